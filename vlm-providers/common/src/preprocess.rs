//! The paper's image preprocessing for the VLM, shared by every provider:
//! RGB, aspect-preserving resize to fit `size`×`size`, centre pad to
//! `size`×`size`, then Qwen2-VL's pixel bounds (`smart_resize`: sides rounded
//! to multiples of 28, total pixels within `[min_pixels, max_pixels]`), and
//! PNG + base64 encoding.
use base64::Engine;
use image::{imageops::FilterType, Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use vadf_api::RgbFrame;

use crate::VlmCommonError;

/// Qwen2-VL's patch merge size: one token per 28×28 pixels.
pub const PATCH_FACTOR: u32 = 28;

/// Image preprocessing parameters; defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImageOptions {
    /// Side of the square canvas images are fitted and padded into (paper: 448).
    pub size: u32,
    /// Lower pixel bound (paper: 256·28·28 = 200704).
    pub min_pixels: u64,
    /// Upper pixel bound (paper: 1280·28·28 = 1003520).
    pub max_pixels: u64,
}

impl Default for ImageOptions {
    fn default() -> Self {
        ImageOptions {
            size: 448,
            min_pixels: 256 * 28 * 28,
            max_pixels: 1280 * 28 * 28,
        }
    }
}

impl ImageOptions {
    /// Checks the values; the message names the key and the valid range.
    pub fn check(&self) -> Result<(), String> {
        if !(PATCH_FACTOR..=4096).contains(&self.size) {
            return Err(format!(
                "image.size = {} is out of range; valid: {PATCH_FACTOR} ..= 4096",
                self.size
            ));
        }
        let f2 = (PATCH_FACTOR * PATCH_FACTOR) as u64;
        if self.min_pixels < f2 || self.min_pixels > self.max_pixels {
            return Err(format!(
                "image.min_pixels = {} / image.max_pixels = {}: need {f2} <= min_pixels <= max_pixels",
                self.min_pixels, self.max_pixels
            ));
        }
        Ok(())
    }
}

/// Qwen2-VL's `smart_resize`: the `(height, width)` an image of
/// `height`×`width` is resized to so both sides are multiples of `factor`
/// and the pixel count lies in `[min_pixels, max_pixels]`, keeping the
/// aspect ratio as closely as possible.
pub fn smart_resize(
    height: u32,
    width: u32,
    factor: u32,
    min_pixels: u64,
    max_pixels: u64,
) -> Result<(u32, u32), VlmCommonError> {
    if height == 0 || width == 0 {
        return Err(VlmCommonError::Image(format!(
            "image is {width}x{height}; both sides must be positive"
        )));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(VlmCommonError::Image(format!(
            "image is {width}x{height}; aspect ratio must be below 200"
        )));
    }
    let mut h_bar = ((h / f).round_ties_even() * f).max(f);
    let mut w_bar = ((w / f).round_ties_even() * f).max(f);
    if h_bar * w_bar > max_pixels as f64 {
        let beta = (h * w / max_pixels as f64).sqrt();
        h_bar = ((h / beta / f).floor() * f).max(f);
        w_bar = ((w / beta / f).floor() * f).max(f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as u32, w_bar as u32))
}

/// Applies the paper's preprocessing to a frame: fit inside
/// `size`×`size` keeping the aspect ratio (bicubic), centre pad with black to
/// `size`×`size`, then the pixel bounds.
pub fn preprocess(frame: &RgbFrame, opts: &ImageOptions) -> Result<RgbImage, VlmCommonError> {
    let img =
        RgbImage::from_raw(frame.width, frame.height, frame.data.clone()).ok_or_else(|| {
            VlmCommonError::Image(format!(
                "frame buffer has {} bytes, expected {}x{}x3 = {}",
                frame.data.len(),
                frame.width,
                frame.height,
                frame.width as usize * frame.height as usize * 3
            ))
        })?;
    if frame.width == 0 || frame.height == 0 {
        return Err(VlmCommonError::Image(format!(
            "frame is {}x{}; both sides must be positive",
            frame.width, frame.height
        )));
    }
    let s = opts.size;
    let scale = (s as f64 / frame.width as f64).min(s as f64 / frame.height as f64);
    let nw = ((frame.width as f64 * scale).round() as u32).clamp(1, s);
    let nh = ((frame.height as f64 * scale).round() as u32).clamp(1, s);
    let resized = if (nw, nh) == (frame.width, frame.height) {
        img
    } else {
        image::imageops::resize(&img, nw, nh, FilterType::CatmullRom)
    };
    let mut canvas = RgbImage::from_pixel(s, s, Rgb([0, 0, 0]));
    image::imageops::overlay(
        &mut canvas,
        &resized,
        ((s - nw) / 2) as i64,
        ((s - nh) / 2) as i64,
    );
    let (h, w) = smart_resize(s, s, PATCH_FACTOR, opts.min_pixels, opts.max_pixels)?;
    if (w, h) != (s, s) {
        canvas = image::imageops::resize(&canvas, w, h, FilterType::CatmullRom);
    }
    Ok(canvas)
}

/// PNG-encodes an image and returns the standard base64 text (no prefix).
pub fn png_base64(img: &RgbImage) -> Result<String, VlmCommonError> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| VlmCommonError::Image(format!("PNG encoding failed: {e}")))?;
    Ok(base64::engine::general_purpose::STANDARD.encode(bytes))
}

/// [`preprocess`] then [`png_base64`]: what providers put on the wire.
pub fn frame_png_base64(frame: &RgbFrame, opts: &ImageOptions) -> Result<String, VlmCommonError> {
    png_base64(&preprocess(frame, opts)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32) -> RgbFrame {
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend_from_slice(&[200, (x % 256) as u8, (y % 256) as u8]);
            }
        }
        RgbFrame::new(w, h, data).unwrap()
    }

    #[test]
    fn paper_defaults_give_448_square() {
        let o = ImageOptions::default();
        assert_eq!(o.min_pixels, 448 * 448);
        for (w, h) in [(96, 96), (640, 480), (100, 30), (448, 448), (1000, 2000)] {
            let img = preprocess(&frame(w, h), &o).unwrap();
            assert_eq!((img.width(), img.height()), (448, 448), "{w}x{h}");
        }
    }

    #[test]
    fn aspect_is_preserved_and_padding_is_centred_black() {
        // 200x100 scales by 2.24 to 448x224, padded 112 rows above and below.
        let img = preprocess(&frame(200, 100), &ImageOptions::default()).unwrap();
        assert_eq!(img.get_pixel(224, 50).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(224, 400).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(224, 224).0[0], 200);
        assert_eq!(img.get_pixel(224, 113).0[0], 200);
        assert_eq!(img.get_pixel(224, 334).0[0], 200);
    }

    #[test]
    fn smart_resize_matches_qwen() {
        // Values from Qwen2-VL's image processor.
        let (min, max) = (256 * 28 * 28, 1280 * 28 * 28);
        assert_eq!(smart_resize(448, 448, 28, min, max).unwrap(), (448, 448));
        assert_eq!(smart_resize(1080, 1920, 28, min, max).unwrap(), (728, 1316));
        assert_eq!(smart_resize(100, 100, 28, min, max).unwrap(), (448, 448));
        assert!(smart_resize(1, 500, 28, min, max).is_err());
        assert!(smart_resize(0, 5, 28, min, max).is_err());
    }

    #[test]
    fn smaller_canvas_is_lifted_to_min_pixels() {
        let o = ImageOptions {
            size: 224,
            ..ImageOptions::default()
        };
        let img = preprocess(&frame(96, 96), &o).unwrap();
        assert_eq!((img.width(), img.height()), (448, 448));
    }

    #[test]
    fn bad_frame_is_an_error() {
        let f = RgbFrame {
            width: 4,
            height: 4,
            data: vec![0; 10],
        };
        let e = preprocess(&f, &ImageOptions::default()).unwrap_err();
        assert!(e.to_string().contains("10 bytes"), "{e}");
    }

    #[test]
    fn png_round_trip() {
        let b = frame_png_base64(&frame(50, 20), &ImageOptions::default()).unwrap();
        let bytes = base64::engine::general_purpose::STANDARD.decode(b).unwrap();
        let img = image::load_from_memory(&bytes).unwrap();
        assert_eq!((img.width(), img.height()), (448, 448));
    }
}
