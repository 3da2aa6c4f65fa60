//! An oracle splitting the demo into equal segments recognised by their mean
//! first state value, correct and with one flaw at a time.
use vadf_api::testing::conformance::{stage_oracle::check, ConformanceFailure};
use vadf_api::testing::fixtures::episodes;
use vadf_api::{
    async_trait, BudgetRanges, DemoTrace, OracleData, Result, StageBelief, StageBudget,
    StageOracle, StageQuery, StageTemplate, TaskContext, VadfError,
};

use crate::{fails_with, passes};

#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    SameNames,
    EveryStageHardest,
    UnknownStage,
    AcceptsNoStages,
    WorstFirst,
}

struct Segments(Option<Flaw>);

fn mean0(states: &[Vec<f32>]) -> f32 {
    states.iter().map(|s| s[0]).sum::<f32>() / states.len().max(1) as f32
}

/// The segment mean this oracle wrote into the stage's signature.
fn centre(s: &StageTemplate) -> Result<f32> {
    s.signature
        .as_ref()
        .and_then(|d| d.as_str().parse().ok())
        .ok_or_else(|| {
            VadfError::invalid(
                "stage signature",
                format!("stage `{}` was not made by this oracle", s.name),
            )
        })
}

#[async_trait]
impl StageOracle for Segments {
    fn describe(&self) -> String {
        "segments".into()
    }

    async fn decompose(&self, task: &TaskContext) -> Result<Vec<StageTemplate>> {
        let demo = task
            .demos
            .first()
            .ok_or_else(|| VadfError::invalid("task", "no demo"))?;
        let k = task.n_stages;
        if k == 0 {
            return Err(VadfError::invalid("n_stages", "must be at least 1"));
        }
        let len = demo.states.len().div_ceil(k);
        Ok(demo
            .states
            .chunks(len)
            .enumerate()
            .map(|(i, seg)| StageTemplate {
                name: if self.0 == Some(Flaw::SameNames) {
                    "stage".into()
                } else {
                    format!("stage_{i}")
                },
                description: format!("segment {i}"),
                signature: Some(OracleData::new(mean0(seg).to_string())),
            })
            .collect())
    }

    async fn assign(
        &self,
        _task: &TaskContext,
        stages: &[StageTemplate],
        ranges: &BudgetRanges,
    ) -> Result<Vec<StageBudget>> {
        Ok(stages
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let hard = i == 1 || self.0 == Some(Flaw::EveryStageHardest);
                let b = if hard {
                    ranges.safe()
                } else {
                    vadf_api::Budget {
                        n_action_steps: ranges.n_action_steps[1],
                        n_denoise_steps: ranges.n_denoise_steps[0],
                    }
                };
                StageBudget {
                    name: s.name.clone(),
                    n_action_steps: b.n_action_steps,
                    n_denoise_steps: b.n_denoise_steps,
                }
            })
            .collect())
    }

    async fn classify(
        &self,
        stages: &[StageTemplate],
        query: &StageQuery,
        top_k: usize,
    ) -> Result<StageBelief> {
        if stages.is_empty() && self.0 != Some(Flaw::AcceptsNoStages) {
            return Err(VadfError::invalid("stages", "none to classify into"));
        }
        let x = mean0(&query.states);
        let mut ranked: Vec<(String, f32)> = stages
            .iter()
            .map(|s| Ok((s.name.clone(), (-(centre(s)? - x).abs()).exp())))
            .collect::<Result<_>>()?;
        let total: f32 = ranked.iter().map(|r| r.1).sum();
        ranked.iter_mut().for_each(|r| r.1 /= total);
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        if self.0 == Some(Flaw::WorstFirst) {
            ranked.reverse();
        }
        if self.0 == Some(Flaw::UnknownStage) {
            ranked[0].0 = "somewhere".into();
        }
        ranked.truncate(top_k);
        Ok(StageBelief { ranked })
    }
}

fn task() -> TaskContext {
    let b = episodes(2, 2, &[20], None);
    TaskContext {
        task: "move along the line".into(),
        n_stages: 3,
        demos: vec![DemoTrace {
            frames: vec![],
            states: (0..20).map(|t| b.state_row(t).to_vec()).collect(),
            actions: (0..20).map(|t| b.action_row(t).to_vec()).collect(),
        }],
    }
}

async fn run(flaw: Option<Flaw>) -> std::result::Result<(), ConformanceFailure> {
    check(&Segments(flaw), &task(), &BudgetRanges::default()).await
}

#[tokio::test]
async fn a_correct_oracle_passes() {
    passes(run(None).await);
}

#[tokio::test]
async fn each_broken_variant_fails_naming_its_flaw() {
    for (flaw, text) in [
        // duplicate stage names fail
        (Flaw::SameNames, "are not unique"),
        // more than one hardest stage fails
        (Flaw::EveryStageHardest, "exactly one must"),
        // ranking an unknown stage fails
        (Flaw::UnknownStage, "which is not one of the stages"),
        // classifying into no stages fails
        (Flaw::AcceptsNoStages, "empty stage list was accepted"),
        // a ranking worst first fails
        (Flaw::WorstFirst, "not sorted best first"),
    ] {
        fails_with(run(Some(flaw)).await, text);
    }
}
