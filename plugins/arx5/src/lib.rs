//! # vadf-arx5
//!
//! The ARX5 arm as a [`RobotIo`] (`kind = "arx5"`). A small Python sidecar
//! (`sidecar/arx5_sidecar.py`, on `arx5-interface` from PyPI) owns the SDK
//! controller and serves a versioned JSON-lines protocol over loopback TCP;
//! this crate starts it (or connects to a running one), commands it in joint
//! or Cartesian space at the configured control rate, and reads frames from a
//! camera source. The sidecar has a `hardware` backend (CAN) and a `sim`
//! backend (no hardware, the SDK's own limits and kinematics) for tests.
//!
//! Safety is applied on both sides: NaN/inf refused, targets clipped to the
//! joint/gripper (or workspace) limits, per-step jumps capped; the sidecar's
//! watchdog damps the arm after at most 200 ms without a command; dropping
//! the robot, Ctrl-C and the sidecar's shutdown damp it too; the SDK's
//! emergency state is an error and is never retried.
#![warn(missing_docs)]

pub mod camera;
mod error;
mod heartbeat;
mod params;
pub mod protocol;
mod robot;
pub mod safety;
pub mod sidecar;
mod validate;

use vadf_api::{Constructor, PluginEntry};

pub use error::Arx5Error;
pub use params::{ActionMode, Arx5Params, Backend, CameraKind, CameraParams, StateField};
pub use robot::Arx5Robot;

vadf_api::inventory::submit! {
    PluginEntry {
        name: "arx5",
        description: "ARX5 arm through the arx5-interface sidecar (hardware over CAN, or simulated), joint or Cartesian actions, V4L2/replay camera",
        validate: robot::validate,
        build: Constructor::RobotIo(robot::build),
    }
}
