//! Diffusion Policy's `ReplayBuffer` layout in Zarr v2: reading (plugin `zarr`)
//! and writing ([`write_replay_zarr`]).
//!
//! Layout (as `diffusion_policy.common.replay_buffer.ReplayBuffer` keeps it):
//!
//! ```text
//! <root>/.zgroup
//! <root>/data/<key>/.zarray + chunks     one array per key, first axis = step
//! <root>/meta/episode_ends               int, exclusive end step of each episode
//! ```
//!
//! Chunks are decoded by the `zarrs` crate (blosc lz4/zstd/... with byte or bit
//! shuffle, as numcodecs writes them). A `.zip` path is read through
//! `zarrs_zip` (zarr's `ZipStore`).
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;
use serde_json::json;
use vadf_api::{atomic, BuildContext, Dataset, EpisodeBuffer, PointCloud, RgbFrame};
use zarrs::array::data_type::{
    Float32DataType, Float64DataType, Int16DataType, Int32DataType, Int64DataType, Int8DataType,
    UInt16DataType, UInt32DataType, UInt64DataType, UInt8DataType,
};
use zarrs::array::{Array, ArrayMetadata, ArrayMetadataV2};
use zarrs::filesystem::FilesystemStore;
use zarrs::storage::{
    ReadableListableStorage, ReadableListableStorageTraits, StoreKey, StorePrefix,
};

use crate::guard::{check_max_bytes, default_max_bytes, product, to_usize, Budget};
use crate::zarr_check::{check_array, check_zip};
use crate::{io_err, DataError, KeySpec, DEFAULT_MAX_BYTES};

/// Which arrays make up a step.
#[derive(Debug, Clone, PartialEq)]
pub struct ZarrKeys {
    /// Arrays under `data/` concatenated (flattened per step) into the state vector, in order.
    pub obs: Vec<KeySpec>,
    /// The action array.
    pub action: KeySpec,
    /// An image array `[T, H, W, 3]` (uint8, or float in `[0, 255]` as DP stores `img`) → frames.
    pub image: Option<String>,
    /// A point-cloud array `[T, N, C]` float, C ≥ 3 (DP3's `point_cloud`:
    /// xyz, then colour when C = 6, which is dropped) → clouds of xyz.
    pub points: Option<String>,
}

impl Default for ZarrKeys {
    fn default() -> Self {
        ZarrKeys {
            obs: vec![KeySpec::all("state")],
            action: KeySpec::all("action"),
            image: None,
            points: None,
        }
    }
}

/// Config of the `zarr` dataset plugin.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZarrParams {
    /// Store directory (`*.zarr`) or zip file (`*.zarr.zip`), relative to the config file.
    pub path: PathBuf,
    /// Keys under `data/` forming the per-step state, e.g. `["keypoint", "state[:2]"]`
    /// (DP's Push-T low-dim obs, 18 + 2 = 20). Default `["state"]`.
    #[serde(default = "default_obs")]
    pub obs_keys: Vec<KeySpec>,
    /// Action key (a slice is allowed). Default `"action"`.
    #[serde(default = "default_action")]
    pub action_key: KeySpec,
    /// Image key, e.g. `"img"`; its frames go to `EpisodeBuffer::frames`.
    #[serde(default)]
    pub image_key: Option<String>,
    /// Point-cloud key, e.g. `"point_cloud"` (DP3); its clouds go to `EpisodeBuffer::points`.
    #[serde(default)]
    pub points_key: Option<String>,
    /// Check the loaded widths against `policy.state_dim` / `policy.action_dim` (default true).
    #[serde(default = "yes")]
    pub check_dims: bool,
    /// Memory cap in bytes on what the arrays read may declare in total (default 8 GiB).
    #[serde(default = "default_max_bytes")]
    pub max_bytes: u64,
}

fn default_obs() -> Vec<KeySpec> {
    vec![KeySpec::all("state")]
}
fn default_action() -> KeySpec {
    KeySpec::all("action")
}
fn yes() -> bool {
    true
}

impl ZarrParams {
    fn keys(&self) -> ZarrKeys {
        ZarrKeys {
            obs: self.obs_keys.clone(),
            action: self.action_key.clone(),
            image: self.image_key.clone(),
            points: self.points_key.clone(),
        }
    }
}

/// The `zarr` dataset: a DP replay buffer on disk.
#[derive(Debug, Clone)]
pub struct ZarrDataset {
    path: PathBuf,
    keys: ZarrKeys,
    /// `(state_dim, action_dim)` the policy expects, when checked.
    expect: Option<(usize, usize)>,
    max_bytes: u64,
}

impl ZarrDataset {
    /// A dataset reading `path` with `keys`; `expect` = `(state_dim, action_dim)` to check.
    pub fn new(path: impl Into<PathBuf>, keys: ZarrKeys, expect: Option<(usize, usize)>) -> Self {
        ZarrDataset {
            path: path.into(),
            keys,
            expect,
            max_bytes: DEFAULT_MAX_BYTES,
        }
    }

    /// The same dataset with memory cap `max_bytes` (default [`DEFAULT_MAX_BYTES`]).
    pub fn with_max_bytes(mut self, max_bytes: u64) -> Self {
        self.max_bytes = max_bytes;
        self
    }
}

impl Dataset for ZarrDataset {
    fn describe(&self) -> String {
        let obs: Vec<String> = self.keys.obs.iter().map(|k| k.to_string()).collect();
        format!(
            "zarr replay buffer {} (obs [{}], action {}{}{})",
            self.path.display(),
            obs.join(", "),
            self.keys.action,
            self.keys
                .image
                .as_ref()
                .map(|i| format!(", image {i}"))
                .unwrap_or_default(),
            self.keys
                .points
                .as_ref()
                .map(|p| format!(", points {p}"))
                .unwrap_or_default()
        )
    }

    fn load(&self) -> vadf_api::Result<EpisodeBuffer> {
        let b = read_replay_zarr(&self.path, &self.keys, self.max_bytes)?;
        check_dims(&self.path, &b, self.expect)?;
        Ok(b)
    }
}

pub(crate) fn check_dims(
    path: &Path,
    b: &EpisodeBuffer,
    expect: Option<(usize, usize)>,
) -> Result<(), DataError> {
    if let Some((s, a)) = expect {
        if b.state_dim != s || b.action_dim != a {
            return Err(DataError::Inconsistent {
                path: path.to_path_buf(),
                key: "obs/action keys".into(),
                message: format!(
                    "the keys give state_dim {} and action_dim {} per step, the policy expects {s} and {a}; \
                     change the keys (column slices) or the policy dims, or set check_dims = false",
                    b.state_dim, b.action_dim
                ),
            });
        }
    }
    Ok(())
}

fn build(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<Box<dyn Dataset>> {
    let p: ZarrParams = ctx.parse(table)?;
    check_params(ctx, &p)?;
    let expect = p
        .check_dims
        // a policy that picks `state_indices` reads a wider row: the trainer checks it
        .then_some((ctx.policy.state_dim, ctx.policy.action_dim))
        .filter(|_| ctx.policy.state_indices.is_none());
    Ok(Box::new(
        ZarrDataset::new(ctx.resolve_path(&p.path), p.keys(), expect).with_max_bytes(p.max_bytes),
    ))
}

fn check_params(ctx: &BuildContext, p: &ZarrParams) -> vadf_api::Result<()> {
    if p.obs_keys.is_empty() && p.image_key.is_none() {
        return Err(ctx.config_error(
            "obs_keys",
            "empty; name at least one array under data/, e.g. [\"state\"]",
        ));
    }
    if let Some(m) = check_max_bytes(p.max_bytes) {
        return Err(ctx.config_error("max_bytes", m));
    }
    Ok(())
}

fn validate(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<()> {
    let p: ZarrParams = ctx.parse(table)?;
    check_params(ctx, &p)
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "zarr",
        description: "Diffusion Policy replay buffer (zarr v2, blosc; directory or .zip): data/<keys>, meta/episode_ends",
        validate,
        build: vadf_api::Constructor::Dataset(build),
    }
}

// ------------------------------------------------------------------ reading --

type Store = dyn ReadableListableStorageTraits;

fn open_store(path: &Path, budget: &Budget) -> Result<ReadableListableStorage, DataError> {
    let open_err = |message: String| DataError::Open {
        path: path.to_path_buf(),
        message,
    };
    let meta = std::fs::metadata(path).map_err(|e| {
        open_err(format!(
            "cannot open the dataset ({e}); give the path of a `.zarr` directory or `.zarr.zip` file"
        ))
    })?;
    if meta.is_dir() {
        let fs = FilesystemStore::new(path).map_err(|e| open_err(e.to_string()))?;
        return Ok(Arc::new(fs));
    }
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| open_err("file name is not UTF-8".into()))?;
    check_zip(path, budget)?;
    let fs = Arc::new(FilesystemStore::new(parent).map_err(|e| open_err(e.to_string()))?);
    let key = StoreKey::new(name).map_err(|e| open_err(e.to_string()))?;
    let zip = zarrs_zip::ZipStorageAdapter::new(fs, key).map_err(|e| {
        open_err(format!(
            "not a zarr directory, and not a readable zip store: {e}"
        ))
    })?;
    Ok(Arc::new(zip))
}

/// Names of the child nodes of group `group` (e.g. `data`).
fn children(store: &Store, group: &str) -> Vec<String> {
    let Ok(prefix) = StorePrefix::new(format!("{group}/")) else {
        return Vec::new();
    };
    let mut v: Vec<String> = match store.list_dir(&prefix) {
        Ok(kp) => kp
            .prefixes()
            .iter()
            .filter_map(|p| {
                p.as_str()
                    .strip_prefix(prefix.as_str())
                    .map(|s| s.trim_end_matches('/').to_string())
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    v.sort();
    v
}

struct Source<'a> {
    path: &'a Path,
    store: ReadableListableStorage,
    budget: Budget,
}

impl Source<'_> {
    fn zerr(&self, key: &str, e: impl std::fmt::Display) -> DataError {
        DataError::Zarr {
            path: self.path.to_path_buf(),
            key: key.to_string(),
            message: e.to_string(),
        }
    }

    /// Opens `group/name`, with a "missing key" error listing the group's arrays.
    fn open(&self, group: &str, name: &str) -> Result<Array<Store>, DataError> {
        let key = format!("{group}/{name}");
        let avail = children(&*self.store, group);
        if !avail.iter().any(|a| a == name) {
            return Err(DataError::MissingKey {
                path: self.path.to_path_buf(),
                key,
                available: if avail.is_empty() {
                    format!("(no arrays under {group}/: is this a Diffusion Policy replay buffer?)")
                } else {
                    avail
                        .iter()
                        .map(|a| format!("{group}/{a}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                },
            });
        }
        Array::open(self.store.clone(), &format!("/{key}")).map_err(|e| self.zerr(&key, e))
    }

    /// Checks array `key` of element type `num` before reading it ([`check_array`]).
    fn check(&self, key: &str, a: &Array<Store>, num: Num) -> Result<(), DataError> {
        check_array(&*self.store, self.path, key, a, num.size(), &self.budget)
    }
}

/// The numeric element types we convert to `f32`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Num {
    F32,
    F64,
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
}

impl Num {
    fn of(a: &Array<Store>) -> Option<Num> {
        let dt = a.data_type();
        Some(if dt.is::<Float32DataType>() {
            Num::F32
        } else if dt.is::<Float64DataType>() {
            Num::F64
        } else if dt.is::<Int8DataType>() {
            Num::I8
        } else if dt.is::<Int16DataType>() {
            Num::I16
        } else if dt.is::<Int32DataType>() {
            Num::I32
        } else if dt.is::<Int64DataType>() {
            Num::I64
        } else if dt.is::<UInt8DataType>() {
            Num::U8
        } else if dt.is::<UInt16DataType>() {
            Num::U16
        } else if dt.is::<UInt32DataType>() {
            Num::U32
        } else if dt.is::<UInt64DataType>() {
            Num::U64
        } else {
            return None;
        })
    }

    fn is_int(self) -> bool {
        !matches!(self, Num::F32 | Num::F64)
    }

    /// Bytes per element.
    fn size(self) -> u64 {
        match self {
            Num::I8 | Num::U8 => 1,
            Num::I16 | Num::U16 => 2,
            Num::F32 | Num::I32 | Num::U32 => 4,
            Num::F64 | Num::I64 | Num::U64 => 8,
        }
    }
}

fn dtype_name(a: &Array<Store>) -> String {
    match a.metadata() {
        ArrayMetadata::V2(m) => serde_json::to_value(&m.dtype)
            .map(|v| v.as_str().map(str::to_string).unwrap_or(v.to_string()))
            .unwrap_or_else(|_| a.data_type().to_string()),
        ArrayMetadata::V3(_) => a.data_type().to_string(),
    }
}

/// The subset of steps `rows` with every other axis (of sizes `rest`) whole.
fn subset(rows: std::ops::Range<u64>, rest: &[u64]) -> Vec<std::ops::Range<u64>> {
    std::iter::once(rows)
        .chain(rest.iter().map(|&d| 0..d))
        .collect()
}

/// Reads rows `rows` of `a` (all other axes whole) as f32.
fn read_block(
    src: &Source,
    key: &str,
    a: &Array<Store>,
    num: Num,
    rows: std::ops::Range<u64>,
) -> Result<Vec<f32>, DataError> {
    let sub = subset(rows, &a.shape()[1..]);
    macro_rules! get {
        ($t:ty) => {
            a.retrieve_array_subset::<Vec<$t>>(&sub)
                .map_err(|e| src.zerr(key, e))?
                .into_iter()
                .map(|v| v as f32)
                .collect()
        };
    }
    Ok(match num {
        Num::F32 => a
            .retrieve_array_subset::<Vec<f32>>(&sub)
            .map_err(|e| src.zerr(key, e))?,
        Num::F64 => get!(f64),
        Num::I8 => get!(i8),
        Num::I16 => get!(i16),
        Num::I32 => get!(i32),
        Num::I64 => get!(i64),
        Num::U8 => get!(u8),
        Num::U16 => get!(u16),
        Num::U32 => get!(u32),
        Num::U64 => get!(u64),
    })
}

/// Rows per read: one chunk along the step axis (at least 1).
fn block_rows(a: &Array<Store>) -> u64 {
    a.chunk_shape(&vec![0; a.dimensionality()])
        .ok()
        .and_then(|c| c.first().map(|n| n.get()))
        .unwrap_or(1024)
        .max(1)
}

/// One `data/` array as per-step f32 rows, restricted to the key's columns.
fn read_rows(src: &Source, spec: &KeySpec, n_steps: usize) -> Result<(usize, Vec<f32>), DataError> {
    let a = src.open("data", &spec.key)?;
    let key = format!("data/{}", spec.key);
    let num = Num::of(&a).ok_or_else(|| DataError::Dtype {
        path: src.path.to_path_buf(),
        key: key.clone(),
        found: dtype_name(&a),
        expected: "a numeric type (float32/64, int or uint of 8..64 bits)".into(),
    })?;
    let shape = a.shape().to_vec();
    if shape.first() != Some(&(n_steps as u64)) {
        return Err(DataError::Inconsistent {
            path: src.path.to_path_buf(),
            key,
            message: format!(
                "shape {shape:?}: expected {n_steps} steps on the first axis (meta/episode_ends ends at {n_steps})"
            ),
        });
    }
    src.check(&key, &a, num)?;
    let width = to_usize(src.path, &key, product(src.path, &key, &shape[1..], 1)?)?;
    let cols = spec.range(width).map_err(|m| DataError::Inconsistent {
        path: src.path.to_path_buf(),
        key: key.clone(),
        message: m,
    })?;
    let mut out = Vec::with_capacity(n_steps * cols.len());
    let step = block_rows(&a);
    let mut r = 0u64;
    while r < n_steps as u64 {
        let e = r.saturating_add(step).min(n_steps as u64);
        let block = read_block(src, &key, &a, num, r..e)?;
        for row in block.chunks_exact(width) {
            out.extend_from_slice(&row[cols.clone()]);
        }
        r = e;
    }
    Ok((cols.len(), out))
}

fn read_frames(src: &Source, name: &str, n_steps: usize) -> Result<Vec<RgbFrame>, DataError> {
    let a = src.open("data", name)?;
    let key = format!("data/{name}");
    let shape = a.shape().to_vec();
    if shape.len() != 4 || shape[3] != 3 || shape[0] != n_steps as u64 {
        return Err(DataError::Inconsistent {
            path: src.path.to_path_buf(),
            key,
            message: format!("shape {shape:?}: expected [{n_steps}, H, W, 3] (RGB, channel last)"),
        });
    }
    let num = Num::of(&a).filter(|n| matches!(n, Num::U8 | Num::F32 | Num::F64));
    let Some(num) = num else {
        return Err(DataError::Dtype {
            path: src.path.to_path_buf(),
            key,
            found: dtype_name(&a),
            expected: "uint8, or float32/float64 in [0, 255] (DP's img)".into(),
        });
    };
    src.check(&key, &a, num)?;
    let side = |v: u64| {
        u32::try_from(v).map_err(|_| DataError::Inconsistent {
            path: src.path.to_path_buf(),
            key: key.clone(),
            message: format!("shape {shape:?}: an image side of {v} pixels is beyond u32"),
        })
    };
    let (h, w) = (side(shape[1])?, side(shape[2])?);
    let per = to_usize(src.path, &key, product(src.path, &key, &shape[1..], 1)?)?;
    let mut frames = Vec::with_capacity(n_steps);
    let step = block_rows(&a);
    let mut r = 0u64;
    while r < n_steps as u64 {
        let e = r.saturating_add(step).min(n_steps as u64);
        let sub = subset(r..e, &shape[1..]);
        let bytes: Vec<u8> = if num == Num::U8 {
            a.retrieve_array_subset::<Vec<u8>>(&sub)
                .map_err(|er| src.zerr(&key, er))?
        } else {
            read_block(src, &key, &a, num, r..e)?
                .into_iter()
                .map(|v| v.round().clamp(0.0, 255.0) as u8)
                .collect()
        };
        for px in bytes.chunks_exact(per) {
            frames.push(RgbFrame::new(w, h, px.to_vec()).map_err(|er| src.zerr(&key, er))?);
        }
        r = e;
    }
    Ok(frames)
}

fn read_clouds(src: &Source, name: &str, n_steps: usize) -> Result<Vec<PointCloud>, DataError> {
    let a = src.open("data", name)?;
    let key = format!("data/{name}");
    let shape = a.shape().to_vec();
    if shape.len() != 3 || shape[0] != n_steps as u64 || shape[1] == 0 || shape[2] < 3 {
        return Err(DataError::Inconsistent {
            path: src.path.to_path_buf(),
            key,
            message: format!(
                "shape {shape:?}: expected [{n_steps}, N, C] with N >= 1 points of C >= 3 channels \
                 (xyz first, as DP3's point_cloud)"
            ),
        });
    }
    let Some(num) = Num::of(&a).filter(|n| matches!(n, Num::F32 | Num::F64)) else {
        return Err(DataError::Dtype {
            path: src.path.to_path_buf(),
            key,
            found: dtype_name(&a),
            expected: "float32 or float64".into(),
        });
    };
    src.check(&key, &a, num)?;
    let (n_points, c) = (
        to_usize(src.path, &key, shape[1])?,
        to_usize(src.path, &key, shape[2])?,
    );
    let mut clouds = Vec::with_capacity(n_steps);
    let step = block_rows(&a);
    let mut r = 0u64;
    while r < n_steps as u64 {
        let e = r.saturating_add(step).min(n_steps as u64);
        let block = read_block(src, &key, &a, num, r..e)?;
        for (t, cloud) in block.chunks_exact(n_points * c).enumerate() {
            let points: Vec<[f32; 3]> = cloud.chunks_exact(c).map(|p| [p[0], p[1], p[2]]).collect();
            if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
                return Err(DataError::Inconsistent {
                    path: src.path.to_path_buf(),
                    key,
                    message: format!("point {i} of step {} is not finite", r as usize + t),
                });
            }
            clouds.push(PointCloud { points });
        }
        r = e;
    }
    Ok(clouds)
}

fn read_episode_ends(src: &Source) -> Result<Vec<usize>, DataError> {
    let key = "meta/episode_ends";
    let a = src.open("meta", "episode_ends")?;
    let num = Num::of(&a).filter(|n| n.is_int());
    let Some(num) = num else {
        return Err(DataError::Dtype {
            path: src.path.to_path_buf(),
            key: key.into(),
            found: dtype_name(&a),
            expected: "an integer type (DP writes int64)".into(),
        });
    };
    if a.shape().len() != 1 {
        return Err(DataError::Inconsistent {
            path: src.path.to_path_buf(),
            key: key.into(),
            message: format!("shape {:?}: expected one axis [n_episodes]", a.shape()),
        });
    }
    src.check(key, &a, num)?;
    let sub = subset(0..a.shape()[0], &[]);
    let ends: Vec<i64> = match num {
        Num::I64 => a.retrieve_array_subset::<Vec<i64>>(&sub),
        Num::I32 => a
            .retrieve_array_subset::<Vec<i32>>(&sub)
            .map(|v| v.into_iter().map(i64::from).collect()),
        // beyond i64::MAX: -1, refused below as not increasing
        Num::U64 => a.retrieve_array_subset::<Vec<u64>>(&sub).map(|v| {
            v.into_iter()
                .map(|x| i64::try_from(x).unwrap_or(-1))
                .collect()
        }),
        Num::U32 => a
            .retrieve_array_subset::<Vec<u32>>(&sub)
            .map(|v| v.into_iter().map(i64::from).collect()),
        _ => {
            return Err(DataError::Dtype {
                path: src.path.to_path_buf(),
                key: key.into(),
                found: dtype_name(&a),
                expected: "int64, int32, uint64 or uint32".into(),
            })
        }
    }
    .map_err(|e| src.zerr(key, e))?;
    let mut prev = 0i64;
    for (i, &e) in ends.iter().enumerate() {
        if e <= prev {
            return Err(DataError::Inconsistent {
                path: src.path.to_path_buf(),
                key: key.into(),
                message: format!(
                    "entry {i} is {e} after {prev}: episode ends must be strictly increasing and positive (no empty episodes)"
                ),
            });
        }
        prev = e;
    }
    ends.into_iter()
        .map(|e| to_usize(src.path, key, e.unsigned_abs()))
        .collect()
}

/// Reads a DP replay buffer (directory or `.zip`) into an [`EpisodeBuffer`].
///
/// Every array must have `episode_ends.last()` steps on its first axis; the
/// state row of a step is the concatenation of `keys.obs` (each flattened per
/// step and sliced).
///
/// What the arrays read declare (shape × element size, summed) may not pass
/// `max_bytes`; every array is checked against its stored chunks first.
pub fn read_replay_zarr(
    path: &Path,
    keys: &ZarrKeys,
    max_bytes: u64,
) -> Result<EpisodeBuffer, DataError> {
    let budget = Budget::new(max_bytes);
    let src = Source {
        path,
        store: open_store(path, &budget)?,
        budget,
    };
    let episode_ends = read_episode_ends(&src)?;
    let n = episode_ends.last().copied().unwrap_or(0);

    let mut parts = Vec::with_capacity(keys.obs.len());
    for k in &keys.obs {
        parts.push(read_rows(&src, k, n)?);
    }
    let state_dim: usize = parts.iter().map(|p| p.0).sum();
    let mut state = Vec::with_capacity(n * state_dim);
    for t in 0..n {
        for (w, v) in &parts {
            state.extend_from_slice(&v[t * w..(t + 1) * w]);
        }
    }
    let (action_dim, action) = read_rows(&src, &keys.action, n)?;
    let frames = match &keys.image {
        Some(name) => Some(read_frames(&src, name, n)?),
        None => None,
    };
    let points = match &keys.points {
        Some(name) => Some(read_clouds(&src, name, n)?),
        None => None,
    };
    let b = EpisodeBuffer {
        state_dim,
        action_dim,
        state,
        action,
        episode_ends,
        frames,
        points,

        episode_labels: Vec::new(),
    };
    b.validate().map_err(|e| DataError::Inconsistent {
        path: path.to_path_buf(),
        key: "episode buffer".into(),
        message: e.to_string(),
    })?;
    Ok(b)
}

// ------------------------------------------------------------------ writing --

/// Array names [`write_replay_zarr`] uses under `data/`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayKeys {
    /// State array (default `state`).
    pub state: String,
    /// Action array (default `action`).
    pub action: String,
    /// Image array, written when the buffer has frames (default `img`).
    pub image: String,
    /// Point-cloud array `[T, N, 3]`, written when the buffer has clouds
    /// (default `point_cloud`, DP3's).
    pub points: String,
}

impl Default for ReplayKeys {
    fn default() -> Self {
        ReplayKeys {
            state: "state".into(),
            action: "action".into(),
            image: "img".into(),
            points: "point_cloud".into(),
        }
    }
}

/// numcodecs' default `Blosc()`: lz4, level 5, byte shuffle.
fn blosc() -> serde_json::Value {
    json!({"id": "blosc", "cname": "lz4", "clevel": 5, "shuffle": 1, "blocksize": 0})
}

/// Rows per chunk so that a chunk holds about 2 MB (at least one row).
fn chunk_rows(n: usize, row_bytes: usize) -> u64 {
    ((2 << 20) / row_bytes.max(1)).clamp(1, n.max(1)) as u64
}

fn write_array<T: zarrs::array::Element>(
    store: &Arc<FilesystemStore>,
    tmp: &Path,
    key: &str,
    dtype: &str,
    shape: &[u64],
    compressor: Option<serde_json::Value>,
    data: &[T],
) -> Result<(), DataError> {
    let zerr = |e: &dyn std::fmt::Display| DataError::Zarr {
        path: tmp.to_path_buf(),
        key: key.to_string(),
        message: e.to_string(),
    };
    let row: usize = shape[1..].iter().product::<u64>() as usize;
    let rows = chunk_rows(shape[0] as usize, row * std::mem::size_of::<T>());
    let mut chunks = vec![rows];
    chunks.extend_from_slice(&shape[1..]);
    let meta: ArrayMetadataV2 = serde_json::from_value(json!({
        "zarr_format": 2,
        "shape": shape,
        "chunks": chunks,
        "dtype": dtype,
        "compressor": compressor,
        "fill_value": 0,
        "order": "C",
        "filters": null,
    }))
    .map_err(|e| zerr(&e))?;
    let a = Array::new_with_metadata(store.clone(), &format!("/{key}"), ArrayMetadata::V2(meta))
        .map_err(|e| zerr(&e))?;
    a.store_metadata().map_err(|e| zerr(&e))?;
    let n = shape[0];
    let mut r = 0u64;
    while r < n {
        let e = (r + rows).min(n);
        let sub = subset(r..e, &shape[1..]);
        a.store_array_subset(&sub, &data[r as usize * row..e as usize * row])
            .map_err(|er| zerr(&er))?;
        r = e;
    }
    Ok(())
}

/// Writes `buffer` as a Diffusion Policy replay buffer (Zarr v2): `data/<state>`
/// `[T, state_dim]` float32, `data/<action>` `[T, action_dim]` float32,
/// `data/<image>` `[T, H, W, 3]` uint8 when the buffer has frames,
/// `data/<points>` `[T, N, 3]` float32 when it has point clouds (DP3), and
/// `meta/episode_ends` int64; blosc lz4 as numcodecs' default. Python's
/// `ReplayBuffer.create_from_path(path)` opens it.
///
/// The store is written to a temporary sibling directory, fsynced and renamed
/// into place (`vadf_api::atomic`), so a reader never sees a half-written
/// store and a crash leaves the old or the new one; an existing zarr store at
/// `path` is replaced, any other existing file or directory is an error.
pub fn write_replay_zarr(
    buffer: &EpisodeBuffer,
    path: &Path,
    keys: &ReplayKeys,
) -> Result<(), DataError> {
    let bad = |key: &str, message: String| DataError::Inconsistent {
        path: path.to_path_buf(),
        key: key.into(),
        message,
    };
    buffer
        .validate()
        .map_err(|e| bad("episode buffer", e.to_string()))?;
    if buffer.is_empty() {
        return Err(bad("episode buffer", "no episodes to write".into()));
    }
    for k in [&keys.state, &keys.action, &keys.image, &keys.points] {
        if k.is_empty() || k.contains(['/', '\\', '.']) {
            return Err(bad(
                k,
                "array names must be non-empty without `/`, `\\` or `.`".into(),
            ));
        }
    }
    if keys.state == keys.action {
        return Err(bad(
            &keys.state,
            "state and action need different array names".into(),
        ));
    }
    if path.exists() && !path.join(".zgroup").is_file() {
        return Err(DataError::Open {
            path: path.to_path_buf(),
            message: "exists and is not a zarr store; refusing to replace it (pick another path)"
                .into(),
        });
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    atomic::recover(path)?;
    let tmp = atomic::temp_sibling(path)?;
    let res = write_store(buffer, &tmp, keys).and_then(|_| {
        atomic::sync_tree(&tmp)?;
        Ok(atomic::commit_dir(&tmp, path)?)
    });
    if res.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    res
}

fn write_store(buffer: &EpisodeBuffer, tmp: &Path, keys: &ReplayKeys) -> Result<(), DataError> {
    std::fs::create_dir_all(tmp).map_err(io_err(tmp))?;
    let store = Arc::new(FilesystemStore::new(tmp).map_err(|e| DataError::Open {
        path: tmp.to_path_buf(),
        message: e.to_string(),
    })?);
    let group = |p: &str| -> Result<(), DataError> {
        let dir = if p.is_empty() {
            tmp.to_path_buf()
        } else {
            tmp.join(p)
        };
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        let f = dir.join(".zgroup");
        std::fs::write(&f, b"{\n    \"zarr_format\": 2\n}").map_err(io_err(&f))
    };
    group("")?;
    group("data")?;
    group("meta")?;
    let n = buffer.len() as u64;
    write_array(
        &store,
        tmp,
        &format!("data/{}", keys.state),
        "<f4",
        &[n, buffer.state_dim as u64],
        Some(blosc()),
        &buffer.state,
    )?;
    write_array(
        &store,
        tmp,
        &format!("data/{}", keys.action),
        "<f4",
        &[n, buffer.action_dim as u64],
        Some(blosc()),
        &buffer.action,
    )?;
    if let Some(frames) = &buffer.frames {
        let (w, h) = (frames[0].width, frames[0].height);
        if let Some((i, f)) = frames
            .iter()
            .enumerate()
            .find(|(_, f)| (f.width, f.height) != (w, h))
        {
            return Err(DataError::Inconsistent {
                path: tmp.to_path_buf(),
                key: "frames".into(),
                message: format!(
                    "frame {i} is {}x{}, frame 0 is {w}x{h}: a zarr image array needs one size",
                    f.width, f.height
                ),
            });
        }
        let mut px = Vec::with_capacity(frames.len() * (w * h * 3) as usize);
        for f in frames {
            px.extend_from_slice(&f.data);
        }
        write_array(
            &store,
            tmp,
            &format!("data/{}", keys.image),
            "|u1",
            &[n, h as u64, w as u64, 3],
            Some(blosc()),
            &px,
        )?;
    }
    if let Some(clouds) = &buffer.points {
        let np = clouds[0].points.len();
        if let Some((i, c)) = clouds
            .iter()
            .enumerate()
            .find(|(_, c)| c.points.len() != np)
        {
            return Err(DataError::Inconsistent {
                path: tmp.to_path_buf(),
                key: "points".into(),
                message: format!(
                    "cloud {i} has {} points, cloud 0 has {np}: a zarr point-cloud array needs one size",
                    c.points.len()
                ),
            });
        }
        let xyz: Vec<f32> = clouds
            .iter()
            .flat_map(|c| c.points.iter().flatten().copied())
            .collect();
        write_array(
            &store,
            tmp,
            &format!("data/{}", keys.points),
            "<f4",
            &[n, np as u64, 3],
            Some(blosc()),
            &xyz,
        )?;
    }
    let ends: Vec<i64> = buffer.episode_ends.iter().map(|&e| e as i64).collect();
    write_array(
        &store,
        tmp,
        "meta/episode_ends",
        "<i8",
        &[ends.len() as u64],
        None,
        &ends,
    )?;
    Ok(())
}
