//! # vadf-hvts
//!
//! HVTS (inference time): stage oracles that split a task into K stages and
//! give each a budget `(N_a, N_d)`, the per-task schedule table, online stage
//! tracking, and the schedulers the rollout asks for each chunk's budget.
//!
//! Plugins:
//! - stage-oracle `vlm`: the paper's three VLM steps over any `Vlm` ([`vlm_oracle`]);
//! - stage-oracle `trajectory`: VLM-free, from demonstration signals ([`trajectory`]);
//! - scheduler `fixed`: vanilla DP, one budget for every chunk ([`scheduler::FixedScheduler`]);
//! - scheduler `hvts`: the stage table + [`tracker::StageTracker`] ([`scheduler::HvtsScheduler`]).
//!
//! The CLI's `vadf hvts plan` / `vadf hvts show` call [`table::plan`] (or
//! [`table::plan_for_config`]) and [`table::show`].
#![warn(missing_docs)]

pub mod budgets;
pub mod prompts;
pub mod repair;
pub mod scheduler;
pub mod table;
pub mod tracker;
pub mod trajectory;
pub mod vlm_oracle;

pub use scheduler::{FixedScheduler, HvtsParams, HvtsScheduler};
pub use table::{plan, plan_for_config, show};
pub use tracker::{StageTracker, TrackerConfig};
pub use trajectory::{TrajectoryOracle, TrajectoryParams};
pub use vlm_oracle::VlmOracle;

/// Errors of the HVTS crate.
#[derive(Debug, thiserror::Error)]
pub enum HvtsError {
    /// The input given to an oracle or the tracker is unusable.
    #[error("{0}")]
    Input(String),
    /// A VLM reply could not be used, even after repair.
    #[error("unusable VLM reply: {0}")]
    Reply(String),
    /// A schedule table file is wrong.
    #[error("schedule table {path}: {message}")]
    Table {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong and how to fix it.
        message: String,
    },
    /// The background oracle runtime could not start.
    #[error("cannot start the oracle runtime: {0}")]
    Runtime(String),
}

impl From<HvtsError> for vadf_api::VadfError {
    fn from(e: HvtsError) -> Self {
        vadf_api::VadfError::plugin("vadf-hvts", e)
    }
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "vlm",
        description: "HVTS stage oracle: the paper's VLM prompts (decompose, assign, classify) over any vlm provider",
        validate: vlm_oracle::validate,
        build: vadf_api::Constructor::StageOracle(vlm_oracle::build),
    }
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "trajectory",
        description: "HVTS stage oracle without a VLM: stages from demo signals (gripper, speed, velocity, curvature, keypoint distances and speeds, state channels)",
        validate: trajectory::validate,
        build: vadf_api::Constructor::StageOracle(trajectory::build),
    }
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "fixed",
        description: "vanilla Diffusion Policy: the same N_a and N_d for every chunk",
        validate: scheduler::validate_fixed,
        build: vadf_api::Constructor::Scheduler(scheduler::build_fixed),
    }
}

vadf_api::inventory::submit! {
    vadf_api::PluginEntry {
        name: "hvts",
        description: "HVTS: per-stage budgets from a schedule table, current stage tracked online by a stage oracle",
        validate: scheduler::validate_hvts,
        build: vadf_api::Constructor::Scheduler(scheduler::build_hvts),
    }
}
