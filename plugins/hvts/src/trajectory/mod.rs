//! The `trajectory` stage oracle: VLM-free and offline. It segments
//! demonstrations into K stages from their state signals, gives budgets from
//! measured stage difficulty, and recognises the current stage online by the
//! nearest stage prototype under a forward-progress prior.
//!
//! Signals (`features`): the dynamics of the motion (gripper value, speed,
//! signed velocity, curvature), and task-relative signals a user declares:
//! `dist(A, B)`, the log distance between two named keypoints of the state
//! (`keypoints = { gripper = [0, 1], object = [4, 5] }`), `speed(A)`, the log
//! speed of one keypoint, and `state(I)`, the raw value of one state dim (a
//! binary contact/holding channel).
//!
//! Segmentation: per-step features are standardised over all demos, and each
//! demo is split into K contiguous segments by dynamic programming that
//! minimises the within-segment squared deviation (piecewise-constant fit),
//! with a minimum segment length. Segment k of every demo forms stage k's
//! prototype: per-feature mean and standard deviation in raw units, stored in
//! the stage template's `signature` as JSON text (so a table read from disk
//! classifies on its own; codec in [`Prototype::to_signature`]).
//!
//! One file per concern: `feature.rs` (the `features` DSL), `params.rs` (the
//! TOML table and its checks), `layout.rs` (feature extraction),
//! `prototype.rs` and `signature.rs` (a stage's statistics and their codec),
//! `segment.rs` (segmentation and difficulty), `oracle.rs` (the stage oracle).
mod feature;
mod layout;
mod oracle;
mod params;
mod prototype;
mod segment;
mod signature;

pub use feature::Feature;
pub use layout::{detect_gripper, Layout, Signal, SPEED_FLOOR};
pub use oracle::TrajectoryOracle;
pub(crate) use oracle::{build, validate};
pub use params::{ProgressPrior, TrajectoryParams};
pub use prototype::Prototype;
pub use segment::{labels_from_starts, segment_rows};
