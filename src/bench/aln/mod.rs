//! `vadf bench aln`: does a training-time sampler reach a higher task
//! success in fewer training steps than uniform? Every arm ([`arms`]) is
//! trained from the same seeds on the same demos, checkpointed every M
//! steps, and every checkpoint is evaluated on the sim with each of the
//! config's fixed `[eval]` schedules (DDPM and DDIM) on the same reset
//! seeds, disjoint from the demos'.
//!
//! Files: [`plan`] (what runs: arms, seeds, M, episodes, target, λ sweep),
//! [`arms`] (the sampler tables of each arm), [`run`] (one run: train,
//! checkpoints, evaluation), [`probe`] (per-step timing), [`sweep`] (the
//! λ choice of `aln-best`), [`summary`] (curves, steps to target, paired
//! tests and verdicts, overhead), [`report`] (tables, files), `plot`
//! (`curves.svg`).
//!
//! Fairness: both runs of a seed share the model init, the train/validation
//! split, the batches' RNG stream and the evaluation episodes; their configs
//! differ only in the two sampler tables. Runs rotate through the arms (seed
//! i starts at the i-th arm) so that a change of machine load does not hit
//! one arm only. An arm that trains exactly as an earlier one (`aln-best`
//! when the sweep picks the paper's λ) reuses its runs and says so.
use std::path::PathBuf;
use std::time::Instant;

use vadf_api::{Result, VadfError};
use vadf_runtime::Composition;

pub mod arms;
pub mod labels;
pub mod plan;
mod plot;
pub mod probe;
pub mod report;
pub mod run;
pub mod summary;
pub mod sweep;

pub use plan::BenchPlan;
pub use report::AlnBenchReport;

use arms::{Arm, ArmBase, PAPER_LAMBDA};
use run::{arm_source, compose, train_and_evaluate, RunResult, RunSettings};
use summary::ArmRuns;
use sweep::{best_lambda, Sweep, SweepPoint};

/// What `vadf bench aln` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct AlnBenchOptions {
    /// The run config (model, data, `[robot]`, the `[eval]` schedules).
    pub config: PathBuf,
    /// Arms, seeds, steps, M, episodes, target, sweep.
    pub plan: BenchPlan,
    /// Output folder: `report.json`, `report.md`, `curves.svg`,
    /// `runs/<arm>/seed-<s>/`, `sweep/lambda-<λ>/`.
    pub out: PathBuf,
    /// torch intra-op threads (default: tch's current count).
    pub threads: Option<i32>,
    /// Print one line per finished run to stderr.
    pub verbose: bool,
    /// Plugin libraries the config may load.
    pub allow: vadf_runtime::AllowList,
}

/// What [`Bench::preflight`] finds out before the first run.
struct Preflight {
    /// The runs' training options (every arm's but the sampler tables).
    train: vadf_runtime::trainer::TrainOptions,
    /// Episodes per schedule and checkpoint, and the first reset seed.
    episodes: (usize, u64),
    /// The `[eval]` variants' labels.
    schedules: Vec<String>,
}

/// What every run shares: the base config, its arm tables, the plan.
struct Bench<'a> {
    base: Composition,
    arm_base: ArmBase,
    opts: &'a AlnBenchOptions,
}

impl Bench<'_> {
    /// The plan's overrides for a run of `seed`, checkpointed every `checkpoint_every` steps.
    fn settings(&self, seed: u64, checkpoint_every: usize) -> RunSettings {
        RunSettings {
            seed,
            steps: self.opts.plan.steps,
            checkpoint_every,
            episodes: self.opts.plan.episodes,
        }
    }

    /// One run of `arm` into `dir`.
    fn run(
        &self,
        arm: &Arm,
        s: RunSettings,
        dir: &std::path::Path,
        order: usize,
        eval: bool,
    ) -> Result<RunResult> {
        let comp = compose(&self.base, &arm_source(&self.base.source, arm, s)?)?;
        train_and_evaluate(&comp, dir, s.seed, order, eval)
    }

    /// Checks that every arm composes and can be evaluated before the first
    /// (long) run.
    fn preflight(&self) -> Result<Preflight> {
        let mut last = None;
        for name in &self.opts.plan.arms {
            let arm = self.arm_base.arm(name, Some(PAPER_LAMBDA))?;
            arm.check_registered(&self.base.registry)?;
            let s = self.settings(self.base.config.seed, self.opts.plan.eval_every);
            let c = compose(&self.base, &arm_source(&self.base.source, &arm, s)?)?;
            c.validate()
                .map_err(|e| VadfError::invalid(format!("arm `{name}`"), e.to_string()))?;
            last = Some(c);
        }
        let c = last.ok_or_else(|| VadfError::invalid("--arms", "no arm"))?;
        let train = vadf_runtime::train::train_options(&c)?;
        if train.val_ratio <= 0.0 {
            return Err(self.config_error(
                "train.val_ratio",
                "the bench reports validation loss and sweeps λ by it; set val_ratio > 0",
            ));
        }
        if c.table("robot").is_none() {
            return Err(self.config_error(
                "robot",
                "the bench evaluates task success on the config's robot; add a [robot] table",
            ));
        }
        let eval = vadf_runtime::eval::eval_options(&c)?;
        let schedules = vadf_runtime::eval::resolve(&c, &eval)?
            .into_iter()
            .map(|v| v.label)
            .collect();
        Ok(Preflight {
            train,
            episodes: (eval.episodes, eval.first_seed),
            schedules,
        })
    }

    fn config_error(&self, key: &str, message: &str) -> VadfError {
        VadfError::Config {
            file: self.base.file.clone(),
            key: key.into(),
            message: message.into(),
        }
    }

    /// ALN (mean, uniform episodes) at every λ on the sweep seed, scored by
    /// the final validation loss.
    fn sweep(&self) -> Result<Sweep> {
        let plan = &self.opts.plan;
        let mut points = Vec::new();
        for &lambda in &plan.lambdas {
            let arm = self.arm_base.arm("aln-best", Some(lambda))?;
            let dir = self.opts.out.join("sweep").join(format!("lambda-{lambda}"));
            let r = self.run(&arm, self.settings(plan.sweep_seed, 0), &dir, 0, false)?;
            if self.opts.verbose {
                eprintln!(
                    "[sweep] λ {lambda} seed {}: val {:.5}, H(π) {:.3}, {:.0} s",
                    plan.sweep_seed, r.final_val_loss, r.final_sampler_entropy, r.train_s
                );
            }
            points.push(SweepPoint {
                lambda,
                final_val_loss: r.final_val_loss,
                final_sampler_entropy: r.final_sampler_entropy,
            });
        }
        Ok(Sweep {
            seed: plan.sweep_seed,
            best: best_lambda(&points),
            points,
        })
    }

    /// Every arm × seed, rotating the arm order per seed; arms that train
    /// as an earlier one reuse its runs.
    fn run_arms(&self, arms: &[Arm], seeds: &[u64]) -> Result<Vec<ArmRuns>> {
        let same: Vec<Option<usize>> = arms
            .iter()
            .enumerate()
            .map(|(i, a)| arms[..i].iter().position(|b| b.same_training(a)))
            .collect();
        let trained: Vec<usize> = (0..arms.len()).filter(|&i| same[i].is_none()).collect();
        let mut runs: Vec<Vec<RunResult>> = vec![Vec::new(); arms.len()];
        let total = trained.len() * seeds.len();
        for (si, &seed) in seeds.iter().enumerate() {
            for k in 0..trained.len() {
                let ai = trained[(k + si) % trained.len()];
                let order = si * trained.len() + k;
                let dir = self.opts.out.join(run::run_dir(&arms[ai].name, seed));
                let s = self.settings(seed, self.opts.plan.eval_every);
                let r = self.run(&arms[ai], s, &dir, order, true)?;
                if self.opts.verbose {
                    print_run(&r, &arms[ai].name, total);
                }
                runs[ai].push(r);
            }
        }
        Ok(arms
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let mut rs = runs[same[i].unwrap_or(i)].clone();
                rs.sort_by_key(|r| r.seed);
                ArmRuns {
                    name: a.name.clone(),
                    samplers: a.kinds(),
                    same_as: same[i].map(|j| arms[j].name.clone()),
                    runs: rs,
                }
            })
            .collect())
    }
}

/// Runs the bench: the λ sweep (when an arm needs it), every arm × seed,
/// then the report files.
pub fn bench_aln(opts: &AlnBenchOptions) -> Result<AlnBenchReport> {
    if let Some(n) = opts.threads {
        if n < 1 {
            return Err(VadfError::invalid("--threads", "must be at least 1"));
        }
        tch::set_num_threads(n);
    }
    let t_all = Instant::now();
    let mut base = Composition::load(&opts.config)?;
    base.load_plugins(&opts.allow)?;
    let plan = &opts.plan;
    plan.check(base.config.seed)?;
    let seeds = plan.training_seeds(base.config.seed);
    let parsed: toml::Table = toml::from_str(&base.source)
        .map_err(|e| VadfError::invalid(base.file.display().to_string(), e.to_string()))?;
    let bench = Bench {
        arm_base: ArmBase::of(&parsed),
        base,
        opts,
    };
    let Preflight {
        train,
        episodes,
        schedules,
    } = bench.preflight()?;
    let sweep = plan.needs_sweep().then(|| bench.sweep()).transpose()?;
    let best = sweep.as_ref().and_then(|s| s.best);
    if plan.needs_sweep() && best.is_none() {
        return Err(VadfError::invalid(
            "λ sweep",
            "no λ gave a finite validation loss, so `aln-best` has no λ",
        ));
    }
    let arms: Vec<Arm> = plan
        .arms
        .iter()
        .map(|n| bench.arm_base.arm(n, best))
        .collect::<Result<_>>()?;
    let runs = bench.run_arms(&arms, &seeds)?;
    let mut report = AlnBenchReport {
        config: opts.config.clone(),
        plan: plan.clone(),
        steps: train.steps,
        batch_size: train.batch_size,
        seeds,
        episodes,
        threads: tch::get_num_threads(),
        sweep,
        arms: summary::summarise(runs, &schedules, plan.target_success),
        schedules,
        wall_s: 0.0,
    };
    report.wall_s = t_all.elapsed().as_secs_f64();
    report::write_report(&opts.out, &report)?;
    Ok(report)
}

/// Prints a finished run's line to stderr (`total`: runs in the bench).
fn print_run(r: &RunResult, arm: &str, total: usize) {
    let last: Vec<String> = r
        .success
        .iter()
        .filter(|s| s.step == r.success.last().map(|l| l.step).unwrap_or(0))
        .map(|s| format!("{} {}/{}", s.schedule, s.successes, s.episodes))
        .collect();
    eprintln!(
        "[{}/{total}] {arm} seed {}: val {:.5}, success at the end: {}; step {:.1} ms (samplers {:.2} ms), train {:.0} s, eval {:.0} s",
        r.order + 1,
        r.seed,
        r.final_val_loss,
        last.join(", "),
        r.median_step_ms,
        r.mean_sampler_ms,
        r.train_s,
        r.eval_s
    );
}
