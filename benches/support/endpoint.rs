//! The VLM server double as the closed-loop benchmark's endpoint (shared by
//! `benches/hvts_vlm.rs` and `tests/bench_hvts_vlm.rs`): each request's text
//! and last image go to the setting's responder; what it cannot answer comes
//! back as HTTP 400 with its reason.
use std::sync::Arc;

use vadf::bench::hvts_vlm::{Endpoint, Responder};
use vadf_test_double::{decode_png, openai_images, openai_text, Scripted, VlmTestDouble};

/// The double with a responder per setting.
pub struct Double(pub VlmTestDouble);

impl Endpoint for Double {
    fn base_url(&self) -> String {
        self.0.base_url()
    }

    fn serve(&self, responder: Arc<Responder>) {
        self.0.respond_with(move |body| {
            let frame = openai_images(body)
                .last()
                .ok_or_else(|| "the request has no image".to_string())
                .and_then(|url| decode_png(url));
            let reply =
                frame.and_then(|(w, h, rgb)| responder.answer(&openai_text(body), (w, h, &rgb)));
            match reply {
                Ok(text) => Scripted::text(text),
                Err(message) => Scripted::Status(400, message),
            }
        });
    }
}
