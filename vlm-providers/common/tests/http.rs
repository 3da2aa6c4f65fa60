//! `JsonEndpoint` against the loopback VLM test double: retries, the
//! response-size cap, error bodies.
use serde_json::json;
use vadf_test_double::{refused_url, Scripted, VlmTestDouble, Wire};
use vadf_vlm_common::{JsonEndpoint, RetryPolicy, UsageCounter, VlmCommonError};

const FAST: RetryPolicy = RetryPolicy {
    max_retries: 2,
    backoff_ms: 1,
    max_backoff_ms: 5,
};

fn endpoint(d: &VlmTestDouble) -> JsonEndpoint {
    JsonEndpoint::new(format!("{}/api/chat", d.base_url()), None, 10.0, FAST).unwrap()
}

fn post(e: &JsonEndpoint, usage: &UsageCounter) -> Result<serde_json::Value, VlmCommonError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(e.post_json(&json!({"model": "m"}), usage))
}

#[test]
fn retries_then_parses_the_reply() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.push([
        Scripted::Status(503, "busy".into()),
        Scripted::Status(429, "slow down".into()),
        Scripted::text("ok"),
    ]);
    let usage = UsageCounter::default();
    let v = post(&endpoint(&d), &usage).unwrap();
    assert_eq!(v["message"]["content"], "ok");
    assert_eq!(d.requests().len(), 3);
    assert_eq!(d.requests()[0]["model"], "m");
    assert_eq!(usage.totals().retries, 2);
}

#[test]
fn refused_connection_is_retried_then_named() {
    let e = JsonEndpoint::new(format!("{}/api/chat", refused_url()), None, 10.0, FAST).unwrap();
    let usage = UsageCounter::default();
    let err = post(&e, &usage).unwrap_err();
    assert!(matches!(err, VlmCommonError::Connect { .. }), "{err}");
    assert!(err.to_string().contains("cannot connect"), "{err}");
    let t = usage.totals();
    assert_eq!((t.retries, t.failures), (2, 1));
}

#[test]
fn oversized_reply_is_refused_with_a_clear_error() {
    let d = VlmTestDouble::start(Wire::Ollama);
    let big = format!("{{\"message\": {{\"content\": \"{}\"}}}}", "x".repeat(4096));
    d.push([Scripted::RawBody(big.clone()), Scripted::RawBody(big)]);
    let usage = UsageCounter::default();
    let e = endpoint(&d).with_max_response_bytes(1024);
    let err = post(&e, &usage).unwrap_err();
    assert!(
        matches!(err, VlmCommonError::TooLarge { limit: 1024, .. }),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("more than 1024 bytes") && msg.contains("base_url"),
        "{msg}"
    );
    assert_eq!(d.requests().len(), 1, "a too-large reply is not retried");
    // The same body under the default cap is read whole.
    let v = post(&endpoint(&d), &usage).unwrap();
    assert_eq!(v["message"]["content"].as_str().unwrap().len(), 4096);
}

#[test]
fn oversized_error_body_keeps_the_status() {
    let d = VlmTestDouble::start(Wire::Ollama);
    d.push([Scripted::Status(400, "e".repeat(4096))]);
    let usage = UsageCounter::default();
    let err = post(&endpoint(&d).with_max_response_bytes(1024), &usage).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("HTTP 400") && msg.contains("more than 1024 bytes"),
        "{msg}"
    );
}

#[test]
fn long_multi_byte_error_bodies_are_cut_on_a_character() {
    let d = VlmTestDouble::start(Wire::Ollama);
    let body = format!("x{}", "阶段".repeat(300));
    assert!(
        !body.is_char_boundary(500),
        "the cut must fall inside a character"
    );
    d.push([Scripted::Status(400, body.clone()), Scripted::RawBody(body)]);
    let usage = UsageCounter::default();
    let e = endpoint(&d);
    let status = post(&e, &usage).unwrap_err().to_string();
    assert!(
        status.contains("HTTP 400") && status.contains("… (1801 bytes)"),
        "{status}"
    );
    let not_json = post(&e, &usage).unwrap_err().to_string();
    assert!(
        not_json.contains("not JSON") && not_json.contains("(1801 bytes)"),
        "{not_json}"
    );
}

/// A one-shot server on loopback answering 200 with `body` in chunked
/// transfer encoding (no `Content-Length`), `chunk` bytes at a time.
fn chunked_server(body: String, chunk: usize) -> String {
    use std::io::{Read, Write};
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    std::thread::spawn(move || {
        let (mut s, _) = l.accept().unwrap();
        let mut req = Vec::new();
        let mut buf = [0u8; 4096];
        // The request is small: headers and body arrive before we answer.
        while !String::from_utf8_lossy(&req).contains("\"m\"}") {
            let n = s.read(&mut buf).unwrap();
            if n == 0 {
                break;
            }
            req.extend_from_slice(&buf[..n]);
        }
        let mut out = b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ntransfer-encoding: chunked\r\n\r\n".to_vec();
        for c in body.as_bytes().chunks(chunk) {
            out.extend_from_slice(format!("{:x}\r\n", c.len()).as_bytes());
            out.extend_from_slice(c);
            out.extend_from_slice(b"\r\n");
        }
        out.extend_from_slice(b"0\r\n\r\n");
        // The client may hang up once it has read enough.
        let _ = s.write_all(&out);
    });
    format!("http://{addr}/api/chat")
}

#[test]
fn oversized_chunked_reply_without_length_is_refused() {
    let body = format!("{{\"message\": {{\"content\": \"{}\"}}}}", "x".repeat(4096));
    let usage = UsageCounter::default();
    let e = JsonEndpoint::new(chunked_server(body.clone(), 512), None, 10.0, FAST)
        .unwrap()
        .with_max_response_bytes(1024);
    let err = post(&e, &usage).unwrap_err();
    assert!(
        matches!(err, VlmCommonError::TooLarge { limit: 1024, .. }),
        "{err}"
    );
    // Under the cap, the same chunked body is read whole.
    let e = JsonEndpoint::new(chunked_server(body, 512), None, 10.0, FAST).unwrap();
    let v = post(&e, &usage).unwrap();
    assert_eq!(v["message"]["content"].as_str().unwrap().len(), 4096);
}
