//! Registrations: the robot `sim` and the dataset `sim-expert`.
use serde::Deserialize;
use vadf_api::{
    BuildContext, Constructor, Dataset, EpisodeBuffer, PluginEntry, Result, RobotIo, VadfError,
};

use crate::demos::{generate_demos, DemoOptions};
use crate::env::{ImageSize, SimConfig, SimEnv};
use crate::task::TaskKind;
use crate::SimError;

fn config_error(ctx: &BuildContext, e: SimError) -> VadfError {
    match e {
        SimError::Param { name, .. } => ctx.config_error(name, e.to_string()),
        other => ctx.config_error("", other.to_string()),
    }
}

fn parse_robot(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<SimConfig> {
    let cfg: SimConfig = ctx.parse(table)?;
    cfg.check().map_err(|e| config_error(ctx, e))?;
    Ok(cfg)
}

fn validate_robot(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    parse_robot(ctx, table).map(|_| ())
}

fn build_robot(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn RobotIo>> {
    let cfg = parse_robot(ctx, table)?;
    Ok(Box::new(SimEnv::new(cfg, ctx.seed)?))
}

vadf_api::inventory::submit! {
    PluginEntry {
        name: "sim",
        description: "native simulated tasks (pick-place, push): state, top-down frames, ground-truth stages",
        validate: validate_robot,
        build: Constructor::RobotIo(build_robot),
    }
}

fn hundred() -> usize {
    100
}

fn one() -> f32 {
    1.0
}

/// Parameters of the `sim-expert` dataset.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SimExpertParams {
    task: TaskKind,
    #[serde(default = "hundred")]
    episodes: usize,
    /// First episode seed; the run seed when absent.
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    with_frames: bool,
    #[serde(default)]
    image_size: ImageSize,
    /// Points per cloud, one cloud per step (DP3's `point_cloud`); none: no clouds.
    #[serde(default)]
    points: Option<usize>,
    #[serde(default)]
    max_steps: Option<usize>,
    #[serde(default = "one")]
    tolerance_scale: f32,
    #[serde(default)]
    recovery: f32,
    /// Fraction of demos whose commanded position drifts (known noisy episodes).
    #[serde(default)]
    noisy: f32,
    #[serde(default)]
    drift_std: Option<f32>,
    #[serde(default)]
    drift_correlation: Option<f32>,
}

fn parse_dataset(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<DemoOptions> {
    let p: SimExpertParams = ctx.parse(table)?;
    ctx.check_range("episodes", p.episodes, 1, 100_000)?;
    ctx.check_range("recovery", p.recovery, 0.0, 1.0)?;
    ctx.check_range("noisy", p.noisy, 0.0, 1.0)?;
    let d = crate::Drift::default();
    let drift = crate::Drift {
        std: p.drift_std.unwrap_or(d.std),
        correlation: p.drift_correlation.unwrap_or(d.correlation),
    };
    ctx.check_range("drift_std", drift.std, 0.0, 0.2)?;
    ctx.check_range("drift_correlation", drift.correlation, 0.0, 0.99)?;
    let sim = SimConfig {
        task: p.task,
        image_size: p.image_size,
        obs_points: p.points,
        max_steps: p.max_steps,
        tolerance_scale: p.tolerance_scale,
        ..SimConfig::new(p.task)
    };
    sim.check().map_err(|e| config_error(ctx, e))?;
    Ok(DemoOptions {
        sim,
        episodes: p.episodes,
        seed: p.seed.unwrap_or(ctx.seed),
        with_frames: p.with_frames,
        recovery: p.recovery,
        noisy: p.noisy,
        drift,
    })
}

fn validate_dataset(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<()> {
    parse_dataset(ctx, table).map(|_| ())
}

fn build_dataset(ctx: &BuildContext, table: &vadf_api::toml::Table) -> Result<Box<dyn Dataset>> {
    Ok(Box::new(SimExpertDataset {
        opts: parse_dataset(ctx, table)?,
    }))
}

vadf_api::inventory::submit! {
    PluginEntry {
        name: "sim-expert",
        description: "scripted expert demos of a sim task, generated in memory (no files)",
        validate: validate_dataset,
        build: Constructor::Dataset(build_dataset),
    }
}

/// The `sim-expert` dataset: expert demos generated on `load`.
pub struct SimExpertDataset {
    opts: DemoOptions,
}

impl SimExpertDataset {
    /// A dataset generating demos with `opts`.
    pub fn new(opts: DemoOptions) -> Self {
        SimExpertDataset { opts }
    }
}

impl Dataset for SimExpertDataset {
    fn describe(&self) -> String {
        format!(
            "sim-expert: {} {} demos from seed {}{}",
            self.opts.episodes,
            self.opts.sim.task,
            self.opts.seed,
            if self.opts.with_frames {
                " with frames"
            } else {
                ""
            }
        )
    }

    fn load(&self) -> Result<EpisodeBuffer> {
        Ok(generate_demos(&self.opts)?.buffer)
    }
}
