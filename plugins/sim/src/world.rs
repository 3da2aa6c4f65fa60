//! The interface every simulated task and scripted expert implements, and
//! the control rate they share.
use vadf_api::RgbFrame;

/// Control rate (as Push-T).
pub const CONTROL_HZ: f64 = 10.0;
/// Control period, seconds.
pub const CONTROL_DT: f32 = 0.1;
/// Physics substeps per control period (100 Hz).
pub const SUBSTEPS: usize = 10;

/// A simulated world. Actions given to `step` are already validated.
pub(crate) trait Task: Send {
    fn reset(&mut self, seed: u64);
    fn state(&self) -> Vec<f32>;
    fn step(&mut self, action: &[f32]);
    fn reward(&self) -> f32;
    fn success(&self) -> bool;
    fn stage(&self) -> usize;
    fn render(&self, w: u32, h: u32) -> RgbFrame;
}

/// A scripted policy that sees only the state vector.
pub trait Expert: Send {
    /// The action for the current state.
    fn act(&mut self, state: &[f32]) -> Vec<f32>;
    /// Whether this episode shows a deliberate miss and its recovery.
    fn demonstrates_recovery(&self) -> bool {
        false
    }
}
