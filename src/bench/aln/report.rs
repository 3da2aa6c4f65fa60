//! `vadf bench aln`'s report: what ran, the tables (stdout and `report.md`
//! from the same rows), `report.json`, and the plots.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};

use super::plan::BenchPlan;
use super::summary::{ArmSummary, ScheduleSummary, OVERHEAD_TARGET};
use super::sweep::Sweep;
use crate::bench::stats::MeanStd;

/// What `vadf bench aln` reports (`report.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlnBenchReport {
    /// The config file.
    pub config: PathBuf,
    /// What ran.
    pub plan: BenchPlan,
    /// Steps per run.
    pub steps: usize,
    /// Batch size.
    pub batch_size: usize,
    /// The training seeds.
    pub seeds: Vec<u64>,
    /// Episodes per schedule and checkpoint, and the first reset seed.
    pub episodes: (usize, u64),
    /// The `[eval]` variants (fixed schedules), in order.
    pub schedules: Vec<String>,
    /// torch intra-op threads.
    pub threads: i32,
    /// The λ sweep (`None` when no arm needs it).
    pub sweep: Option<Sweep>,
    /// Every arm, in the plan's order.
    pub arms: Vec<ArmSummary>,
    /// Wall time of the whole bench, s.
    pub wall_s: f64,
}

/// `m ± s` with `d` decimals, or `–`.
fn ms(s: &Option<MeanStd>, d: usize) -> String {
    s.map(|s| format!("{s:.d$}")).unwrap_or_else(|| "–".into())
}

/// A percentage `m ± s %`, or `–`.
fn pct(s: &Option<MeanStd>) -> String {
    s.map(|s| format!("{:+.2} ± {:.2} %", 100.0 * s.mean, 100.0 * s.std))
        .unwrap_or_else(|| "–".into())
}

/// A table's heading line, as text or a Markdown `##`.
fn heading(h: &str, markdown: bool) -> String {
    if markdown {
        format!("## {h}\n\n")
    } else {
        format!("{h}\n")
    }
}

/// Rows under headers, as aligned text or a Markdown table.
fn render(headers: &[String], rows: &[Vec<String>], markdown: bool) -> String {
    if markdown {
        let line = |c: &[String]| format!("| {} |\n", c.join(" | "));
        let rule = format!("|{}\n", "---|".repeat(headers.len()));
        return line(headers) + &rule + &rows.iter().map(|r| line(r)).collect::<String>();
    }
    let w: Vec<usize> = (0..headers.len())
        .map(|i| {
            rows.iter()
                .map(|r| r[i].chars().count())
                .chain([headers[i].chars().count()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |c: &[String]| {
        let cells: Vec<String> = c.iter().zip(&w).map(|(x, w)| format!("{x:<w$}")).collect();
        cells.join("  ").trim_end().to_string() + "\n"
    };
    line(headers) + &rows.iter().map(|r| line(r)).collect::<String>()
}

impl AlnBenchReport {
    /// One schedule's table: success per checkpoint, steps to target, the
    /// paired comparison with uniform.
    fn schedule_table(&self, i: usize, markdown: bool) -> String {
        fn of(a: &ArmSummary, i: usize) -> Option<&ScheduleSummary> {
            a.schedules.get(i)
        }
        let steps: Vec<usize> = self
            .arms
            .first()
            .and_then(|a| of(a, i))
            .map(|s| s.curve.iter().map(|p| p.0).collect())
            .unwrap_or_default();
        let mut headers = vec!["arm".to_string(), "samplers".into()];
        headers.extend(steps.iter().map(|s| format!("@{s}")));
        headers.extend([
            format!("steps to {:.0} %", 100.0 * self.plan.target_success),
            "Δ vs uniform [t 95 %]".into(),
            "bootstrap 95 %".into(),
            "final pooled Δ [Newcombe]".into(),
            "verdict".into(),
        ]);
        let rows: Vec<Vec<String>> = self
            .arms
            .iter()
            .filter_map(|a| of(a, i).map(|s| (a, s)))
            .map(|(a, s)| {
                let mut r = vec![a.name.clone(), format!("{}+{}", a.samplers.0, a.samplers.1)];
                r.extend(steps.iter().map(|st| {
                    s.curve
                        .iter()
                        .find(|p| p.0 == *st)
                        .map(|p| format!("{:.2}", p.1))
                        .unwrap_or_else(|| "–".into())
                }));
                r.push(format!(
                    "{} ({}/{})",
                    ms(&s.steps_to_target, 0),
                    s.reached,
                    a.runs.len()
                ));
                let iv = |x: [f64; 2]| format!("[{:+.3}, {:+.3}]", x[0], x[1]);
                match &s.vs_uniform {
                    Some(p) => r.extend([
                        format!("{:+.3} {}", p.mean, iv(p.t_ci)),
                        iv(p.bootstrap_ci),
                        iv(p.final_pooled_ci),
                        p.verdict.to_string(),
                    ]),
                    None => r.extend(["(reference)".into(), "".into(), "".into(), "".into()]),
                }
                r
            })
            .collect();
        render(&headers, &rows, markdown)
    }

    /// Validation loss, π(k) at the end and the per-step cost per arm.
    fn training_table(&self, markdown: bool) -> String {
        let headers: Vec<String> = [
            "arm",
            "final val loss",
            "Δ val vs uniform",
            "H(π) end",
            "K·max π end",
            "step ms",
            "sampler ms",
            "overhead direct",
            "end to end",
            "≤ 2 %",
        ]
        .map(String::from)
        .to_vec();
        let rows: Vec<Vec<String>> = self
            .arms
            .iter()
            .map(|a| {
                let mean = |f: fn(&super::run::RunResult) -> f64| {
                    ms(
                        &MeanStd::nonempty(&a.runs.iter().map(f).collect::<Vec<_>>()),
                        3,
                    )
                };
                let o = a.overhead.as_ref();
                vec![
                    a.name.clone(),
                    ms(&a.final_val, 5),
                    ms(&a.val_diff, 5),
                    mean(|r| r.final_sampler_entropy),
                    mean(|r| r.final_pi_peak),
                    ms(&a.step_ms, 1),
                    ms(&a.sampler_ms, 3),
                    o.map(|o| pct(&o.direct)).unwrap_or_default(),
                    o.map(|o| pct(&o.end_to_end)).unwrap_or_default(),
                    match o.and_then(|o| o.meets) {
                        Some(true) => "meets".into(),
                        Some(false) => "MISSES".into(),
                        None => "".into(),
                    },
                ]
            })
            .collect();
        render(&headers, &rows, markdown)
    }

    /// Per re-weighting run on labelled data: each labelled group's mean
    /// weight against the clean episodes' (empty when no run has labels).
    fn label_table(&self, markdown: bool) -> Option<String> {
        let headers: Vec<String> = [
            "arm",
            "seed",
            "label",
            "episodes",
            "mean weight",
            "clean (episodes)",
            "ratio",
            "Δ [Welch 95 %]",
            "direction",
        ]
        .map(String::from)
        .to_vec();
        let rows: Vec<Vec<String>> = self
            .arms
            .iter()
            .filter(|a| a.same_as.is_none())
            .flat_map(|a| a.runs.iter().map(move |r| (a, r)))
            .flat_map(|(a, r)| {
                r.label_weights.iter().map(move |c| {
                    vec![
                        a.name.clone(),
                        r.seed.to_string(),
                        c.label.clone(),
                        c.episodes.to_string(),
                        format!("{:.4}", c.mean),
                        format!("{:.4} ({})", c.clean_mean, c.clean_episodes),
                        format!("{:.3}", c.ratio),
                        format!("[{:+.4}, {:+.4}]", c.diff_ci[0], c.diff_ci[1]),
                        c.direction.to_string(),
                    ]
                })
            })
            .collect();
        (!rows.is_empty()).then(|| render(&headers, &rows, markdown))
    }

    /// What ran, the sweep and how to read the test.
    pub fn notes(&self) -> String {
        let sweep = match &self.sweep {
            Some(s) => format!(
                "λ sweep (ALN mean, no re-weighting, training seed {}, by final validation loss): {}; chosen λ = {} (aln-best)\n",
                s.seed,
                s.points
                    .iter()
                    .map(|p| format!("λ {} → {:.5}", p.lambda, p.final_val_loss))
                    .collect::<Vec<_>>()
                    .join(", "),
                s.best.map(|b| b.to_string()).unwrap_or_else(|| "none".into())
            ),
            None => String::new(),
        };
        let reused: String = self
            .arms
            .iter()
            .filter_map(|a| {
                a.same_as
                    .as_ref()
                    .map(|o| format!("{} trains as {o} (its runs reused)\n", a.name))
            })
            .collect();
        let top = self
            .arms
            .iter()
            .flat_map(|a| a.schedules.iter().flat_map(|s| s.curve.iter()))
            .fold(0f64, |m, p| m.max(p.1.mean));
        let nothing = if top == 0.0 {
            "every success rate is 0 %: the success columns and verdicts compare nothing at this budget (train longer: --steps)\n"
        } else {
            ""
        };
        format!(
            "{} arms × {} training seeds {:?} × {} steps (batch {}), evaluated at every checkpoint \
             (every {} steps) on {} episodes per schedule (reset seeds {}..), {} torch threads, {:.1} min\n\
             {sweep}{reused}{nothing}\
             Δ vs uniform: per training seed, arm − uniform success averaged over the checkpoints; \
             verdict from the paired t 95 % interval (df = seeds − 1: with 3 seeds t = 4.30, only a large, \
             consistent difference is significant; the bootstrap over 3 seeds has 10 distinct resamples \
             and is shown for reference only). Overhead: (sampler ms − uniform's) / uniform's median step, \
             per seed pair; target ≤ {:.0} %.\n",
            self.arms.len(),
            self.seeds.len(),
            self.seeds,
            self.steps,
            self.batch_size,
            self.plan.eval_every,
            self.episodes.0,
            self.episodes.1,
            self.threads,
            self.wall_s / 60.0,
            100.0 * OVERHEAD_TARGET,
        )
    }

    /// The tables, as text (`markdown` false) or Markdown.
    pub fn tables(&self, markdown: bool) -> String {
        let mut s = String::new();
        for (i, name) in self.schedules.iter().enumerate() {
            s.push_str(&heading(
                &format!("success vs steps, {name} (mean ± std over seeds)"),
                markdown,
            ));
            s.push_str(&self.schedule_table(i, markdown));
            s.push('\n');
        }
        s.push_str(&heading(
            "training: validation loss, π(k), per-step cost",
            markdown,
        ));
        s.push_str(&self.training_table(markdown));
        if let Some(t) = self.label_table(markdown) {
            s.push('\n');
            s.push_str(&heading(
                "trajectory weights by data label (end of training; the paper's intent: hard ⇒ higher)",
                markdown,
            ));
            s.push_str(&t);
        }
        s
    }

    /// `report.md`: notes, tables, plots, π(k) heat maps of the ALN runs.
    pub fn markdown(&self) -> String {
        let heat: String = self
            .arms
            .iter()
            .filter(|a| a.samplers.0 == "aln" && a.same_as.is_none())
            .filter_map(|a| a.runs.first().map(|r| (a, r)))
            .map(|(a, r)| {
                let dir = super::run::run_dir(&a.name, r.seed);
                format!(
                    "- {} seed {}: ![π(k)]({}/pi_heatmap.svg)\n",
                    a.name,
                    r.seed,
                    dir.display()
                )
            })
            .collect();
        format!(
            "# vadf bench aln\n\nconfig: `{}`\n\n{}\n{}\n![success and validation loss vs steps](curves.svg)\n\n\
             π(k) over training (every run's own `pi_heatmap.svg` and `summary.json` `pi_history`):\n\n{heat}",
            self.config.display(),
            self.notes().replace('\n', "\n\n"),
            self.tables(true),
        )
    }
}

/// Writes `report.json`, `report.md` and `curves.svg` into `out`.
pub fn write_report(out: &Path, report: &AlnBenchReport) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| VadfError::io(out, e))?;
    let js = out.join("report.json");
    crate::report::write_json(&js, report)?;
    let md = out.join("report.md");
    crate::report::write_text(&md, &report.markdown())?;
    let svg = out.join("curves.svg");
    super::plot::curves(&svg, report)?;
    Ok(vec![js, md, svg])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_markdown_tables_hold_the_same_cells() {
        let h = vec!["arm".to_string(), "x".into()];
        let rows = vec![
            vec!["uniform".to_string(), "0.5".into()],
            vec!["kim".into(), "WORSE".into()],
        ];
        let t = render(&h, &rows, false);
        assert_eq!(t.lines().nth(2), Some("kim      WORSE"));
        let m = render(&h, &rows, true);
        assert!(
            m.starts_with("| arm | x |\n|---|---|\n| uniform | 0.5 |"),
            "{m}"
        );
    }
}
