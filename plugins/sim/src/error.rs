//! The crate's error type.
use vadf_api::VadfError;

/// What can go wrong in the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The task name is not one of the built-in tasks.
    #[error("unknown sim task `{name}`; valid tasks: {valid}")]
    UnknownTask {
        /// Name asked for.
        name: String,
        /// Valid names.
        valid: String,
    },
    /// The action has the wrong number of values.
    #[error("action has {found} values; task `{task}` takes {expected} ({layout})")]
    ActionLen {
        /// Task name.
        task: &'static str,
        /// Expected size.
        expected: usize,
        /// Found size.
        found: usize,
        /// The action layout, for the message.
        layout: &'static str,
    },
    /// An action value is NaN or infinite (always rejected).
    #[error("action dimension {dim} ({name}) is {value}; actions must be finite")]
    NonFinite {
        /// Dimension index.
        dim: usize,
        /// Dimension name.
        name: &'static str,
        /// The value.
        value: f32,
    },
    /// An action value is outside the robot's limits and `on_bad_action = "reject"`.
    #[error("action dimension {dim} ({name}) is {value}, outside [{low}, {high}]; clip it or set `on_bad_action = \"clip\"`")]
    OutOfRange {
        /// Dimension index.
        dim: usize,
        /// Dimension name.
        name: &'static str,
        /// The value.
        value: f32,
        /// Lower limit.
        low: f32,
        /// Upper limit.
        high: f32,
    },
    /// `act` after the episode ended.
    #[error(
        "the episode is over (success or step limit {max_steps}); call reset before acting again"
    )]
    EpisodeOver {
        /// The step limit.
        max_steps: usize,
    },
    /// A state vector of the wrong size was given to render.
    #[error("state has {found} values; task `{task}` states have {expected}")]
    StateLen {
        /// Task name.
        task: &'static str,
        /// Expected size.
        expected: usize,
        /// Found size.
        found: usize,
    },
    /// A step index beyond the buffer.
    #[error("step {step} is out of range; the buffer has {len} steps")]
    StepOutOfRange {
        /// Asked step.
        step: usize,
        /// Buffer length.
        len: usize,
    },
    /// The expert failed too often to collect the demos asked for.
    #[error("the `{task}` expert collected only {got} of {wanted} successful demos in {tries} seeds; raise max_steps or tolerance_scale")]
    ExpertFailed {
        /// Task name.
        task: &'static str,
        /// Successful demos collected.
        got: usize,
        /// Demos asked for.
        wanted: usize,
        /// Seeds tried.
        tries: usize,
    },
    /// A parameter is out of range.
    #[error("{name} = {value} is out of range; valid: {valid}")]
    Param {
        /// Parameter name.
        name: &'static str,
        /// The value, printed.
        value: String,
        /// Valid range.
        valid: &'static str,
    },
}

impl From<SimError> for VadfError {
    fn from(e: SimError) -> Self {
        VadfError::plugin("vadf-sim", e)
    }
}
