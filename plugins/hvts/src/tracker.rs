//! Online stage tracking. The tracker keeps a buffer of recent frames and
//! states (oldest first), asks the stage oracle to classify every M control
//! steps **in the background** (a tokio runtime the tracker owns), and never
//! makes the control loop wait: a result is picked up by the first
//! `observe`/`decide` after it arrives. A classification still running at its
//! deadline is abandoned and the last stage stands; `max_failures` failures
//! in a row (errors, unusable replies, missed deadlines) switch to the safe
//! budget until the oracle answers again. Every such event is logged and
//! reported in the next decision's note.
use std::collections::VecDeque;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rand::Rng as _;
use serde::{Deserialize, Serialize};
use vadf_api::rng::{seeded, Rng};
use vadf_api::{
    Observation, Result, RgbFrame, StageBelief, StageOracle, StageQuery, StageTemplate,
};

use crate::error::HvtsError;

/// Tracker settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackerConfig {
    /// Classify every M control steps.
    pub every_m: usize,
    /// Frames/states kept for a classification.
    pub buffer_len: usize,
    /// Stages asked for per classification.
    pub top_k: usize,
    /// Top-1 must lead top-2 by this much to be taken outright; otherwise
    /// the stage is sampled among the top-k by probability.
    pub gap: f32,
    /// Milliseconds a classification may take before it is abandoned.
    pub deadline_ms: u64,
    /// Failures in a row that switch to the safe budget.
    pub max_failures: usize,
    /// Wait for each classification (up to the deadline) instead of running
    /// it in the background: deterministic, for evaluations with a fast local oracle.
    pub blocking: bool,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            every_m: 4,
            buffer_len: 8,
            top_k: 3,
            gap: 0.2,
            deadline_ms: 2000,
            max_failures: 3,
            blocking: false,
        }
    }
}

/// Counters of one episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TrackerStats {
    /// Classifications started.
    pub launched: usize,
    /// Classifications that gave a stage.
    pub answered: usize,
    /// Of those, decided by sampling among the top-k (gap not met).
    pub sampled: usize,
    /// Oracle errors and unusable beliefs.
    pub failed: usize,
    /// Classifications abandoned at the deadline.
    pub late: usize,
    /// Times the safe budget was switched on.
    pub safe_switches: usize,
}

/// What the tracker believes now.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Index of the current stage.
    pub stage: usize,
    /// The oracle failed too often: use the safe budget.
    pub safe: bool,
    /// What happened since the last decision, when not the normal path.
    pub note: Option<String>,
}

struct Pending {
    rx: mpsc::Receiver<Result<StageBelief>>,
    handle: tokio::task::JoinHandle<()>,
    started: Instant,
    step: usize,
}

/// The online stage tracker.
pub struct StageTracker {
    oracle: Arc<dyn StageOracle>,
    stages: Arc<Vec<StageTemplate>>,
    cfg: TrackerConfig,
    runtime: Option<tokio::runtime::Runtime>,
    frames: VecDeque<RgbFrame>,
    states: VecDeque<Vec<f32>>,
    last_step: usize,
    current: usize,
    pending: Option<Pending>,
    last_launch: Option<usize>,
    failures: usize,
    safe: bool,
    rng: Rng,
    notes: Vec<String>,
    stats: TrackerStats,
}

impl StageTracker {
    /// A tracker over `stages` (task order) classified by `oracle`.
    pub fn new(
        oracle: Arc<dyn StageOracle>,
        stages: Vec<StageTemplate>,
        cfg: TrackerConfig,
        seed: u64,
    ) -> Result<Self> {
        if stages.is_empty() {
            return Err(HvtsError::Input("the tracker needs at least one stage".into()).into());
        }
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("vadf-hvts-oracle")
            .enable_all()
            .build()
            .map_err(|e| HvtsError::Runtime(e.to_string()))?;
        let cfg = TrackerConfig {
            every_m: cfg.every_m.max(1),
            buffer_len: cfg.buffer_len.max(1),
            top_k: cfg.top_k.max(1),
            max_failures: cfg.max_failures.max(1),
            ..cfg
        };
        Ok(StageTracker {
            oracle,
            stages: Arc::new(stages),
            cfg,
            runtime: Some(runtime),
            frames: VecDeque::new(),
            states: VecDeque::new(),
            last_step: 0,
            current: 0,
            pending: None,
            last_launch: None,
            failures: 0,
            safe: false,
            rng: seeded(seed),
            notes: Vec::new(),
            stats: TrackerStats::default(),
        })
    }

    /// Starts an episode: empty buffers, first stage, no failures.
    pub fn reset(&mut self, seed: u64) {
        if let Some(p) = self.pending.take() {
            p.handle.abort();
        }
        self.frames.clear();
        self.states.clear();
        self.current = 0;
        self.last_launch = None;
        self.failures = 0;
        self.safe = false;
        self.rng = seeded(seed);
        self.notes.clear();
        self.stats = TrackerStats::default();
    }

    /// The stages, in task order.
    pub fn stages(&self) -> &[StageTemplate] {
        &self.stages
    }

    /// Index of the stage believed now.
    pub fn current(&self) -> usize {
        self.current
    }

    /// Failures in a row so far.
    pub fn failures(&self) -> usize {
        self.failures
    }

    /// Whether the safe budget is on.
    pub fn is_safe(&self) -> bool {
        self.safe
    }

    /// This episode's counters.
    pub fn stats(&self) -> TrackerStats {
        self.stats
    }

    /// Whether a classification is running.
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Records one control step's observation and starts a classification
    /// when one is due. Never waits (unless `blocking`).
    pub fn observe(&mut self, step: usize, obs: &Observation) {
        self.last_step = step;
        self.states.push_back(obs.state.clone());
        while self.states.len() > self.cfg.buffer_len {
            self.states.pop_front();
        }
        if let Some(f) = &obs.image {
            self.frames.push_back(f.clone());
            while self.frames.len() > self.cfg.buffer_len {
                self.frames.pop_front();
            }
        }
        self.poll();
        let due = self
            .last_launch
            .is_none_or(|l| step >= l + self.cfg.every_m);
        if due && self.pending.is_none() {
            self.launch(step);
            if self.cfg.blocking {
                self.wait();
            }
        }
    }

    /// The current belief, after picking up any finished classification.
    pub fn decide(&mut self) -> Decision {
        self.poll();
        let note = if self.notes.is_empty() {
            None
        } else {
            Some(std::mem::take(&mut self.notes).join("; "))
        };
        Decision {
            stage: self.current,
            safe: self.safe,
            note,
        }
    }

    fn launch(&mut self, step: usize) {
        let query = StageQuery {
            frames: self.frames.iter().cloned().collect(),
            states: self.states.iter().cloned().collect(),
            step,
            current_stage: Some(self.current),
        };
        let oracle = self.oracle.clone();
        let stages = self.stages.clone();
        let top_k = self.cfg.top_k;
        let (tx, rx) = mpsc::channel();
        let rt = self
            .runtime
            .as_ref()
            .expect("runtime lives as long as the tracker");
        let handle = rt.spawn(async move {
            let r = oracle.classify(&stages, &query, top_k).await;
            let _ = tx.send(r);
        });
        self.pending = Some(Pending {
            rx,
            handle,
            started: Instant::now(),
            step,
        });
        self.last_launch = Some(step);
        self.stats.launched += 1;
    }

    fn wait(&mut self) {
        let Some(p) = &self.pending else { return };
        let left = Duration::from_millis(self.cfg.deadline_ms).saturating_sub(p.started.elapsed());
        match p.rx.recv_timeout(left) {
            Ok(r) => {
                self.pending = None;
                self.settle(r);
            }
            Err(_) => self.poll(),
        }
    }

    fn poll(&mut self) {
        let Some(p) = &self.pending else { return };
        match p.rx.try_recv() {
            Ok(r) => {
                self.pending = None;
                self.settle(r);
            }
            Err(mpsc::TryRecvError::Empty) => {
                let elapsed = p.started.elapsed();
                if elapsed >= Duration::from_millis(self.cfg.deadline_ms) {
                    let p = self.pending.take().expect("checked");
                    p.handle.abort();
                    self.stats.late += 1;
                    let msg = format!(
                        "stage oracle {} missed the {} ms deadline (classification started at step {}); stage `{}` stands",
                        self.oracle.describe(),
                        self.cfg.deadline_ms,
                        p.step,
                        self.stages[self.current].name
                    );
                    self.fail(msg);
                }
            }
            Err(mpsc::TryRecvError::Disconnected) => {
                self.pending = None;
                self.stats.failed += 1;
                self.fail(format!(
                    "stage oracle {} ended without an answer (panicked?); stage `{}` stands",
                    self.oracle.describe(),
                    self.stages[self.current].name
                ));
            }
        }
    }

    fn settle(&mut self, r: Result<StageBelief>) {
        match r {
            Ok(b) => match self.choose(&b) {
                Ok(()) => {}
                Err(msg) => {
                    self.stats.failed += 1;
                    self.fail(msg);
                }
            },
            Err(e) => {
                self.stats.failed += 1;
                self.fail(format!(
                    "stage oracle {} failed: {e}; stage `{}` stands",
                    self.oracle.describe(),
                    self.stages[self.current].name
                ));
            }
        }
    }

    /// The confidence-gap rule on a belief: take top-1 when it leads top-2 by
    /// at least `gap`, else sample among the top-k by probability.
    fn choose(&mut self, b: &StageBelief) -> std::result::Result<(), String> {
        let mut ranked: Vec<(usize, f32)> = Vec::new();
        for (name, p) in &b.ranked {
            match self.stages.iter().position(|s| &s.name == name) {
                Some(i) if p.is_finite() && *p >= 0.0 => ranked.push((i, *p)),
                Some(_) => {
                    tracing::warn!(target: "vadf::hvts", "ignored probability {p} for stage `{name}`")
                }
                None => {
                    tracing::warn!(target: "vadf::hvts", "oracle named an unknown stage `{name}`; ignored")
                }
            }
        }
        ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
        ranked.truncate(self.cfg.top_k);
        if ranked.is_empty() {
            return Err(format!(
                "stage oracle {} gave no usable stage; stage `{}` stands",
                self.oracle.describe(),
                self.stages[self.current].name
            ));
        }
        let previous = self.current;
        let lead = ranked[0].1 - ranked.get(1).map(|r| r.1).unwrap_or(0.0);
        let chosen = if ranked.len() == 1 || lead >= self.cfg.gap {
            ranked[0].0
        } else {
            let total: f32 = ranked.iter().map(|r| r.1).sum();
            let pick = if total > 0.0 {
                let mut u = self.rng.random::<f32>() * total;
                let mut pick = ranked[ranked.len() - 1].0;
                for (i, p) in &ranked {
                    if u < *p {
                        pick = *i;
                        break;
                    }
                    u -= p;
                }
                pick
            } else {
                ranked[self.rng.random_range(0..ranked.len())].0
            };
            self.stats.sampled += 1;
            let desc: Vec<String> = ranked
                .iter()
                .map(|(i, p)| format!("{} {:.2}", self.stages[*i].name, p))
                .collect();
            self.notes.push(format!(
                "top-1 led by {lead:.2} < gap {}; sampled `{}` among [{}]",
                self.cfg.gap,
                self.stages[pick].name,
                desc.join(", ")
            ));
            pick
        };
        self.current = chosen;
        self.stats.answered += 1;
        if self.safe {
            self.safe = false;
            let msg = format!(
                "stage oracle answered again after {} failures; leaving the safe budget",
                self.failures
            );
            tracing::info!(target: "vadf::hvts", "{msg}");
            self.notes.push(msg);
        }
        self.failures = 0;
        if chosen != previous {
            tracing::debug!(
                target: "vadf::hvts",
                "stage {} → {} at step {}",
                self.stages[previous].name,
                self.stages[chosen].name,
                self.last_step
            );
        }
        Ok(())
    }

    fn fail(&mut self, msg: String) {
        self.failures += 1;
        tracing::warn!(
            target: "vadf::hvts",
            "{msg} (failure {} in a row, safe budget after {})",
            self.failures,
            self.cfg.max_failures
        );
        self.notes.push(msg);
        if self.failures >= self.cfg.max_failures && !self.safe {
            self.safe = true;
            self.stats.safe_switches += 1;
            let msg = format!(
                "{} stage-oracle failures in a row: switching to the safe budget (max N_d, min N_a) until it answers again",
                self.failures
            );
            tracing::warn!(target: "vadf::hvts", "{msg}");
            self.notes.push(msg);
        }
    }
}

impl Drop for StageTracker {
    fn drop(&mut self) {
        if let Some(p) = self.pending.take() {
            p.handle.abort();
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}
