//! Episode videos (`[eval] videos`): the frames the robot showed in an
//! episode, as an animated GIF (the `gif` crate) at the robot's control
//! rate, each frame scaled up (to at least [`MIN_WIDTH`] pixels) under a caption band — the variant and seed,
//! then the chunk's stage, N_a and N_d and the step (8×8 glyphs of the
//! `font8x8` crate) — and the last frame held with the outcome.
use std::collections::HashMap;
use std::ops::Range;
use std::path::Path;
use std::sync::{Arc, Mutex};

use font8x8::UnicodeFonts;
use vadf_api::{Observation, Result, RgbFrame, RobotIo, RobotSpec, StepOutcome, VadfError};
use vadf_runtime::rollout::EpisodeRecord;

/// Width the frames are scaled up to at least (nearest neighbour, at most
/// ×[`MAX_SCALE`]): 36 caption glyphs.
const MIN_WIDTH: usize = 36 * 8;
/// Largest frame scale.
const MAX_SCALE: usize = 6;
/// Caption band height, pixels: two lines of 8×8 glyphs with margins.
const BAND: usize = 2 * 8 + 6;
/// The last frame is held this many control periods.
const HOLD: u16 = 10;

/// Frames of the episodes being filmed, by reset seed (the workers' robots share it).
pub struct Film {
    seeds: Range<u64>,
    frames: Mutex<HashMap<u64, Vec<RgbFrame>>>,
}

impl Film {
    /// Films the episodes whose reset seed is in `seeds`.
    pub fn new(seeds: Range<u64>) -> Arc<Self> {
        Arc::new(Film {
            seeds,
            frames: Mutex::new(HashMap::new()),
        })
    }

    fn with<R>(&self, f: impl FnOnce(&mut HashMap<u64, Vec<RgbFrame>>) -> R) -> R {
        f(&mut self.frames.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// The frames of episode `seed`, if it was filmed (removed from the film).
    pub fn take(&self, seed: u64) -> Option<Vec<RgbFrame>> {
        self.with(|m| m.remove(&seed))
    }
}

/// A robot whose frames go to a [`Film`] in the episodes it films.
pub struct Filming {
    inner: Box<dyn RobotIo>,
    film: Arc<Film>,
    seed: Option<u64>,
}

impl Filming {
    /// Films `inner`'s episodes of `film`'s seeds.
    pub fn new(inner: Box<dyn RobotIo>, film: Arc<Film>) -> Self {
        Filming {
            inner,
            film,
            seed: None,
        }
    }

    fn keep(&self, obs: &Observation) -> Result<()> {
        let Some(seed) = self.seed else {
            return Ok(());
        };
        let frame = obs.image.clone().ok_or_else(|| {
            VadfError::invalid(
                "eval.videos",
                format!(
                    "`{}` shows no camera frames to film; for the sim set `[robot] obs_image = true` \
                     (a policy without `policy.image_size` ignores them), or set `[eval] videos = 0`",
                    self.inner.spec().name
                ),
            )
        })?;
        self.film.with(|m| m.entry(seed).or_default().push(frame));
        Ok(())
    }
}

impl RobotIo for Filming {
    fn spec(&self) -> &RobotSpec {
        self.inner.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.inner.reset(seed)?;
        self.seed = self.film.seeds.contains(&seed).then_some(seed);
        if let Some(s) = self.seed {
            self.film.with(|m| m.insert(s, Vec::new()));
        }
        self.keep(&obs)?;
        Ok(obs)
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        let out = self.inner.act(action)?;
        self.keep(&out.observation)?;
        Ok(out)
    }

    fn safe_stop(&mut self) -> Result<()> {
        self.inner.safe_stop()
    }
}

/// An RGB canvas the frames and captions are drawn on.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Canvas {
            w,
            h,
            rgb: vec![0; w * h * 3],
        }
    }

    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = 3 * (y * self.w + x);
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// `text` at (x, y) in 8×8 glyphs; characters without a glyph show as `?`.
    fn text(&mut self, x: usize, y: usize, text: &str, c: [u8; 3]) {
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        self.set(x + 8 * i + col, y + row, c);
                    }
                }
            }
        }
    }

    /// `frame` scaled by `scale` with its top-left corner at (0, top).
    fn frame(&mut self, f: &RgbFrame, top: usize, scale: usize) {
        let (fw, fh) = (f.width as usize, f.height as usize);
        for y in 0..fh * scale {
            for x in 0..fw * scale {
                let i = 3 * ((y / scale) * fw + x / scale);
                if let Some(p) = f.data.get(i..i + 3) {
                    self.set(x, top + y, [p[0], p[1], p[2]]);
                }
            }
        }
    }
}

/// The scale of frames `width` pixels wide.
fn scale_for(width: usize) -> usize {
    MIN_WIDTH.div_ceil(width.max(1)).clamp(1, MAX_SCALE)
}

/// The caption's second line at frame `t` (frame 0: after the reset; frame
/// t: after step t): the chunk being executed, its stage and budget.
fn chunk_caption(rec: &EpisodeRecord, t: usize) -> String {
    match rec.chunks.iter().rev().find(|c| c.step <= t) {
        Some(c) => format!(
            "{} N_a {} N_d {} t {t}",
            c.stage.as_deref().unwrap_or("-"),
            c.n_action_steps,
            c.n_denoise_steps
        ),
        None => format!("t {t}"),
    }
}

/// Writes episode `rec`'s `frames` as `path` (a GIF) captioned with `label`.
///
/// # Errors
/// No frames, frames of different sizes or too large for a GIF, or the file
/// cannot be written (encoded in memory, then written crash-safely: no
/// half-written video).
pub fn write_gif(
    path: &Path,
    label: &str,
    rec: &EpisodeRecord,
    frames: &[RgbFrame],
    control_hz: f64,
) -> Result<()> {
    let first = frames.first().ok_or_else(|| {
        VadfError::invalid("eval.videos", format!("episode {} has no frames", rec.seed))
    })?;
    if let Some(f) = frames
        .iter()
        .find(|f| (f.width, f.height) != (first.width, first.height))
    {
        return Err(VadfError::invalid(
            "eval.videos",
            format!(
                "frames of {}x{} and {}x{} in episode {}: a video needs one size",
                first.width, first.height, f.width, f.height, rec.seed
            ),
        ));
    }
    let scale = scale_for(first.width as usize);
    let (w, h) = (
        first.width as usize * scale,
        first.height as usize * scale + BAND,
    );
    let (gw, gh) = (u16::try_from(w), u16::try_from(h));
    let (Ok(gw), Ok(gh)) = (gw, gh) else {
        return Err(VadfError::invalid(
            "eval.videos",
            format!("{w}x{h} is too large for a GIF"),
        ));
    };
    let delay = (100.0 / control_hz.max(1e-3)).round().clamp(1.0, 6000.0) as u16;
    let gif_err = |e: gif::EncodingError| VadfError::invalid("eval.videos", e.to_string());
    let outcome = if rec.success { "success" } else { "failure" };
    let title = format!("{label} seed {}", rec.seed);
    let mut bytes = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut bytes, gw, gh, &[]).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        let last = frames.len() - 1;
        for (t, f) in frames.iter().enumerate() {
            let mut c = Canvas::new(w, h);
            c.text(3, 2, &title, [255, 255, 255]);
            let (line, colour) = if t == last {
                let colour = if rec.success {
                    [120, 230, 120]
                } else {
                    [240, 110, 110]
                };
                (format!("{outcome} after {} steps", rec.steps), colour)
            } else {
                (chunk_caption(rec, t), [255, 220, 120])
            };
            c.text(3, 12, &line, colour);
            c.frame(f, BAND, scale);
            let mut frame = gif::Frame::from_rgb_speed(gw, gh, &c.rgb, 10);
            frame.delay = if t == last { delay * HOLD } else { delay };
            enc.write_frame(&frame).map_err(gif_err)?;
        }
    }
    vadf_api::atomic::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_runtime::rollout::ChunkRecord;

    fn record() -> EpisodeRecord {
        let chunk = |step, stage: &str, na, nd| ChunkRecord {
            step,
            stage: Some(stage.into()),
            true_stage: None,
            n_action_steps: na,
            n_denoise_steps: nd,
            latency_ms: 1.0,
            scheduler_ms: 0.0,
            stall_ms: 1.0,
            skipped_actions: 0,
            note: None,
        };
        EpisodeRecord {
            seed: 7,
            success: true,
            early_success: true,
            steps: 3,
            max_reward: 1.0,
            chunks: vec![chunk(0, "reach", 2, 30), chunk(2, "grasp", 8, 20)],
        }
    }

    fn frame(v: u8) -> RgbFrame {
        RgbFrame {
            width: 4,
            height: 3,
            data: vec![v; 36],
        }
    }

    #[test]
    fn captions_follow_the_chunk_being_executed() {
        let r = record();
        assert_eq!(chunk_caption(&r, 0), "reach N_a 2 N_d 30 t 0");
        assert_eq!(chunk_caption(&r, 1), "reach N_a 2 N_d 30 t 1");
        assert_eq!(chunk_caption(&r, 2), "grasp N_a 8 N_d 20 t 2");
    }

    #[test]
    fn a_gif_holds_every_frame_scaled_under_its_caption() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("v.gif");
        let frames: Vec<RgbFrame> = (0..4).map(|i| frame(60 * i)).collect();
        write_gif(&path, "DDPM + HVTS", &record(), &frames, 10.0).unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut d = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        assert_eq!(scale_for(4), MAX_SCALE);
        assert_eq!((scale_for(96), scale_for(112), scale_for(400)), (3, 3, 1));
        let s = MAX_SCALE as u16;
        assert_eq!((d.width(), d.height()), (4 * s, 3 * s + BAND as u16));
        let mut delays = Vec::new();
        let mut last_pixel = 0;
        while let Some(f) = d.read_next_frame().unwrap() {
            delays.push(f.delay);
            // bottom-right pixel: the frame's grey value
            last_pixel = f.buffer[f.buffer.len() - 4];
        }
        assert_eq!(delays, [10, 10, 10, 100], "10 Hz, the last frame held");
        assert!(last_pixel.abs_diff(180) <= 8, "{last_pixel}");
    }

    #[test]
    fn frames_of_two_sizes_or_none_are_refused_and_nothing_is_written() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("v.gif");
        let mut odd = frame(0);
        odd.width = 2;
        odd.data.truncate(18);
        let e = write_gif(&path, "x", &record(), &[frame(0), odd], 10.0).unwrap_err();
        assert!(e.to_string().contains("one size"), "{e}");
        assert!(write_gif(&path, "x", &record(), &[], 10.0).is_err());
        assert!(!path.exists());
    }
}
