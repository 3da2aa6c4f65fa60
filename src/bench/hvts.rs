//! `vadf bench hvts`: each HVTS variant against its **twin**, the fixed
//! schedule of the paper's latency table with the same noise scheduler
//! (same `[noise]` table: kind, timestep spacing, everything), the same
//! checkpoint, reset seeds and noise: DDPM + HVTS against fixed DDPM-50,
//! DDIM + HVTS against fixed DDIM-25. Other fixed variants (DDPM-100,
//! DDIM-10) are extra rows. A variant is met when it is faster than its twin
//! both per chunk and per episode (control-thread time, its oracle's time
//! included) — the lower end of the paired bootstrap 95% interval of each
//! speedup above 1 — and its success is not significantly lower: Newcombe's
//! 95% interval of (variant − twin) reaches 0 or above.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};
use vadf_runtime::eval::interval::{difference, paired_bootstrap, BOOTSTRAP_RESAMPLES};
use vadf_runtime::eval::ResolvedVariant;
use vadf_runtime::rollout::EpisodeRecord;
use vadf_runtime::Composition;

use crate::report::{self, tables::success_cell, EvalReport, ReportRow};

/// The paper's speedup of DDPM + VADF over fixed DDPM-50 (Push-T latency table).
pub const PAPER_DDPM_SPEEDUP: f64 = 1.35;
/// The paper's speedup of DDIM + VADF over fixed DDPM-50.
pub const PAPER_DDIM_SPEEDUP: f64 = 2.46;
/// This project's target for DDPM + HVTS over its DDPM-50 twin: per chunk, per episode.
pub const TARGET_DDPM: (f64, f64) = (2.0, 3.0);
/// The floor on episodes per variant.
pub const MIN_EPISODES: usize = 50;

/// The fixed schedule's denoising steps in the paper's latency table, by
/// noise scheduler kind: the twin an HVTS variant is held to.
pub fn twin_steps(noise_kind: &str) -> Option<usize> {
    match noise_kind {
        "ddpm" => Some(50),
        "ddim" => Some(25),
        _ => None,
    }
}

/// What a variant is in the benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Role {
    /// The speedup baseline (first row): fixed DDPM-50.
    Baseline,
    /// An HVTS variant, with the index of its twin.
    Hvts {
        /// Index of the twin among the variants.
        twin: usize,
    },
    /// The twin of one or more HVTS variants.
    Twin,
    /// A fixed variant shown for reference only.
    Extra,
}

/// A variant's speedups over its twin from episodes paired by reset seed
/// (and checkpoint), each with its paired percentile-bootstrap 95% interval
/// over episodes. The interval holds episode-to-episode variation; drift of
/// the machine's load between the two arms' runs is not in it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Speedup {
    /// Twin's mean policy latency per chunk / the variant's.
    pub chunk: f64,
    /// 95% interval of [`Speedup::chunk`].
    pub chunk_ci: [f64; 2],
    /// Twin's control-thread time per episode / the variant's.
    pub episode: f64,
    /// 95% interval of [`Speedup::episode`].
    pub episode_ci: [f64; 2],
}

impl Speedup {
    /// From the two arms' episodes, in the same order of (checkpoint, seed).
    ///
    /// # Errors
    /// The arms are not paired: other lengths or another seed at some position.
    pub fn paired(
        twin: &[EpisodeRecord],
        variant: &[EpisodeRecord],
    ) -> std::result::Result<Self, String> {
        if twin.len() != variant.len() {
            return Err(format!(
                "{} episodes against the twin's {}: the arms must run the same seeds",
                variant.len(),
                twin.len()
            ));
        }
        if let Some((t, v)) = twin.iter().zip(variant).find(|(t, v)| t.seed != v.seed) {
            return Err(format!(
                "seed {} paired with the twin's seed {}: the arms must run the same seeds in the same order",
                v.seed, t.seed
            ));
        }
        let sum = |eps: &[EpisodeRecord], idx: &[usize], f: &dyn Fn(&EpisodeRecord) -> f64| {
            idx.iter().map(|&i| f(&eps[i])).sum::<f64>()
        };
        let per_chunk = |eps: &[EpisodeRecord], idx: &[usize]| {
            sum(eps, idx, &|e| e.inference_ms()) / sum(eps, idx, &|e| e.chunks.len() as f64)
        };
        let chunk = |idx: &[usize]| per_chunk(twin, idx) / per_chunk(variant, idx);
        let episode = |idx: &[usize]| {
            sum(twin, idx, &|e| e.control_ms()) / sum(variant, idx, &|e| e.control_ms())
        };
        let all: Vec<usize> = (0..twin.len()).collect();
        Ok(Speedup {
            chunk: chunk(&all),
            chunk_ci: paired_bootstrap(all.len(), BOOTSTRAP_RESAMPLES, 0, chunk),
            episode: episode(&all),
            episode_ci: paired_bootstrap(all.len(), BOOTSTRAP_RESAMPLES, 1, episode),
        })
    }
}

/// One HVTS variant judged against its twin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The HVTS variant's label.
    pub label: String,
    /// Its twin's label.
    pub twin: String,
    /// Noise scheduler kind (`ddpm`, `ddim`).
    pub noise: String,
    /// Twin's policy latency per chunk / the variant's.
    pub chunk_speedup: f64,
    /// Twin's control-thread time per episode / the variant's.
    pub episode_speedup: f64,
    /// The speedups with their intervals.
    pub speedup: Speedup,
    /// Speedup per chunk over the baseline row (fixed DDPM-50), the paper's column.
    pub baseline_speedup: f64,
    /// The paper's figure for this noise scheduler, over fixed DDPM-50.
    pub paper_speedup: f64,
    /// The variant's row (success, interval, latencies).
    pub row: ReportRow,
    /// The twin's row.
    pub twin_row: ReportRow,
    /// Newcombe's 95% interval of success(variant) − success(twin).
    pub success_difference: [f64; 2],
    /// Faster than the twin per chunk and per episode: both intervals above 1.
    pub faster: bool,
    /// Success not significantly lower than the twin's (the interval's upper end ≥ 0).
    pub as_successful: bool,
    /// `faster && as_successful`.
    pub met: bool,
}

impl Verdict {
    /// Judges `row` against its twin's.
    pub fn judge(
        noise: &str,
        row: &ReportRow,
        twin_row: &ReportRow,
        speedup: Speedup,
        baseline_speedup: f64,
    ) -> Self {
        let n = |r: &ReportRow| r.episodes * r.checkpoints;
        let success_difference = difference(row.successes, n(row), twin_row.successes, n(twin_row));
        // NaN (no chunks) compares false: not faster.
        let faster = speedup.chunk_ci[0] > 1.0 && speedup.episode_ci[0] > 1.0;
        let as_successful = success_difference[1] >= 0.0;
        Verdict {
            label: row.label.clone(),
            twin: twin_row.label.clone(),
            noise: noise.to_string(),
            chunk_speedup: speedup.chunk,
            episode_speedup: speedup.episode,
            speedup,
            baseline_speedup,
            paper_speedup: if noise == "ddim" {
                PAPER_DDIM_SPEEDUP
            } else {
                PAPER_DDPM_SPEEDUP
            },
            row: row.clone(),
            twin_row: twin_row.clone(),
            success_difference,
            faster,
            as_successful,
            met: faster && as_successful,
        }
    }

    /// One Markdown line: the figures, then **met** / **not met** and why.
    pub fn markdown(&self) -> String {
        let [lo, hi] = self.success_difference;
        let s = &self.speedup;
        let mut why = Vec::new();
        // A NaN bound (no chunks) is not faster either.
        let faster = |ci: [f64; 2]| ci[0] > 1.0;
        for (what, ci) in [("chunk", s.chunk_ci), ("episode", s.episode_ci)] {
            if !faster(ci) {
                why.push(if ci[1] < 1.0 {
                    format!("slower per {what} than its twin")
                } else {
                    format!("not faster per {what} than its twin beyond the interval")
                });
            }
        }
        if !self.as_successful {
            why.push("significantly less successful than its twin".into());
        }
        let ci = |c: [f64; 2]| format!("[{:.2}, {:.2}]", c[0], c[1]);
        format!(
            "- {} vs its twin `{}`: {:.2}× {} per chunk, {:.2}× {} per episode; success {} vs {} (difference [{:+.1}, {:+.1}] points); {:.2}× per chunk over fixed DDPM-50 (the paper: {:.2}×) → **{}**{}\n",
            self.label,
            self.twin,
            s.chunk,
            ci(s.chunk_ci),
            s.episode,
            ci(s.episode_ci),
            success_cell(&self.row),
            success_cell(&self.twin_row),
            100.0 * lo,
            100.0 * hi,
            self.baseline_speedup,
            self.paper_speedup,
            if self.met { "met" } else { "not met" },
            if why.is_empty() {
                String::new()
            } else {
                format!(" ({})", why.join(", "))
            }
        )
    }
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HvtsBench {
    /// Checkpoints evaluated (training seeds; rows are mean ± std over them).
    pub checkpoints: Vec<PathBuf>,
    /// Episodes per variant (same reset seeds for all).
    pub episodes: usize,
    /// First reset seed.
    pub first_seed: u64,
    /// One row per variant (the paper's latency-table columns).
    pub rows: Vec<ReportRow>,
    /// What each row is.
    pub roles: Vec<Role>,
    /// Each HVTS variant against its twin.
    pub verdicts: Vec<Verdict>,
}

impl HvtsBench {
    /// The result as Markdown: the table, one line per verdict, the target.
    pub fn markdown(&self) -> String {
        let roles: Vec<String> = self
            .rows
            .iter()
            .zip(&self.roles)
            .map(|(r, role)| {
                let what = match role {
                    Role::Baseline => "baseline (speedup column) and twin".to_string(),
                    Role::Hvts { twin } => format!("HVTS, twin `{}`", self.rows[*twin].label),
                    Role::Twin => "twin".into(),
                    Role::Extra => "extra row (not a twin)".into(),
                };
                format!("`{}`: {what}", r.label)
            })
            .collect();
        let mut s = format!(
            "# `vadf bench hvts`\n\n{}; {} episodes per variant and checkpoint, reset seeds {}..{}, the same for every variant. Success: mean with Wilson's 95% interval (all episodes pooled); with several checkpoints the other columns are mean ± std over them. Speedups: paired bootstrap 95% intervals over episodes (same checkpoint and seed in both arms). Rows: {}.\n\n{}\n## Verdicts (each HVTS variant against its twin)\n\n",
            checkpoint_list(&self.checkpoints),
            self.episodes,
            self.first_seed,
            self.first_seed + self.episodes as u64,
            roles.join("; "),
            report::rows_markdown(&self.rows)
        );
        for v in &self.verdicts {
            s.push_str(&v.markdown());
        }
        if let Some(v) = self.verdicts.iter().find(|v| v.noise == "ddpm") {
            let met = v.chunk_speedup >= TARGET_DDPM.0
                && v.episode_speedup >= TARGET_DDPM.1
                && v.as_successful;
            s.push_str(&format!(
                "\nTarget (this project): DDPM + HVTS ≥ {:.0}× per chunk and ≥ {:.0}× per episode over its DDPM-50 twin at no lower success: {:.2}× / {:.2}× → **{}**\n",
                TARGET_DDPM.0,
                TARGET_DDPM.1,
                v.chunk_speedup,
                v.episode_speedup,
                if met { "met" } else { "not met" }
            ));
        }
        s
    }
}

fn kind_of(t: &toml::Table) -> &str {
    t.get("kind").and_then(|k| k.as_str()).unwrap_or("?")
}

fn fixed_steps(v: &ResolvedVariant) -> Option<usize> {
    (kind_of(&v.scheduler) == "fixed")
        .then(|| v.scheduler.get("n_denoise_steps")?.as_integer())
        .flatten()
        .and_then(|n| usize::try_from(n).ok())
}

/// What each variant is: the first must be fixed DDPM-50 (the paper's
/// baseline); each HVTS variant needs a twin, a fixed variant with the same
/// `[noise]` table and the paper's N_d for it ([`twin_steps`]).
///
/// # Errors
/// A message saying which variant lacks what.
pub fn roles(variants: &[ResolvedVariant]) -> std::result::Result<Vec<Role>, String> {
    let is_twin_for = |v: &ResolvedVariant, noise: &toml::Table| {
        v.noise == *noise
            && fixed_steps(v).is_some()
            && fixed_steps(v) == twin_steps(kind_of(noise))
    };
    match variants.first() {
        Some(v) if kind_of(&v.noise) == "ddpm" && fixed_steps(v) == Some(50) => {}
        _ => {
            return Err("the first variant must be the paper's baseline: noise `ddpm`, scheduler `fixed` with n_denoise_steps = 50 (see examples/configs/demo.toml)".into())
        }
    }
    if !variants.iter().any(|v| kind_of(&v.scheduler) == "hvts") {
        return Err("no variant with scheduler `hvts` to benchmark".into());
    }
    let mut roles = vec![Role::Extra; variants.len()];
    for (i, v) in variants.iter().enumerate() {
        if kind_of(&v.scheduler) != "hvts" {
            continue;
        }
        let noise = kind_of(&v.noise);
        let steps = twin_steps(noise).ok_or_else(|| {
            format!("variant `{}` uses noise `{noise}`; the benchmark knows the paper's baselines of `ddpm` (50 steps) and `ddim` (25)", v.label)
        })?;
        let twin = variants
            .iter()
            .position(|t| is_twin_for(t, &v.noise))
            .ok_or_else(|| {
                format!(
                    "variant `{}` (hvts, {noise}) has no twin: add a variant with scheduler `fixed`, n_denoise_steps = {steps} and exactly the same `noise` table (kind, timestep_spacing, ...) so that only the schedule differs",
                    v.label
                )
            })?;
        roles[i] = Role::Hvts { twin };
        if roles[twin] == Role::Extra {
            roles[twin] = Role::Twin;
        }
    }
    roles[0] = Role::Baseline;
    Ok(roles)
}

/// [`roles`] of a composed config's `[[eval.variants]]`.
pub fn variant_roles(comp: &Composition) -> Result<(Vec<ResolvedVariant>, Vec<Role>)> {
    let opts = vadf_runtime::eval::eval_options(comp)?;
    if opts.batch > 1 {
        // the verdicts compare chunk latencies; batched calls' are not one chunk's
        return Err(VadfError::Config {
            file: comp.file.clone(),
            key: "eval.batch".into(),
            message: format!(
                "{}: the benchmark compares the latency of one chunk, which batched \
                 episodes do not measure; set `[eval] batch = 1` (workers are fine)",
                opts.batch
            ),
        });
    }
    let variants = if opts.variants.is_empty() {
        Vec::new()
    } else {
        vadf_runtime::eval::resolve(comp, &opts)?
    };
    let roles = roles(&variants).map_err(|message| VadfError::Config {
        file: comp.file.clone(),
        key: "eval.variants".into(),
        message,
    })?;
    Ok((variants, roles))
}

/// Every variant's episodes over all checkpoints, checkpoint by checkpoint,
/// each checkpoint's in seed order as evaluation returns them (so that two
/// variants' lists pair up; [`Speedup::paired`] checks that they do).
pub fn episodes_by_variant(eval: &EvalReport) -> Vec<Vec<EpisodeRecord>> {
    let n = eval.per_checkpoint.first().map_or(0, |(_, r)| r.len());
    (0..n)
        .map(|v| {
            eval.per_checkpoint
                .iter()
                .flat_map(|(_, results)| results[v].episodes.iter().cloned())
                .collect()
        })
        .collect()
}

/// Each HVTS row judged against its twin's; `episodes` per variant as
/// [`episodes_by_variant`] gives them.
///
/// # Errors
/// A variant's episodes do not pair with its twin's.
pub fn verdicts(
    variants: &[ResolvedVariant],
    roles: &[Role],
    rows: &[ReportRow],
    episodes: &[Vec<EpisodeRecord>],
) -> Result<Vec<Verdict>> {
    roles
        .iter()
        .enumerate()
        .filter_map(|(i, role)| match role {
            Role::Hvts { twin } => Some((i, *twin)),
            _ => None,
        })
        .map(|(i, twin)| {
            let speedup = Speedup::paired(&episodes[twin], &episodes[i])
                .map_err(|m| VadfError::invalid(format!("variant `{}`", variants[i].label), m))?;
            Ok(Verdict::judge(
                kind_of(&variants[i].noise),
                &rows[i],
                &rows[twin],
                speedup,
                rows[i].speedup.mean,
            ))
        })
        .collect()
}

/// `Checkpoint `a``, or `3 checkpoints: `a`, `b`, `c``.
pub fn checkpoint_list(checkpoints: &[PathBuf]) -> String {
    let names: Vec<String> = checkpoints
        .iter()
        .map(|c| format!("`{}`", c.display()))
        .collect();
    match names.len() {
        1 => format!("Checkpoint {}", names[0]),
        n => format!("{n} checkpoints (training seeds): {}", names.join(", ")),
    }
}

/// Refuses fewer episodes than [`MIN_EPISODES`].
pub fn check_episodes(episodes: usize) -> Result<()> {
    if episodes < MIN_EPISODES {
        return Err(VadfError::invalid(
            "--episodes",
            format!("{episodes} is too few for the benchmark; use {MIN_EPISODES} or more"),
        ));
    }
    Ok(())
}

/// The config at `config` with `[eval] episodes` set and `edit` applied,
/// written to `out/config.toml` and composed as if it were the original file
/// (relative paths resolve as they do for `vadf eval`), its plugin libraries
/// loaded if `allow` allows them, validated.
pub fn compose(
    config: &Path,
    episodes: usize,
    out: &Path,
    allow: &vadf_runtime::AllowList,
    edit: impl FnOnce(&mut toml::Table) -> Result<()>,
) -> Result<Composition> {
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    let text = std::fs::read_to_string(config).map_err(|e| VadfError::io(config, e))?;
    let mut t: toml::Table = toml::from_str(&text)
        .map_err(|e| VadfError::invalid(config.display().to_string(), e.to_string()))?;
    t.entry("eval")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .ok_or_else(|| VadfError::invalid("[eval]", "must be a table"))?
        .insert("episodes".into(), toml::Value::Integer(episodes as i64));
    edit(&mut t)?;
    let text = toml::to_string(&t).map_err(|e| VadfError::invalid("config", e.to_string()))?;
    report::write_text(&out.join("config.toml"), &text)?;
    let mut comp = Composition::from_str(config, &text)?;
    comp.load_plugins(allow)?;
    comp.validate()?;
    Ok(comp)
}

/// Runs the benchmark: every variant of the config on `episodes` seeds
/// (at least [`MIN_EPISODES`]), writing `bench-hvts.md`/`.json`, the
/// evaluation files and plots into `out`. The config's plugin libraries
/// load if `allow` allows them.
pub fn bench_hvts(
    config: &Path,
    checkpoints: &[PathBuf],
    episodes: usize,
    out: &Path,
    allow: &vadf_runtime::AllowList,
) -> Result<HvtsBench> {
    check_episodes(episodes)?;
    let comp = compose(config, episodes, out, allow, |_| Ok(()))?;
    let (variants, roles) = variant_roles(&comp)?;
    let eval = report::evaluate_checkpoints(&comp, checkpoints, out)?;
    let opts = vadf_runtime::eval::eval_options(&comp)?;
    let bench = HvtsBench {
        checkpoints: checkpoints.to_vec(),
        episodes,
        first_seed: opts.first_seed,
        verdicts: verdicts(&variants, &roles, &eval.rows, &episodes_by_variant(&eval))?,
        roles,
        rows: eval.rows,
    };
    crate::report::write_text(&out.join("bench-hvts.md"), &bench.markdown())?;
    crate::report::write_json(&out.join("bench-hvts.json"), &bench)?;
    Ok(bench)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_runtime::eval::interval::wilson;
    use vadf_runtime::eval::MeanStd;

    /// A row of `successes` / 50 with `chunk_ms` per chunk and `episode_ms` per episode.
    fn row(label: &str, successes: usize, chunk_ms: f64, episode_ms: f64) -> ReportRow {
        let m = |x: f64| MeanStd::of(&[x]);
        ReportRow {
            label: label.into(),
            checkpoints: 1,
            episodes: 50,
            success: m(successes as f64 / 50.0),
            successes,
            success_ci: wilson(successes, 50),
            early_success: m(0.5),
            mean_denoise_steps: m(10.0),
            mean_action_steps: m(8.0),
            chunk_latency_ms: m(chunk_ms),
            episode_latency_ms: m(episode_ms),
            scheduler_ms: m(0.0),
            control_ms: m(episode_ms),
            chunks_per_episode: m(20.0),
            chunk_hz: m(1e3 / chunk_ms),
            speedup: m(1.0),
            episode_speedup: m(1.0),
        }
    }

    fn variant(label: &str, noise: &str, spacing: &str, scheduler: &str) -> ResolvedVariant {
        ResolvedVariant {
            label: label.into(),
            key: String::new(),
            noise: toml::from_str(&format!(
                "kind = \"{noise}\"\ntimestep_spacing = \"{spacing}\""
            ))
            .unwrap(),
            scheduler: toml::from_str(scheduler).unwrap(),
        }
    }

    /// 50 episodes (seeds 0..50) of 20 chunks at about `chunk_ms` (±10%
    /// from episode to episode, in a pattern that `mix` changes) plus
    /// `scheduler_ms` per chunk.
    fn episodes(chunk_ms: f64, scheduler_ms: f64, mix: u64) -> Vec<EpisodeRecord> {
        (0..50u64)
            .map(|seed| {
                let jitter = 1.0 + 0.1 * ((seed * mix % 21) as f64 / 10.0 - 1.0);
                EpisodeRecord {
                    seed,
                    success: true,
                    early_success: true,
                    steps: 160,
                    max_reward: 1.0,
                    chunks: (0..20)
                        .map(|c| vadf_runtime::rollout::ChunkRecord {
                            step: 8 * c,
                            stage: None,
                            true_stage: None,
                            n_action_steps: 8,
                            n_denoise_steps: 10,
                            latency_ms: chunk_ms * jitter,
                            scheduler_ms,
                            stall_ms: chunk_ms * jitter,
                            skipped_actions: 0,
                            note: None,
                        })
                        .collect(),
                }
            })
            .collect()
    }

    /// Twin and variant with independent episode-to-episode noise.
    fn speedup(twin: (f64, f64), variant: (f64, f64)) -> Speedup {
        Speedup::paired(
            &episodes(twin.0, twin.1, 2),
            &episodes(variant.0, variant.1, 5),
        )
        .unwrap()
    }

    const FIXED_50: &str = "kind = \"fixed\"\nn_action_steps = 8\nn_denoise_steps = 50";
    const FIXED_25: &str = "kind = \"fixed\"\nn_action_steps = 8\nn_denoise_steps = 25";
    const FIXED_100: &str = "kind = \"fixed\"\nn_action_steps = 8\nn_denoise_steps = 100";
    const HVTS: &str = "kind = \"hvts\"";

    #[test]
    fn a_variant_slower_than_its_twin_is_not_met_whatever_its_success() {
        let twin = row("DDIM-25", 40, 12.4, 248.0);
        // Slower per chunk (the 15.2 vs 12.4 ms), so slower per episode too.
        let s = speedup((12.4, 0.0), (15.2, 0.0));
        assert!(s.chunk_ci[1] < 1.0, "{s:?}");
        let v = Verdict::judge("ddim", &row("DDIM + HVTS", 45, 15.2, 304.0), &twin, s, 9.0);
        assert!(!v.met && !v.faster && v.as_successful);
        assert!(
            v.markdown().contains(
                "**not met** (slower per chunk than its twin, slower per episode than its twin)"
            ),
            "{}",
            v.markdown()
        );
        // Faster per chunk, slower per episode (an oracle that stalls the loop).
        let s = speedup((12.4, 0.0), (6.0, 10.0));
        let v = Verdict::judge("ddim", &row("DDIM + HVTS", 45, 6.0, 320.0), &twin, s, 9.0);
        assert!(
            !v.met && v.markdown().contains("slower per episode"),
            "{}",
            v.markdown()
        );
        // 2% faster on average is within the episodes' noise: not claimed.
        let s = speedup((12.4, 0.0), (12.4 / 1.01, 0.0));
        assert!(s.chunk > 1.0 && s.chunk_ci[0] < 1.0, "{s:?}");
        let v = Verdict::judge("ddim", &row("DDIM + HVTS", 45, 12.2, 244.0), &twin, s, 9.0);
        assert!(
            !v.faster
                && v.markdown()
                    .contains("not faster per chunk than its twin beyond the interval"),
            "{}",
            v.markdown()
        );
    }

    #[test]
    fn a_variant_significantly_less_successful_is_not_met_a_noisy_dip_is() {
        let twin = row("DDPM-50", 48, 60.0, 1200.0);
        // 36/50 vs 48/50: Newcombe's interval lies below 0.
        let s = speedup((60.0, 0.0), (30.0, 0.0));
        let v = Verdict::judge("ddpm", &row("DDPM + HVTS", 36, 30.0, 400.0), &twin, s, 2.0);
        assert!(v.faster && !v.as_successful && !v.met);
        assert!(v.success_difference[1] < 0.0);
        assert!(v.markdown().contains("significantly less successful"));
        // 46/50 vs 48/50: within the interval, met.
        // The same noise in both arms: the ratio is exact, its interval a point.
        let s = Speedup::paired(&episodes(60.0, 0.0, 2), &episodes(20.0, 0.0, 2)).unwrap();
        let v = Verdict::judge("ddpm", &row("DDPM + HVTS", 46, 20.0, 400.0), &twin, s, 2.0);
        assert!(v.met, "{}", v.markdown());
        assert!((v.chunk_speedup - 3.0).abs() < 1e-9 && (v.episode_speedup - 3.0).abs() < 1e-9);
        assert!(
            v.markdown().contains("3.00× [3.00, 3.00] per chunk"),
            "{}",
            v.markdown()
        );
        assert!(
            v.markdown().contains("92.0% [81.2, 96.8]"),
            "{}",
            v.markdown()
        );
    }

    #[test]
    fn twins_share_the_noise_table_and_take_the_papers_step_counts() {
        let vs = [
            variant("DDPM-50", "ddpm", "trailing", FIXED_50),
            variant("DDPM + HVTS", "ddpm", "trailing", HVTS),
            variant("DDIM-25", "ddim", "trailing", FIXED_25),
            variant("DDIM + HVTS", "ddim", "trailing", HVTS),
            variant("DDPM-100", "ddpm", "trailing", FIXED_100),
        ];
        let r = roles(&vs).unwrap();
        assert_eq!(
            r,
            [
                Role::Baseline,
                Role::Hvts { twin: 0 },
                Role::Twin,
                Role::Hvts { twin: 2 },
                Role::Extra
            ]
        );
        // A twin with another timestep spacing is no twin.
        let mut other = vs.clone();
        other[2] = variant("DDIM-25", "ddim", "leading", FIXED_25);
        let e = roles(&other).unwrap_err();
        assert!(
            e.contains("`DDIM + HVTS` (hvts, ddim) has no twin")
                && e.contains("n_denoise_steps = 25"),
            "{e}"
        );
        // The baseline must be fixed DDPM-50.
        let e = roles(&vs[4..]).unwrap_err();
        assert!(
            e.contains("first variant must be the paper's baseline"),
            "{e}"
        );
        let e = roles(&vs[..1]).unwrap_err();
        assert!(e.contains("no variant with scheduler `hvts`"), "{e}");
    }

    #[test]
    fn the_report_shows_every_verdict_and_the_target() {
        let vs = [
            variant("DDPM-50", "ddpm", "trailing", FIXED_50),
            variant("DDPM + HVTS", "ddpm", "trailing", HVTS),
        ];
        let roles = roles(&vs).unwrap();
        let rows = [
            row("DDPM-50", 48, 60.0, 1200.0),
            row("DDPM + HVTS", 48, 40.0, 800.0),
        ];
        let eps = [episodes(60.0, 0.0, 2), episodes(40.0, 0.0, 5)];
        let b = HvtsBench {
            checkpoints: vec!["ck".into()],
            episodes: 50,
            first_seed: 7,
            verdicts: verdicts(&vs, &roles, &rows, &eps).unwrap(),
            roles,
            rows: rows.to_vec(),
        };
        let md = b.markdown();
        assert!(md.contains("7..57") && md.contains("**met**"), "{md}");
        assert!(
            md.lines().any(|l| l.starts_with("Target")
                && l.contains(": 1.")
                && l.ends_with("**not met**")),
            "the 2×/3× target: {md}"
        );
        // Arms that ran other seeds are refused, not compared.
        let mut other = eps[1].clone();
        other[3].seed = 99;
        let e = Speedup::paired(&eps[0], &other).unwrap_err();
        assert!(e.contains("seed 99 paired with the twin's seed 3"), "{e}");
        assert!(Speedup::paired(&eps[0], &eps[1][1..]).is_err());
    }
}
