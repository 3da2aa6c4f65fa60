//! `vadf bench hvts`: fixed vs HVTS schedules with DDPM and DDIM on the same
//! seeds, against the paper's latency table (benches/README.md, "Reference
//! figures": DDPM+VADF 1.35×, DDIM+VADF 2.46×, both vs fixed DDPM), at a
//! success rate no lower than the fixed schedule's with the same noise scheduler.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};

use crate::report::{self, ReportRow};
use vadf_runtime::Composition;

/// The paper's speedup of DDPM + VADF over fixed DDPM (Push-T latency table).
pub const PAPER_DDPM_SPEEDUP: f64 = 1.35;
/// The paper's speedup of DDIM + VADF over fixed DDPM.
pub const PAPER_DDIM_SPEEDUP: f64 = 2.46;
/// The floor on episodes per variant.
pub const MIN_EPISODES: usize = 50;

/// One HVTS variant judged against its target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// The HVTS variant's label.
    pub label: String,
    /// The fixed variant with the same noise scheduler it is held to.
    pub fixed_label: String,
    /// Noise scheduler kind (`ddpm`, `ddim`).
    pub noise: String,
    /// Chunk-latency speedup over the baseline (first variant, fixed DDPM).
    pub speedup: f64,
    /// The paper's figure for this noise scheduler.
    pub paper_speedup: f64,
    /// Success rate of the HVTS variant.
    pub success: f64,
    /// Success rate of the fixed variant with the same noise scheduler.
    pub fixed_success: f64,
    /// Faster than the paper and no less successful than fixed.
    pub met: bool,
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct HvtsBench {
    /// Checkpoint evaluated.
    pub checkpoint: PathBuf,
    /// Episodes per variant (same reset seeds for all).
    pub episodes: usize,
    /// First reset seed.
    pub first_seed: u64,
    /// One row per variant (the paper's latency-table columns).
    pub rows: Vec<ReportRow>,
    /// Each HVTS variant against its target.
    pub verdicts: Vec<Verdict>,
}

impl HvtsBench {
    /// The result as Markdown: the table, then one line per verdict.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# `vadf bench hvts`\n\nCheckpoint `{}`; {} episodes per variant, reset seeds {}..{}; speedup = fixed DDPM's policy latency per chunk / the variant's.\n\n{}\n",
            self.checkpoint.display(),
            self.episodes,
            self.first_seed,
            self.first_seed + self.episodes as u64,
            report::rows_markdown(&self.rows)
        );
        for v in &self.verdicts {
            s.push_str(&format!(
                "- {}: {:.2}× vs the paper's {:.2}× ({}), success {:.1}% vs {:.1}% for `{}` → **{}**\n",
                v.label,
                v.speedup,
                v.paper_speedup,
                v.noise,
                100.0 * v.success,
                100.0 * v.fixed_success,
                v.fixed_label,
                if v.met { "met" } else { "not met" }
            ));
        }
        s
    }
}

fn kind_of(t: &toml::Table) -> String {
    t.get("kind")
        .and_then(|k| k.as_str())
        .unwrap_or("?")
        .to_string()
}

/// Checks the config's `[[eval.variants]]` form the benchmark: the first is
/// fixed DDPM, and every HVTS variant has a fixed one with the same noise
/// scheduler. Returns `(label, noise kind, scheduler kind)` per variant.
pub fn variant_kinds(comp: &Composition) -> Result<Vec<(String, String, String)>> {
    let opts = vadf_runtime::eval::eval_options(comp)?;
    let kinds: Vec<(String, String, String)> = if opts.variants.is_empty() {
        Vec::new()
    } else {
        vadf_runtime::eval::resolve(comp, &opts)?
            .into_iter()
            .map(|v| (v.label, kind_of(&v.noise), kind_of(&v.scheduler)))
            .collect()
    };
    let bad = |message: String| VadfError::Config {
        file: comp.file.clone(),
        key: "eval.variants".into(),
        message,
    };
    match kinds.first() {
        Some((_, n, s)) if n == "ddpm" && s == "fixed" => {}
        _ => {
            return Err(bad(
                "the first variant must be the baseline: noise `ddpm`, scheduler `fixed` (see examples/configs/demo.toml)".into(),
            ))
        }
    }
    if !kinds.iter().any(|(_, _, s)| s == "hvts") {
        return Err(bad("no variant with scheduler `hvts` to benchmark".into()));
    }
    for (label, n, s) in &kinds {
        if s == "hvts" && !kinds.iter().any(|(_, m, f)| m == n && f == "fixed") {
            return Err(bad(format!(
                "variant `{label}` (hvts, {n}) has no fixed variant with noise `{n}` to compare success with"
            )));
        }
    }
    Ok(kinds)
}

/// Judges each HVTS row against the paper and its fixed counterpart.
pub fn verdicts(kinds: &[(String, String, String)], rows: &[ReportRow]) -> Vec<Verdict> {
    let mut out = Vec::new();
    for (i, (label, noise, sched)) in kinds.iter().enumerate() {
        if sched != "hvts" {
            continue;
        }
        let Some(j) = kinds
            .iter()
            .position(|(_, n, s)| n == noise && s == "fixed")
        else {
            continue;
        };
        let paper = if noise == "ddim" {
            PAPER_DDIM_SPEEDUP
        } else {
            PAPER_DDPM_SPEEDUP
        };
        let (speedup, success, fixed_success) = (
            rows[i].speedup.mean,
            rows[i].success.mean,
            rows[j].success.mean,
        );
        out.push(Verdict {
            label: label.clone(),
            fixed_label: kinds[j].0.clone(),
            noise: noise.clone(),
            speedup,
            paper_speedup: paper,
            success,
            fixed_success,
            met: speedup > paper && success >= fixed_success,
        });
    }
    out
}

/// Runs the benchmark: every variant of the config on `episodes` seeds
/// (at least [`MIN_EPISODES`]), writing `bench-hvts.md`/`.json`, the
/// evaluation files and plots into `out`. The config's plugin libraries
/// load if `allow` allows them.
pub fn bench_hvts(
    config: &Path,
    checkpoint: &Path,
    episodes: usize,
    out: &Path,
    allow: &vadf_runtime::AllowList,
) -> Result<HvtsBench> {
    if episodes < MIN_EPISODES {
        return Err(VadfError::invalid(
            "--episodes",
            format!("{episodes} is too few for the benchmark; use {MIN_EPISODES} or more"),
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    // The config with the episode count overridden, kept next to the results.
    let text = std::fs::read_to_string(config).map_err(|e| VadfError::io(config, e))?;
    let mut t: toml::Table = toml::from_str(&text)
        .map_err(|e| VadfError::invalid(config.display().to_string(), e.to_string()))?;
    t.entry("eval")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .ok_or_else(|| VadfError::invalid("[eval]", "must be a table"))?
        .insert("episodes".into(), toml::Value::Integer(episodes as i64));
    let text = toml::to_string(&t).map_err(|e| VadfError::invalid("config", e.to_string()))?;
    // Parsed as if it were the original file, so relative paths (schedule
    // tables) resolve as they do for `vadf eval`.
    let mut comp = Composition::from_str(config, &text)?;
    comp.load_plugins(allow)?;
    comp.validate()?;
    let kinds = variant_kinds(&comp)?;
    let eval = report::evaluate_checkpoints(&comp, &[checkpoint.to_path_buf()], out)?;
    let opts = vadf_runtime::eval::eval_options(&comp)?;
    let bench = HvtsBench {
        checkpoint: checkpoint.to_path_buf(),
        episodes,
        first_seed: opts.first_seed,
        verdicts: verdicts(&kinds, &eval.rows),
        rows: eval.rows,
    };
    crate::report::write_text(&out.join("bench-hvts.md"), &bench.markdown())?;
    crate::report::write_json(&out.join("bench-hvts.json"), &bench)?;
    Ok(bench)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vadf_runtime::eval::MeanStd;

    fn row(label: &str, success: f64, speedup: f64) -> ReportRow {
        let m = |x: f64| MeanStd::of(&[x]);
        ReportRow {
            label: label.into(),
            checkpoints: 1,
            episodes: 50,
            success: m(success),
            early_success: m(success),
            mean_denoise_steps: m(10.0),
            mean_action_steps: m(8.0),
            chunk_latency_ms: m(1.0),
            episode_latency_ms: m(10.0),
            chunk_hz: m(1.0),
            speedup: m(speedup),
            episode_speedup: m(speedup),
        }
    }

    fn k(l: &str, n: &str, s: &str) -> (String, String, String) {
        (l.into(), n.into(), s.into())
    }

    #[test]
    fn each_hvts_variant_is_held_to_its_own_fixed_variant_and_the_paper() {
        let kinds = [
            k("ddpm fixed", "ddpm", "fixed"),
            k("ddpm hvts", "ddpm", "hvts"),
            k("ddim fixed", "ddim", "fixed"),
            k("ddim hvts", "ddim", "hvts"),
        ];
        let rows = [
            row("ddpm fixed", 0.8, 1.0),
            row("ddpm hvts", 0.82, 2.0),
            row("ddim fixed", 0.9, 9.0),
            row("ddim hvts", 0.88, 20.0),
        ];
        let v = verdicts(&kinds, &rows);
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].fixed_label, "ddpm fixed");
        assert_eq!(v[0].paper_speedup, PAPER_DDPM_SPEEDUP);
        assert!(v[0].met, "faster than 1.35x and no less successful");
        assert_eq!(v[1].fixed_label, "ddim fixed");
        assert_eq!(v[1].paper_speedup, PAPER_DDIM_SPEEDUP);
        assert!(!v[1].met, "fast, but 88% < the fixed DDIM's 90%");
        let slow = [row("ddpm fixed", 0.8, 1.0), row("ddpm hvts", 0.9, 1.2)];
        assert!(
            !verdicts(&kinds[..2], &slow)[0].met,
            "1.2x is below the paper's 1.35x"
        );
        let md = HvtsBench {
            checkpoint: "ck".into(),
            episodes: 50,
            first_seed: 7,
            rows: rows.to_vec(),
            verdicts: v,
        }
        .markdown();
        assert!(
            md.contains("**met**") && md.contains("**not met**") && md.contains("7..57"),
            "{md}"
        );
    }
}
