//! # vadf-sim
//!
//! The embedded simulator every VADF demo, test and benchmark runs on: two
//! 2D top-down tasks with scripted experts, ground-truth stages and a small
//! rasteriser.
//!
//! - `pick-place`: reach an object, grasp it (tight tolerance), carry it
//!   around a wall by the left or the right (the expert picks one at random
//!   per episode, so demos are bimodal), place it in a zone (tight
//!   tolerance), retract.
//! - `push`: push a puck into a goal circle with a disc pusher (quasi-static
//!   contact), then back away.
//!
//! Plugins: the robot `sim` ([`SimEnv`], a [`vadf_api::RobotIo`]) and the
//! dataset `sim-expert` ([`SimExpertDataset`], a [`vadf_api::Dataset`]).
//! Library entry points for the CLI: [`generate_demos`], [`render_step`],
//! [`benchmark`].
#![warn(missing_docs)]

mod bench;
pub mod cloud;
mod demos;
mod env;
mod error;
pub mod geom;
mod noisy;
pub mod pick_place;
mod plugin;
pub mod push;
pub mod render;
mod task;
mod world;

pub use bench::{benchmark, BenchReport};
pub use demos::{
    expert_demos, expert_episode, expert_episode_with, generate_demos, random_episode, render_step,
    run_episode, DemoOptions, Demos, Episode,
};
pub use env::{ImageSize, OnBadAction, SimConfig, SimEnv};
pub use error::SimError;
pub use noisy::{Drift, NoisyExpert};
pub use plugin::SimExpertDataset;
pub use task::TaskKind;
pub use world::{Expert, CONTROL_DT, CONTROL_HZ, SUBSTEPS};
