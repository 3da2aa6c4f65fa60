//! `vadf bench train CONFIG`: the trainer's step against Diffusion Policy's
//! training step in PyTorch eager (tools/bench_torch_train.py), measured
//! side by side in one run: the same network and initial weights, the same
//! demonstrations, batch, optimiser settings, LR schedule, EMA and gradient
//! clipping, the same intra-op threads. Timesteps are uniform on both sides
//! (the config's ALN samplers are replaced by the uniform ones); windows are
//! drawn as each side does it (vadf: an episode, then a window in it; DP:
//! any window), the same work per step.
//! The sides alternate for several rounds (vadf's steps, then a PyTorch
//! run), so a machine whose speed drifts over minutes shows as a spread of
//! per-round ratios rather than as one lucky or unlucky ratio.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Tensor;
use vadf_api::{EpisodeBuffer, Result, VadfError};
use vadf_runtime::trainer::{RunSpec, TrainOptions, Trainer};
use vadf_runtime::Composition;

use super::denoiser::{run_torch_side, tempfile_dir, write_torch_script};
use super::stats::median;
use crate::cli::inspect::sorted_variables;

/// Random episodes stand in for a config without `[dataset]`.
pub const SYNTHETIC_EPISODES: usize = 20;
/// Steps per random episode.
pub const SYNTHETIC_LEN: usize = 200;

/// One side's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepTimes {
    /// Median step time, ms.
    pub step_ms: f64,
    /// Mean step time, ms.
    pub mean_ms: f64,
    /// Training samples per second at the median step time.
    pub samples_per_s: f64,
    /// Peak resident memory of the process, MiB.
    pub rss_mib: f64,
    /// Loss of the first timed step.
    pub loss_first: f64,
    /// Loss of the last timed step.
    pub loss_last: f64,
}

/// The result of `vadf bench train`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainBench {
    /// Backbone plugin.
    pub backbone: String,
    /// Batch size.
    pub batch: usize,
    /// Untimed steps per side.
    pub warmup: usize,
    /// Timed steps per side and round.
    pub steps: usize,
    /// Rounds (vadf's steps, then PyTorch's).
    pub rounds: usize,
    /// Intra-op threads of both sides.
    pub threads: i32,
    /// Where the demonstrations came from.
    pub data: String,
    /// This trainer.
    pub rust: StepTimes,
    /// PyTorch (its version line and figures), or why it was skipped.
    pub torch: std::result::Result<(String, StepTimes), String>,
    /// vadf's median step time / PyTorch's, per round.
    pub ratios: Vec<f64>,
}

impl TrainBench {
    /// The table: quantity, vadf, PyTorch, ratio.
    pub fn table(&self) -> String {
        let t = self.torch.as_ref().ok().map(|(_, t)| t);
        let row = |name: &str, ours: f64, theirs: Option<f64>, prec: usize| {
            let (tv, r) = match theirs {
                Some(x) => (format!("{x:.prec$}"), format!("{:.2}x", ours / x)),
                None => ("-".into(), "-".into()),
            };
            format!("{name:<20} {ours:>12.prec$} {tv:>12} {r:>8}\n")
        };
        let mut s = format!("{:<20} {:>12} {:>12} {:>8}\n", "", "vadf", "torch", "ratio");
        s += &row(
            "step ms (median)",
            self.rust.step_ms,
            t.map(|t| t.step_ms),
            1,
        );
        s += &row("step ms (mean)", self.rust.mean_ms, t.map(|t| t.mean_ms), 1);
        s += &row(
            "samples/s",
            self.rust.samples_per_s,
            t.map(|t| t.samples_per_s),
            1,
        );
        s += &row("peak RSS MiB", self.rust.rss_mib, t.map(|t| t.rss_mib), 0);
        s += &row(
            "loss, first timed",
            self.rust.loss_first,
            t.map(|t| t.loss_first),
            4,
        );
        s += &row(
            "loss, last timed",
            self.rust.loss_last,
            t.map(|t| t.loss_last),
            4,
        );
        s += &self.ratio_line();
        s
    }

    /// The per-round ratios, their median and range (empty without PyTorch).
    fn ratio_line(&self) -> String {
        if self.ratios.is_empty() {
            return String::new();
        }
        let r: Vec<String> = self.ratios.iter().map(|r| format!("{r:.2}x")).collect();
        let lo = self.ratios.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = self.ratios.iter().cloned().fold(0.0, f64::max);
        format!(
            "step ratio per round: {} (median {:.2}x, range [{lo:.2}, {hi:.2}])\n",
            r.join(", "),
            median(&self.ratios)
        )
    }
}

/// [`SYNTHETIC_EPISODES`] random episodes of the policy's shapes (standard
/// normal, torch's generator seeded with the run seed).
fn synthetic(comp: &Composition) -> Result<EpisodeBuffer> {
    let p = &comp.config.policy;
    tch::manual_seed(comp.config.seed as i64);
    let n = (SYNTHETIC_EPISODES * SYNTHETIC_LEN) as i64;
    // a policy that picks `state_indices` reads a row wide enough for them
    let s = p
        .state_indices
        .as_ref()
        .and_then(|ix| ix.iter().max().map(|&m| m + 1))
        .unwrap_or(p.state_dim);
    let a = p.action_dim;
    let normal = |k: usize| -> Result<Vec<f32>> {
        Ok(Vec::<f32>::try_from(&Tensor::randn(
            [n * k as i64],
            tch::kind::FLOAT_CPU,
        ))?)
    };
    Ok(EpisodeBuffer {
        state_dim: s,
        action_dim: a,
        state: normal(s)?,
        action: normal(a)?,
        episode_ends: (1..=SYNTHETIC_EPISODES)
            .map(|e| e * SYNTHETIC_LEN)
            .collect(),
        ..Default::default()
    })
}

/// Peak resident memory of this process (`VmHWM`), MiB.
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// How the PyTorch side runs: the interpreter, the script (`None`: the
/// built-in copy), the step counts and the threads.
pub struct TorchTrainSide<'a> {
    /// Python with torch.
    pub python: &'a Path,
    /// The script, `None` for the built-in tools/bench_torch_train.py.
    pub script: Option<&'a Path>,
}

/// For each of `rounds`: `steps` timed training steps of the config (after
/// `warmup` untimed ones in the first round), then a PyTorch run of
/// `warmup` + `steps` steps.
pub fn bench_train(
    comp: &Composition,
    steps: usize,
    warmup: usize,
    rounds: usize,
    side: &TorchTrainSide,
) -> Result<TrainBench> {
    let (steps, rounds) = (steps.max(1), rounds.max(1));
    let (data, what) = match comp.table("dataset") {
        Some(t) => {
            let ds = comp.registry.build_dataset(&comp.context("dataset")?, t)?;
            (ds.load()?, ds.describe())
        }
        None => (
            synthetic(comp)?,
            format!(
                "{SYNTHETIC_EPISODES} random episodes of {SYNTHETIC_LEN} steps (the config has no [dataset])"
            ),
        ),
    };
    let (mut parts, opts) = vadf_runtime::train::train_parts_on(comp, data.clone(), &what)?;
    let backbone = comp
        .context("backbone")?
        .kind_of(comp.require("backbone", "training")?)?;
    let uniform = |k: Option<usize>| {
        let mut t = toml::Table::new();
        t.insert("kind".into(), toml::Value::String("uniform".into()));
        if let Some(k) = k {
            t.insert("num_train_timesteps".into(), toml::Value::Integer(k as i64));
        }
        t
    };
    let k = parts.noise.num_train_timesteps();
    parts.timestep_sampler = comp
        .registry
        .build_timestep_sampler(&comp.context("train.timestep_sampler")?, &uniform(Some(k)))?;
    parts.episode_sampler = comp
        .registry
        .build_episode_sampler(&comp.context("train.episode_sampler")?, &uniform(None))?;
    let dir = tempfile_dir().map_err(|e| VadfError::io(std::env::temp_dir(), e))?;
    let weights = dir.join("weights.safetensors");
    Tensor::write_safetensors(&sorted_variables(parts.denoiser.as_ref()), &weights)?;
    let threads = tch::get_num_threads();
    let run = RunSpec {
        run_dir: dir.join("run"),
        ..Default::default()
    };
    let mut trainer = Trainer::new(parts, opts.clone(), run)?;
    for _ in 0..warmup {
        trainer.train_step()?;
    }
    let image = comp.config.policy.image_size.is_some();
    let mut skipped = (backbone != "dp-unet" || image).then(|| {
        format!(
            "the PyTorch side trains DP's low-dim ConditionalUnet1D only; this is `{backbone}`{}",
            if image { " with images" } else { "" }
        )
    });
    let spec = TorchSpec {
        comp,
        data: &data,
        opts: &opts,
        dir: &dir,
        weights: &weights,
        steps,
        warmup,
        threads,
    };
    let (mut ours, mut theirs, mut about) = (Vec::new(), Vec::new(), String::new());
    for _ in 0..rounds {
        let (mut times, mut losses) = (Vec::with_capacity(steps), Vec::with_capacity(steps));
        for _ in 0..steps {
            let t0 = std::time::Instant::now();
            losses.push(trainer.train_step()?.loss);
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        ours.push(step_times(&times, &losses, opts.batch_size, peak_rss_mib()));
        if skipped.is_none() {
            match torch_side(&spec, side) {
                Ok((a, t)) => {
                    about = a;
                    theirs.push(t);
                }
                Err(e) => skipped = Some(e),
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    let ratios = match &skipped {
        None => ours
            .iter()
            .zip(&theirs)
            .map(|(o, t)| o.step_ms / t.step_ms)
            .collect(),
        Some(_) => Vec::new(),
    };
    Ok(TrainBench {
        backbone,
        batch: opts.batch_size,
        warmup,
        steps,
        rounds,
        threads,
        data: what,
        rust: pooled(&ours),
        torch: match skipped {
            Some(why) => Err(why),
            None => Ok((about, pooled(&theirs))),
        },
        ratios,
    })
}

/// Rounds pooled: the median of their medians, means and rates, the
/// largest RSS, the first round's first loss and the last round's last.
fn pooled(rounds: &[StepTimes]) -> StepTimes {
    let of = |f: fn(&StepTimes) -> f64| median(&rounds.iter().map(f).collect::<Vec<_>>());
    StepTimes {
        step_ms: of(|t| t.step_ms),
        mean_ms: of(|t| t.mean_ms),
        samples_per_s: of(|t| t.samples_per_s),
        rss_mib: rounds.iter().map(|t| t.rss_mib).fold(0.0, f64::max),
        loss_first: rounds[0].loss_first,
        loss_last: rounds[rounds.len() - 1].loss_last,
    }
}

fn step_times(times: &[f64], losses: &[f64], batch: usize, rss_mib: f64) -> StepTimes {
    let step_ms = median(times);
    StepTimes {
        step_ms,
        mean_ms: times.iter().sum::<f64>() / times.len() as f64,
        samples_per_s: batch as f64 / step_ms * 1e3,
        rss_mib,
        loss_first: losses[0],
        loss_last: losses[losses.len() - 1],
    }
}

/// What the PyTorch side is given.
struct TorchSpec<'a> {
    comp: &'a Composition,
    data: &'a EpisodeBuffer,
    opts: &'a TrainOptions,
    /// The temporary folder (the caller removes it).
    dir: &'a Path,
    weights: &'a Path,
    steps: usize,
    warmup: usize,
    threads: i32,
}

/// Writes the data and the spec beside the weights, runs the PyTorch side
/// and reads its figures.
fn torch_side(
    spec: &TorchSpec,
    side: &TorchTrainSide,
) -> std::result::Result<(String, StepTimes), String> {
    let (script, spec_path) = write_spec(spec, side)?;
    let stdout = run_torch_side(side.python, &script, &spec_path)?;
    let v: serde_json::Value = serde_json::from_slice(&stdout)
        .map_err(|e| format!("unreadable output of {}: {e}", script.display()))?;
    let f = |k: &str| {
        v[k].as_f64()
            .ok_or_else(|| format!("no `{k}` in the output of {}", script.display()))
    };
    let about = format!(
        "PyTorch {} eager, {} threads",
        v["torch"].as_str().unwrap_or("?"),
        v["threads"]
    );
    let step_ms = f("step_ms")?;
    Ok((
        about,
        StepTimes {
            step_ms,
            mean_ms: f("mean_ms")?,
            samples_per_s: spec.opts.batch_size as f64 / step_ms * 1e3,
            rss_mib: f("rss_mib")?,
            loss_first: f("loss_first")?,
            loss_last: f("loss_last")?,
        },
    ))
}

/// The data (`state`, `action`, `episode_ends`), the JSON spec and the
/// script in the temporary folder (written again each round); returns the
/// script and the spec.
fn write_spec(
    spec: &TorchSpec,
    side: &TorchTrainSide,
) -> std::result::Result<(PathBuf, PathBuf), String> {
    let (comp, data, opts, dir) = (spec.comp, spec.data, spec.opts, spec.dir);
    let bbc = crate::cli::import::dp_unet_config(comp).map_err(|e| format!("[backbone]: {e}"))?;
    let p = &comp.config.policy;
    let (t, s, a) = (
        data.len() as i64,
        data.state_dim as i64,
        data.action_dim as i64,
    );
    let ends: Vec<i64> = data.episode_ends.iter().map(|&e| e as i64).collect();
    let tensors = [
        (
            "state".to_string(),
            Tensor::from_slice(&data.state).view([t, s]),
        ),
        (
            "action".to_string(),
            Tensor::from_slice(&data.action).view([t, a]),
        ),
        ("episode_ends".to_string(), Tensor::from_slice(&ends)),
    ];
    let data_path = dir.join("data.safetensors");
    Tensor::write_safetensors(&tensors, &data_path).map_err(|e| format!("writing data: {e}"))?;
    let json = serde_json::json!({
        "weights": spec.weights, "data": data_path,
        "unet": {
            "input_dim": p.action_dim,
            "global_cond_dim": p.n_obs_steps * p.state_dim,
            "diffusion_step_embed_dim": bbc.diffusion_step_embed_dim,
            "down_dims": bbc.down_dims,
            "kernel_size": bbc.kernel_size,
            "n_groups": bbc.n_groups,
            "cond_predict_scale": bbc.cond_predict_scale,
        },
        "horizon": p.horizon, "n_obs_steps": p.n_obs_steps, "n_action_steps": p.n_action_steps,
        "state_indices": p.state_indices, "batch": opts.batch_size,
        "steps": spec.steps, "warmup": spec.warmup, "threads": spec.threads,
        "noise": comp.config.noise.clone().unwrap_or_default(),
        "optim": {"lr": opts.lr, "betas": opts.betas, "eps": opts.eps, "weight_decay": opts.weight_decay},
        "lr_schedule": {"warmup_steps": opts.warmup_steps, "total_steps": opts.steps},
        "ema": opts.ema, "grad_clip": opts.grad_clip,
    });
    let spec_path = dir.join("spec.json");
    std::fs::write(&spec_path, json.to_string()).map_err(|e| format!("writing spec: {e}"))?;
    let script = match side.script {
        Some(s) if !s.is_file() => return Err(format!("{} not found", s.display())),
        Some(s) => s.to_path_buf(),
        None => write_torch_script(dir, "bench_torch_train.py", TORCH_TRAIN)
            .map_err(|e| format!("writing the PyTorch side: {e}"))?,
    };
    Ok((script, spec_path))
}

/// The PyTorch side, built in so an installed `vadf` needs no source tree.
const TORCH_TRAIN: &str = include_str!("../../tools/bench_torch_train.py");
