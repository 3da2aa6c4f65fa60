//! Episode storage: the buffer every `Dataset` fills.
use serde::{Deserialize, Serialize};

use crate::{PointCloud, Result, RgbFrame, VadfError};

/// Episodes of (observation, action) in one flat buffer, like DP's ReplayBuffer.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct EpisodeBuffer {
    /// State size per step.
    pub state_dim: usize,
    /// Action size per step.
    pub action_dim: usize,
    /// `len * state_dim` values, row-major.
    pub state: Vec<f32>,
    /// `len * action_dim` values, row-major.
    pub action: Vec<f32>,
    /// Exclusive end index of each episode, increasing (DP's `meta/episode_ends`).
    pub episode_ends: Vec<usize>,
    /// One frame per step, when the data has images.
    #[serde(default)]
    pub frames: Option<Vec<RgbFrame>>,
    /// One cloud per step, when the data has point clouds.
    #[serde(default)]
    pub points: Option<Vec<PointCloud>>,
    /// What is known about each episode (`"clean"`, `"noisy"`, ...), one per
    /// episode, or empty when nothing is: a generator's ground truth that
    /// reports group episode weights by (never an input of training).
    #[serde(default)]
    pub episode_labels: Vec<String>,
}

impl EpisodeBuffer {
    /// Total steps over all episodes.
    pub fn len(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    /// Whether there are no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of episodes.
    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// Step range of episode `i`.
    pub fn episode_range(&self, i: usize) -> std::ops::Range<usize> {
        let start = if i == 0 { 0 } else { self.episode_ends[i - 1] };
        start..self.episode_ends[i]
    }

    /// State row of step `t`.
    pub fn state_row(&self, t: usize) -> &[f32] {
        &self.state[t * self.state_dim..(t + 1) * self.state_dim]
    }

    /// Action row of step `t`.
    pub fn action_row(&self, t: usize) -> &[f32] {
        &self.action[t * self.action_dim..(t + 1) * self.action_dim]
    }

    /// Appends one episode given as rows.
    pub fn push_episode(&mut self, states: &[Vec<f32>], actions: &[Vec<f32>]) -> Result<()> {
        if states.len() != actions.len() || states.is_empty() {
            return Err(VadfError::invalid(
                "episode",
                format!(
                    "{} states and {} actions; need the same non-zero count",
                    states.len(),
                    actions.len()
                ),
            ));
        }
        for (s, a) in states.iter().zip(actions) {
            if s.len() != self.state_dim || a.len() != self.action_dim {
                return Err(VadfError::shape(
                    "episode row",
                    format!("state {} / action {}", self.state_dim, self.action_dim),
                    format!("state {} / action {}", s.len(), a.len()),
                ));
            }
            self.state.extend_from_slice(s);
            self.action.extend_from_slice(a);
        }
        self.episode_ends.push(self.len() + states.len());
        Ok(())
    }

    /// Checks that every array agrees with `episode_ends`.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        if self.episode_ends.windows(2).any(|w| w[1] <= w[0])
            || self.episode_ends.first() == Some(&0)
        {
            return Err(VadfError::invalid(
                "episode_ends",
                "must be strictly increasing and start above 0 (no empty episodes)",
            ));
        }
        if self.state.len() != n * self.state_dim {
            return Err(VadfError::shape(
                "state",
                format!("[{n}, {}] from episode_ends", self.state_dim),
                format!("{} values", self.state.len()),
            ));
        }
        if self.action.len() != n * self.action_dim {
            return Err(VadfError::shape(
                "action",
                format!("[{n}, {}] from episode_ends", self.action_dim),
                format!("{} values", self.action.len()),
            ));
        }
        if let Some(f) = &self.frames {
            if f.len() != n {
                return Err(VadfError::shape(
                    "frames",
                    format!("{n} frames"),
                    format!("{}", f.len()),
                ));
            }
        }
        if !self.episode_labels.is_empty() && self.episode_labels.len() != self.n_episodes() {
            return Err(VadfError::shape(
                "episode_labels",
                format!("none or one per episode ({})", self.n_episodes()),
                format!("{}", self.episode_labels.len()),
            ));
        }
        if let Some(p) = &self.points {
            if p.len() != n {
                return Err(VadfError::shape(
                    "points",
                    format!("{n} clouds"),
                    format!("{}", p.len()),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::fixtures::counting_episodes as buffer;

    #[test]
    fn validate_catches_inconsistency() {
        let mut b = buffer(&[3]);
        b.episode_ends = vec![4];
        assert!(b.validate().is_err());
        let mut b = buffer(&[3, 2]);
        b.episode_labels = vec!["clean".into()];
        assert!(b.validate().is_err(), "one label for two episodes");
        b.episode_labels.push("noisy".into());
        b.validate().unwrap();
    }
}
