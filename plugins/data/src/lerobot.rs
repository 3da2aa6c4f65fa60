//! LeRobot datasets (plugin `lerobot`): codebase versions v2.0/v2.1 and v3.0.
//!
//! - v2.x: `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`
//!   (one file per episode, path template `data_path` in `meta/info.json`),
//!   episode list and lengths in `meta/episodes.jsonl`.
//! - v3.0: `data/chunk-XXX/file-XXX.parquet` with many episodes per file (read
//!   in sorted path order, as LeRobot's `load_nested_dataset` does), episode
//!   lengths in `meta/episodes/chunk-XXX/file-XXX.parquet`.
//!
//! Episode boundaries come from the `episode_index` column (rows of one
//! episode are contiguous); they are checked against the lengths in the
//! episode metadata. Features are LeRobot's `fixed_size_list<float32>` columns
//! (`observation.state`, `observation.environment_state`, `action`, ...), read
//! with the `parquet` crate's record API.
//!
//! A camera (`image_key`) stored as mp4 video (`dtype: "video"`) gives every
//! row the frame at its `timestamp` (plus, in v3.0, its episode's
//! `videos/<key>/from_timestamp` in the shared file), the video found through
//! `video_path` (v2.1: `videos/chunk-XXX/<key>/episode_XXXXXX.mp4`; v3.0:
//! `videos/<key>/chunk-XXX/file-XXX.mp4` from the episode metadata), decoded
//! by [`crate::video`] (feature `video`).
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use parquet::schema::types::Type;
use serde::Deserialize;
use vadf_api::{BuildContext, Dataset, EpisodeBuffer, RgbFrame};

use crate::guard::{
    check_max_bytes, contained, default_max_bytes, inside, product, to_usize, Budget,
    MAX_TEMPLATE_WIDTH,
};
use crate::zarr::check_dims;
use crate::{io_err, video, DataError, KeySpec, DEFAULT_MAX_BYTES};

/// Which features make up a step.
#[derive(Debug, Clone, PartialEq)]
pub struct LerobotKeys {
    /// Features concatenated into the state vector, e.g. `observation.environment_state`, `observation.state`.
    pub state: Vec<KeySpec>,
    /// The action feature.
    pub action: KeySpec,
    /// A camera feature stored as mp4 video, e.g. `observation.images.top`: its frames
    /// go to `EpisodeBuffer::frames`.
    pub image: Option<String>,
}

impl Default for LerobotKeys {
    fn default() -> Self {
        LerobotKeys {
            state: vec![KeySpec::all("observation.state")],
            action: KeySpec::all("action"),
            image: None,
        }
    }
}

/// Config of the `lerobot` dataset plugin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LerobotParams {
    /// Dataset root (holding `meta/info.json`), relative to the config file.
    pub path: PathBuf,
    /// Features forming the per-step state (slices allowed). Default `["observation.state"]`.
    #[serde(default = "default_state")]
    pub state_keys: Vec<KeySpec>,
    /// Action feature. Default `"action"`.
    #[serde(default = "default_action")]
    pub action_key: KeySpec,
    /// Check the loaded widths against `policy.state_dim` / `policy.action_dim` (default true).
    #[serde(default = "yes")]
    pub check_dims: bool,
    /// Memory cap in bytes on what the metadata and parquet files declare (default 8 GiB).
    #[serde(default = "default_max_bytes")]
    pub max_bytes: u64,
    /// A camera feature stored as mp4 video (`dtype: "video"`), e.g.
    /// `"observation.images.top"`: one frame per row (needs the `video` feature).
    #[serde(default)]
    pub image_key: Option<String>,
    /// How far (seconds) the nearest video frame may be from a row's timestamp:
    /// LeRobot's `tolerance_s`, default 1e-4.
    #[serde(default = "default_tolerance")]
    pub video_tolerance_s: f64,
}

fn default_tolerance() -> f64 {
    DEFAULT_VIDEO_TOLERANCE_S
}

/// LeRobot's default `tolerance_s`.
pub const DEFAULT_VIDEO_TOLERANCE_S: f64 = 1e-4;

fn default_state() -> Vec<KeySpec> {
    vec![KeySpec::all("observation.state")]
}
fn default_action() -> KeySpec {
    KeySpec::all("action")
}
fn yes() -> bool {
    true
}

/// The `lerobot` dataset.
#[derive(Debug, Clone)]
pub struct LerobotDataset {
    path: PathBuf,
    keys: LerobotKeys,
    expect: Option<(usize, usize)>,
    max_bytes: u64,
    tolerance_s: f64,
}

impl LerobotDataset {
    /// A dataset reading the LeRobot dataset at `path`; `expect` = `(state_dim, action_dim)` to check.
    pub fn new(
        path: impl Into<PathBuf>,
        keys: LerobotKeys,
        expect: Option<(usize, usize)>,
    ) -> Self {
        LerobotDataset {
            path: path.into(),
            keys,
            expect,
            max_bytes: DEFAULT_MAX_BYTES,
            tolerance_s: DEFAULT_VIDEO_TOLERANCE_S,
        }
    }

    /// The same dataset accepting video frames up to `tolerance_s` seconds from a row's timestamp.
    pub fn with_video_tolerance(mut self, tolerance_s: f64) -> Self {
        self.tolerance_s = tolerance_s;
        self
    }

    /// The same dataset with memory cap `max_bytes` (default [`DEFAULT_MAX_BYTES`]).
    pub fn with_max_bytes(mut self, max_bytes: u64) -> Self {
        self.max_bytes = max_bytes;
        self
    }
}

impl Dataset for LerobotDataset {
    fn describe(&self) -> String {
        let s: Vec<String> = self.keys.state.iter().map(|k| k.to_string()).collect();
        let image = match &self.keys.image {
            Some(k) => format!(", video {k}"),
            None => String::new(),
        };
        format!(
            "LeRobot dataset {} (state [{}], action {}{image})",
            self.path.display(),
            s.join(", "),
            self.keys.action
        )
    }

    fn load(&self) -> vadf_api::Result<EpisodeBuffer> {
        let b = read_lerobot_with(&self.path, &self.keys, self.max_bytes, self.tolerance_s)?;
        check_dims(&self.path, &b, self.expect)?;
        Ok(b)
    }
}

fn build(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<Box<dyn Dataset>> {
    let p: LerobotParams = ctx.parse(table)?;
    check_params(ctx, &p)?;
    let expect = p
        .check_dims
        // a policy that picks `state_indices` reads a wider row: the trainer checks it
        .then_some((ctx.policy.state_dim, ctx.policy.action_dim))
        .filter(|_| ctx.policy.state_indices.is_none());
    let keys = LerobotKeys {
        state: p.state_keys,
        action: p.action_key,
        image: p.image_key,
    };
    Ok(Box::new(
        LerobotDataset::new(ctx.resolve_path(&p.path), keys, expect)
            .with_max_bytes(p.max_bytes)
            .with_video_tolerance(p.video_tolerance_s),
    ))
}

fn check_params(ctx: &BuildContext, p: &LerobotParams) -> vadf_api::Result<()> {
    if p.state_keys.is_empty() {
        return Err(ctx.config_error(
            "state_keys",
            "empty; name at least one feature, e.g. [\"observation.state\"]",
        ));
    }
    if let Some(m) = check_max_bytes(p.max_bytes) {
        return Err(ctx.config_error("max_bytes", m));
    }
    if !(p.video_tolerance_s > 0.0 && p.video_tolerance_s.is_finite()) {
        return Err(ctx.config_error(
            "video_tolerance_s",
            format!(
                "{}: expected a positive number of seconds (LeRobot's default is 1e-4)",
                p.video_tolerance_s
            ),
        ));
    }
    Ok(())
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<()> {
    let p: LerobotParams = ctx.parse(table)?;
    check_params(ctx, &p)
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "lerobot",
        description: "LeRobot dataset v2.1 / v3.0 (parquet): state/action features, episodes from episode_index, a camera from its mp4 video",
        validate,
        build: vadf_api::Constructor::Dataset(build),
    }
}

#[derive(Debug, Deserialize)]
struct Feature {
    dtype: String,
    #[serde(default)]
    shape: Vec<u64>,
}

#[derive(Debug, Deserialize)]
struct Info {
    codebase_version: String,
    #[serde(default)]
    data_path: Option<String>,
    #[serde(default)]
    video_path: Option<String>,
    #[serde(default = "default_chunks")]
    chunks_size: u64,
    features: BTreeMap<String, Feature>,
}

fn default_chunks() -> u64 {
    1000
}

#[derive(Debug, Deserialize)]
struct EpisodeLine {
    episode_index: i64,
    length: i64,
}

fn layout(path: &Path, key: &str, message: impl Into<String>) -> DataError {
    DataError::Inconsistent {
        path: path.to_path_buf(),
        key: key.into(),
        message: message.into(),
    }
}

/// `(zero-padded, width)` of a Python int format spec `""`, `Nd`, `0Nd` (`d` optional),
/// N at most [`MAX_TEMPLATE_WIDTH`]; `None` for anything else.
fn int_spec(spec: &str) -> Option<(bool, usize)> {
    let digits = spec.strip_suffix('d').unwrap_or(spec);
    if digits.len() > 4 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let width = if digits.is_empty() {
        0
    } else {
        digits.parse().ok()?
    };
    (width <= MAX_TEMPLATE_WIDTH).then_some((digits.starts_with('0'), width))
}

/// Fills a Python format template such as
/// `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`.
fn format_template(t: &str, vars: &[(&str, i64)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = t;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed `{{` in `{t}`"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let v = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| format!("unknown field `{name}` in `{t}`"))?;
        let (zero, width) = int_spec(spec).ok_or_else(|| {
            format!(
                "`{{{field}}}` in `{t}`: expected `{{{name}}}`, `{{{name}:Nd}}` or `{{{name}:0Nd}}` \
                 with a width N of at most {MAX_TEMPLATE_WIDTH}"
            )
        })?;
        if zero {
            out.push_str(&format!("{v:0width$}"));
        } else {
            out.push_str(&format!("{v:width$}"));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// One column of the frame table, as read.
struct Column {
    key: KeySpec,
    width: usize,
    cols: std::ops::Range<usize>,
    /// As read (f64: timestamps must keep their precision over an hour of video).
    values: Vec<f64>,
}

impl Column {
    /// A column of one value per row.
    fn scalar(key: &str) -> Self {
        Column {
            key: KeySpec::all(key),
            width: 1,
            cols: 0..1,
            values: Vec::new(),
        }
    }
}

fn num(f: &Field) -> Option<f64> {
    Some(match *f {
        Field::Float(v) => f64::from(v),
        Field::Double(v) => v,
        Field::Float16(v) => v.to_f64(),
        Field::Byte(v) => f64::from(v),
        Field::Short(v) => f64::from(v),
        Field::Int(v) => f64::from(v),
        Field::Long(v) => v as f64,
        Field::UByte(v) => f64::from(v),
        Field::UShort(v) => f64::from(v),
        Field::UInt(v) => f64::from(v),
        Field::ULong(v) => v as f64,
        _ => return None,
    })
}

fn int(f: &Field) -> Option<i64> {
    Some(match *f {
        Field::Long(v) => v,
        Field::Int(v) => v as i64,
        Field::Short(v) => v as i64,
        Field::ULong(v) => i64::try_from(v).ok()?,
        Field::UInt(v) => i64::from(v),
        _ => return None,
    })
}

fn type_name(f: &Field) -> String {
    match f {
        Field::ListInternal(l) => format!(
            "list<{}>",
            l.elements()
                .first()
                .map(type_name)
                .unwrap_or_else(|| "?".into())
        ),
        Field::Str(_) => "string".into(),
        Field::Bool(_) => "bool".into(),
        Field::Bytes(_) => "binary".into(),
        Field::Group(_) => "struct".into(),
        Field::Null => "null".into(),
        other => format!("{other:?}")
            .split('(')
            .next()
            .unwrap_or("?")
            .to_lowercase(),
    }
}

/// Checks what the footer of `file` (of `len` bytes) declares: every column
/// chunk inside the file and within the cap, and the rows kept (an
/// `episode_index` and `row_values` floats each) charged to the budget.
fn check_parquet(
    file: &Path,
    reader: &SerializedFileReader<File>,
    len: u64,
    row_values: usize,
    budget: &Budget,
) -> Result<(), DataError> {
    let perr = |message: String| DataError::Parquet {
        path: file.to_path_buf(),
        message,
    };
    for (g, rg) in reader.metadata().row_groups().iter().enumerate() {
        for c in rg.columns() {
            let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset());
            let (start, size, full) = (
                u64::try_from(start),
                u64::try_from(c.compressed_size()),
                u64::try_from(c.uncompressed_size()),
            );
            let (Ok(start), Ok(size), Ok(full)) = (start, size, full) else {
                return Err(perr(format!(
                    "row group {g}, column `{}`: negative offset or size in the footer (corrupt file)",
                    c.column_path()
                )));
            };
            if start.checked_add(size).is_none_or(|end| end > len) {
                return Err(perr(format!(
                    "row group {g}, column `{}` declares bytes {start}..+{size}, past the end of the {len}-byte file (truncated or forged)",
                    c.column_path()
                )));
            }
            let what = format!("row group {g}, column `{}`", c.column_path());
            budget.check(file, &what, full)?;
        }
    }
    let rows = u64::try_from(reader.metadata().file_metadata().num_rows())
        .map_err(|_| perr("negative row count in the footer (corrupt file)".into()))?;
    let kept = (row_values as u64)
        .checked_mul(8)
        .and_then(|b| b.checked_add(8))
        .and_then(|b| b.checked_mul(rows))
        .unwrap_or(u64::MAX);
    budget.charge(file, &format!("{rows} rows"), kept)
}

/// The schema of `episode_index` and the `columns` in the parquet file `file`.
fn projection(
    file: &Path,
    reader: &SerializedFileReader<File>,
    columns: &[Column],
) -> Result<Type, DataError> {
    let schema = reader.metadata().file_metadata().schema();
    let mut want: Vec<&str> = vec!["episode_index"];
    want.extend(columns.iter().map(|c| c.key.key.as_str()));
    let mut fields: Vec<Arc<Type>> = Vec::new();
    for w in &want {
        let f = schema
            .get_fields()
            .iter()
            .find(|f| f.name() == *w)
            .ok_or_else(|| DataError::MissingKey {
                path: file.to_path_buf(),
                key: w.to_string(),
                available: schema
                    .get_fields()
                    .iter()
                    .map(|f| f.name().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
            })?;
        if !fields.iter().any(|g| g.name() == f.name()) {
            fields.push(f.clone());
        }
    }
    Type::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .map_err(|e| DataError::Parquet {
            path: file.to_path_buf(),
            message: e.to_string(),
        })
}

/// Reads the frame rows of one parquet file: `episode_index` per row and the
/// columns. The `parquet` crate's decoders can panic on a corrupt file (a
/// dictionary-encoded page without its dictionary: found by the `lerobot`
/// fuzz target); such a panic is this file's error, not the process's end.
fn read_file(
    file: &Path,
    columns: &mut [Column],
    episode_index: &mut Vec<i64>,
    budget: &Budget,
) -> Result<(), DataError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        read_rows(file, columns, episode_index, budget)
    }))
    .unwrap_or_else(|p| {
        Err(DataError::Parquet {
            path: file.to_path_buf(),
            message: format!(
                "corrupt: the parquet reader failed on it ({})",
                vadf_api::error::panic_message(&*p)
            ),
        })
    })
}

fn read_rows(
    file: &Path,
    columns: &mut [Column],
    episode_index: &mut Vec<i64>,
    budget: &Budget,
) -> Result<(), DataError> {
    let perr = |e: &dyn std::fmt::Display| DataError::Parquet {
        path: file.to_path_buf(),
        message: e.to_string(),
    };
    let f = File::open(file).map_err(io_err(file))?;
    let len = f.metadata().map_err(io_err(file))?.len();
    let reader = SerializedFileReader::new(f).map_err(|e| perr(&e))?;
    let row_values = columns.iter().map(|c| c.cols.len()).sum();
    check_parquet(file, &reader, len, row_values, budget)?;
    let projection = projection(file, &reader, columns)?;
    let rows = reader
        .get_row_iter(Some(projection))
        .map_err(|e| perr(&e))?;
    for (r, row) in rows.enumerate() {
        let row = row.map_err(|e| perr(&e))?;
        let get = |name: &str| -> Option<&Field> {
            row.get_column_iter()
                .find(|(n, _)| n.as_str() == name)
                .map(|(_, f)| f)
        };
        let ep = get("episode_index")
            .and_then(int)
            .ok_or_else(|| DataError::Dtype {
                path: file.to_path_buf(),
                key: "episode_index".into(),
                found: get("episode_index")
                    .map(type_name)
                    .unwrap_or("missing".into()),
                expected: "int64".into(),
            })?;
        episode_index.push(ep);
        for c in columns.iter_mut() {
            let name = c.key.key.as_str();
            let field = get(name).unwrap_or(&Field::Null);
            let before = c.values.len();
            let dtype_err = || DataError::Dtype {
                path: file.to_path_buf(),
                key: name.to_string(),
                found: type_name(field),
                expected: "a list of numbers (LeRobot's fixed_size_list<float32>) or a number"
                    .into(),
            };
            let mut push_all = |vals: &[Field]| -> Result<(), DataError> {
                if vals.len() != c.width {
                    return Err(layout(
                        file,
                        name,
                        format!(
                            "row {r} has {} values, meta/info.json declares shape with {} values",
                            vals.len(),
                            c.width
                        ),
                    ));
                }
                for v in &vals[c.cols.clone()] {
                    c.values.push(num(v).ok_or_else(dtype_err)?);
                }
                Ok(())
            };
            match field {
                Field::ListInternal(l) => push_all(l.elements())?,
                other if num(other).is_some() => push_all(std::slice::from_ref(other))?,
                _ => return Err(dtype_err()),
            }
            debug_assert_eq!(c.values.len() - before, c.cols.len());
        }
    }
    Ok(())
}

/// The parquet files in the chunk folders of `dir`, sorted; each must resolve inside `root`.
fn sorted_parquet_files(root: &Path, dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(io_err(dir))?;
    for chunk in rd {
        let chunk = chunk.map_err(io_err(dir))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(io_err(&chunk))? {
            let f = f.map_err(io_err(&chunk))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                contained(root, &f)?;
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// What the episode metadata says of one episode.
struct EpisodeMeta {
    length: i64,
    /// The camera's video file and the episode's start time in it.
    video: Option<(PathBuf, f64)>,
}

/// v3.0: the episodes from the episode metadata parquet files, with the
/// camera's file (`videos/<key>/chunk_index`, `file_index` through `video_path`)
/// and start time (`videos/<key>/from_timestamp`).
fn v3_episodes(
    root: &Path,
    info: &Info,
    camera: Option<&Camera>,
    budget: &Budget,
) -> Result<BTreeMap<i64, EpisodeMeta>, DataError> {
    let dir = root.join("meta/episodes");
    let files = sorted_parquet_files(root, &dir)?;
    if files.is_empty() {
        return Err(layout(
            &dir,
            "meta/episodes",
            "no parquet files under meta/episodes/chunk-*/",
        ));
    }
    let template = info
        .video_path
        .as_deref()
        .unwrap_or("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4");
    let mut out = BTreeMap::new();
    for file in files {
        let mut cols = vec![Column::scalar("length")];
        if let Some(c) = camera {
            for what in ["chunk_index", "file_index", "from_timestamp"] {
                cols.push(Column::scalar(&format!("videos/{}/{what}", c.key)));
            }
        }
        let mut eps = Vec::new();
        read_file(&file, &mut cols, &mut eps, budget)?;
        for (r, e) in eps.into_iter().enumerate() {
            let video = match camera {
                Some(c) => {
                    let rel = format_template(
                        &template.replace("{video_key}", &c.key),
                        &[
                            ("chunk_index", cols[1].values[r] as i64),
                            ("file_index", cols[2].values[r] as i64),
                        ],
                    )
                    .map_err(|m| layout(&file, "video_path", m))?;
                    Some((inside(root, &rel, "video_path")?, cols[3].values[r]))
                }
                None => None,
            };
            let length = cols[0].values[r] as i64;
            out.insert(e, EpisodeMeta { length, video });
        }
    }
    Ok(out)
}

/// A metadata text file, refused when larger than the cap.
fn read_text(path: &Path, budget: &Budget) -> Result<String, DataError> {
    let len = std::fs::metadata(path).map_err(io_err(path))?.len();
    budget.check(path, "the file", len)?;
    std::fs::read_to_string(path).map_err(io_err(path))
}

fn read_info(root: &Path, budget: &Budget) -> Result<(PathBuf, Info, bool), DataError> {
    let info_path = root.join("meta/info.json");
    let text = read_text(&info_path, budget).map_err(|e| match e {
        DataError::Io { source, .. } => DataError::Open {
            path: info_path.clone(),
            message: format!("{source}; a LeRobot dataset root holds meta/info.json"),
        },
        other => other,
    })?;
    let info: Info = serde_json::from_str(&text).map_err(|e| DataError::Open {
        path: info_path.clone(),
        message: format!("not LeRobot's info.json: {e}"),
    })?;
    let v3 = match info.codebase_version.as_str() {
        "v2.0" | "v2.1" => false,
        "v3.0" => true,
        other => {
            return Err(DataError::Open {
                path: info_path,
                message: format!(
                    "codebase_version {other}: supported are v2.0, v2.1 and v3.0 (convert with LeRobot's scripts)"
                ),
            })
        }
    };
    Ok((info_path, info, v3))
}

/// The columns of `keys` (state features, then the action), widths from the declared shapes.
fn feature_columns(
    info_path: &Path,
    info: &Info,
    keys: &LerobotKeys,
    budget: &Budget,
) -> Result<Vec<Column>, DataError> {
    let mut specs: Vec<&KeySpec> = keys.state.iter().collect();
    specs.push(&keys.action);
    let mut columns = Vec::new();
    for k in specs {
        let ft = info
            .features
            .get(&k.key)
            .ok_or_else(|| DataError::MissingKey {
                path: info_path.to_path_buf(),
                key: k.key.clone(),
                available: info.features.keys().cloned().collect::<Vec<_>>().join(", "),
            })?;
        let numeric = ft.dtype.starts_with("float")
            || ft.dtype.starts_with("int")
            || ft.dtype.starts_with("uint");
        if !numeric {
            return Err(DataError::Dtype {
                path: info_path.to_path_buf(),
                key: k.key.clone(),
                found: ft.dtype.clone(),
                expected: "a numeric feature (float32, float64, int...); image/video features are not loaded".into(),
            });
        }
        let row_bytes = product(info_path, &k.key, &ft.shape, 4)?;
        let what = format!("one row of feature `{}` (shape {:?})", k.key, ft.shape);
        budget.check(info_path, &what, row_bytes)?;
        let width = to_usize(info_path, &k.key, row_bytes / 4)?;
        let cols = k.range(width).map_err(|m| layout(info_path, &k.key, m))?;
        columns.push(Column {
            key: k.clone(),
            width,
            cols,
            values: Vec::new(),
        });
    }
    Ok(columns)
}

/// v2.x: the episode files from `data_path` and `meta/episodes.jsonl`, with the
/// declared lengths and the camera's video file per episode (`video_path`).
fn v2_files(
    root: &Path,
    info_path: &Path,
    info: &Info,
    camera: Option<&Camera>,
    budget: &Budget,
) -> Result<(Vec<PathBuf>, BTreeMap<i64, EpisodeMeta>), DataError> {
    let chunks_size = i64::try_from(info.chunks_size)
        .ok()
        .filter(|&c| c > 0)
        .ok_or_else(|| {
            layout(
                info_path,
                "chunks_size",
                format!(
                    "{}: expected a positive number of episodes per chunk (LeRobot writes 1000)",
                    info.chunks_size
                ),
            )
        })?;
    let ep_path = root.join("meta/episodes.jsonl");
    let text = read_text(&ep_path, budget)?;
    let template = info
        .data_path
        .as_deref()
        .unwrap_or("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet");
    let mut files = Vec::new();
    let mut declared = BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let at = format!("line {}", i + 1);
        let e: EpisodeLine =
            serde_json::from_str(line).map_err(|er| layout(&ep_path, &at, er.to_string()))?;
        if e.episode_index < 0 {
            return Err(layout(
                &ep_path,
                &at,
                format!("episode_index {} is negative", e.episode_index),
            ));
        }
        let vars = [
            ("episode_chunk", e.episode_index / chunks_size),
            ("episode_index", e.episode_index),
        ];
        let rel =
            format_template(template, &vars).map_err(|m| layout(info_path, "data_path", m))?;
        files.push(inside(root, &rel, "data_path")?);
        let video = match camera {
            Some(c) => {
                let t = info.video_path.as_deref().unwrap_or(
                    "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
                );
                let rel = format_template(&t.replace("{video_key}", &c.key), &vars)
                    .map_err(|m| layout(info_path, "video_path", m))?;
                Some((inside(root, &rel, "video_path")?, 0.0))
            }
            None => None,
        };
        declared.insert(
            e.episode_index,
            EpisodeMeta {
                length: e.length,
                video,
            },
        );
    }
    Ok((files, declared))
}

/// Episode ends from runs of equal `episode_index`, checked against the `declared` lengths.
fn episode_ends(
    root: &Path,
    episode_index: &[i64],
    declared: &BTreeMap<i64, EpisodeMeta>,
) -> Result<Vec<usize>, DataError> {
    let bad = |m: String| layout(root, "episode_index", m);
    let mut ends = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut order = Vec::new();
    for (t, &e) in episode_index.iter().enumerate() {
        if t == 0 || episode_index[t - 1] != e {
            if t > 0 {
                ends.push(t);
            }
            if !seen.insert(e) {
                return Err(bad(format!(
                    "rows of episode {e} are not contiguous (row {t} returns to it)"
                )));
            }
            order.push(e);
        }
    }
    if !episode_index.is_empty() {
        ends.push(episode_index.len());
    }
    for (i, &e) in order.iter().enumerate() {
        let start = if i == 0 { 0 } else { ends[i - 1] };
        let len = (ends[i] - start) as i64;
        match declared.get(&e).map(|m| m.length) {
            Some(d) if d == len => {}
            Some(d) => {
                return Err(bad(format!(
                "episode {e} has {len} rows in the data files, the episode metadata says length {d}"
            )))
            }
            None => {
                return Err(bad(format!(
                    "episode {e} is in the data files but not in the episode metadata"
                )))
            }
        }
    }
    if declared.len() != order.len() {
        let missing: Vec<String> = declared
            .keys()
            .filter(|k| !seen.contains(k))
            .map(|k| k.to_string())
            .collect();
        return Err(bad(format!(
            "episodes {} are in the episode metadata but have no rows",
            missing.join(", ")
        )));
    }
    Ok(ends)
}

/// A camera feature stored as video.
struct Camera {
    key: String,
    width: u32,
    height: u32,
}

/// The camera feature `key` of `meta/info.json`: a `video` of shape `[H, W, 3]`.
fn camera_feature(
    info_path: &Path,
    info: &Info,
    key: &str,
    budget: &Budget,
) -> Result<Camera, DataError> {
    let ft = info
        .features
        .get(key)
        .ok_or_else(|| DataError::MissingKey {
            path: info_path.to_path_buf(),
            key: key.to_string(),
            available: info.features.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
    if ft.dtype != "video" {
        return Err(DataError::Dtype {
            path: info_path.to_path_buf(),
            key: key.to_string(),
            found: ft.dtype.clone(),
            expected: "video (a camera stored as mp4; frames stored as images in the parquet \
                       files are not read: re-encode with LeRobot's video option)"
                .into(),
        });
    }
    let (&[h, w, 3], true) = (ft.shape.as_slice(), !ft.shape.contains(&0)) else {
        return Err(layout(
            info_path,
            key,
            format!(
                "shape {:?}: expected [height, width, 3] as LeRobot declares a video",
                ft.shape
            ),
        ));
    };
    let frame = product(info_path, key, &ft.shape, 1)?;
    budget.check(info_path, &format!("one frame of `{key}`"), frame)?;
    let (Ok(width), Ok(height)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(layout(
            info_path,
            key,
            format!("frame size {w}x{h} is too large"),
        ));
    };
    Ok(Camera {
        key: key.to_string(),
        width,
        height,
    })
}

/// Every row's frame: the frame of its episode's video nearest its `timestamp`
/// (+ the episode's start in the file), each file decoded once.
fn camera_frames(
    camera: &Camera,
    episode_index: &[i64],
    timestamps: &[f64],
    episodes: &BTreeMap<i64, EpisodeMeta>,
    tolerance_s: f64,
    budget: &Budget,
) -> Result<Vec<RgbFrame>, DataError> {
    let mut by_file: BTreeMap<&Path, (Vec<usize>, Vec<f64>)> = BTreeMap::new();
    for (row, (e, t)) in episode_index.iter().zip(timestamps).enumerate() {
        let (file, start) = episodes[e]
            .video
            .as_ref()
            .expect("videos read with a camera");
        let entry = by_file.entry(file).or_default();
        entry.0.push(row);
        entry.1.push(start + t);
    }
    let frame = u64::from(camera.width) * u64::from(camera.height) * 3;
    for file in by_file.keys() {
        video::check_exists(file, &camera.key)?;
    }
    let mut out: Vec<Option<RgbFrame>> = vec![None; episode_index.len()];
    for (file, (rows, queries)) in by_file {
        let what = format!("{} frames of `{}`", rows.len(), camera.key);
        budget.charge(file, &what, frame.saturating_mul(rows.len() as u64))?;
        let frames = video::frames_at(
            file,
            &camera.key,
            (camera.width, camera.height),
            &queries,
            tolerance_s,
        )?;
        for (row, f) in rows.into_iter().zip(frames) {
            out[row] = Some(f);
        }
    }
    Ok(out.into_iter().flatten().collect())
}

/// Reads a LeRobot dataset (v2.0, v2.1 or v3.0) into an [`EpisodeBuffer`],
/// with LeRobot's default video tolerance.
pub fn read_lerobot(
    root: &Path,
    keys: &LerobotKeys,
    max_bytes: u64,
) -> Result<EpisodeBuffer, DataError> {
    read_lerobot_with(root, keys, max_bytes, DEFAULT_VIDEO_TOLERANCE_S)
}

/// Reads a LeRobot dataset (v2.0, v2.1 or v3.0) into an [`EpisodeBuffer`].
///
/// What its files declare (metadata sizes, feature rows, parquet column chunks
/// and rows kept, decoded frames) may not pass `max_bytes`; paths from the
/// metadata must stay inside `root`. A camera's frame is the video frame
/// nearest the row's timestamp, at most `tolerance_s` away.
pub fn read_lerobot_with(
    root: &Path,
    keys: &LerobotKeys,
    max_bytes: u64,
    tolerance_s: f64,
) -> Result<EpisodeBuffer, DataError> {
    let budget = Budget::new(max_bytes);
    let (info_path, info, v3) = read_info(root, &budget)?;
    let camera = keys
        .image
        .as_deref()
        .map(|k| camera_feature(&info_path, &info, k, &budget))
        .transpose()?;
    let mut columns = feature_columns(&info_path, &info, keys, &budget)?;
    if camera.is_some() {
        columns.push(Column::scalar("timestamp"));
    }
    let (files, episodes) = if v3 {
        let files = sorted_parquet_files(root, &root.join("data"))?;
        (files, v3_episodes(root, &info, camera.as_ref(), &budget)?)
    } else {
        v2_files(root, &info_path, &info, camera.as_ref(), &budget)?
    };
    if files.is_empty() {
        return Err(layout(root, "data", "no parquet data files found"));
    }
    let mut episode_index = Vec::new();
    for f in &files {
        read_file(f, &mut columns, &mut episode_index, &budget)?;
    }
    let episode_ends = episode_ends(root, &episode_index, &episodes)?;
    let frames = match &camera {
        Some(c) => {
            let ts = columns.pop().expect("timestamp column pushed last");
            Some(camera_frames(
                c,
                &episode_index,
                &ts.values,
                &episodes,
                tolerance_s,
                &budget,
            )?)
        }
        None => None,
    };

    let n = episode_index.len();
    let action_col = columns.pop().expect("action column pushed last");
    let state_dim: usize = columns.iter().map(|c| c.cols.len()).sum();
    let mut state = Vec::with_capacity(n * state_dim);
    for t in 0..n {
        for c in &columns {
            let w = c.cols.len();
            state.extend(c.values[t * w..(t + 1) * w].iter().map(|&v| v as f32));
        }
    }
    let b = EpisodeBuffer {
        state_dim,
        action_dim: action_col.cols.len(),
        state,
        action: action_col.values.iter().map(|&v| v as f32).collect(),
        episode_ends,
        frames,
        points: None,

        episode_labels: Vec::new(),
    };
    b.validate()
        .map_err(|e| layout(root, "episode buffer", e.to_string()))?;
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_templates() {
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            format_template(t, &[("episode_chunk", 1), ("episode_index", 1042)]).unwrap(),
            "data/chunk-001/episode_001042.parquet"
        );
        assert!(format_template("{nope}", &[]).is_err());
        assert!(format_template("{episode_index", &[("episode_index", 1)]).is_err());
    }
}
