//! The `hvts` scheduler's config: its TOML table, parsed and range-checked,
//! and the budget ranges it resolves to.
use std::path::PathBuf;

use serde::Deserialize;
use vadf_api::{BudgetRanges, BuildContext, Result};

use crate::budgets;
use crate::tracker::TrackerConfig;

fn default_stages() -> usize {
    5
}
fn default_oracle() -> toml::Table {
    let mut t = toml::Table::new();
    t.insert("kind".into(), toml::Value::String("trajectory".into()));
    t
}

/// Config of the `hvts` scheduler.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HvtsParams {
    /// The schedule table file (relative to the config file), made by `vadf hvts plan`.
    pub table: PathBuf,
    /// Task instruction the table is planned for.
    #[serde(default)]
    pub task: String,
    /// Number of stages K (paper: 5).
    #[serde(default = "default_stages")]
    pub n_stages: usize,
    /// The stage oracle table (`[scheduler.oracle]`, default `kind = "trajectory"`).
    #[serde(default = "default_oracle")]
    pub oracle: toml::Table,
    /// Budget ranges (default: the paper's N_a [8, 16], N_d [20, 40], with
    /// N_a capped at the policy's horizon - n_obs_steps + 1).
    #[serde(default)]
    pub ranges: Option<BudgetRanges>,
    /// Classify every M control steps (default 4).
    #[serde(default = "d_every_m")]
    pub every_m: usize,
    /// Frames/states given to a classification (default 8).
    #[serde(default = "d_buffer_len")]
    pub buffer_len: usize,
    /// Stages asked for per classification (default 3).
    #[serde(default = "d_top_k")]
    pub top_k: usize,
    /// Confidence gap of top-1 over top-2 to take it outright (default 0.2).
    #[serde(default = "d_gap")]
    pub gap: f32,
    /// Milliseconds a classification may take (default 2000).
    #[serde(default = "d_deadline")]
    pub deadline_ms: u64,
    /// Failures in a row that switch to the safe budget (default 3).
    #[serde(default = "d_failures")]
    pub max_failures: usize,
    /// Wait for each classification (deterministic; for fast local oracles).
    #[serde(default)]
    pub blocking: bool,
    /// The robot's control rate, Hz: with `blocking`, a `deadline_ms` longer
    /// than one control period (the longest a classification may stall
    /// the loop) is refused.
    #[serde(default)]
    pub control_hz: Option<f64>,
}

fn d_every_m() -> usize {
    TrackerConfig::default().every_m
}
fn d_buffer_len() -> usize {
    TrackerConfig::default().buffer_len
}
fn d_top_k() -> usize {
    TrackerConfig::default().top_k
}
fn d_gap() -> f32 {
    TrackerConfig::default().gap
}
fn d_deadline() -> u64 {
    TrackerConfig::default().deadline_ms
}
fn d_failures() -> usize {
    TrackerConfig::default().max_failures
}

impl HvtsParams {
    /// The tracker settings of this config.
    pub fn tracker(&self) -> TrackerConfig {
        TrackerConfig {
            every_m: self.every_m,
            buffer_len: self.buffer_len,
            top_k: self.top_k,
            gap: self.gap,
            deadline_ms: self.deadline_ms,
            max_failures: self.max_failures,
            blocking: self.blocking,
        }
    }
}

/// Parses and range-checks an `hvts` scheduler table.
pub fn parse_hvts(ctx: &BuildContext, table: &toml::Table) -> Result<HvtsParams> {
    let p: HvtsParams = ctx.parse(table)?;
    ctx.check_range("n_stages", p.n_stages, 1, 64)?;
    let t = p.tracker();
    ctx.check_range("every_m", t.every_m, 1, 100_000)?;
    ctx.check_range("buffer_len", t.buffer_len, 1, 1024)?;
    ctx.check_range("top_k", t.top_k, 1, 64)?;
    ctx.check_range("gap", t.gap, 0.0, 1.0)?;
    ctx.check_range("deadline_ms", t.deadline_ms, 1, 3_600_000)?;
    ctx.check_range("max_failures", t.max_failures, 1, 1_000_000)?;
    check_blocking(ctx, &p)?;
    Ok(p)
}

/// A blocking classification stalls the control loop up to `deadline_ms`:
/// with `control_hz` given, more than one control period is refused;
/// without it, that cannot be checked and is warned about (once).
fn check_blocking(ctx: &BuildContext, p: &HvtsParams) -> Result<()> {
    let Some(hz) = p.control_hz else {
        static WARNED: std::sync::Once = std::sync::Once::new();
        if p.blocking {
            WARNED.call_once(|| {
                tracing::warn!(target: "vadf::hvts", "{}: `{}.blocking = true` stalls the control loop for each classification, up to deadline_ms = {} ms; fine for a simulator, but for a real robot set `control_hz` to its rate to have the stall checked, or use blocking = false", ctx.file.display(), ctx.key, p.deadline_ms);
            });
        }
        return Ok(());
    };
    ctx.check_range("control_hz", hz, 1e-3, 1e4)?;
    let period_ms = 1000.0 / hz;
    if p.blocking && p.deadline_ms as f64 > period_ms {
        return Err(ctx.config_error(
            "deadline_ms",
            format!(
                "{} ms with `blocking = true` can stall the control loop for more than one control period ({period_ms:.1} ms at control_hz {hz}); lower deadline_ms to at most {} or set blocking = false (the classification then runs in the background)",
                p.deadline_ms,
                period_ms.floor() as u64
            ),
        ));
    }
    Ok(())
}

/// The ranges of an `hvts` config: given, or the paper's capped to the policy.
pub fn resolve_ranges(ctx: &BuildContext, p: &HvtsParams) -> Result<BudgetRanges> {
    let max_a = ctx.policy.max_action_steps();
    let r = match p.ranges {
        Some(r) => r,
        None => {
            let mut r = BudgetRanges::default();
            if r.n_action_steps[1] > max_a {
                tracing::info!(target: "vadf::hvts", "default N_a range [8, 16] capped at {max_a} (horizon {} - n_obs_steps {} + 1)", ctx.policy.horizon, ctx.policy.n_obs_steps);
                r.n_action_steps[1] = max_a;
                r.n_action_steps[0] = r.n_action_steps[0].min(max_a);
            }
            r
        }
    };
    budgets::check_ranges(&r).map_err(|m| ctx.config_error("ranges", m))?;
    if r.n_action_steps[1] > max_a {
        return Err(ctx.config_error(
            "ranges.n_action_steps",
            format!(
                "max {} exceeds what a chunk can execute: horizon {} - n_obs_steps {} + 1 = {max_a}",
                r.n_action_steps[1], ctx.policy.horizon, ctx.policy.n_obs_steps
            ),
        ));
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_api::testing::fixtures;
    use vadf_api::Registry;

    fn parse(extra: &str) -> Result<HvtsParams> {
        let reg = Registry::empty();
        let ctx = fixtures::context(&reg, fixtures::dims(8, 3, 16)).with_key("scheduler");
        let table: toml::Table = format!("table = \"t.toml\"\n{extra}").parse().unwrap();
        parse_hvts(&ctx, &table)
    }

    #[test]
    fn a_blocking_deadline_longer_than_a_control_period_is_refused() {
        let e = parse("blocking = true\ncontrol_hz = 50.0\ndeadline_ms = 200")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`scheduler.deadline_ms`")
                && e.contains("20.0 ms at control_hz 50")
                && e.contains("at most 20"),
            "{e}"
        );
        parse("blocking = true\ncontrol_hz = 50.0\ndeadline_ms = 20").unwrap();
        // In the background a long deadline does not stall the loop.
        parse("blocking = false\ncontrol_hz = 50.0\ndeadline_ms = 200").unwrap();
        let e = parse("control_hz = 0.0").unwrap_err().to_string();
        assert!(e.contains("control_hz"), "{e}");
    }
}
