//! # vadf-test-double
//!
//! A **test double** of a VLM server: a scripted HTTP server on loopback that
//! speaks the OpenAI-compatible `/v1/chat/completions` wire format and
//! Ollama's native `/api/chat`. Tests point a provider at
//! [`VlmTestDouble::base_url`], script the replies (well-formed, malformed,
//! HTTP errors, slow), and afterwards inspect every request body the server
//! received. It is never linked into the `vadf` binary.
//!
//! The server runs on its own thread with its own tokio runtime, so it works
//! from synchronous tests and from any async runtime alike.
#![warn(missing_docs)]

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::Router;
use base64::Engine;
use serde_json::{json, Value};

/// Which wire format the double speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    /// `POST /v1/chat/completions`, reply in `choices[0].message.content`.
    OpenAi,
    /// `POST /api/chat`, reply in `message.content`.
    Ollama,
}

/// One scripted answer.
#[derive(Debug, Clone)]
pub enum Scripted {
    /// A well-formed reply whose generated text is the string.
    Text(String),
    /// A well-formed reply with token counts.
    TextWithUsage(String, u64, u64),
    /// An HTTP error status with a body.
    Status(u16, String),
    /// A 200 response with this raw body (for malformed JSON envelopes).
    RawBody(String),
    /// Waits, then answers with the inner reply.
    Delayed(Duration, Box<Scripted>),
}

impl Scripted {
    /// Shorthand for [`Scripted::Text`].
    pub fn text(s: impl Into<String>) -> Self {
        Scripted::Text(s.into())
    }

    /// Shorthand for [`Scripted::Delayed`].
    pub fn delayed(ms: u64, inner: Scripted) -> Self {
        Scripted::Delayed(Duration::from_millis(ms), Box::new(inner))
    }
}

/// Answers a request body (see [`VlmTestDouble::respond_with`]).
pub type Responder = Arc<dyn Fn(&Value) -> Scripted + Send + Sync>;

/// Request bodies and headers kept for inspection (the oldest are dropped
/// beyond this, so a long benchmark's images do not pile up).
pub const KEPT_REQUESTS: usize = 256;

#[derive(Default)]
struct Shared {
    script: VecDeque<Scripted>,
    responder: Option<Responder>,
    fallback: Option<Scripted>,
    requests: VecDeque<Value>,
    headers: VecDeque<Vec<(String, String)>>,
    received: usize,
}

#[derive(Clone)]
struct AppState {
    wire: Wire,
    shared: Arc<Mutex<Shared>>,
}

/// The running double. Dropping it stops the server.
pub struct VlmTestDouble {
    addr: SocketAddr,
    wire: Wire,
    shared: Arc<Mutex<Shared>>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl VlmTestDouble {
    /// Starts a double on `127.0.0.1` with an OS-chosen port.
    pub fn start(wire: Wire) -> Self {
        let shared = Arc::new(Mutex::new(Shared::default()));
        let state = AppState {
            wire,
            shared: shared.clone(),
        };
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .enable_all()
                .build()
                .expect("test double runtime");
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
                    .await
                    .expect("bind loopback");
                addr_tx
                    .send(listener.local_addr().expect("local addr"))
                    .expect("send addr");
                let path = match wire {
                    Wire::OpenAi => "/v1/chat/completions",
                    Wire::Ollama => "/api/chat",
                };
                let app = Router::new().route(path, post(handle)).with_state(state);
                // No graceful shutdown: a scripted slow reply must not keep
                // the double alive after the test is done with it.
                tokio::select! {
                    _ = axum::serve(listener, app) => {}
                    _ = stop_rx => {}
                }
            });
            // Slow handlers still sleeping are dropped with the runtime.
            rt.shutdown_timeout(Duration::from_millis(100));
        });
        let addr = addr_rx.recv().expect("test double started");
        VlmTestDouble {
            addr,
            wire,
            shared,
            stop: Some(stop_tx),
            thread: Some(thread),
        }
    }

    /// The base URL a provider is configured with: `http://127.0.0.1:PORT/v1`
    /// for OpenAI, `http://127.0.0.1:PORT` for Ollama.
    pub fn base_url(&self) -> String {
        match self.wire {
            Wire::OpenAi => format!("http://{}/v1", self.addr),
            Wire::Ollama => format!("http://{}", self.addr),
        }
    }

    /// Queues replies, answered in order.
    pub fn push(&self, replies: impl IntoIterator<Item = Scripted>) {
        self.shared
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .script
            .extend(replies);
    }

    /// Answers every request the queue does not with `f(request body)`,
    /// before any fallback. `f` runs on a blocking thread of the server, so
    /// it may take its time (a benchmark holding a reply back); requests are
    /// answered concurrently.
    pub fn respond_with(&self, f: impl Fn(&Value) -> Scripted + Send + Sync + 'static) {
        self.shared
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .responder = Some(Arc::new(f));
    }

    /// Requests received so far (all of them, also those no longer kept).
    pub fn received(&self) -> usize {
        self.shared
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .received
    }

    /// The reply used once the queue is empty (without one: HTTP 500 "script exhausted").
    pub fn set_fallback(&self, reply: Scripted) {
        self.shared
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .fallback = Some(reply);
    }

    /// The request bodies received so far, in order (the last [`KEPT_REQUESTS`]).
    pub fn requests(&self) -> Vec<Value> {
        let s = self.shared.lock().unwrap_or_else(|p| p.into_inner());
        s.requests.iter().cloned().collect()
    }

    /// The headers of the requests received so far (lower-case names; the last [`KEPT_REQUESTS`]).
    pub fn headers(&self) -> Vec<Vec<(String, String)>> {
        let s = self.shared.lock().unwrap_or_else(|p| p.into_inner());
        s.headers.iter().cloned().collect()
    }
}

impl Drop for VlmTestDouble {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn handle(
    State(state): State<AppState>,
    headers: axum::http::HeaderMap,
    body: String,
) -> Response {
    let parsed: Value = serde_json::from_str(&body).unwrap_or(Value::String(body));
    let (scripted, responder) = {
        let mut s = state.shared.lock().unwrap_or_else(|p| p.into_inner());
        s.received += 1;
        s.requests.push_back(parsed.clone());
        s.headers.push_back(
            headers
                .iter()
                .map(|(k, v)| {
                    (
                        k.as_str().to_string(),
                        v.to_str().unwrap_or_default().to_string(),
                    )
                })
                .collect(),
        );
        while s.requests.len() > KEPT_REQUESTS {
            s.requests.pop_front();
            s.headers.pop_front();
        }
        (s.script.pop_front(), s.responder.clone())
    };
    let reply = match (scripted, responder) {
        (Some(r), _) => Some(r),
        (None, Some(f)) => tokio::task::spawn_blocking(move || f(&parsed)).await.ok(),
        (None, None) => None,
    }
    .or_else(|| {
        let s = state.shared.lock().unwrap_or_else(|p| p.into_inner());
        s.fallback.clone()
    });
    let mut reply = match reply {
        Some(r) => r,
        None => return (StatusCode::INTERNAL_SERVER_ERROR, "script exhausted").into_response(),
    };
    loop {
        match reply {
            Scripted::Delayed(d, inner) => {
                tokio::time::sleep(d).await;
                reply = *inner;
            }
            Scripted::Text(t) => return envelope(state.wire, &t, 11, 7),
            Scripted::TextWithUsage(t, p, c) => return envelope(state.wire, &t, p, c),
            Scripted::Status(code, body) => {
                let code = StatusCode::from_u16(code).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
                return (code, body).into_response();
            }
            Scripted::RawBody(b) => {
                return (StatusCode::OK, [("content-type", "application/json")], b).into_response()
            }
        }
    }
}

fn envelope(wire: Wire, text: &str, prompt: u64, completion: u64) -> Response {
    let v = match wire {
        Wire::OpenAi => json!({
            "id": "chatcmpl-double",
            "object": "chat.completion",
            "model": "double",
            "choices": [{"index": 0, "finish_reason": "stop",
                         "message": {"role": "assistant", "content": text}}],
            "usage": {"prompt_tokens": prompt, "completion_tokens": completion,
                      "total_tokens": prompt + completion}
        }),
        Wire::Ollama => json!({
            "model": "double",
            "created_at": "2024-01-01T00:00:00Z",
            "message": {"role": "assistant", "content": text},
            "done": true,
            "prompt_eval_count": prompt,
            "eval_count": completion
        }),
    };
    axum::Json(v).into_response()
}

/// Decodes a base64 PNG (with or without a `data:image/png;base64,` prefix)
/// and returns its `(width, height)`; errors say what was wrong.
pub fn png_size(b64: &str) -> Result<(u32, u32), String> {
    decode_png(b64).map(|(w, h, _)| (w, h))
}

/// Decodes a base64 PNG (with or without a `data:image/png;base64,` prefix)
/// into `(width, height, RGB bytes row by row)`; errors say what was wrong.
pub fn decode_png(b64: &str) -> Result<(u32, u32, Vec<u8>), String> {
    let raw = b64.strip_prefix("data:image/png;base64,").unwrap_or(b64);
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(raw)
        .map_err(|e| format!("not base64: {e}"))?;
    let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
        .map_err(|e| format!("not a PNG: {e}"))?
        .into_rgb8();
    Ok((img.width(), img.height(), img.into_raw()))
}

/// The images of an OpenAI-format request body (data URLs, in message order).
pub fn openai_images(request: &Value) -> Vec<String> {
    let mut out = Vec::new();
    for m in request["messages"].as_array().into_iter().flatten() {
        for p in m["content"].as_array().into_iter().flatten() {
            if p["type"] == "image_url" {
                if let Some(u) = p["image_url"]["url"].as_str() {
                    out.push(u.to_string());
                }
            }
        }
    }
    out
}

/// The text parts of an OpenAI-format request body, system prompt included, joined by newlines.
pub fn openai_text(request: &Value) -> String {
    let mut out = Vec::new();
    for m in request["messages"].as_array().into_iter().flatten() {
        match &m["content"] {
            Value::String(s) => out.push(s.clone()),
            Value::Array(parts) => {
                for p in parts {
                    if p["type"] == "text" {
                        out.push(p["text"].as_str().unwrap_or_default().to_string());
                    }
                }
            }
            _ => {}
        }
    }
    out.join("\n")
}

/// A loopback address where nothing listens (connection refused).
pub fn refused_url() -> String {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let addr = l.local_addr().expect("addr");
    drop(l);
    format!("http://{addr}")
}
