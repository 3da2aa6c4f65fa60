//! One run of an arm: its config text, training with the samplers wrapped in
//! the timing probe and a checkpoint every M steps, the π(k) heat map, and
//! every checkpoint evaluated with each of the config's `[eval]` variants
//! (the fixed DDPM and DDIM schedules) on the same reset seeds.
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};
use vadf_runtime::trainer::{self, outputs, RunSpec, TrainSummary};
use vadf_runtime::Composition;

use super::arms::Arm;
use super::labels::{compare, LabelComparison};
use super::probe::{Probe, TimedEpisodes, TimedTimesteps};
use crate::bench::stats::median;

/// Successes of one schedule at one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Success {
    /// Training step of the checkpoint.
    pub step: usize,
    /// The `[eval]` variant's label.
    pub schedule: String,
    /// Episodes that succeeded.
    pub successes: usize,
    /// Episodes run.
    pub episodes: usize,
}

impl Success {
    /// Success rate.
    pub fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// One training run of an arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// Run seed.
    pub seed: u64,
    /// Position in the run sequence (0 = first run of the bench).
    pub order: usize,
    /// `(step, validation loss)`.
    pub val_losses: Vec<(usize, f64)>,
    /// Validation loss at the step budget.
    pub final_val_loss: f64,
    /// Every checkpoint × schedule (empty for runs trained without evaluation).
    pub success: Vec<Success>,
    /// Training steps the probe timed (all of them).
    pub timed_steps: usize,
    /// Median step wall time, ms.
    pub median_step_ms: f64,
    /// Mean time inside the samplers per step, ms.
    pub mean_sampler_ms: f64,
    /// Entropy of π(k) at the end, nats (ln K is uniform).
    pub final_sampler_entropy: f64,
    /// Largest π(k) at the end × K (1 is uniform).
    pub final_pi_peak: f64,
    /// Min / max trajectory weight at the end (`None` for `uniform` episodes).
    pub trajectory_weight_range: Option<(f32, f32)>,
    /// The data set's labelled episode groups against its clean ones, at the
    /// end (re-weighting runs on labelled data only).
    #[serde(default)]
    pub label_weights: Vec<LabelComparison>,
    /// Held-out episodes (identical across arms for a seed).
    pub val_episodes: Vec<usize>,
    /// Training wall time, s.
    pub train_s: f64,
    /// Evaluation wall time, s.
    pub eval_s: f64,
    /// The run folder (`pi_heatmap.svg`, `summary.json`, `checkpoints/`).
    pub dir: PathBuf,
}

impl RunResult {
    /// This run's `(step, rate)` for one schedule, in step order.
    pub fn curve(&self, schedule: &str) -> Vec<(usize, f64)> {
        self.success
            .iter()
            .filter(|s| s.schedule == schedule)
            .map(|s| (s.step, s.rate()))
            .collect()
    }
}

fn toml_err(e: impl std::fmt::Display) -> VadfError {
    VadfError::invalid("config", e.to_string())
}

/// What a run changes in the config besides the arm's samplers.
#[derive(Debug, Clone, Copy)]
pub struct RunSettings {
    /// Run seed.
    pub seed: u64,
    /// `train.steps` (`None`: the config's).
    pub steps: Option<usize>,
    /// `train.checkpoint_every` (M; 0: only the last).
    pub checkpoint_every: usize,
    /// `[eval] episodes` (`None`: the config's).
    pub episodes: Option<usize>,
}

/// The config text of one run: `seed`, `train.steps`,
/// `train.checkpoint_every`, `[eval] episodes` and the arm's two sampler tables.
pub fn arm_source(source: &str, arm: &Arm, s: RunSettings) -> Result<String> {
    let mut t: toml::Table = toml::from_str(source).map_err(toml_err)?;
    t.insert("seed".into(), toml::Value::Integer(s.seed as i64));
    let table = |t: &mut toml::Table, key: &str| -> Result<toml::Table> {
        match t.remove(key) {
            None => Ok(toml::Table::new()),
            Some(toml::Value::Table(x)) => Ok(x),
            Some(_) => Err(VadfError::invalid(key, "must be a table")),
        }
    };
    let mut train = table(&mut t, "train")?;
    if let Some(n) = s.steps {
        train.insert("steps".into(), (n as i64).into());
    }
    train.insert(
        "checkpoint_every".into(),
        (s.checkpoint_every as i64).into(),
    );
    train.insert("progress".into(), false.into());
    train.insert("timestep_sampler".into(), arm.timestep.clone().into());
    train.insert("episode_sampler".into(), arm.episode.clone().into());
    t.insert("train".into(), train.into());
    if let Some(n) = s.episodes {
        let mut eval = table(&mut t, "eval")?;
        eval.insert("episodes".into(), (n as i64).into());
        t.insert("eval".into(), eval.into());
    }
    toml::to_string(&t).map_err(toml_err)
}

/// A run's folder under the bench's output folder: `runs/<arm>/seed-<seed>`.
pub fn run_dir(arm: &str, seed: u64) -> PathBuf {
    Path::new("runs").join(arm).join(format!("seed-{seed}"))
}

/// One run's config, loading the plugin libraries the base config was allowed.
pub fn compose(base: &Composition, text: &str) -> Result<Composition> {
    let mut c = Composition::from_str(&base.file, text)?;
    c.load_plugins(&base.allowed)?;
    Ok(c)
}

/// The checkpoints a run of `steps` with `every` writes: `(step, dir)`.
fn checkpoints(dir: &Path, steps: usize, every: usize) -> Vec<(usize, PathBuf)> {
    let root = dir.join(outputs::CHECKPOINTS);
    let mut v: Vec<(usize, PathBuf)> = (1..)
        .map(|i| i * every.max(1))
        .take_while(|&s| every > 0 && s < steps)
        .map(|s| (s, root.join(format!("step_{s:08}"))))
        .collect();
    v.push((steps, root.join("last")));
    v
}

/// Trains `comp` into `dir` (emptied first) with the probe, writes its
/// training plots (`pi_heatmap.svg`, …), then evaluates every checkpoint
/// when `evaluate`.
pub fn train_and_evaluate(
    comp: &Composition,
    dir: &Path,
    seed: u64,
    order: usize,
    evaluate: bool,
) -> Result<RunResult> {
    let (mut parts, opts) = vadf_runtime::train::train_parts(comp)?;
    let probe: Probe = Default::default();
    parts.timestep_sampler = Box::new(TimedTimesteps {
        inner: parts.timestep_sampler,
        probe: probe.clone(),
    });
    parts.episode_sampler = Box::new(TimedEpisodes {
        inner: parts.episode_sampler,
        probe: probe.clone(),
    });
    let _ = std::fs::remove_dir_all(dir);
    let spec = RunSpec {
        run_dir: dir.to_path_buf(),
        config_toml: vadf_runtime::train::resolved_config(comp)?,
        resume: None,
    };
    let t0 = Instant::now();
    let (summary, parts) = trainer::train(parts, opts.clone(), spec)?;
    let train_s = t0.elapsed().as_secs_f64();
    let pi = parts.timestep_sampler.distribution();
    drop(parts);
    crate::report::plots::write_plots(dir, &summary)?;
    let t1 = Instant::now();
    let success = if evaluate {
        evaluate_checkpoints(comp, &checkpoints(dir, opts.steps, opts.checkpoint_every))?
    } else {
        Vec::new()
    };
    let p = probe
        .lock()
        .map(|p| p.clone())
        .map_err(|_| VadfError::invalid("bench probe", "poisoned lock"))?;
    Ok(RunResult {
        seed,
        order,
        final_val_loss: summary.final_val_loss.unwrap_or(f64::NAN),
        success,
        timed_steps: p.step_ms.len(),
        median_step_ms: median(&p.step_ms),
        mean_sampler_ms: p.sampler_ms.iter().sum::<f64>() / p.sampler_ms.len().max(1) as f64,
        final_sampler_entropy: vadf_aln::timestep::distribution_entropy(&pi),
        final_pi_peak: pi.iter().fold(0f32, |a, &b| a.max(b)) as f64 * pi.len() as f64,
        trajectory_weight_range: weight_range(comp, &summary),
        label_weights: match weight_range(comp, &summary) {
            Some(_) => compare(&summary.weights_by_label()),
            None => Vec::new(),
        },
        val_episodes: summary.val_episodes.clone(),
        val_losses: summary.val_losses,
        train_s,
        eval_s: t1.elapsed().as_secs_f64(),
        dir: dir.to_path_buf(),
    })
}

/// Every `(step, checkpoint)` evaluated with each `[eval]` variant.
fn evaluate_checkpoints(comp: &Composition, ckpts: &[(usize, PathBuf)]) -> Result<Vec<Success>> {
    let mut out = Vec::new();
    for (step, ckpt) in ckpts {
        for v in vadf_runtime::eval::evaluate(comp, ckpt, |_, _| {})? {
            out.push(Success {
                step: *step,
                schedule: v.summary.label.clone(),
                successes: v.summary.successes,
                episodes: v.summary.episodes,
            });
        }
    }
    Ok(out)
}

/// Min / max trajectory weight of a re-weighting episode sampler (`None` for
/// `uniform`, whose weights are window shares).
fn weight_range(comp: &Composition, s: &TrainSummary) -> Option<(f32, f32)> {
    let kind = comp
        .table("train")
        .and_then(|t| t.get("episode_sampler"))
        .and_then(|t| t.get("kind"))
        .and_then(|k| k.as_str());
    let w = &s.trajectory_weights;
    (kind != Some("uniform") && !w.is_empty()).then(|| {
        (
            w.iter().copied().fold(f32::INFINITY, f32::min),
            w.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::aln::arms::ArmBase;

    #[test]
    fn arm_sources_differ_only_in_the_samplers() {
        let src =
            "seed = 3\n[noise]\nkind = \"ddpm\"\nnum_train_timesteps = 50\n[train]\nsteps = 9\n\
                   [train.timestep_sampler]\nkind = \"aln\"\n[eval]\nepisodes = 4\n";
        let base = ArmBase::of(&toml::from_str(src).unwrap());
        let s = RunSettings {
            seed: 7,
            steps: Some(5),
            checkpoint_every: 2,
            episodes: Some(3),
        };
        let parse = |name: &str| -> toml::Table {
            let arm = base.arm(name, None).unwrap();
            toml::from_str(&arm_source(src, &arm, s).unwrap()).unwrap()
        };
        let (mut u, mut a) = (parse("uniform"), parse("aln-sum+rw"));
        assert_eq!(u["seed"].as_integer(), Some(7));
        assert_eq!(u["train"]["steps"].as_integer(), Some(5));
        assert_eq!(u["train"]["checkpoint_every"].as_integer(), Some(2));
        assert_eq!(u["eval"]["episodes"].as_integer(), Some(3));
        assert_eq!(
            a["train"]["episode_sampler"]["kind"].as_str(),
            Some("aln-reweight")
        );
        for t in [&mut u, &mut a] {
            let tr = t["train"].as_table_mut().unwrap();
            tr.remove("timestep_sampler");
            tr.remove("episode_sampler");
        }
        assert_eq!(u, a);
    }

    #[test]
    fn checkpoints_are_every_m_steps_and_the_last() {
        let d = Path::new("r");
        let steps: Vec<usize> = checkpoints(d, 10, 4).iter().map(|c| c.0).collect();
        assert_eq!(steps, [4, 8, 10]);
        let c = checkpoints(d, 8, 4);
        assert_eq!(c.iter().map(|c| c.0).collect::<Vec<_>>(), [4, 8]);
        assert!(c[0].1.ends_with("checkpoints/step_00000004") && c[1].1.ends_with("last"));
        assert_eq!(checkpoints(d, 8, 0).len(), 1);
    }
}
