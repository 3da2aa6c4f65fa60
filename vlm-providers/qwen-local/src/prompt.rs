//! Turns a provider-neutral [`VlmRequest`] into Qwen2-VL chat messages:
//! images become `<|vision_start|><|image_pad|><|vision_end|>` at their
//! place among the text parts (exactly what Qwen2-VL's chat template writes
//! for an `{"type": "image"}` part), preprocessed the paper's way.
use image::RgbImage;
use vadf_api::{ContentPart, VlmRequest};
use vadf_vlm_common::{preprocess, thin_images, ImageOptions};

use crate::QwenLocalError;

/// The placeholder Qwen2-VL's chat template writes for one image; the
/// processor expands `<|image_pad|>` to the image's token count.
pub const IMAGE_PLACEHOLDER: &str = "<|vision_start|><|image_pad|><|vision_end|>";

/// Qwen2's control tokens; text parts must not carry them (one stray
/// `<|image_pad|>` would shift every image), so they are removed with a warning.
pub const CONTROL_TOKENS: [&str; 8] = [
    "<|im_start|>",
    "<|im_end|>",
    "<|endoftext|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
];

/// A request as the engine takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatPrompt {
    /// The system message, if any.
    pub system: Option<String>,
    /// The user message with one [`IMAGE_PLACEHOLDER`] per image, in order.
    pub user: String,
    /// The preprocessed images, in placeholder order.
    pub images: Vec<RgbImage>,
}

/// Builds the prompt; at most `max_images` images are kept (uniformly, first
/// and last included; a warning names the kept ones).
pub fn build(
    request: &VlmRequest,
    opts: &ImageOptions,
    max_images: Option<usize>,
    who: &str,
) -> Result<ChatPrompt, QwenLocalError> {
    let mut user = String::new();
    let mut images = Vec::new();
    for part in thin_images(&request.parts, max_images, who) {
        match part {
            ContentPart::Text(t) => user.push_str(&strip_control(t, who)),
            ContentPart::Image(frame) => {
                let img = preprocess::preprocess(frame, opts).map_err(|e| {
                    QwenLocalError::Image(format!("image {} of the request: {e}", images.len()))
                })?;
                user.push_str(IMAGE_PLACEHOLDER);
                images.push(img);
            }
        }
    }
    if user.is_empty() {
        return Err(QwenLocalError::Request(
            "the request has no text and no image".into(),
        ));
    }
    Ok(ChatPrompt {
        system: request.system.as_deref().map(|s| strip_control(s, who)),
        user,
        images,
    })
}

fn strip_control(text: &str, who: &str) -> String {
    let mut out = text.to_string();
    for t in CONTROL_TOKENS {
        if out.contains(t) {
            tracing::warn!(target: "vadf::vlm", "{who}: removed the control token {t} from the prompt text");
            out = out.replace(t, "");
        }
    }
    out
}
