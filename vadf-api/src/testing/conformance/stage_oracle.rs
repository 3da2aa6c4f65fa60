//! The [`StageOracle`] suite: `decompose` gives 1 to K stages with unique,
//! non-empty names, and refuses K = 0; `assign` gives one budget per stage,
//! in stage order, inside the ranges, exactly one stage hardest (fewest
//! executed actions, most denoising steps) when there are several;
//! `classify` ranks between 1 and `top_k` distinct stages that exist, with
//! finite probabilities in `[0, 1]`, best first, and refuses an empty stage
//! list.
use super::{or_panic, ConformanceFailure, Report};
use crate::{BudgetRanges, StageOracle, StageQuery, StageTemplate, TaskContext};

const TOP_K: usize = 2;
/// Newest demo steps (states and frames) a classification query holds.
const QUERY_LEN: usize = 8;

/// Checks `oracle` on `task` (at least one demo; frames in it when the
/// oracle classifies from frames) with budget `ranges`. Classification
/// queries are the newest steps of the task's first demo.
pub async fn check(
    oracle: &dyn StageOracle,
    task: &TaskContext,
    ranges: &BudgetRanges,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("stage oracle");
    r.expect(!oracle.describe().trim().is_empty(), || {
        "describe() is empty".into()
    });
    let none = TaskContext {
        n_stages: 0,
        ..task.clone()
    };
    r.rejects_async("decompose with n_stages = 0", oracle.decompose(&none))
        .await;
    let Some(stages) = r.call_async("decompose", oracle.decompose(task)).await else {
        return r.finish();
    };
    if !templates(&mut r, &stages, task.n_stages) {
        return r.finish();
    }
    if let Some(b) = r
        .call_async("assign", oracle.assign(task, &stages, ranges))
        .await
    {
        budgets(&mut r, &stages, &b, ranges);
    }
    let Some(demo) = task.demos.first() else {
        r.fail("the task has no demo to build classification queries from");
        return r.finish();
    };
    let tail = |n: usize| n.saturating_sub(QUERY_LEN)..n;
    let mut query = StageQuery {
        frames: demo.frames[tail(demo.frames.len())].to_vec(),
        states: demo.states[tail(demo.states.len())].to_vec(),
        step: demo.states.len().saturating_sub(1),
        current_stage: None,
    };
    for current in [None, Some(stages.len() - 1)] {
        query.current_stage = current;
        let what = format!("classify (current stage {current:?})");
        if let Some(belief) = r
            .call_async(&what, oracle.classify(&stages, &query, TOP_K))
            .await
        {
            ranked(&mut r, &stages, &belief.ranked, &what, TOP_K);
        }
    }
    r.rejects_async(
        "classify into an empty stage list",
        oracle.classify(&[], &query, TOP_K),
    )
    .await;
    r.finish()
}

/// [`check`], panicking with the failures.
pub async fn assert_conforms(oracle: &dyn StageOracle, task: &TaskContext, ranges: &BudgetRanges) {
    or_panic(check(oracle, task, ranges).await)
}

/// The suite's checks of one `decompose` result for `n_stages` (for callers
/// that drive the oracle themselves, e.g. a fuzz target).
pub fn check_stages(
    stages: &[StageTemplate],
    n_stages: usize,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("stage oracle");
    templates(&mut r, stages, n_stages);
    r.finish()
}

/// The suite's checks of one `assign` result.
pub fn check_budgets(
    stages: &[StageTemplate],
    budgets: &[crate::StageBudget],
    ranges: &BudgetRanges,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("stage oracle");
    self::budgets(&mut r, stages, budgets, ranges);
    r.finish()
}

/// The suite's checks of one `classify` result for `top_k`.
pub fn check_belief(
    stages: &[StageTemplate],
    belief: &crate::StageBelief,
    top_k: usize,
) -> std::result::Result<(), ConformanceFailure> {
    let mut r = Report::new("stage oracle");
    ranked(&mut r, stages, &belief.ranked, "classify", top_k);
    r.finish()
}

fn templates(r: &mut Report, stages: &[StageTemplate], k: usize) -> bool {
    let count = r.expect((1..=k).contains(&stages.len()), || {
        format!(
            "decompose gave {} stages; between 1 and n_stages = {k} are needed",
            stages.len()
        )
    });
    let names: Vec<&str> = stages.iter().map(|s| s.name.as_str()).collect();
    let unique = r.expect(
        names
            .iter()
            .enumerate()
            .all(|(i, n)| !n.trim().is_empty() && !names[..i].contains(n)),
        || format!("stage names {names:?} are not unique and non-empty"),
    );
    count && unique
}

fn budgets(
    r: &mut Report,
    stages: &[StageTemplate],
    b: &[crate::StageBudget],
    ranges: &BudgetRanges,
) {
    let names = |v: Vec<&str>| v.join(", ");
    if !r.expect(
        b.len() == stages.len() && b.iter().zip(stages).all(|(b, s)| b.name == s.name),
        || {
            format!(
                "assign gave budgets for [{}]; one per stage, in stage order, is needed: [{}]",
                names(b.iter().map(|b| b.name.as_str()).collect()),
                names(stages.iter().map(|s| s.name.as_str()).collect())
            )
        },
    ) {
        return;
    }
    if let Some(x) = b.iter().find(|x| !ranges.contains(x.budget())) {
        r.fail(format!(
            "stage `{}` got N_a = {}, N_d = {}, outside the ranges {:?} / {:?}",
            x.name,
            x.n_action_steps,
            x.n_denoise_steps,
            ranges.n_action_steps,
            ranges.n_denoise_steps
        ));
    }
    let hardest = b.iter().filter(|x| x.budget() == ranges.safe()).count();
    r.expect(b.len() < 2 || hardest == 1, || {
        format!(
            "{hardest} stages have the hardest budget (N_a = {}, N_d = {}); exactly one must",
            ranges.n_action_steps[0], ranges.n_denoise_steps[1]
        )
    });
}

fn ranked(
    r: &mut Report,
    stages: &[StageTemplate],
    ranked: &[(String, f32)],
    what: &str,
    top_k: usize,
) {
    r.expect((1..=top_k).contains(&ranked.len()), || {
        format!(
            "{what} ranked {} stages for top_k = {top_k}; between 1 and top_k are needed",
            ranked.len()
        )
    });
    for (i, (name, p)) in ranked.iter().enumerate() {
        r.expect(stages.iter().any(|s| &s.name == name), || {
            format!("{what} ranked `{name}`, which is not one of the stages")
        });
        r.expect(!ranked[..i].iter().any(|(n, _)| n == name), || {
            format!("{what} ranked `{name}` twice")
        });
        r.expect(p.is_finite() && (0.0..=1.0).contains(p), || {
            format!("{what} gave `{name}` probability {p}")
        });
    }
    r.expect(ranked.windows(2).all(|w| w[0].1 >= w[1].1), || {
        format!("{what} is not sorted best first: {ranked:?}")
    });
}
