//! Expert demonstrations, episodes under any policy, and frame rendering.
use rand::Rng as _;
use vadf_api::rng::{seeded, Rng};
use vadf_api::{EpisodeBuffer, RgbFrame};

use crate::env::{ImageSize, SimConfig, SimEnv};
use crate::noisy::{Drift, NoisyExpert};
use crate::task::TaskKind;
use crate::SimError;

/// What to generate (the CLI's `vadf sim demos` options).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// Simulator settings (task, step limit, tolerances, frame size).
    pub sim: SimConfig,
    /// Successful episodes wanted.
    pub episodes: usize,
    /// First episode seed; episode seeds are `seed, seed + 1, ...`
    /// (an expert failure skips its seed).
    pub seed: u64,
    /// Render one frame per step into the buffer.
    pub with_frames: bool,
    // One point cloud per step goes into the buffer when `sim.obs_points` is set.
    /// Fraction of pick-place demos that show a deliberately missed grasp and
    /// its recovery (reopen, re-approach, grasp), so a learned policy has seen
    /// a closed-but-empty gripper. 0 (the default) = clean demos only.
    pub recovery: f32,
    /// Fraction of demos (both tasks) whose commanded position drifts by
    /// [`DemoOptions::drift`]: known suboptimal episodes for measuring
    /// re-weighting. Drawn per seed apart from everything else, so the clean
    /// demos are the same whatever the fraction. 0 (the default) = none.
    pub noisy: f32,
    /// The drift of the noisy demos.
    pub drift: Drift,
}

impl DemoOptions {
    /// `episodes` demos of `task` from `seed`, defaults otherwise, no frames.
    pub fn new(task: TaskKind, episodes: usize, seed: u64) -> Self {
        DemoOptions {
            sim: SimConfig::new(task),
            episodes,
            seed,
            with_frames: false,
            recovery: 0.0,
            noisy: 0.0,
            drift: Drift::default(),
        }
    }
}

/// Generated demonstrations and what is known about them.
#[derive(Debug, Clone, PartialEq)]
pub struct Demos {
    /// Observations (state, optional frames) and actions, DP layout.
    pub buffer: EpisodeBuffer,
    /// Reset seed of each episode, in buffer order.
    pub seeds: Vec<u64>,
    /// Ground-truth stage of every step (same length as the buffer), for evaluation only.
    pub stages: Vec<usize>,
    /// Seeds on which the expert failed and that were skipped.
    pub skipped: Vec<u64>,
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// State before each action.
    pub states: Vec<Vec<f32>>,
    /// Action taken at each step.
    pub actions: Vec<Vec<f32>>,
    /// Ground-truth stage of each recorded state.
    pub stages: Vec<usize>,
    /// Frame of each recorded state, when asked for.
    pub frames: Vec<RgbFrame>,
    /// Reward after each action.
    pub rewards: Vec<f32>,
    /// Whether the episode ended in success.
    pub success: bool,
}

/// The seed of the expert's own choices (route, speed) for an episode seed.
fn expert_seed(seed: u64) -> u64 {
    seed ^ 0x9E37_79B9_7F4A_7C15
}

/// The seed of a noisy demo's choices (whether it is noisy, its drift).
fn noise_seed(seed: u64) -> u64 {
    expert_seed(seed).rotate_left(31) ^ 0xD1B5_4A32_D192_ED03
}

/// Whether the demo of `seed` is noisy when a fraction `noisy` of them is.
fn is_noisy(seed: u64, noisy: f32) -> bool {
    noisy > 0.0 && seeded(noise_seed(seed)).random::<f32>() < noisy
}

/// Runs one episode from `seed` with `policy` (state → action) until success
/// or the step limit, recording states, actions, stages and (optionally) frames.
pub fn run_episode(
    env: &mut SimEnv,
    seed: u64,
    with_frames: bool,
    mut policy: impl FnMut(&[f32]) -> Vec<f32>,
) -> Result<Episode, SimError> {
    use vadf_api::RobotIo;
    let mut ep = Episode {
        states: Vec::new(),
        actions: Vec::new(),
        stages: Vec::new(),
        frames: Vec::new(),
        rewards: Vec::new(),
        success: false,
    };
    // RobotIo::reset on the simulator cannot fail.
    let _ = env.reset(seed);
    loop {
        let s = env.state();
        let a = policy(&s);
        ep.stages.push(env.stage());
        if with_frames {
            ep.frames.push(env.render());
        }
        let out = env.step(&a)?;
        ep.states.push(s);
        ep.actions.push(a);
        ep.rewards.push(out.reward);
        if out.done {
            ep.success = out.success;
            return Ok(ep);
        }
    }
}

/// Runs the scripted expert of the env's task for one episode (clean demo).
pub fn expert_episode(env: &mut SimEnv, seed: u64, with_frames: bool) -> Result<Episode, SimError> {
    expert_episode_with(env, seed, with_frames, 0.0, None)
}

/// Runs the scripted expert for one episode; `recovery` is the chance that it
/// demonstrates a missed grasp and its recovery (see [`DemoOptions::recovery`]);
/// with `drift` its commanded position drifts (see [`DemoOptions::noisy`]).
pub fn expert_episode_with(
    env: &mut SimEnv,
    seed: u64,
    with_frames: bool,
    recovery: f32,
    drift: Option<Drift>,
) -> Result<Episode, SimError> {
    let mut rng = seeded(expert_seed(seed));
    let mut expert = env.config().task.expert(&mut rng, recovery);
    if let Some(d) = drift {
        expert = Box::new(NoisyExpert::new(expert, d, noise_seed(seed)));
    }
    run_episode(env, seed, with_frames, |s| expert.act(s))
}

/// What is known about the demo of `seed`: `"clean"`, `"recovery"`,
/// `"noisy"` or `"noisy+recovery"` (the generator's ground truth).
fn label(recovers: bool, noisy: bool) -> &'static str {
    match (noisy, recovers) {
        (false, false) => "clean",
        (false, true) => "recovery",
        (true, false) => "noisy",
        (true, true) => "noisy+recovery",
    }
}

/// Runs a policy drawing every action uniformly within the action limits.
pub fn random_episode(env: &mut SimEnv, seed: u64) -> Result<Episode, SimError> {
    let (low, high) = env.config().task.action_limits();
    let mut rng: Rng = seeded(expert_seed(seed).rotate_left(17));
    run_episode(env, seed, false, |_| {
        low.iter()
            .zip(&high)
            .map(|(l, h)| rng.random_range(*l..=*h))
            .collect()
    })
}

/// Generates successful expert demonstrations (the `sim-expert` dataset and
/// `vadf sim demos`). Deterministic in the options.
pub fn generate_demos(opts: &DemoOptions) -> Result<Demos, SimError> {
    for (name, v) in [("recovery", opts.recovery), ("noisy", opts.noisy)] {
        if !(0.0..=1.0).contains(&v) {
            return Err(SimError::Param {
                name,
                value: v.to_string(),
                valid: "0.0 ..= 1.0",
            });
        }
    }
    if !(0.0..=0.2).contains(&opts.drift.std) || !(0.0..1.0).contains(&opts.drift.correlation) {
        return Err(SimError::Param {
            name: "drift",
            value: format!("{:?}", opts.drift),
            valid: "std in 0 ..= 0.2, correlation in 0 ..< 1",
        });
    }
    if opts.episodes == 0 {
        return Err(SimError::Param {
            name: "episodes",
            value: "0".into(),
            valid: "1 or more",
        });
    }
    let mut env = SimEnv::new(opts.sim.clone(), opts.seed)?;
    let task = opts.sim.task;
    let mut buffer = EpisodeBuffer {
        state_dim: task.state_dim(),
        action_dim: task.action_dim(),
        frames: opts.with_frames.then(Vec::new),
        points: opts.sim.obs_points.map(|_| Vec::new()),
        ..Default::default()
    };
    let mut demos = Demos {
        buffer: EpisodeBuffer::default(),
        seeds: Vec::new(),
        stages: Vec::new(),
        skipped: Vec::new(),
    };
    let tries = opts.episodes * 2 + 20;
    for k in 0..tries {
        if demos.seeds.len() == opts.episodes {
            break;
        }
        let seed = opts.seed.wrapping_add(k as u64);
        let noisy = is_noisy(seed, opts.noisy);
        let drift = noisy.then_some(opts.drift);
        let ep = expert_episode_with(&mut env, seed, opts.with_frames, opts.recovery, drift)?;
        if !ep.success {
            demos.skipped.push(seed);
            continue;
        }
        buffer
            .push_episode(&ep.states, &ep.actions)
            .expect("episode rows have the task's sizes");
        if let Some(f) = buffer.frames.as_mut() {
            f.extend(ep.frames);
        }
        if let (Some(p), Some(n)) = (buffer.points.as_mut(), opts.sim.obs_points) {
            p.extend(
                ep.states
                    .iter()
                    .map(|s| crate::cloud::sample(&task.solids(s), n)),
            );
        }
        demos.stages.extend(ep.stages);
        demos.seeds.push(seed);
        let recovers = task
            .expert(&mut seeded(expert_seed(seed)), opts.recovery)
            .demonstrates_recovery();
        buffer.episode_labels.push(label(recovers, noisy).into());
    }
    if demos.seeds.len() < opts.episodes {
        return Err(SimError::ExpertFailed {
            task: task.name(),
            got: demos.seeds.len(),
            wanted: opts.episodes,
            tries,
        });
    }
    demos.buffer = buffer;
    Ok(demos)
}

/// `n_episodes` successful expert demos of `task` (default settings, no
/// frames) from episode seed `seed` on.
pub fn expert_demos(
    task: TaskKind,
    n_episodes: usize,
    seed: u64,
) -> Result<EpisodeBuffer, SimError> {
    generate_demos(&DemoOptions::new(task, n_episodes, seed)).map(|d| d.buffer)
}

/// Renders step `step` of a buffer of `task` states (for saving images of a
/// demo; the state vector holds everything drawn).
pub fn render_step(
    task: TaskKind,
    buffer: &EpisodeBuffer,
    step: usize,
    size: ImageSize,
) -> Result<RgbFrame, SimError> {
    if step >= buffer.len() {
        return Err(SimError::StepOutOfRange {
            step,
            len: buffer.len(),
        });
    }
    if buffer.state_dim != task.state_dim() {
        return Err(SimError::StateLen {
            task: task.name(),
            expected: task.state_dim(),
            found: buffer.state_dim,
        });
    }
    task.render_state(buffer.state_row(step), size.width, size.height)
}
