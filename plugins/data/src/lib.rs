//! # vadf-data
//!
//! [`Dataset`](vadf_api::Dataset) plugins that load demonstrations into an
//! [`EpisodeBuffer`](vadf_api::EpisodeBuffer):
//!
//! - `zarr`: Diffusion Policy's `ReplayBuffer` layout (`data/<key>`,
//!   `meta/episode_ends`), Zarr v2 with blosc as Python zarr 2.x / numcodecs
//!   writes it, from a directory store or a `.zarr.zip`; per-step observation
//!   built from several keys and column slices ([`KeySpec`]).
//! - `lerobot`: LeRobot datasets, codebase versions v2.1 (one parquet file per
//!   episode, `meta/episodes.jsonl`) and v3.0 (many episodes per parquet file,
//!   `meta/episodes/*/*.parquet`); a camera stored as mp4 video (`image_key`)
//!   is decoded frame-exactly at the rows' timestamps with the crate feature
//!   `video` (ffmpeg's libraries).
//!
//! [`write_replay_zarr`] writes an `EpisodeBuffer` in DP's layout so Diffusion
//! Policy's Python code can train on our demonstrations; its output is read
//! back by the `zarr` plugin with its default keys.
//!
//! Windows, padding and the train/validation split are `vadf_api::data`'s
//! (the trainer's); this crate only loads episodes.
#![warn(missing_docs)]

// Only for its `deflate` feature: zarrs_zip then reads deflated zips too.
use rc_zip as _;

use std::path::PathBuf;

mod guard;
mod keys;
pub mod lerobot;
mod video;
pub mod zarr;
mod zarr_check;

pub use guard::DEFAULT_MAX_BYTES;
pub use keys::KeySpec;
pub use lerobot::{
    read_lerobot, read_lerobot_with, LerobotDataset, LerobotKeys, LerobotParams,
    DEFAULT_VIDEO_TOLERANCE_S,
};
pub use zarr::{
    read_replay_zarr, write_replay_zarr, ReplayKeys, ZarrDataset, ZarrKeys, ZarrParams,
};

/// Everything that can go wrong loading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset path does not exist or is not a store.
    #[error("{path}: {message}")]
    Open {
        /// Dataset path.
        path: PathBuf,
        /// What was wrong and how to fix it.
        message: String,
    },
    /// A configured key is not in the dataset.
    #[error("{path}: no array/feature `{key}`; available: {available}. Fix the key in the dataset config")]
    MissingKey {
        /// Dataset path.
        path: PathBuf,
        /// The key that was asked for.
        key: String,
        /// Keys that exist, comma-separated.
        available: String,
    },
    /// An array or column has a data type that cannot be used.
    #[error("{path}: `{key}` has data type {found}; expected {expected}")]
    Dtype {
        /// Dataset path.
        path: PathBuf,
        /// Array or column.
        key: String,
        /// Data type found.
        found: String,
        /// Data types accepted.
        expected: String,
    },
    /// Array shapes or episode boundaries disagree.
    #[error("{path}: `{key}`: {message}")]
    Inconsistent {
        /// Dataset path.
        path: PathBuf,
        /// Array, column or metadata entry.
        key: String,
        /// What disagrees with what.
        message: String,
    },
    /// A file declares more bytes than the memory cap (`[dataset] max_bytes`) allows.
    #[error("{path}: {what} {}", guard::over_cap_message(*.declared, *.total, *.cap))]
    OverCap {
        /// The file (or store) declaring the size.
        path: PathBuf,
        /// The array, chunk, entry or column declaring it.
        what: String,
        /// Bytes it declares.
        declared: u64,
        /// Bytes of the dataset with it.
        total: u64,
        /// The cap, `max_bytes`.
        cap: u64,
    },
    /// The zarr library failed (corrupt or truncated chunk, bad metadata).
    #[error("{path}: zarr array `{key}`: {message}")]
    Zarr {
        /// Dataset path.
        path: PathBuf,
        /// Array.
        key: String,
        /// The library's message.
        message: String,
    },
    /// The parquet library failed (corrupt or truncated file).
    #[error("{path}: parquet: {message}")]
    Parquet {
        /// Parquet file.
        path: PathBuf,
        /// The library's message.
        message: String,
    },
    /// A camera video cannot be read at the data's timestamps (missing file,
    /// codec without a decoder, timestamp outside the video, built without `video`).
    #[error("{path}: video of `{key}`: {message}")]
    Video {
        /// Video file.
        path: PathBuf,
        /// The dataset feature it holds.
        key: String,
        /// What was wrong and how to fix it.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// Path involved.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A crash-safe write (`vadf_api::atomic`) failed.
    #[error(transparent)]
    Api(#[from] vadf_api::VadfError),
}

impl From<DataError> for vadf_api::VadfError {
    fn from(e: DataError) -> Self {
        vadf_api::VadfError::plugin("vadf-data", e)
    }
}

pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> DataError {
    let path = path.into();
    move |source| DataError::Io { path, source }
}
