//! Frames of LeRobot's mp4 camera videos at the data rows' timestamps.
//!
//! LeRobot picks, for each query timestamp, the decoded frame whose
//! presentation time is nearest, and refuses the row when that frame is
//! `tolerance_s` (default 1e-4 s) or more away (`decode_video_frames`); the
//! same rule here. One file is decoded once, front to back, keeping only the
//! previous frame: the queries are answered in time order as the decoder
//! passes them.
//!
//! Decoding is ffmpeg's (`ffmpeg-next` over the system's libavformat,
//! libavcodec and libswscale; Debian's decode AV1, LeRobot's default codec,
//! through libdav1d), behind the crate feature `video`. Without it, a video
//! feature is a clear error saying how to build with it.
use std::path::Path;

use vadf_api::RgbFrame;

use crate::DataError;

/// A video error about `path` and the feature `key`.
pub(crate) fn video_err(path: &Path, key: &str, message: impl Into<String>) -> DataError {
    DataError::Video {
        path: path.to_path_buf(),
        key: key.to_string(),
        message: message.into(),
    }
}

/// An error unless the video `path` of feature `key` exists (checked for every
/// file before any is decoded).
pub(crate) fn check_exists(path: &Path, key: &str) -> Result<(), DataError> {
    if path.is_file() {
        return Ok(());
    }
    Err(video_err(
        path,
        key,
        "missing: meta/info.json's video_path names this file for the feature; \
         the dataset is incomplete (download its videos too)",
    ))
}

/// The frame nearest each of `queries` (seconds, any order) in the video
/// `path` of feature `key`, which must be `width` × `height`.
pub(crate) fn frames_at(
    path: &Path,
    key: &str,
    (width, height): (u32, u32),
    queries: &[f64],
    tolerance_s: f64,
) -> Result<Vec<RgbFrame>, DataError> {
    let mut order: Vec<usize> = (0..queries.len()).collect();
    order.sort_by(|&a, &b| queries[a].total_cmp(&queries[b]));
    let sorted: Vec<f64> = order.iter().map(|&i| queries[i]).collect();
    let picked = decode::nearest(path, key, (width, height), &sorted, tolerance_s)?;
    let mut out: Vec<Option<RgbFrame>> = vec![None; queries.len()];
    for (frame, &i) in picked.into_iter().zip(&order) {
        out[i] = Some(frame);
    }
    Ok(out.into_iter().flatten().collect())
}

#[cfg(feature = "video")]
mod decode {
    use std::path::Path;
    use std::sync::Once;

    use ffmpeg_next as ff;
    use vadf_api::RgbFrame;

    use super::video_err;
    use crate::DataError;

    /// The tolerance check, as LeRobot's: the nearest frame must be closer than `tolerance_s`.
    fn check_near(
        path: &Path,
        key: &str,
        query: f64,
        nearest: Option<f64>,
        last: Option<f64>,
        tolerance_s: f64,
    ) -> Result<(), DataError> {
        match nearest {
            Some(t) if (t - query).abs() < tolerance_s => Ok(()),
            Some(t) => Err(video_err(
                path,
                key,
                format!(
                    "no frame at timestamp {query:.6} s: the nearest is at {t:.6} s ({:.6} s away, \
                     tolerance {tolerance_s} s){}; the data rows and the video disagree (LeRobot \
                     refuses this row too)",
                    (t - query).abs(),
                    match last {
                        Some(l) if query > l => format!(", past the video's last frame at {l:.6} s"),
                        _ => String::new(),
                    }
                ),
            )),
            None => Err(video_err(path, key, "the video has no frames")),
        }
    }

    fn init() {
        static INIT: Once = Once::new();
        INIT.call_once(|| {
            // `init` only registers; it cannot fail on the libraries we link
            let _ = ff::init();
            ff::util::log::set_level(ff::util::log::Level::Error);
        });
    }

    /// Copies a packed RGB24 frame (rows `stride` bytes apart) out of ffmpeg's buffer.
    fn rgb(frame: &ff::util::frame::video::Video) -> Result<RgbFrame, vadf_api::VadfError> {
        let (w, h) = (frame.width(), frame.height());
        let stride = frame.stride(0);
        let row = w as usize * 3;
        let data = frame.data(0);
        let mut px = Vec::with_capacity(row * h as usize);
        for y in 0..h as usize {
            px.extend_from_slice(&data[y * stride..y * stride + row]);
        }
        RgbFrame::new(w, h, px)
    }

    /// The frame nearest each of `queries` (ascending), decoding `path` once.
    pub(super) fn nearest(
        path: &Path,
        key: &str,
        (width, height): (u32, u32),
        queries: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<RgbFrame>, DataError> {
        init();
        let err = |m: String| video_err(path, key, m);
        let mut input =
            ff::format::input(path).map_err(|e| err(format!("cannot open it as a video ({e})")))?;
        let stream = input
            .streams()
            .best(ff::media::Type::Video)
            .ok_or_else(|| err("no video stream in the file".into()))?;
        let index = stream.index();
        let tb = f64::from(stream.time_base());
        let params = stream.parameters();
        let id = params.id();
        if ff::decoder::find(id).is_none() {
            return Err(err(format!(
                "its codec ({}) has no decoder in this machine's ffmpeg (libavcodec {}): install \
                 an ffmpeg that decodes it (Debian's libavcodec decodes LeRobot's AV1 through \
                 libdav1d, H.264 and HEVC natively)",
                codec_name(id),
                version(ff::codec::version())
            )));
        }
        let mut decoder = ff::codec::context::Context::from_parameters(params)
            .and_then(|c| c.decoder().video())
            .map_err(|e| err(format!("cannot start the {} decoder ({e})", codec_name(id))))?;
        if (decoder.width(), decoder.height()) != (width, height) {
            return Err(err(format!(
                "the video is {}x{} (width x height), meta/info.json declares the feature's \
                 shape as [{height}, {width}, 3]",
                decoder.width(),
                decoder.height()
            )));
        }
        let mut scaler = ff::software::scaling::Context::get(
            decoder.format(),
            width,
            height,
            ff::format::Pixel::RGB24,
            width,
            height,
            ff::software::scaling::Flags::BILINEAR,
        )
        .map_err(|e| {
            err(format!(
                "cannot convert {:?} to RGB ({e})",
                decoder.format()
            ))
        })?;

        let mut out = Vec::with_capacity(queries.len());
        // the frame before the last one decoded, and the last one: (time, rgb)
        let mut prev: Option<(f64, RgbFrame)> = None;
        let mut decoded = ff::util::frame::video::Video::empty();
        let mut converted = ff::util::frame::video::Video::empty();
        let mut answer = |t: f64, frame: RgbFrame, out: &mut Vec<RgbFrame>| {
            // every query up to `t` is answered by `prev` or this frame, whichever is nearer
            while out.len() < queries.len() && queries[out.len()] <= t {
                let q = queries[out.len()];
                let pick = match &prev {
                    Some((pt, pf)) if q - pt < t - q => (*pt, pf.clone()),
                    _ => (t, frame.clone()),
                };
                check_near(path, key, q, Some(pick.0), None, tolerance_s)?;
                out.push(pick.1);
            }
            prev = Some((t, frame));
            Ok::<(), DataError>(())
        };
        let mut receive =
            |decoder: &mut ff::decoder::Video, out: &mut Vec<RgbFrame>| -> Result<(), DataError> {
                while decoder.receive_frame(&mut decoded).is_ok() {
                    let pts = decoded.timestamp().or(decoded.pts()).ok_or_else(|| {
                        err("a decoded frame has no presentation timestamp".into())
                    })?;
                    scaler
                        .run(&decoded, &mut converted)
                        .map_err(|e| err(format!("RGB conversion failed ({e})")))?;
                    let frame = rgb(&converted).map_err(|e| err(e.to_string()))?;
                    answer(pts as f64 * tb, frame, out)?;
                }
                Ok(())
            };
        for (s, packet) in input.packets() {
            if out.len() == queries.len() {
                break;
            }
            if s.index() != index {
                continue;
            }
            decoder
                .send_packet(&packet)
                .map_err(|e| err(format!("corrupt video data ({e})")))?;
            receive(&mut decoder, &mut out)?;
        }
        if out.len() < queries.len() {
            decoder
                .send_eof()
                .map_err(|e| err(format!("corrupt video data at its end ({e})")))?;
            receive(&mut decoder, &mut out)?;
        }
        // queries after the last frame: only that frame can answer them
        let last = prev.as_ref().map(|(t, _)| *t);
        while out.len() < queries.len() {
            let q = queries[out.len()];
            check_near(path, key, q, last, last, tolerance_s)?;
            out.push(prev.as_ref().expect("a last frame exists").1.clone());
        }
        Ok(out)
    }

    fn codec_name(id: ff::codec::Id) -> String {
        match id {
            ff::codec::Id::None => "unknown to ffmpeg".into(),
            other => other.name().to_string(),
        }
    }

    fn version(v: u32) -> String {
        format!("{}.{}.{}", v >> 16, (v >> 8) & 0xff, v & 0xff)
    }
}

#[cfg(not(feature = "video"))]
mod decode {
    use std::path::Path;

    use vadf_api::RgbFrame;

    use super::video_err;
    use crate::DataError;

    pub(super) fn nearest(
        path: &Path,
        key: &str,
        _: (u32, u32),
        _: &[f64],
        _: f64,
    ) -> Result<Vec<RgbFrame>, DataError> {
        Err(video_err(
            path,
            key,
            "this vadf was built without video decoding: rebuild with `--features video` \
             (it needs ffmpeg's libraries, on Debian `apt-get install libavformat-dev \
             libavcodec-dev libswscale-dev pkg-config clang`)",
        ))
    }
}
