//! [`SimEnv`]: a task behind the [`RobotIo`] trait, with action checking.
use std::fmt;

use serde::de::{self, Deserializer, Visitor};
use serde::Deserialize;
use vadf_api::{Observation, PointCloud, Result, RgbFrame, RobotIo, RobotSpec, StepOutcome};

use crate::task::TaskKind;
use crate::world::{Task, CONTROL_HZ};
use crate::SimError;

/// What to do with an out-of-range action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnBadAction {
    /// Refuse it with an error naming the dimension and value (default).
    #[default]
    Reject,
    /// Clip it to the limits. NaN and infinite values are still refused.
    Clip,
}

/// Frame size, written `image_size = 96` (square) or `image_size = [height, width]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageSize {
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
}

impl Default for ImageSize {
    fn default() -> Self {
        ImageSize {
            height: 96,
            width: 96,
        }
    }
}

impl<'de> Deserialize<'de> for ImageSize {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = ImageSize;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a side length (96) or [height, width] ([96, 128])")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> std::result::Result<ImageSize, E> {
                let s = u32::try_from(v).map_err(|_| E::custom(format!("{v} is not a size")))?;
                Ok(ImageSize {
                    height: s,
                    width: s,
                })
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> std::result::Result<ImageSize, E> {
                self.visit_i64(i64::try_from(v).unwrap_or(-1))
            }
            fn visit_seq<A: de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> std::result::Result<ImageSize, A::Error> {
                let h: u32 = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::invalid_length(0, &self))?;
                let w: u32 = seq
                    .next_element()?
                    .ok_or_else(|| de::Error::invalid_length(1, &self))?;
                if seq.next_element::<u32>()?.is_some() {
                    return Err(de::Error::invalid_length(3, &self));
                }
                Ok(ImageSize {
                    height: h,
                    width: w,
                })
            }
        }
        d.deserialize_any(V)
    }
}

fn one() -> f32 {
    1.0
}

/// Configuration of a simulated robot (the `[robot]` table of `kind = "sim"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Which task.
    pub task: TaskKind,
    /// Frame size of image observations and of `SimEnv::render`.
    #[serde(default)]
    pub image_size: ImageSize,
    /// Step limit of an episode (default 300).
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// Out-of-range actions: refuse or clip.
    #[serde(default)]
    pub on_bad_action: OnBadAction,
    /// Whether observations carry a rendered frame (off: none; `SimEnv::render` draws one on request).
    #[serde(default)]
    pub obs_image: bool,
    /// Points per cloud when observations carry the scene's point cloud
    /// (`crate::cloud`: top faces, `z` the height; none: no cloud).
    #[serde(default)]
    pub obs_points: Option<usize>,
    /// Multiplies every success tolerance of the task (1 = the documented values).
    #[serde(default = "one")]
    pub tolerance_scale: f32,
}

impl SimConfig {
    /// Defaults for `task`.
    pub fn new(task: TaskKind) -> Self {
        SimConfig {
            task,
            image_size: ImageSize::default(),
            max_steps: None,
            on_bad_action: OnBadAction::Reject,
            obs_image: false,
            obs_points: None,
            tolerance_scale: 1.0,
        }
    }

    /// The step limit in effect.
    pub fn max_steps(&self) -> usize {
        self.max_steps
            .unwrap_or_else(|| self.task.default_max_steps())
    }

    /// Range checks.
    pub fn check(&self) -> std::result::Result<(), SimError> {
        let ImageSize { height, width } = self.image_size;
        if !(8..=2048).contains(&height) || !(8..=2048).contains(&width) {
            return Err(SimError::Param {
                name: "image_size",
                value: format!("[{height}, {width}]"),
                valid: "8 ..= 2048 pixels per side",
            });
        }
        if !(1..=1_000_000).contains(&self.max_steps()) {
            return Err(SimError::Param {
                name: "max_steps",
                value: self.max_steps().to_string(),
                valid: "1 ..= 1000000",
            });
        }
        if !(self.tolerance_scale.is_finite() && (0.1..=5.0).contains(&self.tolerance_scale)) {
            return Err(SimError::Param {
                name: "tolerance_scale",
                value: self.tolerance_scale.to_string(),
                valid: "0.1 ..= 5.0",
            });
        }
        if let Some(n) = self.obs_points.filter(|n| !(1..=100_000).contains(n)) {
            return Err(SimError::Param {
                name: "obs_points",
                value: n.to_string(),
                valid: "1 ..= 100000 points",
            });
        }
        Ok(())
    }
}

/// A simulated task as a robot.
pub struct SimEnv {
    cfg: SimConfig,
    spec: RobotSpec,
    task: Box<dyn Task>,
    steps: usize,
    done: bool,
}

impl fmt::Debug for SimEnv {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SimEnv")
            .field("config", &self.cfg)
            .field("steps", &self.steps)
            .field("done", &self.done)
            .field("state", &self.task.state())
            .finish()
    }
}

impl SimEnv {
    /// Builds the task and resets it with `seed`.
    pub fn new(cfg: SimConfig, seed: u64) -> std::result::Result<Self, SimError> {
        cfg.check()?;
        let (low, high) = cfg.task.action_limits();
        let spec = RobotSpec {
            name: format!("sim/{}", cfg.task),
            state_dim: cfg.task.state_dim(),
            action_dim: cfg.task.action_dim(),
            control_hz: CONTROL_HZ,
            action_low: low,
            action_high: high,
            max_steps: cfg.max_steps(),
            frame_size: Some([cfg.image_size.height, cfg.image_size.width]),
            physical: false,
        };
        let mut env = SimEnv {
            task: cfg.task.make(cfg.tolerance_scale),
            cfg,
            spec,
            steps: 0,
            done: false,
        };
        env.reset_world(seed);
        Ok(env)
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Control steps taken in this episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The current state vector.
    pub fn state(&self) -> Vec<f32> {
        self.task.state()
    }

    /// The ground-truth stage index of the current state.
    pub fn stage(&self) -> usize {
        self.task.stage()
    }

    /// Whether the current state is a success.
    pub fn success(&self) -> bool {
        self.task.success()
    }

    /// Renders the current state.
    pub fn render(&self) -> RgbFrame {
        self.task
            .render(self.cfg.image_size.width, self.cfg.image_size.height)
    }

    /// The current scene's point cloud of `n` points.
    pub fn cloud(&self, n: usize) -> PointCloud {
        crate::cloud::sample(&self.cfg.task.solids(&self.task.state()), n)
    }

    fn reset_world(&mut self, seed: u64) {
        self.task.reset(seed);
        self.steps = 0;
        self.done = false;
    }

    fn observation(&self) -> Observation {
        Observation {
            state: self.task.state(),
            image: self.cfg.obs_image.then(|| self.render()),
            points: self.cfg.obs_points.map(|n| self.cloud(n)),
        }
    }

    /// Checks an action against the limits; returns it, clipped if so configured.
    pub fn check_action(&self, action: &[f32]) -> std::result::Result<Vec<f32>, SimError> {
        let task = self.cfg.task;
        if action.len() != self.spec.action_dim {
            return Err(SimError::ActionLen {
                task: task.name(),
                expected: self.spec.action_dim,
                found: action.len(),
                layout: task.action_layout(),
            });
        }
        let names = task.action_names();
        let mut out = action.to_vec();
        for (i, v) in out.iter_mut().enumerate() {
            let (low, high) = (self.spec.action_low[i], self.spec.action_high[i]);
            if !v.is_finite() {
                return Err(SimError::NonFinite {
                    dim: i,
                    name: names[i],
                    value: *v,
                });
            }
            if *v < low || *v > high {
                match self.cfg.on_bad_action {
                    OnBadAction::Reject => {
                        return Err(SimError::OutOfRange {
                            dim: i,
                            name: names[i],
                            value: *v,
                            low,
                            high,
                        })
                    }
                    OnBadAction::Clip => *v = v.clamp(low, high),
                }
            }
        }
        Ok(out)
    }

    /// One control step with a checked action (the inherent form of `RobotIo::act`).
    pub fn step(&mut self, action: &[f32]) -> std::result::Result<StepOutcome, SimError> {
        if self.done {
            return Err(SimError::EpisodeOver {
                max_steps: self.spec.max_steps,
            });
        }
        let a = self.check_action(action)?;
        self.task.step(&a);
        self.steps += 1;
        let success = self.task.success();
        self.done = success || self.steps >= self.spec.max_steps;
        Ok(StepOutcome {
            observation: self.observation(),
            reward: self.task.reward(),
            done: self.done,
            success,
            true_stage: Some(self.task.stage()),
        })
    }
}

impl RobotIo for SimEnv {
    fn spec(&self) -> &RobotSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        self.reset_world(seed);
        Ok(self.observation())
    }

    fn act(&mut self, action: &[f32]) -> Result<StepOutcome> {
        Ok(self.step(action)?)
    }

    fn safe_stop(&mut self) -> Result<()> {
        // Nothing moves between control steps in the simulator.
        Ok(())
    }
}
