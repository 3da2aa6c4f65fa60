//! What the test binaries share: the build context a `[scheduler.oracle.vlm]`
//! table of a config at `file` is checked and built with.
use std::path::Path;

/// The context of `scheduler.oracle.vlm` in the config file `file`.
pub fn ctx<'a>(reg: &'a vadf_api::Registry, file: &Path) -> vadf_api::BuildContext<'a> {
    vadf_api::BuildContext {
        registry: reg,
        policy: vadf_api::PolicyDims {
            state_dim: 2,
            action_dim: 2,
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 8,
            image_size: None,
            n_points: None,
            state_indices: None,
        },
        device: vadf_api::tch::Device::Cpu,
        file: file.to_path_buf(),
        key: "scheduler.oracle.vlm".into(),
        seed: 0,
    }
}
