//! The training loop: steps, validation, metrics lines, checkpoints, and the
//! run summary (`summary.json`). Plots are the application's business.
use std::fs;
use std::io::Write as _;
use std::path::Path;
use std::time::Instant;

use vadf_api::atomic;

use super::parts::outputs;
use super::summary::{entropy, LossBuckets, MetricsLine, TrainSummary};
use super::{StepResult, Trainer};
use crate::error::{Result, RuntimeError};

/// Losses and step times since the last metrics line.
#[derive(Default)]
struct LogWindow {
    loss: f64,
    time_ms: f64,
    n: usize,
}

/// Validation loss and its per-sample `(k, loss)` pairs.
type Validation = (f64, Vec<(i64, f32)>);

/// Opens `metrics.jsonl` for appending. Lines are appended whole and fsynced
/// ([`append_line`]), so a kill can tear only the last one; on resume the file
/// is first rewritten atomically with the complete lines up to the
/// checkpoint's step (a torn line, and the lines the interrupted run logged
/// after its checkpoint, are dropped).
fn open_metrics(path: &Path, resumed_at: usize) -> Result<fs::File> {
    if path.is_file() {
        let text = fs::read_to_string(path).map_err(|e| RuntimeError::io(path, e))?;
        let kept: String = text
            .lines()
            .filter(|l| serde_json::from_str::<MetricsLine>(l).is_ok_and(|m| m.step <= resumed_at))
            .map(|l| format!("{l}\n"))
            .collect();
        atomic::write_atomic(path, kept.as_bytes())?;
    }
    fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| RuntimeError::io(path, e))
}

/// Appends `line` as one JSON line in a single write, then fsyncs.
fn append_line(f: &mut fs::File, path: &Path, line: &MetricsLine) -> Result<()> {
    let mut js =
        serde_json::to_string(line).map_err(|e| RuntimeError::invalid("metrics", e.to_string()))?;
    js.push('\n');
    f.write_all(js.as_bytes())
        .and_then(|_| f.sync_data())
        .map_err(|e| RuntimeError::io(path, e))
}

fn progress_bar(show: bool, total: usize, start: usize) -> indicatif::ProgressBar {
    let bar = if show {
        indicatif::ProgressBar::new(total as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {per_sec} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start as u64);
    bar
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let js = serde_json::to_string_pretty(value)
        .map_err(|e| RuntimeError::invalid("summary", e.to_string()))?;
    Ok(atomic::write_atomic(path, js.as_bytes())?)
}

/// Mean of the last `n` losses (NaN when there are none).
fn tail_mean(losses: &[f32], n: usize) -> f64 {
    let tail = n.min(losses.len()).max(1);
    if losses.is_empty() {
        return f64::NAN;
    }
    losses[losses.len() - tail..]
        .iter()
        .map(|&x| x as f64)
        .sum::<f64>()
        / tail as f64
}

/// What [`Trainer::run`] accumulates while it runs.
struct Progress {
    metrics: fs::File,
    /// TensorBoard's copy of the metrics lines (`[train] tensorboard`).
    events: Option<crate::tensorboard::EventWriter>,
    metrics_path: std::path::PathBuf,
    bar: indicatif::ProgressBar,
    start: usize,
    snap_every: usize,
    losses: Vec<f32>,
    val_losses: Vec<(usize, f64)>,
    pi_history: Vec<(usize, Vec<f32>)>,
    last_val: Option<Validation>,
    train_buckets: LossBuckets,
    window: LogWindow,
    total_time_ms: f64,
    last_checkpoint: Option<std::path::PathBuf>,
}

impl Trainer {
    /// Runs to `opts.steps`: logs, validates, checkpoints, writes
    /// `metrics.jsonl` (on resume, lines after the checkpoint's step are
    /// dropped and the new ones appended) and `summary.json`. Checkpoints
    /// left half-saved by a killed run are recovered first.
    pub fn run(&mut self) -> Result<TrainSummary> {
        if self.rank() != 0 {
            return self.follow();
        }
        let run_dir = self.run.run_dir.clone();
        fs::create_dir_all(&run_dir).map_err(|e| RuntimeError::io(&run_dir, e))?;
        let ck_root = run_dir.join(outputs::CHECKPOINTS);
        crate::checkpoint::recover_all(&ck_root)?;
        let metrics_path = run_dir.join(outputs::METRICS);
        let total = self.opts.steps;
        let mut p = Progress {
            metrics: open_metrics(&metrics_path, self.step)?,
            events: match self.opts.tensorboard {
                true => Some(crate::tensorboard::EventWriter::create(
                    &run_dir, self.step,
                )?),
                false => None,
            },
            metrics_path,
            bar: progress_bar(self.opts.progress, total, self.step),
            start: self.step,
            snap_every: self.opts.log_every.max(total / 200).max(1),
            losses: Vec::with_capacity(total.saturating_sub(self.step)),
            val_losses: Vec::new(),
            pi_history: vec![(self.step, self.parts.timestep_sampler.distribution())],
            last_val: None,
            train_buckets: LossBuckets::new(self.parts.noise.num_train_timesteps()),
            window: LogWindow::default(),
            total_time_ms: 0.0,
            last_checkpoint: None,
        };
        while self.step < total {
            let t0 = Instant::now();
            let r = self.train_step()?;
            self.record(&mut p, &r, t0.elapsed().as_secs_f64() * 1e3)?;
            let s = self.step;
            if self.opts.checkpoint_every > 0 && s % self.opts.checkpoint_every == 0 && s < total {
                let dir = ck_root.join(format!("step_{s:08}"));
                self.save_checkpoint(&dir)?;
                p.last_checkpoint = Some(dir);
            }
            p.bar.set_position(s as u64);
        }
        p.bar.finish_and_clear();
        if self.step == total && (p.last_checkpoint.is_none() || p.start < total) {
            let dir = ck_root.join("last");
            self.save_checkpoint(&dir)?;
            p.last_checkpoint = Some(dir);
        }
        let summary = self.summary(p)?;
        write_json(&run_dir.join(outputs::SUMMARY), &summary)?;
        Ok(summary)
    }

    /// A rank other than 0 of a data-parallel run: the same steps (so the
    /// same collectives in the same order), no validation, no files; its
    /// summary has the losses and the samplers' end state.
    fn follow(&mut self) -> Result<TrainSummary> {
        let start = self.step;
        let mut losses = Vec::with_capacity(self.opts.steps.saturating_sub(start));
        let t0 = Instant::now();
        while self.step < self.opts.steps {
            losses.push(self.train_step()?.loss as f32);
        }
        Ok(TrainSummary {
            steps: self.step,
            start_step: start,
            final_loss: tail_mean(&losses, self.opts.log_every),
            mean_step_ms: t0.elapsed().as_secs_f64() * 1e3 / losses.len().max(1) as f64,
            losses,
            val_losses: Vec::new(),
            final_val_loss: None,
            pi_history: vec![(self.step, self.parts.timestep_sampler.distribution())],
            loss_per_bucket: Vec::new(),
            trajectory_weights: self.parts.episode_sampler.weights(),
            train_episodes: self.train_eps.clone(),
            trajectory_labels: self.trajectory_labels(),
            val_episodes: self.val_eps.clone(),
            world_size: self.world_size(),
            last_checkpoint: None,
        })
    }

    /// The dataset's label of each training episode (empty without labels).
    fn trajectory_labels(&self) -> Vec<String> {
        match self.parts.data.episode_labels.as_slice() {
            [] => Vec::new(),
            labels => self.train_eps.iter().map(|&e| labels[e].clone()).collect(),
        }
    }

    /// Books one finished step: losses, validation, π snapshot, metrics line.
    fn record(&self, p: &mut Progress, r: &StepResult, dt_ms: f64) -> Result<()> {
        let (s, total) = (self.step, self.opts.steps);
        p.total_time_ms += dt_ms;
        p.losses.push(r.loss as f32);
        if s * 2 > total {
            p.train_buckets.add(&r.timesteps, &r.per_sample);
        }
        p.window.loss += r.loss;
        p.window.time_ms += dt_ms;
        p.window.n += 1;
        let do_val = (self.opts.val_every > 0 && s % self.opts.val_every == 0) || s == total;
        let val = if do_val { self.validate()? } else { None };
        if let Some((v, _)) = &val {
            p.val_losses.push((s, *v));
        }
        if s % p.snap_every == 0 || s == total {
            p.pi_history
                .push((s, self.parts.timestep_sampler.distribution()));
        }
        if s % self.opts.log_every == 0 || s == total || val.is_some() {
            let line = self.metrics_line(&p.window, val.as_ref().map(|v| v.0), r.lr);
            append_line(&mut p.metrics, &p.metrics_path, &line)?;
            if let Some(ev) = &mut p.events {
                let mut scalars = vec![
                    ("train/loss", line.loss),
                    ("train/lr", line.lr),
                    ("train/step_time_ms", line.step_time_ms),
                    ("aln/pi_entropy", line.sampler_entropy),
                ];
                if let Some(v) = line.val_loss {
                    scalars.push(("val/loss", v));
                }
                ev.scalars(s, &scalars)?;
                ev.distribution(s, "aln/pi", &self.parts.timestep_sampler.distribution())?;
            }
            p.bar.set_message(format!(
                "loss {:.4}{}",
                line.loss,
                line.val_loss
                    .map(|v| format!(" val {v:.4}"))
                    .unwrap_or_default()
            ));
            p.window = LogWindow::default();
        }
        if val.is_some() {
            p.last_val = val;
        }
        Ok(())
    }

    /// The run's summary (a final validation first when none ran).
    fn summary(&self, mut p: Progress) -> Result<TrainSummary> {
        if p.last_val.is_none() && !self.val_windows.is_empty() {
            p.last_val = self.validate()?;
        }
        Ok(TrainSummary {
            steps: self.step,
            start_step: p.start,
            final_loss: tail_mean(&p.losses, self.opts.log_every),
            final_val_loss: p.last_val.as_ref().map(|v| v.0),
            mean_step_ms: p.total_time_ms / p.losses.len().max(1) as f64,
            loss_per_bucket: self.loss_per_bucket(p.last_val.as_ref(), p.train_buckets),
            losses: p.losses,
            val_losses: p.val_losses,
            pi_history: p.pi_history,
            trajectory_weights: self.parts.episode_sampler.weights(),
            train_episodes: self.train_eps.clone(),
            trajectory_labels: self.trajectory_labels(),
            val_episodes: self.val_eps.clone(),
            world_size: self.world_size(),
            last_checkpoint: p.last_checkpoint,
        })
    }

    fn metrics_line(&self, w: &LogWindow, val_loss: Option<f64>, lr: f64) -> MetricsLine {
        MetricsLine {
            step: self.step,
            loss: w.loss / w.n.max(1) as f64,
            val_loss,
            lr,
            sampler_entropy: entropy(&self.parts.timestep_sampler.distribution()),
            step_time_ms: w.time_ms / w.n.max(1) as f64,
        }
    }

    /// From the final validation pass, or from the training losses of the
    /// second half when there is no validation set.
    fn loss_per_bucket(
        &self,
        val: Option<&Validation>,
        train: LossBuckets,
    ) -> Vec<(usize, usize, f64)> {
        match val {
            Some((_, pairs)) => {
                let mut b = LossBuckets::new(self.parts.noise.num_train_timesteps());
                let (ts, ls): (Vec<i64>, Vec<f32>) = pairs.iter().copied().unzip();
                b.add(&ts, &ls);
                b.rows()
            }
            None => train.rows(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(step: usize) -> MetricsLine {
        MetricsLine {
            step,
            loss: 0.5,
            val_loss: None,
            lr: 1e-3,
            sampler_entropy: 1.0,
            step_time_ms: 2.0,
        }
    }

    fn steps(path: &Path) -> Vec<usize> {
        fs::read_to_string(path)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<MetricsLine>(l).unwrap().step)
            .collect()
    }

    #[test]
    fn a_torn_metrics_line_is_dropped_on_resume() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("metrics.jsonl");
        let mut f = open_metrics(&path, 0).unwrap();
        for s in 1..=4 {
            append_line(&mut f, &path, &line(s)).unwrap();
        }
        drop(f);
        // a kill in the middle of writing line 5
        let whole = serde_json::to_string(&line(5)).unwrap();
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str(&whole[..whole.len() / 2]);
        fs::write(&path, text).unwrap();
        // resumed from the checkpoint of step 3: lines 4 and the torn 5 go
        let mut f = open_metrics(&path, 3).unwrap();
        assert_eq!(steps(&path), [1, 2, 3]);
        append_line(&mut f, &path, &line(4)).unwrap();
        assert_eq!(steps(&path), [1, 2, 3, 4]);
        // resumed from step 4 with the torn line last: it is dropped too
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str(&whole[..whole.len() / 3]);
        fs::write(&path, text).unwrap();
        let mut f = open_metrics(&path, 4).unwrap();
        append_line(&mut f, &path, &line(5)).unwrap();
        assert_eq!(steps(&path), [1, 2, 3, 4, 5]);
        let left: Vec<_> = fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temp file left");
    }
}
