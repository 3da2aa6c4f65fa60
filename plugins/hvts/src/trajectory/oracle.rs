//! The `trajectory` oracle: segmentation offline, budgets from measured
//! difficulty, online classification against the stage prototypes.
use vadf_api::{
    async_trait, BudgetRanges, BuildContext, DemoTrace, Result, StageBelief, StageBudget,
    StageOracle, StageQuery, StageTemplate, TaskContext,
};

use super::layout::Layout;
use super::params::{check_params, ProgressPrior, TrajectoryParams};
use super::prototype::Prototype;
use super::segment;
use crate::budgets;
use crate::error::HvtsError;

/// The oracle reads the source's whole state: its width is the policy's
/// `state_dim` unless the policy picks `state_indices` out of a wider row,
/// whose width is then checked against the demos and each query.
fn check(ctx: &BuildContext, p: &TrajectoryParams) -> Result<()> {
    let width = ctx
        .policy
        .state_indices
        .is_none()
        .then_some(ctx.policy.state_dim);
    check_params(p, width).map_err(|(k, m)| ctx.config_error(&k, m))
}

pub(crate) fn validate(ctx: &BuildContext, table: &toml::Table) -> Result<()> {
    let p: TrajectoryParams = ctx.parse(table)?;
    check(ctx, &p)
}

pub(crate) fn build(ctx: &BuildContext, table: &toml::Table) -> Result<Box<dyn StageOracle>> {
    let p: TrajectoryParams = ctx.parse(table)?;
    check(ctx, &p)?;
    Ok(Box::new(TrajectoryOracle::new(p)))
}

/// The `trajectory` oracle.
pub struct TrajectoryOracle {
    params: TrajectoryParams,
}

impl TrajectoryOracle {
    /// An oracle with these parameters.
    pub fn new(params: TrajectoryParams) -> Self {
        TrajectoryOracle { params }
    }

    /// Segments `demos` into `k` stages: per-demo labels and the per-stage prototypes.
    pub fn segment(
        &self,
        demos: &[DemoTrace],
        k: usize,
    ) -> Result<(Vec<Vec<usize>>, Vec<Prototype>)> {
        segment::segment(&self.params, demos, k)
    }

    /// Difficulty scores of stages (higher = harder): slow stages and
    /// stages with gripper events are precise; curvy ones slightly harder.
    pub fn difficulty(protos: &[Prototype]) -> Vec<f64> {
        segment::difficulty(protos)
    }

    /// Classifies a state history against stage prototypes under the forward prior.
    pub fn classify_states(
        &self,
        protos: &[Prototype],
        states: &[Vec<f32>],
        current: Option<usize>,
        top_k: usize,
    ) -> std::result::Result<Vec<(usize, f32)>, HvtsError> {
        let first = protos
            .first()
            .ok_or_else(|| HvtsError::Input("no stages to classify into".into()))?;
        if states.is_empty() {
            return Err(HvtsError::Input("the query has no states".into()));
        }
        let layout = &first.layout;
        let need = layout.max_dim().unwrap_or(0);
        if let Some(bad) = states.iter().find(|s| s.len() <= need) {
            return Err(HvtsError::Input(format!(
                "query states have {} values but the table's layout reads dim {need}",
                bad.len()
            )));
        }
        let (x, instant, only_instant) = query_row(layout, states);
        let pr = self.params.prior;
        let logp: Vec<f32> = (0..protos.len())
            .map(|s| {
                protos[s].log_likelihood_where(&x, |j| instant[j] || !only_instant)
                    + prior_weight(&pr, current, s).max(1e-12).ln()
            })
            .collect();
        let m = logp.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = logp.iter().map(|l| (l - m).exp()).collect();
        let z: f32 = e.iter().sum();
        let mut ranked: Vec<(usize, f32)> = e.iter().map(|v| v / z).enumerate().collect();
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        ranked.truncate(top_k.max(1));
        Ok(ranked)
    }
}

/// The feature row a state history is classified by, which columns are
/// instant, and whether only those count.
///
/// Dynamics: the mean over the newest part of the buffer (the smoothing
/// window); state functions (dist, state): the newest step. A single state
/// has no motion: then only the state functions count, if any.
fn query_row(layout: &Layout, states: &[Vec<f32>]) -> (Vec<f32>, Vec<bool>, bool) {
    let rows = layout.features_of(states);
    let w = layout.smooth.max(1).min(rows.len());
    let recent = &rows[rows.len() - w..];
    let newest = &rows[rows.len() - 1];
    let cols = layout.column_signals();
    let instant: Vec<bool> = cols.iter().map(|s| s.is_instant()).collect();
    let only_instant = states.len() < 2 && instant.iter().any(|&i| i);
    let x: Vec<f32> = cols
        .iter()
        .enumerate()
        .map(|(j, s)| {
            if s.is_instant() {
                newest[j]
            } else {
                recent.iter().map(|r| r[j]).sum::<f32>() / w as f32
            }
        })
        .collect();
    (x, instant, only_instant)
}

/// Prior weight of stage `s` given the current stage (none: earlier stages
/// are likelier).
fn prior_weight(pr: &ProgressPrior, current: Option<usize>, s: usize) -> f32 {
    match current {
        None => (-(s as f32)).exp(),
        Some(c) if s == c => pr.stay,
        Some(c) if s == c + 1 => pr.advance,
        Some(c) if s == c + 2 => pr.skip,
        Some(c) if s + 1 == c => pr.back,
        Some(_) => pr.other,
    }
}

fn prototypes_of(stages: &[StageTemplate]) -> std::result::Result<Vec<Prototype>, HvtsError> {
    stages
        .iter()
        .map(|s| {
            let decoded = match &s.signature {
                Some(sig) => Prototype::from_signature(sig),
                None => Err("it has none".to_string()),
            };
            decoded.map_err(|e| {
                HvtsError::Input(format!(
                    "stage `{}` has no usable trajectory signature ({e}); build the table with the trajectory oracle (`vadf hvts plan --force`)",
                    s.name
                ))
            })
        })
        .collect()
}

#[async_trait]
impl StageOracle for TrajectoryOracle {
    fn describe(&self) -> String {
        "trajectory".into()
    }

    async fn decompose(&self, task: &TaskContext) -> Result<Vec<StageTemplate>> {
        let k = task.n_stages;
        let names: Vec<String> = match &self.params.stage_names {
            Some(n) if n.len() == k => n.clone(),
            Some(n) => {
                return Err(HvtsError::Input(format!(
                    "stage_names has {} names but n_stages = {k}",
                    n.len()
                ))
                .into())
            }
            None => (1..=k).map(|i| format!("stage_{i}")).collect(),
        };
        let (_, protos) = self.segment(&task.demos, k)?;
        let diff = Self::difficulty(&protos);
        protos
            .iter()
            .zip(names)
            .zip(diff)
            .map(|((p, name), d)| {
                Ok(StageTemplate {
                    description: format!(
                        "segment {} of the demos: {:.0}% of a demo, mean speed {:.4}, {:.1} gripper events, difficulty {:.2}",
                        name,
                        p.frac * 100.0,
                        p.mean_speed,
                        p.gripper_events,
                        d
                    ),
                    name,
                    signature: Some(p.to_signature().map_err(HvtsError::Input)?),
                })
            })
            .collect()
    }

    async fn assign(
        &self,
        _task: &TaskContext,
        stages: &[StageTemplate],
        ranges: &BudgetRanges,
    ) -> Result<Vec<StageBudget>> {
        let protos = prototypes_of(stages)?;
        let names: Vec<String> = stages.iter().map(|s| s.name.clone()).collect();
        Ok(budgets::spread(&names, &Self::difficulty(&protos), ranges))
    }

    async fn classify(
        &self,
        stages: &[StageTemplate],
        query: &StageQuery,
        top_k: usize,
    ) -> Result<StageBelief> {
        let protos = prototypes_of(stages)?;
        let ranked = self.classify_states(&protos, &query.states, query.current_stage, top_k)?;
        Ok(StageBelief {
            ranked: ranked
                .into_iter()
                .map(|(i, p)| (stages[i].name.clone(), p))
                .collect(),
        })
    }
}
