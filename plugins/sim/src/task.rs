//! The task list: names, layouts and the constructors of each task and its expert.
use std::fmt;
use std::str::FromStr;

use serde::Deserialize;
use vadf_api::rng::Rng;
use vadf_api::{PointCloud, RgbFrame};

use crate::world::{Expert, Task};
use crate::{cloud, pick_place, push, SimError};

/// The built-in tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    /// Reach, grasp, carry around a wall (two routes), place in a zone, retract.
    PickPlace,
    /// Push a puck into a goal circle with a disc pusher, then back away.
    Push,
}

impl TaskKind {
    /// Every task.
    pub const ALL: [TaskKind; 2] = [TaskKind::PickPlace, TaskKind::Push];

    /// The config name (`pick-place`, `push`).
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::PickPlace => "pick-place",
            TaskKind::Push => "push",
        }
    }

    /// Comma-separated valid names, for messages.
    pub fn valid_names() -> String {
        TaskKind::ALL.map(|t| t.name()).join(", ")
    }

    /// One-sentence instruction (what an oracle is told).
    pub fn instruction(self) -> &'static str {
        match self {
            TaskKind::PickPlace => {
                "pick up the orange disc, carry it around the grey wall and place it in the green zone, then move the gripper away"
            }
            TaskKind::Push => {
                "push the orange puck into the green goal circle with the blue pusher, then move the pusher away"
            }
        }
    }

    /// Stage names in task order; `StepOutcome::true_stage` indexes this.
    pub fn stage_names(self) -> &'static [&'static str] {
        match self {
            TaskKind::PickPlace => &pick_place::STAGES,
            TaskKind::Push => &push::STAGES,
        }
    }

    /// Name of each action dimension.
    pub fn action_names(self) -> &'static [&'static str] {
        match self {
            TaskKind::PickPlace => &["target_x", "target_y", "gripper_close"],
            TaskKind::Push => &["target_x", "target_y"],
        }
    }

    /// Name of each state dimension.
    pub fn state_names(self) -> &'static [&'static str] {
        match self {
            TaskKind::PickPlace => &[
                "gripper_x",
                "gripper_y",
                "gripper_closure",
                "holding",
                "object_x",
                "object_y",
                "zone_x",
                "zone_y",
            ],
            TaskKind::Push => &[
                "pusher_x", "pusher_y", "puck_x", "puck_y", "goal_x", "goal_y",
            ],
        }
    }

    /// The action layout in one line, for messages.
    pub fn action_layout(self) -> &'static str {
        match self {
            TaskKind::PickPlace => "[target_x, target_y, gripper_close]",
            TaskKind::Push => "[target_x, target_y]",
        }
    }

    /// State vector size.
    pub fn state_dim(self) -> usize {
        match self {
            TaskKind::PickPlace => pick_place::STATE_DIM,
            TaskKind::Push => push::STATE_DIM,
        }
    }

    /// Action vector size.
    pub fn action_dim(self) -> usize {
        match self {
            TaskKind::PickPlace => pick_place::ACTION_DIM,
            TaskKind::Push => push::ACTION_DIM,
        }
    }

    /// Lower and upper action limits (target xy in `[0, 1]`, gripper command in `[0, 1]`).
    pub fn action_limits(self) -> (Vec<f32>, Vec<f32>) {
        let d = self.action_dim();
        (vec![0.0; d], vec![1.0; d])
    }

    /// Default episode step limit.
    pub fn default_max_steps(self) -> usize {
        300
    }

    pub(crate) fn make(self, tolerance_scale: f32) -> Box<dyn Task> {
        match self {
            TaskKind::PickPlace => Box::new(pick_place::PickPlace::new(
                pick_place::Tolerances::scaled(tolerance_scale),
            )),
            TaskKind::Push => Box::new(push::Push::new(tolerance_scale)),
        }
    }

    /// The scripted expert of this task for one episode (`rng` draws its
    /// per-episode choices: route, speed; `recovery` is the chance that a
    /// pick-place episode shows a missed grasp and its recovery, unused by push).
    pub fn expert(self, rng: &mut Rng, recovery: f32) -> Box<dyn Expert> {
        match self {
            TaskKind::PickPlace => Box::new(pick_place::PickPlaceExpert::new(rng, recovery)),
            TaskKind::Push => Box::new(push::PushExpert::new(rng)),
        }
    }

    /// Renders a state vector of this task as a top-down RGB frame.
    pub fn render_state(
        self,
        state: &[f32],
        width: u32,
        height: u32,
    ) -> Result<RgbFrame, SimError> {
        if state.len() != self.state_dim() {
            return Err(SimError::StateLen {
                task: self.name(),
                expected: self.state_dim(),
                found: state.len(),
            });
        }
        Ok(match self {
            TaskKind::PickPlace => pick_place::render_state(state, width, height),
            TaskKind::Push => push::render_state(state, width, height),
        })
    }

    /// The point cloud of a state vector: `n` points on the scene's top
    /// faces, `z` their height ([`crate::cloud`]).
    pub fn cloud_state(self, state: &[f32], n: usize) -> Result<PointCloud, SimError> {
        if state.len() != self.state_dim() {
            return Err(SimError::StateLen {
                task: self.name(),
                expected: self.state_dim(),
                found: state.len(),
            });
        }
        Ok(cloud::sample(&self.solids(state), n))
    }

    /// The solids of a state vector of this task's width.
    pub(crate) fn solids(self, state: &[f32]) -> Vec<cloud::Solid> {
        match self {
            TaskKind::PickPlace => pick_place::solids_state(state),
            TaskKind::Push => push::solids_state(state),
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskKind {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        TaskKind::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| SimError::UnknownTask {
                name: s.to_string(),
                valid: TaskKind::valid_names(),
            })
    }
}
