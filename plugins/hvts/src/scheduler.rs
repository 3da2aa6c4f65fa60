//! The schedulers: `fixed` (vanilla DP) and `hvts` (stage table + tracker).
use std::sync::Arc;

use serde::Deserialize;
use vadf_api::{
    Budget, BuildContext, ChunkPlan, Observation, Result, ScheduleTable, Scheduler, StageOracle,
};

use crate::error::HvtsError;
use crate::hvts_params::{parse_hvts, resolve_ranges};
use crate::tracker::{StageTracker, TrackerConfig, TrackerStats};
use crate::{budgets, table};

fn default_denoise() -> usize {
    100
}

/// Config of the `fixed` scheduler.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FixedParams {
    /// Executed actions per chunk (default: the policy's `n_action_steps`).
    #[serde(default)]
    pub n_action_steps: Option<usize>,
    /// Denoising steps per chunk (default 100, Diffusion Policy's DDPM setting).
    #[serde(default = "default_denoise")]
    pub n_denoise_steps: usize,
}

fn fixed_budget(ctx: &BuildContext, table: &toml::Table) -> Result<Budget> {
    let p: FixedParams = ctx.parse(table)?;
    let max_a = ctx.policy.max_action_steps();
    let a = p.n_action_steps.unwrap_or(ctx.policy.n_action_steps);
    if a == 0 || a > max_a {
        return Err(ctx.config_error(
            "n_action_steps",
            format!(
                "{a} is out of range; valid: 1 ..= {max_a} (horizon {} - n_obs_steps {} + 1)",
                ctx.policy.horizon, ctx.policy.n_obs_steps
            ),
        ));
    }
    ctx.check_range("n_denoise_steps", p.n_denoise_steps, 1, 10_000)?;
    Ok(Budget {
        n_action_steps: a,
        n_denoise_steps: p.n_denoise_steps,
    })
}

pub(crate) fn validate_fixed(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    fixed_budget(ctx, table).map(|_| ())
}

pub(crate) fn build_fixed(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn Scheduler>> {
    Ok(Box::new(FixedScheduler::new(fixed_budget(ctx, table)?)))
}

/// Vanilla Diffusion Policy: the same budget for every chunk.
pub struct FixedScheduler {
    budget: Budget,
}

impl FixedScheduler {
    /// A scheduler that always answers `budget`.
    pub fn new(budget: Budget) -> Self {
        FixedScheduler { budget }
    }
}

impl Scheduler for FixedScheduler {
    fn reset(&mut self, _seed: u64) -> Result<()> {
        Ok(())
    }
    fn observe(&mut self, _step: usize, _obs: &Observation) -> Result<()> {
        Ok(())
    }
    fn plan(&mut self, _step: usize) -> Result<ChunkPlan> {
        Ok(ChunkPlan {
            budget: self.budget,
            stage: None,
            note: None,
        })
    }
}

pub(crate) fn validate_hvts(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p = parse_hvts(ctx, table)?;
    resolve_ranges(ctx, &p)?;
    ctx.registry.validate(
        &ctx.nested("oracle"),
        vadf_api::PluginKind::StageOracle,
        &p.oracle,
    )
}

pub(crate) fn build_hvts(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn Scheduler>> {
    let p = parse_hvts(ctx, table)?;
    let ranges = resolve_ranges(ctx, &p)?;
    let path = ctx.resolve_path(&p.table);
    if !path.exists() {
        return Err(ctx.config_error(
            "table",
            format!(
                "{} does not exist; build it with `vadf hvts plan CONFIG`",
                path.display()
            ),
        ));
    }
    let t = table::load(&path)?;
    if p.ranges.is_some() && t.ranges != ranges {
        return Err(ctx.config_error(
            "ranges",
            format!(
                "{:?} differ from the table's {:?} ({}); re-plan with `vadf hvts plan CONFIG --force`",
                ranges,
                t.ranges,
                path.display()
            ),
        ));
    }
    let max_a = ctx.policy.max_action_steps();
    if let Some(b) = t.budgets.iter().find(|b| b.n_action_steps > max_a) {
        return Err(ctx.config_error(
            "table",
            format!(
                "{}: stage `{}` has n_action_steps = {} > {max_a} (horizon - n_obs_steps + 1)",
                path.display(),
                b.name,
                b.n_action_steps
            ),
        ));
    }
    let oracle = ctx
        .registry
        .build_stage_oracle(&ctx.nested("oracle"), &p.oracle)?;
    Ok(Box::new(HvtsScheduler::new(
        t,
        Arc::from(oracle),
        p.tracker(),
        ctx.seed,
    )?))
}

/// HVTS: the budget of the stage the tracker believes current.
pub struct HvtsScheduler {
    table: ScheduleTable,
    tracker: StageTracker,
}

impl HvtsScheduler {
    /// A scheduler from a ready table and oracle (for the rollout and tests).
    pub fn new(
        table: ScheduleTable,
        oracle: Arc<dyn StageOracle>,
        cfg: TrackerConfig,
        seed: u64,
    ) -> Result<Self> {
        budgets::check(&table.stages, &table.budgets, &table.ranges)
            .map_err(|m| HvtsError::Input(format!("schedule table: {m}")))?;
        let tracker = StageTracker::new(oracle, table.stages.clone(), cfg, seed)?;
        Ok(HvtsScheduler { table, tracker })
    }

    /// The table in use.
    pub fn table(&self) -> &ScheduleTable {
        &self.table
    }

    /// The tracker (current stage, failures, counters).
    pub fn tracker(&self) -> &StageTracker {
        &self.tracker
    }

    /// This episode's tracker counters.
    pub fn stats(&self) -> TrackerStats {
        self.tracker.stats()
    }
}

impl Scheduler for HvtsScheduler {
    fn reset(&mut self, seed: u64) -> Result<()> {
        self.tracker.reset(seed);
        Ok(())
    }

    fn observe(&mut self, step: usize, obs: &Observation) -> Result<()> {
        self.tracker.observe(step, obs);
        Ok(())
    }

    fn plan(&mut self, _step: usize) -> Result<ChunkPlan> {
        let d = self.tracker.decide();
        let name = self.table.stages[d.stage].name.clone();
        if d.safe {
            let b = self.table.ranges.safe();
            let note = format!(
                "safe budget N_a = {}, N_d = {} (stage oracle failing)",
                b.n_action_steps, b.n_denoise_steps
            );
            return Ok(ChunkPlan {
                budget: b,
                stage: Some(name),
                note: Some(match d.note {
                    Some(n) => format!("{note}; {n}"),
                    None => note,
                }),
            });
        }
        Ok(ChunkPlan {
            budget: self.table.budgets[d.stage].budget(),
            stage: Some(name),
            note: d.note,
        })
    }
}
