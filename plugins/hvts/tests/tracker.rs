//! StageTracker and the hvts scheduler with a scripted oracle: switching,
//! the confidence-gap rule, deadlines, repeated failure and the safe budget.
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use vadf_api::{
    async_trait, BudgetRanges, Observation, Result, RgbFrame, ScheduleTable, Scheduler,
    StageBelief, StageBudget, StageOracle, StageQuery, StageTemplate, TaskContext, VadfError,
};
use vadf_hvts::{HvtsScheduler, StageTracker, TrackerConfig};

#[derive(Clone)]
enum Step {
    Belief(Vec<(&'static str, f32)>),
    Fail(&'static str),
    Slow(u64, Vec<(&'static str, f32)>),
}

#[derive(Default)]
struct Scripted {
    script: Mutex<VecDeque<Step>>,
    fallback: Mutex<Option<Step>>,
    queries: Mutex<Vec<StageQuery>>,
}

impl Scripted {
    fn new(steps: Vec<Step>, fallback: Option<Step>) -> Arc<Self> {
        Arc::new(Scripted {
            script: Mutex::new(steps.into()),
            fallback: Mutex::new(fallback),
            queries: Mutex::new(Vec::new()),
        })
    }
}

#[async_trait]
impl StageOracle for Scripted {
    fn describe(&self) -> String {
        "scripted".into()
    }
    async fn decompose(&self, _t: &TaskContext) -> Result<Vec<StageTemplate>> {
        Ok(stages())
    }
    async fn assign(
        &self,
        _t: &TaskContext,
        s: &[StageTemplate],
        r: &BudgetRanges,
    ) -> Result<Vec<StageBudget>> {
        Ok(vadf_hvts::budgets::heuristic(s, r))
    }
    async fn classify(
        &self,
        _s: &[StageTemplate],
        q: &StageQuery,
        _k: usize,
    ) -> Result<StageBelief> {
        self.queries.lock().unwrap().push(q.clone());
        let step = self
            .script
            .lock()
            .unwrap()
            .pop_front()
            .or_else(|| self.fallback.lock().unwrap().clone());
        let belief = |v: Vec<(&str, f32)>| StageBelief {
            ranked: v.into_iter().map(|(n, p)| (n.to_string(), p)).collect(),
        };
        match step {
            Some(Step::Belief(v)) => Ok(belief(v)),
            Some(Step::Fail(m)) => Err(VadfError::invalid("scripted oracle", m)),
            Some(Step::Slow(ms, v)) => {
                tokio::time::sleep(Duration::from_millis(ms)).await;
                Ok(belief(v))
            }
            None => Err(VadfError::invalid("scripted oracle", "script exhausted")),
        }
    }
}

fn stages() -> Vec<StageTemplate> {
    ["reach", "grasp", "transport", "place", "retract"]
        .iter()
        .map(|n| StageTemplate {
            name: n.to_string(),
            description: format!("{n} the object"),
            signature: None,
        })
        .collect()
}

fn obs(i: usize) -> Observation {
    Observation {
        state: vec![i as f32, 0.0],
        image: Some(RgbFrame::new(2, 2, vec![i as u8; 12]).unwrap()),
        points: None,
    }
}

fn cfg() -> TrackerConfig {
    TrackerConfig {
        every_m: 4,
        buffer_len: 3,
        top_k: 3,
        gap: 0.2,
        deadline_ms: 5_000,
        max_failures: 3,
        blocking: true,
    }
}

fn tracker(o: Arc<Scripted>, cfg: TrackerConfig, seed: u64) -> StageTracker {
    StageTracker::new(o, stages(), cfg, seed).unwrap()
}

#[test]
fn clear_gap_takes_top1_and_switches() {
    let o = Scripted::new(
        vec![
            Step::Belief(vec![("reach", 0.9), ("grasp", 0.1)]),
            Step::Belief(vec![("grasp", 0.8), ("reach", 0.2)]),
        ],
        None,
    );
    let mut t = tracker(o.clone(), cfg(), 0);
    t.observe(0, &obs(0));
    let d = t.decide();
    assert_eq!((d.stage, d.safe, d.note), (0, false, None));
    for i in 1..4 {
        t.observe(i, &obs(i));
    }
    assert_eq!(
        t.stats().launched,
        1,
        "every_m = 4: no classification before step 4"
    );
    t.observe(4, &obs(4));
    assert_eq!(t.decide().stage, 1);
    assert_eq!(t.stats().sampled, 0);
}

#[test]
fn buffer_is_oldest_first_and_bounded() {
    let o = Scripted::new(vec![], Some(Step::Belief(vec![("reach", 1.0)])));
    let mut t = tracker(o.clone(), cfg(), 0);
    for i in 0..9 {
        t.observe(i, &obs(i));
    }
    let q = o.queries.lock().unwrap();
    assert_eq!(q.len(), 3, "steps 0, 4, 8");
    assert_eq!(q[0].states, vec![vec![0.0, 0.0]]);
    let s: Vec<f32> = q[2].states.iter().map(|s| s[0]).collect();
    assert_eq!(s, vec![6.0, 7.0, 8.0]);
    let f: Vec<u8> = q[2].frames.iter().map(|f| f.data[0]).collect();
    assert_eq!(f, vec![6, 7, 8]);
    assert_eq!(q[2].step, 8);
    assert_eq!(q[2].current_stage, Some(0));
}

#[test]
fn small_gap_samples_among_top_k_by_probability_and_is_seeded() {
    let belief = vec![("reach", 0.5), ("grasp", 0.35), ("transport", 0.15)];
    let run = |seed: u64| -> Vec<usize> {
        let o = Scripted::new(vec![], Some(Step::Belief(belief.clone())));
        let mut t = tracker(
            o,
            TrackerConfig {
                every_m: 1,
                ..cfg()
            },
            seed,
        );
        (0..400)
            .map(|i| {
                t.observe(i, &obs(i));
                t.decide().stage
            })
            .collect()
    };
    let a = run(7);
    assert_eq!(a, run(7), "same seed, same choices");
    assert_ne!(a, run(8));
    let freq = |k: usize| a.iter().filter(|&&x| x == k).count() as f64 / a.len() as f64;
    assert!((freq(0) - 0.5).abs() < 0.08, "reach {}", freq(0));
    assert!((freq(1) - 0.35).abs() < 0.08, "grasp {}", freq(1));
    assert!((freq(2) - 0.15).abs() < 0.06, "transport {}", freq(2));
    assert_eq!(freq(3) + freq(4), 0.0);
}

#[test]
fn sampled_choice_is_noted() {
    let o = Scripted::new(
        vec![Step::Belief(vec![("grasp", 0.5), ("place", 0.45)])],
        None,
    );
    let mut t = tracker(o, cfg(), 1);
    t.observe(0, &obs(0));
    let d = t.decide();
    let n = d.note.unwrap();
    assert!(n.contains("< gap 0.2") && n.contains("sampled"), "{n}");
    assert_eq!(t.stats().sampled, 1);
}

#[test]
fn failures_switch_to_safe_and_recovery_leaves_it() {
    let o = Scripted::new(
        vec![
            Step::Belief(vec![("grasp", 1.0)]),
            Step::Fail("server down"),
            Step::Belief(vec![("nonexistent_stage", 1.0)]),
            Step::Fail("server down"),
            Step::Belief(vec![("place", 0.9), ("grasp", 0.1)]),
        ],
        None,
    );
    let mut t = tracker(
        o,
        TrackerConfig {
            every_m: 1,
            ..cfg()
        },
        0,
    );
    t.observe(0, &obs(0));
    assert_eq!(t.decide().stage, 1);
    t.observe(1, &obs(1));
    let d = t.decide();
    assert!(!d.safe && d.stage == 1, "one failure: last stage stands");
    assert!(d.note.unwrap().contains("server down"));
    t.observe(2, &obs(2));
    let d = t.decide();
    assert!(!d.safe && d.note.unwrap().contains("no usable stage"));
    t.observe(3, &obs(3));
    let d = t.decide();
    assert!(d.safe, "three failures in a row");
    assert_eq!(d.stage, 1);
    assert!(d.note.unwrap().contains("switching to the safe budget"));
    t.observe(4, &obs(4));
    let d = t.decide();
    assert!(!d.safe);
    assert_eq!(d.stage, 3);
    assert!(d.note.unwrap().contains("leaving the safe budget"));
    assert_eq!(t.failures(), 0);
}

#[test]
fn deadline_abandons_a_slow_oracle_and_the_stage_stands() {
    let o = Scripted::new(
        vec![Step::Belief(vec![("grasp", 1.0)])],
        Some(Step::Slow(60_000, vec![("retract", 1.0)])),
    );
    let mut t = tracker(
        o,
        TrackerConfig {
            every_m: 1,
            deadline_ms: 30,
            blocking: false,
            ..cfg()
        },
        0,
    );
    t.observe(0, &obs(0));
    // Background: wait (bounded) until the first answer lands.
    for _ in 0..500 {
        if !t.is_pending() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(t.decide().stage, 1);
    t.observe(1, &obs(1)); // launches the slow one
    assert!(t.is_pending());
    let d = t.decide();
    assert_eq!(d.stage, 1, "the control loop does not wait");
    std::thread::sleep(Duration::from_millis(80));
    let d = t.decide();
    assert_eq!(d.stage, 1);
    assert!(d.note.unwrap().contains("missed the 30 ms deadline"));
    assert!(!t.is_pending());
    assert_eq!(t.stats().late, 1);
}

fn table() -> ScheduleTable {
    let r = BudgetRanges {
        n_action_steps: [8, 15],
        n_denoise_steps: [20, 40],
    };
    let s = stages();
    ScheduleTable {
        task: "pick".into(),
        oracle: "scripted".into(),
        ranges: r,
        budgets: vadf_hvts::budgets::heuristic(&s, &r),
        stages: s,
    }
}

#[test]
fn hvts_scheduler_gives_stage_budgets_then_safe() {
    let o = Scripted::new(
        vec![Step::Belief(vec![("grasp", 1.0)])],
        Some(Step::Fail("gone")),
    );
    let tb = table();
    let mut s = HvtsScheduler::new(
        tb.clone(),
        o,
        TrackerConfig {
            every_m: 1,
            ..cfg()
        },
        0,
    )
    .unwrap();
    s.reset(0).unwrap();
    let p = s.plan(0).unwrap();
    assert_eq!(p.stage.as_deref(), Some("reach"));
    assert_eq!(p.budget, tb.budgets[0].budget());
    s.observe(0, &obs(0)).unwrap();
    let p = s.plan(1).unwrap();
    assert_eq!(p.stage.as_deref(), Some("grasp"));
    assert_eq!(p.budget, tb.budgets[1].budget());
    for i in 1..4 {
        s.observe(i, &obs(i)).unwrap();
    }
    let p = s.plan(4).unwrap();
    assert_eq!(p.budget, tb.ranges.safe());
    assert_eq!(p.stage.as_deref(), Some("grasp"));
    assert!(p.note.unwrap().contains("safe budget N_a = 8, N_d = 40"));
    // A new episode starts clean.
    s.reset(1).unwrap();
    let p = s.plan(0).unwrap();
    assert_eq!(p.budget, tb.budgets[0].budget());
    assert!(p.note.is_none());
}

#[test]
fn hvts_scheduler_rejects_a_bad_table() {
    let mut tb = table();
    tb.budgets[0].n_denoise_steps = 99;
    let o = Scripted::new(vec![], None);
    let e = HvtsScheduler::new(tb, o, cfg(), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("outside the ranges"), "{e}");
}
