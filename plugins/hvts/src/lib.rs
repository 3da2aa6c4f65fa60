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
mod error;
pub mod hvts_params;
pub mod prompts;
pub mod repair;
pub mod scheduler;
pub mod table;
pub mod tracker;
pub mod trajectory;
pub mod vlm_oracle;

pub use error::HvtsError;
pub use hvts_params::HvtsParams;
pub use scheduler::{FixedScheduler, HvtsScheduler};
pub use table::{plan, plan_for_config, show};
pub use tracker::{StageTracker, TrackerConfig};
pub use trajectory::{TrajectoryOracle, TrajectoryParams};
pub use vlm_oracle::VlmOracle;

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
