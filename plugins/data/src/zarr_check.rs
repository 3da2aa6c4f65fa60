//! A zarr store checked against what its files can hold, before `zarrs` and
//! `zarrs_zip` allocate what the metadata, chunk headers and zip directory declare.
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use rc_zip::fsm::{ArchiveFsm, FsmResult};
use rc_zip::parse::Method;
use rc_zip::EntryKind;
use zarrs::array::{Array, ArrayMetadata};
use zarrs::storage::byte_range::ByteRange;
use zarrs::storage::{ReadableListableStorageTraits, StoreKey, StorePrefix};

use crate::guard::{product, Budget, FILL_FLOOR, MAX_RATIO};
use crate::{io_err, DataError};

type Store = dyn ReadableListableStorageTraits;

/// The most deflate expands (a 258-byte match per two bits, about 1032:1).
const DEFLATE_RATIO: u64 = 1032;

/// Length of a blosc (v1) chunk header.
const BLOSC_HEADER: u64 = 16;

fn not_zip(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Open {
        path: path.to_path_buf(),
        message: format!("not a zarr directory, and not a readable zip store: {e}"),
    }
}

/// Reads the zip directory of `path` as `zarrs_zip` will.
fn zip_archive(path: &Path) -> Result<(rc_zip::Archive, u64), DataError> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let size = f.metadata().map_err(io_err(path))?.len();
    let mut fsm = ArchiveFsm::new(size);
    loop {
        if let Some(offset) = fsm.wants_read() {
            f.seek(SeekFrom::Start(offset)).map_err(io_err(path))?;
            let n = f.read(fsm.space()).map_err(io_err(path))?;
            if n == 0 {
                // rc-zip asks again forever for bytes past the end.
                return Err(not_zip(
                    path,
                    format!("its directory points at offset {offset}, past the end of the {size}-byte file (truncated or forged zip)"),
                ));
            }
            fsm.fill(n);
        }
        match fsm.process().map_err(|e| not_zip(path, e))? {
            FsmResult::Continue(next) => fsm = next,
            FsmResult::Done(archive) => return Ok((archive, size)),
        }
    }
}

/// Checks every file entry of the zip store at `path`: its data lies inside
/// the file, its uncompressed size is what its method can give from its
/// compressed bytes, and within the cap.
pub(crate) fn check_zip(path: &Path, budget: &Budget) -> Result<(), DataError> {
    let (archive, size) = zip_archive(path)?;
    for e in archive.entries().filter(|e| e.kind() == EntryKind::File) {
        let bad = |message: String| DataError::Inconsistent {
            path: path.to_path_buf(),
            key: format!("zip entry {}", e.name),
            message,
        };
        let (c, u) = (e.compressed_size, e.uncompressed_size);
        if e.header_offset.checked_add(c).is_none_or(|end| end > size) {
            return Err(bad(format!(
                "declares {c} compressed bytes at offset {}, past the end of the {size}-byte file (truncated or forged zip)",
                e.header_offset
            )));
        }
        match e.method {
            Method::Store if u != c => {
                return Err(bad(format!(
                    "is stored uncompressed but declares {u} bytes for its {c} stored bytes (forged size)"
                )))
            }
            Method::Store => {}
            Method::Deflate if u > c.saturating_mul(DEFLATE_RATIO) => {
                return Err(bad(format!(
                    "declares {u} bytes from {c} deflated bytes, more than deflate can expand ({DEFLATE_RATIO}:1): forged size"
                )))
            }
            Method::Deflate => {}
            other => {
                return Err(bad(format!(
                    "is compressed with {other:?}; only stored and deflated entries are read \
                     (zarr's ZipStore, or `zip -r`)"
                )))
            }
        }
        budget.check(path, &format!("zip entry {}", e.name), u)?;
    }
    Ok(())
}

/// How an array's chunks are encoded, as far as their sizes can be checked.
#[derive(Clone, Copy)]
enum Encoding {
    /// No compressor and no filters: a chunk file is exactly the decoded chunk.
    Raw,
    /// Blosc; `exact`: no filters, so the header's size is the decoded chunk's.
    Blosc { exact: bool },
    /// Anything else: only the ratio bound.
    Other,
}

fn encoding(a: &Array<Store>) -> Encoding {
    let ArrayMetadata::V2(m) = a.metadata() else {
        return Encoding::Other;
    };
    let filters = m.filters.as_ref().is_some_and(|f| !f.is_empty());
    match m.compressor.as_ref().map(|c| c.id()) {
        None if !filters => Encoding::Raw,
        Some("blosc") => Encoding::Blosc { exact: !filters },
        _ => Encoding::Other,
    }
}

/// One array checked before it is read: its declared size is charged to the
/// budget, its chunk size is within the cap, every stored chunk agrees with
/// its chunk shape, and the declared size is what the stored bytes can hold.
pub(crate) fn check_array(
    store: &Store,
    path: &Path,
    key: &str,
    a: &Array<Store>,
    elem: u64,
    budget: &Budget,
) -> Result<(), DataError> {
    let zerr = |message: String| DataError::Zarr {
        path: path.to_path_buf(),
        key: key.to_string(),
        message,
    };
    let shape = a.shape().to_vec();
    let declared = product(path, key, &shape, elem)?;
    budget.charge(path, &format!("array `{key}` (shape {shape:?})"), declared)?;
    let chunk: Vec<u64> = a
        .chunk_shape(&vec![0; shape.len()])
        .map_err(|e| zerr(e.to_string()))?
        .iter()
        .map(|n| n.get())
        .collect();
    let chunk_bytes = product(path, key, &chunk, elem)?;
    budget.check(
        path,
        &format!("a chunk of `{key}` (chunk shape {chunk:?})"),
        chunk_bytes,
    )?;
    let stored = check_chunks(store, key, chunk_bytes, encoding(a), budget)
        .map_err(|(k, m)| zerr(format!("chunk `{k}`: {m}")))?;
    if declared > stored.saturating_mul(MAX_RATIO).max(FILL_FLOOR) {
        return Err(zerr(format!(
            "shape {shape:?} declares {declared} bytes but its chunks hold only {stored} bytes, \
             more than {MAX_RATIO}:1: forged shape, or chunks are missing"
        )));
    }
    Ok(())
}

/// Checks each stored chunk of array `key`; the total stored bytes, or the
/// offending chunk key and what is wrong with it.
fn check_chunks(
    store: &Store,
    key: &str,
    chunk_bytes: u64,
    enc: Encoding,
    budget: &Budget,
) -> Result<u64, (String, String)> {
    let fail = |k: &str, m: String| (k.to_string(), m);
    let prefix = StorePrefix::new(format!("{key}/")).map_err(|e| fail(key, e.to_string()))?;
    let keys = store
        .list_prefix(&prefix)
        .map_err(|e| fail(key, e.to_string()))?;
    let mut total = 0u64;
    for k in keys {
        let name = k.as_str().rsplit('/').next().unwrap_or_default();
        if name.starts_with('.') || name == "zarr.json" {
            continue;
        }
        let size = store
            .size_key(&k)
            .map_err(|e| fail(k.as_str(), e.to_string()))?
            .unwrap_or(0);
        total = total.saturating_add(size);
        check_chunk(store, &k, size, chunk_bytes, enc, budget).map_err(|m| fail(k.as_str(), m))?;
    }
    Ok(total)
}

/// One stored chunk of `size` bytes whose decoded chunk has `chunk_bytes`.
fn check_chunk(
    store: &Store,
    k: &StoreKey,
    size: u64,
    chunk_bytes: u64,
    enc: Encoding,
    budget: &Budget,
) -> Result<(), String> {
    let decoded = match enc {
        Encoding::Raw if size != chunk_bytes => {
            return Err(format!(
                "{size} bytes, but an uncompressed chunk has {chunk_bytes} (truncated or corrupt)"
            ))
        }
        Encoding::Raw => return Ok(()),
        Encoding::Blosc { exact } => {
            let nbytes = blosc_nbytes(store, k, size)?;
            if exact && nbytes != chunk_bytes {
                return Err(format!(
                    "the blosc header declares {nbytes} decoded bytes, a chunk of this array has {chunk_bytes} (forged or corrupt)"
                ));
            }
            nbytes
        }
        Encoding::Other => chunk_bytes,
    };
    if decoded > size.saturating_mul(MAX_RATIO) || decoded.max(size) > budget.cap() {
        return Err(format!(
            "decodes to {decoded} bytes from {size} stored bytes, beyond {MAX_RATIO}:1 or the cap of {} bytes (forged or corrupt)",
            budget.cap()
        ));
    }
    Ok(())
}

/// The decoded size a blosc chunk's header declares, after checking that the
/// header's compressed size is the chunk file's.
fn blosc_nbytes(store: &Store, k: &StoreKey, size: u64) -> Result<u64, String> {
    if size < BLOSC_HEADER {
        return Err(format!(
            "{size} bytes, shorter than a blosc header (truncated)"
        ));
    }
    let h = store
        .get_partial(k, ByteRange::FromStart(0, Some(BLOSC_HEADER)))
        .map_err(|e| e.to_string())?
        .ok_or_else(|| "listed but not readable".to_string())?;
    let word = |i: usize| {
        h.get(i..i + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    let (Some(nbytes), Some(cbytes)) = (word(4), word(12)) else {
        return Err("short read of the blosc header".into());
    };
    if u64::from(cbytes) != size {
        return Err(format!(
            "the blosc header says {cbytes} compressed bytes, the chunk has {size} (truncated or corrupt)"
        ));
    }
    Ok(u64::from(nbytes))
}
