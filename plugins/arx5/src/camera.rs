//! Camera sources for the frames oracles and image policies need: V4L2/UVC
//! devices (behind the `v4l2` cargo feature; a RealSense D435's colour
//! stream shows up as one) and a replay source of recorded frames.
use std::path::{Path, PathBuf};

use vadf_api::RgbFrame;

use crate::Arx5Error;

/// Something that yields RGB frames.
pub trait CameraSource: Send {
    /// Device path or folder, for messages.
    fn describe(&self) -> String;
    /// `[height, width]` of every frame.
    fn size(&self) -> [u32; 2];
    /// The frame for control step `step` of the episode: a live device
    /// returns its newest frame, a replay the recorded frame of that step.
    fn frame(&mut self, step: usize) -> Result<RgbFrame, Arx5Error>;
}

fn decode_file(path: &Path) -> Result<RgbFrame, Arx5Error> {
    let err = |m: String| Arx5Error::Camera {
        source_name: path.display().to_string(),
        message: m,
    };
    let img = image::ImageReader::open(path)
        .map_err(|e| err(format!("cannot open: {e}")))?
        .with_guessed_format()
        .map_err(|e| err(format!("cannot read: {e}")))?
        .decode()
        .map_err(|e| err(format!("cannot decode (PNG or JPEG expected): {e}")))?
        .to_rgb8();
    let (w, h) = img.dimensions();
    RgbFrame::new(w, h, img.into_raw()).map_err(|e| err(e.to_string()))
}

/// Recorded frames: a folder of PNG/JPEG files played in file-name order
/// (`frame_000.png`, `frame_001.png`, ...), or one image file. Step `t` of an
/// episode shows file `t` (modulo the count when looping, else the last).
pub struct ReplaySource {
    name: String,
    files: Vec<PathBuf>,
    looped: bool,
    size: [u32; 2],
    cached: Option<(usize, RgbFrame)>,
}

impl ReplaySource {
    /// Lists the frames under `path` and reads the first one for the size.
    pub fn open(path: &Path, looped: bool) -> Result<ReplaySource, Arx5Error> {
        let name = path.display().to_string();
        let err = |m: String| Arx5Error::Camera {
            source_name: name.clone(),
            message: m,
        };
        let files = if path.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| err(format!("cannot list the folder: {e}")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension()
                        .and_then(|x| x.to_str())
                        .map(|x| matches!(x.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
                        .unwrap_or(false)
                })
                .collect();
            v.sort();
            if v.is_empty() {
                return Err(err(
                    "the folder holds no .png/.jpg/.jpeg frames; record some or point `path` elsewhere"
                        .into(),
                ));
            }
            v
        } else if path.is_file() {
            vec![path.to_path_buf()]
        } else {
            return Err(err("no such file or folder".into()));
        };
        let first = decode_file(&files[0])?;
        Ok(ReplaySource {
            name: name.clone(),
            size: [first.height, first.width],
            files,
            looped,
            cached: Some((0, first)),
        })
    }

    /// Number of recorded frames.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// Whether there are no frames (never true for an opened source).
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

impl CameraSource for ReplaySource {
    fn describe(&self) -> String {
        format!("replay {} ({} frames)", self.name, self.files.len())
    }

    fn size(&self) -> [u32; 2] {
        self.size
    }

    fn frame(&mut self, step: usize) -> Result<RgbFrame, Arx5Error> {
        let n = self.files.len();
        let i = if self.looped {
            step % n
        } else {
            step.min(n - 1)
        };
        if let Some((j, f)) = &self.cached {
            if *j == i {
                return Ok(f.clone());
            }
        }
        let f = decode_file(&self.files[i])?;
        if [f.height, f.width] != self.size {
            return Err(Arx5Error::Camera {
                source_name: self.files[i].display().to_string(),
                message: format!(
                    "frame is {}x{} but the first frame is {}x{}; all recorded frames must have one size",
                    f.width, f.height, self.size[1], self.size[0]
                ),
            });
        }
        self.cached = Some((i, f.clone()));
        Ok(f)
    }
}

/// Converts packed YUYV 4:2:2 (BT.601, limited range; what UVC cameras and
/// the D435 colour stream send) to RGB8.
pub fn yuyv_to_rgb(yuyv: &[u8], width: u32, height: u32) -> Result<RgbFrame, Arx5Error> {
    let want = width as usize * height as usize * 2;
    if yuyv.len() < want || width % 2 != 0 {
        return Err(Arx5Error::Camera {
            source_name: "yuyv".into(),
            message: format!(
                "buffer holds {} bytes, a {width}x{height} YUYV frame needs {want} (and an even width)",
                yuyv.len()
            ),
        });
    }
    let mut out = Vec::with_capacity(width as usize * height as usize * 3);
    for px in yuyv[..want].chunks_exact(4) {
        let (y0, u, y1, v) = (px[0] as f32, px[1] as f32, px[2] as f32, px[3] as f32);
        for y in [y0, y1] {
            let c = 1.164 * (y - 16.0);
            let d = u - 128.0;
            let e = v - 128.0;
            let r = c + 1.596 * e;
            let g = c - 0.392 * d - 0.813 * e;
            let b = c + 2.017 * d;
            out.extend([r, g, b].map(|x| x.round().clamp(0.0, 255.0) as u8));
        }
    }
    RgbFrame::new(width, height, out).map_err(|e| Arx5Error::Camera {
        source_name: "yuyv".into(),
        message: e.to_string(),
    })
}

/// Decodes one MJPEG frame to RGB8.
pub fn mjpeg_to_rgb(jpeg: &[u8]) -> Result<RgbFrame, Arx5Error> {
    let img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map_err(|e| Arx5Error::Camera {
            source_name: "mjpeg".into(),
            message: format!("cannot decode the frame: {e}"),
        })?
        .to_rgb8();
    let (w, h) = img.dimensions();
    RgbFrame::new(w, h, img.into_raw()).map_err(|e| Arx5Error::Camera {
        source_name: "mjpeg".into(),
        message: e.to_string(),
    })
}

#[cfg(feature = "v4l2")]
pub use v4l2_source::V4l2Source;

#[cfg(feature = "v4l2")]
mod v4l2_source {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Duration;

    use v4l::buffer::Type;
    use v4l::io::mmap::Stream;
    use v4l::io::traits::CaptureStream;
    use v4l::video::Capture;
    use v4l::{Device, FourCC};
    use vadf_api::RgbFrame;

    use super::{mjpeg_to_rgb, yuyv_to_rgb, CameraSource};
    use crate::Arx5Error;

    type Latest = Arc<(Mutex<Option<Result<RgbFrame, String>>>, Condvar)>;

    /// A V4L2 capture device. A background thread keeps only the newest
    /// frame, so `frame` never returns a stale queued one.
    pub struct V4l2Source {
        path: String,
        size: [u32; 2],
        latest: Latest,
        stop: Arc<AtomicBool>,
        thread: Option<std::thread::JoinHandle<()>>,
    }

    impl V4l2Source {
        /// Opens `path` at `width`×`height`, `fps`, pixel format `fourcc`
        /// (`YUYV` or `MJPG`).
        pub fn open(
            path: &str,
            width: u32,
            height: u32,
            fps: u32,
            fourcc: &str,
        ) -> Result<V4l2Source, Arx5Error> {
            let err = |m: String| Arx5Error::Camera {
                source_name: path.to_string(),
                message: m,
            };
            let dev = Device::with_path(path).map_err(|e| err(format!("cannot open: {e}")))?;
            let mut fmt = dev
                .format()
                .map_err(|e| err(format!("cannot read the format: {e}")))?;
            fmt.width = width;
            fmt.height = height;
            let mut code = [b' '; 4];
            code.copy_from_slice(&fourcc.as_bytes()[..4]);
            fmt.fourcc = FourCC::new(&code);
            let got = dev
                .set_format(&fmt)
                .map_err(|e| err(format!("cannot set {width}x{height} {fourcc}: {e}")))?;
            if got.width != width || got.height != height || got.fourcc != fmt.fourcc {
                return Err(err(format!(
                    "asked for {width}x{height} {fourcc}, the device offers {}x{} {}; pick a mode from `v4l2-ctl --list-formats-ext`",
                    got.width, got.height, got.fourcc
                )));
            }
            dev.set_params(&v4l::video::capture::Parameters::with_fps(fps))
                .map_err(|e| err(format!("cannot set {fps} fps: {e}")))?;
            let latest: Latest = Arc::new((Mutex::new(None), Condvar::new()));
            let stop = Arc::new(AtomicBool::new(false));
            let (l2, s2) = (latest.clone(), stop.clone());
            let mjpg = fourcc == "MJPG";
            let thread = std::thread::spawn(move || {
                let publish = |r: Result<RgbFrame, String>| {
                    let (m, c) = &*l2;
                    *m.lock().unwrap_or_else(|p| p.into_inner()) = Some(r);
                    c.notify_all();
                };
                let mut stream = match Stream::with_buffers(&dev, Type::VideoCapture, 4) {
                    Ok(s) => s,
                    Err(e) => return publish(Err(format!("cannot start streaming: {e}"))),
                };
                while !s2.load(Ordering::Relaxed) {
                    match stream.next() {
                        Ok((buf, meta)) => {
                            let used = (meta.bytesused as usize).min(buf.len());
                            let data = if used == 0 { buf } else { &buf[..used] };
                            let f = if mjpg {
                                mjpeg_to_rgb(data)
                            } else {
                                yuyv_to_rgb(data, width, height)
                            };
                            publish(f.map_err(|e| e.to_string()));
                        }
                        Err(e) => return publish(Err(format!("capture failed: {e}"))),
                    }
                }
            });
            Ok(V4l2Source {
                path: path.to_string(),
                size: [height, width],
                latest,
                stop,
                thread: Some(thread),
            })
        }
    }

    impl CameraSource for V4l2Source {
        fn describe(&self) -> String {
            format!("v4l2 {}", self.path)
        }

        fn size(&self) -> [u32; 2] {
            self.size
        }

        fn frame(&mut self, _step: usize) -> Result<RgbFrame, Arx5Error> {
            let (m, c) = &*self.latest;
            let g = m.lock().unwrap_or_else(|p| p.into_inner());
            let (g, _) = c
                .wait_timeout_while(g, Duration::from_secs(2), |f| f.is_none())
                .unwrap_or_else(|p| p.into_inner());
            match g.as_ref() {
                Some(Ok(f)) => Ok(f.clone()),
                Some(Err(e)) => Err(Arx5Error::Camera {
                    source_name: self.path.clone(),
                    message: e.clone(),
                }),
                None => Err(Arx5Error::Camera {
                    source_name: self.path.clone(),
                    message: "no frame within 2 s".into(),
                }),
            }
        }
    }

    impl Drop for V4l2Source {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }
}

/// A source whose frames are resized to `[height, width]` (bilinear, the
/// `image` crate's triangle filter).
pub struct Resized {
    inner: Box<dyn CameraSource>,
    size: [u32; 2],
}

impl Resized {
    /// `inner`'s frames at `size` (`[height, width]`).
    pub fn new(inner: Box<dyn CameraSource>, size: [u32; 2]) -> Self {
        Resized { inner, size }
    }
}

impl CameraSource for Resized {
    fn describe(&self) -> String {
        format!(
            "{} resized to {}x{}",
            self.inner.describe(),
            self.size[0],
            self.size[1]
        )
    }

    fn size(&self) -> [u32; 2] {
        self.size
    }

    fn frame(&mut self, step: usize) -> Result<RgbFrame, Arx5Error> {
        let f = self.inner.frame(step)?;
        let [h, w] = self.size;
        if [f.height, f.width] == self.size {
            return Ok(f);
        }
        let err = |m: String| Arx5Error::Camera {
            source_name: self.inner.describe(),
            message: m,
        };
        let img = image::RgbImage::from_raw(f.width, f.height, f.data)
            .ok_or_else(|| err("frame buffer does not match its size".into()))?;
        let out = image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle);
        RgbFrame::new(w, h, out.into_raw()).map_err(|e| err(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_grey_and_colours() {
        // Y = 16 is black, Y = 235 white, with neutral chroma.
        let f = yuyv_to_rgb(&[16, 128, 235, 128], 2, 1).unwrap();
        assert_eq!(f.data, vec![0, 0, 0, 255, 255, 255]);
        // Strong V (red difference) gives a red-dominant pixel.
        let f = yuyv_to_rgb(&[81, 90, 81, 240], 2, 1).unwrap();
        assert!(
            f.data[0] > 200 && f.data[1] < 40 && f.data[2] < 40,
            "{:?}",
            f.data
        );
        assert!(yuyv_to_rgb(&[0; 6], 2, 2).is_err());
    }

    #[test]
    fn mjpeg_round_trip() {
        let img = image::RgbImage::from_fn(8, 4, |x, _| image::Rgb([x as u8 * 30, 100, 50]));
        let mut buf = std::io::Cursor::new(Vec::new());
        img.write_to(&mut buf, image::ImageFormat::Jpeg).unwrap();
        let f = mjpeg_to_rgb(buf.get_ref()).unwrap();
        assert_eq!((f.width, f.height), (8, 4));
        assert!((f.data[1] as i32 - 100).abs() < 12, "{:?}", &f.data[..3]);
        assert!(mjpeg_to_rgb(&[1, 2, 3]).is_err());
    }
}
