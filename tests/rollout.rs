//! The receding-horizon loop: chunk indexing, budgets, safe stop on every
//! exit path; pipelined (`[eval] pipeline`): which observation each chunk was
//! predicted from, the actions skipped and blended at the hand-over.
use vadf_api::{
    ActionChunk, Budget, ChunkPlan, Observation, Result, RobotIo, RobotSpec, Scheduler, StepOutcome,
};
use vadf_runtime::pipeline::{run_episode_pipelined, PipelineOptions};
use vadf_runtime::rollout::{run_episode, ChunkPolicy};

/// Test double of a robot: a 1-D integrator that records every action.
struct LineRobot {
    spec: RobotSpec,
    pos: f32,
    actions: Vec<f32>,
    stops: usize,
    /// `act` panics from this step on (a built-in robot with a bug).
    panic_at: Option<usize>,
    /// The state is the number of steps taken, not the integrated actions.
    clock: bool,
}

impl LineRobot {
    fn new(max_steps: usize) -> Self {
        LineRobot {
            spec: RobotSpec {
                name: "line".into(),
                state_dim: 1,
                action_dim: 1,
                control_hz: 10.0,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                max_steps,
                frame_size: None,
                physical: false,
            },
            pos: 0.0,
            actions: vec![],
            stops: 0,
            panic_at: None,
            clock: false,
        }
    }
}

impl LineRobot {
    fn observation(&self) -> Observation {
        Observation {
            state: vec![self.pos],
            ..Default::default()
        }
    }
}

impl RobotIo for LineRobot {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64) -> Result<Observation> {
        self.pos = seed as f32;
        self.actions.clear();
        Ok(self.observation())
    }
    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        if Some(self.actions.len()) == self.panic_at {
            panic!("scripted robot panic");
        }
        self.actions.push(action[0]);
        self.pos += if self.clock { 1.0 } else { action[0] };
        Ok(StepOutcome {
            observation: self.observation(),
            reward: (self.pos / 100.0).min(1.0),
            done: self.pos >= 100.0,
            success: self.pos >= 100.0,
            true_stage: Some((self.pos >= 50.0) as usize),
        })
    }
    fn safe_stop(&mut self) -> Result<()> {
        self.stops += 1;
        Ok(())
    }
}

/// Chunk `i` holds action value `i` (so the executed slice is visible), and
/// checks the history it is given.
struct IndexPolicy {
    horizon: usize,
    fail_at: Option<usize>,
    calls: usize,
}

/// A policy whose `predict` panics (a bug in a backbone, a tch shape assert).
struct PanicPolicy;

impl ChunkPolicy for PanicPolicy {
    fn n_obs_steps(&self) -> usize {
        1
    }
    fn predict(&mut self, _: &[Observation], _: Budget) -> vadf_runtime::Result<ActionChunk> {
        panic!("scripted policy panic")
    }
}

impl ChunkPolicy for IndexPolicy {
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn predict(
        &mut self,
        history: &[Observation],
        budget: Budget,
    ) -> vadf_runtime::Result<ActionChunk> {
        assert_eq!(history.len(), 2);
        self.calls += 1;
        if Some(self.calls) == self.fail_at {
            return Err(vadf_runtime::RuntimeError::invalid(
                "policy",
                "scripted failure",
            ));
        }
        Ok(ActionChunk {
            actions: (0..self.horizon).map(|i| vec![i as f32]).collect(),
            budget,
        })
    }
}

struct Fixed(Budget, usize);

impl Scheduler for Fixed {
    fn reset(&mut self, _seed: u64) -> Result<()> {
        self.1 = 0;
        Ok(())
    }
    fn observe(&mut self, _step: usize, _obs: &Observation) -> Result<()> {
        self.1 += 1;
        Ok(())
    }
    fn plan(&mut self, _step: usize) -> Result<ChunkPlan> {
        Ok(ChunkPlan {
            budget: self.0,
            stage: Some("only".into()),
            note: None,
        })
    }
}

#[test]
fn executes_n_action_steps_from_index_n_obs_minus_one() {
    let mut robot = LineRobot::new(10);
    let mut policy = IndexPolicy {
        horizon: 16,
        fail_at: None,
        calls: 0,
    };
    let budget = Budget {
        n_action_steps: 4,
        n_denoise_steps: 10,
    };
    let mut sched = Fixed(budget, 0);
    let rec = run_episode(&mut robot, &mut policy, &mut sched, 0, None).unwrap();
    // indices [1, 5) of each chunk, step limit 10 cuts the third chunk
    assert_eq!(
        robot.actions,
        vec![1.0, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0, 4.0, 1.0, 2.0]
    );
    assert_eq!(rec.steps, 10);
    assert_eq!(rec.chunks.len(), 3);
    assert!(rec
        .chunks
        .iter()
        .all(|c| c.n_denoise_steps == 10 && c.stage.as_deref() == Some("only")));
    assert_eq!(
        sched.1, 11,
        "scheduler saw the reset observation and every step"
    );
    assert!(!rec.success);
    assert_eq!(robot.stops, 1, "safe stop at the end of the episode");
}

#[test]
fn success_and_early_success() {
    let mut robot = LineRobot::new(300);
    let mut policy = IndexPolicy {
        horizon: 16,
        fail_at: None,
        calls: 0,
    };
    let mut sched = Fixed(
        Budget {
            n_action_steps: 8,
            n_denoise_steps: 5,
        },
        0,
    );
    let rec = run_episode(&mut robot, &mut policy, &mut sched, 60, None).unwrap();
    assert!(rec.success && rec.early_success);
    assert!(rec.max_reward >= 1.0);
    assert_eq!(rec.chunks[0].true_stage, None);
    assert_eq!(rec.chunks[1].true_stage, Some(1));
}

#[test]
fn policy_error_still_stops_the_robot() {
    let mut robot = LineRobot::new(100);
    let mut policy = IndexPolicy {
        horizon: 16,
        fail_at: Some(2),
        calls: 0,
    };
    let mut sched = Fixed(
        Budget {
            n_action_steps: 4,
            n_denoise_steps: 5,
        },
        0,
    );
    let e = run_episode(&mut robot, &mut policy, &mut sched, 0, None).unwrap_err();
    assert!(e.to_string().contains("scripted failure"));
    assert_eq!(robot.stops, 1);
}

#[test]
fn a_budget_that_does_not_fit_the_chunk_is_an_error() {
    let mut robot = LineRobot::new(100);
    let mut policy = IndexPolicy {
        horizon: 8,
        fail_at: None,
        calls: 0,
    };
    let mut sched = Fixed(
        Budget {
            n_action_steps: 8,
            n_denoise_steps: 5,
        },
        0,
    );
    let e = run_episode(&mut robot, &mut policy, &mut sched, 0, None).unwrap_err();
    assert!(e.to_string().contains("does not fit"), "{e}");
    assert_eq!(robot.stops, 1);
    assert!(robot.actions.is_empty());
}

fn four_of_five() -> Fixed {
    Fixed(
        Budget {
            n_action_steps: 4,
            n_denoise_steps: 5,
        },
        0,
    )
}

#[test]
fn a_panicking_policy_is_an_error_and_the_robot_is_stopped() {
    let mut robot = LineRobot::new(100);
    let e = run_episode(&mut robot, &mut PanicPolicy, &mut four_of_five(), 0, None).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("policy in `predict`") && msg.contains("scripted policy panic"),
        "{msg}"
    );
    assert_eq!(robot.stops, 1, "safe_stop ran after the panic");
}

#[test]
fn a_panicking_robot_is_an_error_and_is_stopped() {
    let mut robot = LineRobot::new(100);
    robot.panic_at = Some(3);
    let mut policy = IndexPolicy {
        horizon: 16,
        fail_at: None,
        calls: 0,
    };
    let e = run_episode(&mut robot, &mut policy, &mut four_of_five(), 0, None).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("robot `line` in `act`") && msg.contains("scripted robot panic"),
        "{msg}"
    );
    assert_eq!(robot.actions.len(), 3, "the steps before the panic ran");
    assert_eq!(robot.stops, 1, "safe_stop ran after the panic");
}

/// A policy whose chunk encodes what it was predicted from: action `i` of a
/// chunk predicted from the state `t` (the last observation) is
/// `scale · t + i + shift`.
struct Stamp {
    scale: f32,
    shift: f32,
}

/// Action `i` from state `t`: `100 t + i`.
fn stamp() -> Stamp {
    Stamp {
        scale: 100.0,
        shift: 0.0,
    }
}

impl ChunkPolicy for Stamp {
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn predict(
        &mut self,
        history: &[Observation],
        budget: Budget,
    ) -> vadf_runtime::Result<ActionChunk> {
        let t = history[1].state[0];
        Ok(ActionChunk {
            actions: (0..16)
                .map(|i| vec![self.scale * t + i as f32 + self.shift])
                .collect(),
            budget,
        })
    }
}

/// A fixed schedule of 8 actions per chunk (4 denoising steps).
fn eight_steps() -> Fixed {
    Fixed(
        Budget {
            n_action_steps: 8,
            n_denoise_steps: 4,
        },
        0,
    )
}

/// A robot whose state is the number of steps taken (the action is only recorded).
fn clock_robot(max_steps: usize) -> LineRobot {
    LineRobot {
        clock: true,
        ..LineRobot::new(max_steps)
    }
}

/// One pipelined episode of seed 0 with `lead` steps of lead and `blend` blended actions.
fn run_pipelined(
    robot: &mut LineRobot,
    policy: &mut (dyn ChunkPolicy + Send),
    sched: &mut dyn Scheduler,
    lead: usize,
    blend: usize,
) -> vadf_runtime::Result<vadf_runtime::rollout::EpisodeRecord> {
    run_episode_pipelined(
        robot,
        policy,
        sched,
        0,
        None,
        PipelineOptions {
            lead_steps: lead,
            blend_steps: blend,
        },
    )
}

fn pipelined(lead: usize, blend: usize) -> (LineRobot, vadf_runtime::rollout::EpisodeRecord) {
    let mut robot = clock_robot(20);
    let rec = run_pipelined(&mut robot, &mut stamp(), &mut eight_steps(), lead, blend).unwrap();
    (robot, rec)
}

#[test]
fn a_pipelined_chunk_is_predicted_lead_steps_early_and_skips_them() {
    let (robot, rec) = pipelined(2, 0);
    // Chunk 0 from state 0, indices 1..=8; chunk 1 launched after 6 of them
    // (state 6), executed from index 1 + 2; chunk 2 from state 14, likewise.
    let want: Vec<f32> = (1..=8)
        .map(|i| i as f32)
        .chain((3..=10).map(|i| 600.0 + i as f32))
        .chain((3..=6).map(|i| 1400.0 + i as f32))
        .collect();
    assert_eq!(robot.actions, want);
    assert_eq!(rec.steps, 20);
    let skipped: Vec<usize> = rec.chunks.iter().map(|c| c.skipped_actions).collect();
    assert_eq!(skipped, [0, 2, 2]);
    assert_eq!(
        rec.chunks.iter().map(|c| c.step).collect::<Vec<_>>(),
        [0, 8, 16]
    );
    assert_eq!(robot.stops, 1);
    // The sequential loop on the same doubles: every chunk from the state at its start.
    let mut seq = clock_robot(20);
    let mut sched = eight_steps();
    let r = run_episode(&mut seq, &mut stamp(), &mut sched, 0, None).unwrap();
    assert_eq!(&seq.actions[8..10], [801.0, 802.0]);
    assert!(r
        .chunks
        .iter()
        .all(|c| c.skipped_actions == 0 && c.stall_ms == c.latency_ms));
}

#[test]
fn the_hand_over_blends_the_old_chunks_actions_into_the_new() {
    let (robot, _) = pipelined(2, 2);
    // Step 9 and 10: the old chunk's own actions for them (9, 10) blended
    // into the new chunk's (603, 604) with weights 1/3 and 2/3.
    let a = &robot.actions;
    assert!(
        (a[8] - (2.0 / 3.0 * 9.0 + 1.0 / 3.0 * 603.0)).abs() < 1e-3,
        "{}",
        a[8]
    );
    assert!(
        (a[9] - (1.0 / 3.0 * 10.0 + 2.0 / 3.0 * 604.0)).abs() < 1e-3,
        "{}",
        a[9]
    );
    assert_eq!(a[10], 605.0, "after blend_steps: the new chunk alone");
}

/// [`Stamp`] that panics on its second call (the first one on the pipeline's worker).
struct PanicsSecond(usize);

impl ChunkPolicy for PanicsSecond {
    fn n_obs_steps(&self) -> usize {
        2
    }
    fn predict(
        &mut self,
        history: &[Observation],
        budget: Budget,
    ) -> vadf_runtime::Result<ActionChunk> {
        self.0 += 1;
        assert!(self.0 < 2, "scripted policy panic");
        stamp().predict(history, budget)
    }
}

#[test]
fn a_policy_panicking_on_the_pipeline_worker_is_an_error_and_the_robot_is_stopped() {
    let mut robot = clock_robot(20);
    let e = run_pipelined(&mut robot, &mut PanicsSecond(0), &mut eight_steps(), 2, 0).unwrap_err();
    assert!(e.to_string().contains("scripted policy panic"), "{e}");
    assert_eq!(robot.stops, 1);
}

/// A scheduler whose N_a cycles through its list chunk by chunk (HVTS moving
/// between stages).
struct Cycling(Vec<usize>, usize);

impl Scheduler for Cycling {
    fn reset(&mut self, _seed: u64) -> Result<()> {
        self.1 = 0;
        Ok(())
    }
    fn observe(&mut self, _step: usize, _obs: &Observation) -> Result<()> {
        Ok(())
    }
    fn plan(&mut self, _step: usize) -> Result<ChunkPlan> {
        let n = self.0[self.1 % self.0.len()];
        self.1 += 1;
        Ok(ChunkPlan {
            budget: Budget {
                n_action_steps: n,
                n_denoise_steps: 4,
            },
            stage: Some(format!("N_a {n}")),
            note: None,
        })
    }
}

#[test]
fn pipelined_hand_overs_continue_the_trajectory_when_n_a_changes_every_chunk() {
    // On the clock robot (state = steps taken), action `i` from state `t` is
    // `t + i - 1`, the step it is for: indexing every chunk right executes 0, 1, 2, ...
    for (lead, blend) in [(1, 0), (2, 2), (3, 1)] {
        let mut robot = clock_robot(40);
        let mut sched = Cycling(vec![8, 3, 12, 5, 4], 0);
        let mut policy = Stamp {
            scale: 1.0,
            shift: -1.0,
        };
        let rec = run_pipelined(&mut robot, &mut policy, &mut sched, lead, blend).unwrap();
        let want: Vec<f32> = (0..40).map(|s| s as f32).collect();
        assert_eq!(
            robot.actions, want,
            "lead {lead}, blend {blend}: no jump at any hand-over"
        );
        let n_a: Vec<usize> = rec.chunks.iter().map(|c| c.n_action_steps).collect();
        assert!(n_a.windows(2).any(|w| w[0] != w[1]), "{n_a:?}");
        // A chunk shorter than the lead is predicted from its own start.
        for c in &rec.chunks[1..] {
            assert!(c.skipped_actions <= lead, "{c:?}");
        }
    }
}
