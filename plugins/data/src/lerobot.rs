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
//! with the `parquet` crate's record API. Video features are not decoded.
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::Field;
use parquet::schema::types::Type;
use serde::Deserialize;
use vadf_api::{BuildContext, Dataset, EpisodeBuffer};

use crate::zarr::check_dims;
use crate::{io_err, DataError, KeySpec};

/// Which features make up a step.
#[derive(Debug, Clone, PartialEq)]
pub struct LerobotKeys {
    /// Features concatenated into the state vector, e.g. `observation.environment_state`, `observation.state`.
    pub state: Vec<KeySpec>,
    /// The action feature.
    pub action: KeySpec,
}

impl Default for LerobotKeys {
    fn default() -> Self {
        LerobotKeys {
            state: vec![KeySpec::all("observation.state")],
            action: KeySpec::all("action"),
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
}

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
        }
    }
}

impl Dataset for LerobotDataset {
    fn describe(&self) -> String {
        let s: Vec<String> = self.keys.state.iter().map(|k| k.to_string()).collect();
        format!(
            "LeRobot dataset {} (state [{}], action {})",
            self.path.display(),
            s.join(", "),
            self.keys.action
        )
    }

    fn load(&self) -> vadf_api::Result<EpisodeBuffer> {
        let b = read_lerobot(&self.path, &self.keys)?;
        check_dims(&self.path, &b, self.expect)?;
        Ok(b)
    }
}

fn build(ctx: &BuildContext, table: &toml::Table) -> vadf_api::Result<Box<dyn Dataset>> {
    let p: LerobotParams = ctx.parse(table)?;
    check_params(ctx, &p)?;
    let expect = p
        .check_dims
        .then_some((ctx.policy.state_dim, ctx.policy.action_dim));
    Ok(Box::new(LerobotDataset::new(
        ctx.resolve_path(&p.path),
        LerobotKeys {
            state: p.state_keys,
            action: p.action_key,
        },
        expect,
    )))
}

fn check_params(ctx: &BuildContext, p: &LerobotParams) -> vadf_api::Result<()> {
    if p.state_keys.is_empty() {
        return Err(ctx.config_error(
            "state_keys",
            "empty; name at least one feature, e.g. [\"observation.state\"]",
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
        description: "LeRobot dataset v2.1 / v3.0 (parquet): state/action features, episodes from episode_index",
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
        let width: usize = spec
            .trim_end_matches('d')
            .trim_start_matches('0')
            .parse()
            .unwrap_or(0);
        if spec.starts_with('0') {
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
    values: Vec<f32>,
}

fn num(f: &Field) -> Option<f32> {
    Some(match *f {
        Field::Float(v) => v,
        Field::Double(v) => v as f32,
        Field::Float16(v) => v.to_f32(),
        Field::Byte(v) => v as f32,
        Field::Short(v) => v as f32,
        Field::Int(v) => v as f32,
        Field::Long(v) => v as f32,
        Field::UByte(v) => v as f32,
        Field::UShort(v) => v as f32,
        Field::UInt(v) => v as f32,
        Field::ULong(v) => v as f32,
        _ => return None,
    })
}

fn int(f: &Field) -> Option<i64> {
    Some(match *f {
        Field::Long(v) => v,
        Field::Int(v) => v as i64,
        Field::Short(v) => v as i64,
        Field::ULong(v) => v as i64,
        Field::UInt(v) => v as i64,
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

/// Reads the frame rows of one parquet file: `episode_index` per row and the columns.
fn read_file(
    file: &Path,
    columns: &mut [Column],
    episode_index: &mut Vec<i64>,
) -> Result<(), DataError> {
    let perr = |e: &dyn std::fmt::Display| DataError::Parquet {
        path: file.to_path_buf(),
        message: e.to_string(),
    };
    let f = File::open(file).map_err(io_err(file))?;
    let reader = SerializedFileReader::new(f).map_err(|e| perr(&e))?;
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
    let projection = Type::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .map_err(|e| perr(&e))?;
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

fn sorted_parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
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
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Episode lengths from the v3.0 episode metadata parquet files.
fn v3_lengths(root: &Path) -> Result<BTreeMap<i64, i64>, DataError> {
    let dir = root.join("meta/episodes");
    let files = sorted_parquet_files(&dir)?;
    if files.is_empty() {
        return Err(layout(
            &dir,
            "meta/episodes",
            "no parquet files under meta/episodes/chunk-*/",
        ));
    }
    let mut out = BTreeMap::new();
    for file in files {
        let mut cols = vec![Column {
            key: KeySpec::all("length"),
            width: 1,
            cols: 0..1,
            values: Vec::new(),
        }];
        let mut eps = Vec::new();
        read_file(&file, &mut cols, &mut eps)?;
        for (e, l) in eps.into_iter().zip(&cols[0].values) {
            out.insert(e, *l as i64);
        }
    }
    Ok(out)
}

/// Reads a LeRobot dataset (v2.0, v2.1 or v3.0) into an [`EpisodeBuffer`].
pub fn read_lerobot(root: &Path, keys: &LerobotKeys) -> Result<EpisodeBuffer, DataError> {
    let info_path = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path).map_err(|e| DataError::Open {
        path: info_path.clone(),
        message: format!("{e}; a LeRobot dataset root holds meta/info.json"),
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

    // Columns, with widths from the declared feature shapes.
    let mut specs: Vec<&KeySpec> = keys.state.iter().collect();
    specs.push(&keys.action);
    let mut columns = Vec::new();
    for k in specs {
        let ft = info
            .features
            .get(&k.key)
            .ok_or_else(|| DataError::MissingKey {
                path: info_path.clone(),
                key: k.key.clone(),
                available: info.features.keys().cloned().collect::<Vec<_>>().join(", "),
            })?;
        let numeric = ft.dtype.starts_with("float")
            || ft.dtype.starts_with("int")
            || ft.dtype.starts_with("uint");
        if !numeric {
            return Err(DataError::Dtype {
                path: info_path.clone(),
                key: k.key.clone(),
                found: ft.dtype.clone(),
                expected: "a numeric feature (float32, float64, int...); image/video features are not loaded".into(),
            });
        }
        let width = ft.shape.iter().product::<u64>().max(1) as usize;
        let cols = k.range(width).map_err(|m| layout(&info_path, &k.key, m))?;
        columns.push(Column {
            key: k.clone(),
            width,
            cols,
            values: Vec::new(),
        });
    }

    // Files and declared episode lengths.
    let (files, declared): (Vec<PathBuf>, BTreeMap<i64, i64>) = if v3 {
        let files = sorted_parquet_files(&root.join("data"))?;
        (files, v3_lengths(root)?)
    } else {
        let ep_path = root.join("meta/episodes.jsonl");
        let text = std::fs::read_to_string(&ep_path).map_err(io_err(&ep_path))?;
        let template = info.data_path.clone().unwrap_or_else(|| {
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into()
        });
        let mut files = Vec::new();
        let mut declared = BTreeMap::new();
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let e: EpisodeLine = serde_json::from_str(line)
                .map_err(|er| layout(&ep_path, &format!("line {}", i + 1), er.to_string()))?;
            let chunk = e.episode_index / info.chunks_size.max(1) as i64;
            let rel = format_template(
                &template,
                &[("episode_chunk", chunk), ("episode_index", e.episode_index)],
            )
            .map_err(|m| layout(&info_path, "data_path", m))?;
            files.push(root.join(rel));
            declared.insert(e.episode_index, e.length);
        }
        (files, declared)
    };
    if files.is_empty() {
        return Err(layout(root, "data", "no parquet data files found"));
    }

    let mut episode_index = Vec::new();
    for f in &files {
        read_file(f, &mut columns, &mut episode_index)?;
    }

    // Episode boundaries: runs of equal episode_index.
    let mut episode_ends = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut order = Vec::new();
    for (t, &e) in episode_index.iter().enumerate() {
        let new_run = t == 0 || episode_index[t - 1] != e;
        if new_run {
            if t > 0 {
                episode_ends.push(t);
            }
            if !seen.insert(e) {
                return Err(layout(
                    root,
                    "episode_index",
                    format!("rows of episode {e} are not contiguous (row {t} returns to it)"),
                ));
            }
            order.push(e);
        }
    }
    if !episode_index.is_empty() {
        episode_ends.push(episode_index.len());
    }
    for (i, &e) in order.iter().enumerate() {
        let start = if i == 0 { 0 } else { episode_ends[i - 1] };
        let len = (episode_ends[i] - start) as i64;
        match declared.get(&e) {
            Some(&d) if d == len => {}
            Some(&d) => {
                return Err(layout(
                    root,
                    "episode_index",
                    format!("episode {e} has {len} rows in the data files, the episode metadata says length {d}"),
                ))
            }
            None => {
                return Err(layout(
                    root,
                    "episode_index",
                    format!("episode {e} is in the data files but not in the episode metadata"),
                ))
            }
        }
    }
    if declared.len() != order.len() {
        let missing: Vec<String> = declared
            .keys()
            .filter(|k| !seen.contains(k))
            .map(|k| k.to_string())
            .collect();
        return Err(layout(
            root,
            "episode_index",
            format!(
                "episodes {} are in the episode metadata but have no rows",
                missing.join(", ")
            ),
        ));
    }

    let n = episode_index.len();
    let action_col = columns.pop().expect("action column pushed last");
    let state_dim: usize = columns.iter().map(|c| c.cols.len()).sum();
    let mut state = Vec::with_capacity(n * state_dim);
    for t in 0..n {
        for c in &columns {
            let w = c.cols.len();
            state.extend_from_slice(&c.values[t * w..(t + 1) * w]);
        }
    }
    let b = EpisodeBuffer {
        state_dim,
        action_dim: action_col.cols.len(),
        state,
        action: action_col.values,
        episode_ends,
        frames: None,
        points: None,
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
