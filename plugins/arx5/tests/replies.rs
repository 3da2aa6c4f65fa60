//! Untrusted sidecar replies against fake sidecars (plain loopback TCP, no
//! Python): a reply line over the cap and a reply trickled byte by byte are
//! errors that break the connection, never an unbounded read or a read that
//! lasts as long as the peer likes. (Field checks of `hello` and states:
//! tests/guards.rs and the unit tests of src/validate.rs.)
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

use vadf_arx5::protocol::{Conn, MAX_REPLY_BYTES};
use vadf_arx5::Arx5Error;

/// A one-connection sidecar that answers the first request with `reply`.
fn fake_sidecar(reply: impl FnOnce(&mut TcpStream) + Send + 'static) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        let mut request = String::new();
        BufReader::new(s.try_clone().unwrap())
            .read_line(&mut request)
            .unwrap();
        reply(&mut s);
    });
    addr
}

fn lost_detail(e: Arx5Error) -> String {
    match e {
        Arx5Error::Lost { detail, .. } => detail,
        other => panic!("expected a lost connection, got {other}"),
    }
}

#[test]
fn a_reply_line_over_the_cap_is_an_error() {
    let addr = fake_sidecar(|s| {
        let pad = "x".repeat(MAX_REPLY_BYTES + 1);
        // The client stops reading at the cap and closes: a failed write is fine.
        let _ = writeln!(s, "{{\"id\":1,\"ok\":true,\"pad\":\"{pad}\"}}");
    });
    let mut c = Conn::connect(&addr, Duration::from_secs(30)).unwrap();
    let detail = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(
        detail.contains(&format!("longer than {MAX_REPLY_BYTES} bytes")),
        "{detail}"
    );
    // The stream is mid-line: the connection stays broken.
    let again = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(again.contains("already failed"), "{again}");
}

#[test]
fn a_trickled_reply_hits_the_deadline_of_the_whole_reply() {
    // One byte every 20 ms, each well inside the 300 ms timeout, for 6 s:
    // a timeout per read would wait for all of it and then succeed.
    let addr = fake_sidecar(|s| {
        let reply = format!("{{\"id\":1,\"ok\":true,\"pad\":\"{}\"}}\n", "x".repeat(300));
        for b in reply.as_bytes() {
            if s.write_all(&[*b]).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    });
    let mut c = Conn::connect(&addr, Duration::from_millis(300)).unwrap();
    let detail = lost_detail(c.request("get_state", serde_json::Value::Null).unwrap_err());
    assert!(detail.contains("did not finish within 0.3 s"), "{detail}");
}
