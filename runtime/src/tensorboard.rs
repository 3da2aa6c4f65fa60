//! TensorBoard event files next to `metrics.jsonl`: the scalars of every
//! metrics line and π(k) as a histogram over the timesteps, in TensorFlow's
//! event format (TFRecord framing with masked CRC-32C, `Event` protobufs
//! encoded by `prost`), readable by `tensorboard --logdir RUN` (tested with
//! its `EventAccumulator`; `wandb sync --sync-tensorboard` reads the same
//! format, not tested here). A resumed run opens a new file that starts with
//! a `SessionLog.START` at the step after the resume step, so TensorBoard
//! drops what the interrupted run logged after its checkpoint.
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Result, RuntimeError};

/// TensorFlow's `Event` (event.proto): only the fields written here.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// Global step.
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// What the event holds.
    #[prost(oneof = "EventWhat", tags = "3, 5, 7")]
    pub what: Option<EventWhat>,
}

/// `Event.what`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum EventWhat {
    /// `brain.Event:2`, the first event of a file.
    #[prost(string, tag = "3")]
    FileVersion(String),
    /// Scalars and histograms.
    #[prost(message, tag = "5")]
    Summary(Summary),
    /// A (re)start marker.
    #[prost(message, tag = "7")]
    SessionLog(SessionLog),
}

/// TensorFlow's `Summary` (summary.proto).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// The values.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `Summary.Value`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    /// Tag, e.g. `train/loss`.
    #[prost(string, tag = "1")]
    pub tag: String,
    /// The value.
    #[prost(oneof = "ValueKind", tags = "2, 5")]
    pub value: Option<ValueKind>,
}

/// `Summary.Value.value`.
#[derive(Clone, PartialEq, prost::Oneof)]
pub enum ValueKind {
    /// A scalar.
    #[prost(float, tag = "2")]
    SimpleValue(f32),
    /// A histogram.
    #[prost(message, tag = "5")]
    Histo(HistogramProto),
}

/// TensorFlow's `HistogramProto`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct HistogramProto {
    /// Smallest value.
    #[prost(double, tag = "1")]
    pub min: f64,
    /// Largest value.
    #[prost(double, tag = "2")]
    pub max: f64,
    /// Total count (weight).
    #[prost(double, tag = "3")]
    pub num: f64,
    /// Sum of the values (weighted).
    #[prost(double, tag = "4")]
    pub sum: f64,
    /// Sum of their squares (weighted).
    #[prost(double, tag = "5")]
    pub sum_squares: f64,
    /// Right edge of each bucket.
    #[prost(double, repeated, tag = "6")]
    pub bucket_limit: Vec<f64>,
    /// Count (weight) of each bucket.
    #[prost(double, repeated, tag = "7")]
    pub bucket: Vec<f64>,
}

/// TensorFlow's `SessionLog`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SessionLog {
    /// 1 = START: TensorBoard purges later steps of earlier files.
    #[prost(int32, tag = "1")]
    pub status: i32,
}

/// `SessionLog.START`.
const START: i32 = 1;

/// How every event file's name starts (TensorFlow's convention).
pub const FILE_PREFIX: &str = "events.out.tfevents.";

/// TFRecord's masked CRC-32C.
fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c::crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord: length, its masked CRC, the data, its masked CRC.
pub fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// The records of an event file, each checked (length and data CRCs).
pub fn read_records(bytes: &[u8]) -> std::result::Result<Vec<Vec<u8>>, String> {
    let (mut out, mut at) = (Vec::new(), 0);
    while at < bytes.len() {
        let head = bytes.get(at..at + 12).ok_or("truncated record header")?;
        let len_bytes: [u8; 8] = head[..8].try_into().expect("8 bytes");
        let crc = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"));
        if crc != masked_crc(&len_bytes) {
            return Err(format!("bad length CRC at byte {at}"));
        }
        let len = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|_| "huge record")?;
        let end = (at + 12).checked_add(len).ok_or("huge record")?;
        let data = bytes.get(at + 12..end).ok_or("truncated record")?;
        let crc = bytes.get(end..end + 4).ok_or("truncated record CRC")?;
        if u32::from_le_bytes(crc.try_into().expect("4 bytes")) != masked_crc(data) {
            return Err(format!("bad data CRC at byte {at}"));
        }
        out.push(data.to_vec());
        at = end + 4;
    }
    Ok(out)
}

/// An open event file.
pub struct EventWriter {
    path: PathBuf,
    file: fs::File,
}

impl EventWriter {
    /// A new event file in `dir` (`events.out.tfevents.<secs>.<host>.<pid>.vadf`);
    /// a run resumed at `resumed_at` (> 0) starts it with `SessionLog.START`
    /// at the next step.
    pub fn create(dir: &Path, resumed_at: usize) -> Result<Self> {
        let now = wall_time();
        let host = fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| {
                !h.is_empty()
                    && h.chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.')
            })
            .unwrap_or_else(|| "localhost".into());
        let name = format!(
            "{FILE_PREFIX}{}.{host}.{}.vadf",
            now as u64,
            std::process::id()
        );
        // a second file of the same second and process gets `.1`, `.2`, ...
        // (sorted after the first, as TensorBoard reads them)
        let path = (0..)
            .map(|i| match i {
                0 => dir.join(&name),
                i => dir.join(format!("{name}.{i}")),
            })
            .find(|p| !p.exists())
            .expect("some suffix is free");
        let file = fs::File::create_new(&path).map_err(|e| RuntimeError::io(&path, e))?;
        let mut w = EventWriter { path, file };
        w.write(Event {
            wall_time: now,
            step: resumed_at as i64,
            what: Some(EventWhat::FileVersion("brain.Event:2".into())),
        })?;
        if resumed_at > 0 {
            // TensorBoard purges earlier files' events from this step on
            w.write(Event {
                wall_time: now,
                step: resumed_at as i64 + 1,
                what: Some(EventWhat::SessionLog(SessionLog { status: START })),
            })?;
        }
        Ok(w)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Scalars `(tag, value)` at `step` (non-finite values are skipped: TensorBoard cannot plot them).
    pub fn scalars(&mut self, step: usize, values: &[(&str, f64)]) -> Result<()> {
        let value = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(tag, v)| SummaryValue {
                tag: tag.to_string(),
                value: Some(ValueKind::SimpleValue(*v as f32)),
            })
            .collect();
        self.summary(step, value)
    }

    /// A distribution over `0..weights.len()` as a histogram at `step`:
    /// bucket k (right edge k + 0.5) has weight `weights[k]` (π(k) over the timesteps).
    pub fn distribution(&mut self, step: usize, tag: &str, weights: &[f32]) -> Result<()> {
        if weights.is_empty() {
            return Ok(());
        }
        let w: Vec<f64> = weights.iter().map(|&x| f64::from(x)).collect();
        let histo = HistogramProto {
            min: 0.0,
            max: (w.len() - 1) as f64,
            num: w.iter().sum(),
            sum: w.iter().enumerate().map(|(k, p)| k as f64 * p).sum(),
            sum_squares: w.iter().enumerate().map(|(k, p)| (k * k) as f64 * p).sum(),
            bucket_limit: (0..w.len()).map(|k| k as f64 + 0.5).collect(),
            bucket: w,
        };
        let value = vec![SummaryValue {
            tag: tag.to_string(),
            value: Some(ValueKind::Histo(histo)),
        }];
        self.summary(step, value)
    }

    fn summary(&mut self, step: usize, value: Vec<SummaryValue>) -> Result<()> {
        self.write(Event {
            wall_time: wall_time(),
            step: step as i64,
            what: Some(EventWhat::Summary(Summary { value })),
        })
    }

    fn write(&mut self, event: Event) -> Result<()> {
        let data = prost::Message::encode_to_vec(&event);
        self.file
            .write_all(&record(&data))
            .and_then(|_| self.file.flush())
            .map_err(|e| RuntimeError::io(&self.path, e))
    }
}

fn wall_time() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_corruption_is_detected() {
        let d = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(d.path(), 7).unwrap();
        w.scalars(8, &[("train/loss", 0.5), ("train/lr", f64::NAN)])
            .unwrap();
        w.distribution(8, "aln/pi", &[0.25, 0.75]).unwrap();
        let mut bytes = fs::read(w.path()).unwrap();
        let events: Vec<Event> = read_records(&bytes)
            .unwrap()
            .iter()
            .map(|r| <Event as prost::Message>::decode(r.as_slice()).unwrap())
            .collect();
        assert_eq!(events.len(), 4);
        assert_eq!(
            events[0].what,
            Some(EventWhat::FileVersion("brain.Event:2".into()))
        );
        assert_eq!(
            events[1].what,
            Some(EventWhat::SessionLog(SessionLog { status: START }))
        );
        let Some(EventWhat::Summary(s)) = &events[2].what else {
            panic!()
        };
        assert_eq!(s.value.len(), 1, "the NaN scalar is skipped");
        assert_eq!(s.value[0].value, Some(ValueKind::SimpleValue(0.5)));
        let Some(EventWhat::Summary(s)) = &events[3].what else {
            panic!()
        };
        let Some(ValueKind::Histo(h)) = &s.value[0].value else {
            panic!()
        };
        assert_eq!((h.num, h.sum, h.bucket.len()), (1.0, 0.75, 2));
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        assert!(read_records(&bytes).unwrap_err().contains("CRC"));
    }
}
