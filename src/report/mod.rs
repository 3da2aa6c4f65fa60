//! Reports a researcher would publish: `report.md` and `report.json` written
//! from the same data (so the tables match), plus SVG plots.
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};

use crate::eval::{EvalSummary, MeanStd};
use crate::rollout::EpisodeRecord;
use crate::run::{self, VariantResult};
use crate::Composition;

/// One row of the results table: a variant, mean ± std over checkpoints
/// (training seeds); std is 0 with one checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportRow {
    /// Variant label.
    pub label: String,
    /// Checkpoints (training seeds) aggregated.
    pub checkpoints: usize,
    /// Episodes per checkpoint.
    pub episodes: usize,
    /// Success rate.
    pub success: MeanStd,
    /// Success within the first half of the step limit.
    pub early_success: MeanStd,
    /// Mean denoising steps per chunk.
    pub mean_denoise_steps: MeanStd,
    /// Mean executed actions per chunk.
    pub mean_action_steps: MeanStd,
    /// Policy latency per chunk, ms.
    pub chunk_latency_ms: MeanStd,
    /// Policy time per episode, ms.
    pub episode_latency_ms: MeanStd,
    /// Chunks per second of policy time.
    pub chunk_hz: MeanStd,
    /// Baseline chunk latency / this one.
    pub speedup: MeanStd,
    /// Baseline policy time per episode / this one.
    pub episode_speedup: MeanStd,
}

impl ReportRow {
    /// Aggregates one variant's summaries over checkpoints.
    pub fn from_summaries(s: &[&EvalSummary]) -> Self {
        let f = |g: &dyn Fn(&EvalSummary) -> f64| {
            MeanStd::of(&s.iter().map(|x| g(x)).collect::<Vec<_>>())
        };
        ReportRow {
            label: s[0].label.clone(),
            checkpoints: s.len(),
            episodes: s[0].episodes,
            success: f(&|x| x.success_rate),
            early_success: f(&|x| x.early_success_rate),
            mean_denoise_steps: f(&|x| x.mean_denoise_steps),
            mean_action_steps: f(&|x| x.mean_action_steps),
            chunk_latency_ms: f(&|x| x.chunk_latency_ms.mean),
            episode_latency_ms: f(&|x| x.episode_latency_ms.mean),
            chunk_hz: f(&|x| x.chunk_hz),
            speedup: f(&|x| x.speedup.unwrap_or(1.0)),
            episode_speedup: f(&|x| x.episode_speedup.unwrap_or(1.0)),
        }
    }
}

/// The results table in Markdown (what report.md shows of `rows`).
pub fn rows_markdown(rows: &[ReportRow]) -> String {
    let mut s = String::from(
        "| variant | ckpts × episodes | success | early success | mean N_d | mean N_a | latency / chunk (ms) | policy time / episode (ms) | chunk Hz | speedup | episode speedup |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let pct = |m: &MeanStd| format!("{:.1} ± {:.1}%", 100.0 * m.mean, 100.0 * m.std);
    for r in rows {
        s.push_str(&format!(
            "| {} | {} × {} | {} | {} | {:.1} | {:.1} | {:.2} | {:.0} | {:.1} | {:.2}× | {:.2}× |\n",
            r.label,
            r.checkpoints,
            r.episodes,
            pct(&r.success),
            pct(&r.early_success),
            r.mean_denoise_steps,
            r.mean_action_steps,
            r.chunk_latency_ms,
            r.episode_latency_ms,
            r.chunk_hz,
            r.speedup.mean,
            r.episode_speedup.mean,
        ));
    }
    s
}

/// What `evaluate_checkpoints` returns and writes as `eval.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    /// Table rows, one per variant.
    pub rows: Vec<ReportRow>,
    /// Raw results per checkpoint.
    pub per_checkpoint: Vec<(PathBuf, Vec<VariantResult>)>,
    /// The rows as Markdown.
    pub table_markdown: String,
    /// Plots written (relative to the output folder).
    pub plots: Vec<String>,
}

/// Evaluates each checkpoint with every variant and writes `eval.json`,
/// `report.md`, `report.json` and plots into `dir`.
pub fn evaluate_checkpoints(
    comp: &Composition,
    checkpoints: &[PathBuf],
    dir: &Path,
) -> Result<EvalReport> {
    std::fs::create_dir_all(dir).map_err(|e| VadfError::io(dir, e))?;
    let opts = run::eval_options(comp)?;
    let n_variants = opts.variants.len().max(1);
    let bar = indicatif::ProgressBar::new((checkpoints.len() * n_variants * opts.episodes) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "eval {bar:30} {pos}/{len} episodes [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut per_checkpoint = Vec::new();
    for ckpt in checkpoints {
        let mut ok = 0usize;
        let mut n = 0usize;
        let results = run::evaluate(comp, ckpt, |label, rec| {
            n += 1;
            ok += rec.success as usize;
            bar.set_message(format!("{label}: {ok}/{n} success"));
            bar.inc(1);
        })?;
        per_checkpoint.push((ckpt.clone(), results));
    }
    bar.finish_and_clear();
    let report = build_report(dir, per_checkpoint)?;
    let md = format!(
        "# Evaluation: {}\n\nCheckpoints: {}\n\nEpisodes per variant: {} (reset seeds {}..{}); robot `{}`.\n\n{}\n{}",
        comp.config.name,
        checkpoints.iter().map(|c| format!("`{}`", c.display())).collect::<Vec<_>>().join(", "),
        opts.episodes,
        opts.first_seed,
        opts.first_seed + opts.episodes as u64,
        comp.table("robot").and_then(|t| t.get("kind")).and_then(|k| k.as_str()).unwrap_or("?"),
        report.table_markdown,
        report.plots.iter().map(|p| format!("![{p}]({p})\n")).collect::<String>(),
    );
    write_text(&dir.join("report.md"), &md)?;
    write_json(
        &dir.join("report.json"),
        &serde_json::json!({ "rows": report.rows, "plots": report.plots }),
    )?;
    Ok(report)
}

/// Aggregates per-checkpoint results into rows and writes `eval.json` and the plots.
pub fn build_report(
    dir: &Path,
    per_checkpoint: Vec<(PathBuf, Vec<VariantResult>)>,
) -> Result<EvalReport> {
    let n_variants = per_checkpoint.first().map(|(_, v)| v.len()).unwrap_or(0);
    let rows: Vec<ReportRow> = (0..n_variants)
        .map(|i| {
            ReportRow::from_summaries(
                &per_checkpoint
                    .iter()
                    .map(|(_, v)| &v[i].summary)
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    let mut plots = Vec::new();
    if let Some((_, variants)) = per_checkpoint.first() {
        let p = "success_vs_latency.svg";
        success_vs_latency(&dir.join(p), &rows)?;
        plots.push(p.to_string());
        if let Some(v) = variants
            .iter()
            .find(|v| {
                v.episodes.iter().any(|e| {
                    e.chunks
                        .iter()
                        .any(|c| c.stage.is_some() && c.note.is_none())
                }) && v.summary.label.to_lowercase().contains("hvts")
            })
            .or(variants.last())
        {
            if let Some(ep) = v.episodes.iter().find(|e| e.success).or(v.episodes.first()) {
                let p = "stage_timeline.svg";
                stage_timeline(&dir.join(p), &v.summary.label, ep)?;
                plots.push(p.to_string());
            }
        }
    }
    let report = EvalReport {
        table_markdown: rows_markdown(&rows),
        rows,
        per_checkpoint,
        plots,
    };
    write_json(&dir.join("eval.json"), &report)?;
    Ok(report)
}

fn write_text(path: &Path, s: &str) -> Result<()> {
    std::fs::write(path, s).map_err(|e| VadfError::io(path, e))
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let s = serde_json::to_string_pretty(v)
        .map_err(|e| VadfError::invalid(path.display().to_string(), e.to_string()))?;
    write_text(path, &s)
}

fn perr<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> VadfError + '_ {
    move |e| VadfError::invalid(format!("plot {}", path.display()), e.to_string())
}

/// Success rate against policy time per episode, one point per variant.
fn success_vs_latency(path: &Path, rows: &[ReportRow]) -> Result<()> {
    let e = perr(path);
    let root = SVGBackend::new(path, (720, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let xmax = rows
        .iter()
        .map(|r| r.episode_latency_ms.mean)
        .fold(1.0, f64::max)
        * 1.15;
    let mut chart = ChartBuilder::on(&root)
        .caption("success vs policy time per episode", ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..xmax, 0.0..105.0)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("policy time per episode (ms)")
        .y_desc("success (%)")
        .draw()
        .map_err(&e)?;
    for (i, r) in rows.iter().enumerate() {
        let c = Palette99::pick(i).to_rgba();
        let pt = (r.episode_latency_ms.mean, 100.0 * r.success.mean);
        chart
            .draw_series(std::iter::once(Circle::new(pt, 6, c.filled())))
            .map_err(&e)?
            .label(r.label.clone())
            .legend(move |(x, y)| Circle::new((x, y), 5, c.filled()));
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

/// One episode's chunks over time: the stage believed, and N_a / N_d per chunk.
fn stage_timeline(path: &Path, label: &str, ep: &EpisodeRecord) -> Result<()> {
    let e = perr(path);
    let root = SVGBackend::new(path, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let steps = ep.steps.max(1) as f64;
    let nd_max = ep
        .chunks
        .iter()
        .map(|c| c.n_denoise_steps)
        .max()
        .unwrap_or(1) as f64
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{label}: episode seed {} ({})",
                ep.seed,
                if ep.success { "success" } else { "failure" }
            ),
            ("sans-serif", 18),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..steps, 0.0..nd_max)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("control step")
        .y_desc("N_d (bars) / N_a (line)")
        .draw()
        .map_err(&e)?;
    let mut stages: Vec<String> = Vec::new();
    for c in &ep.chunks {
        let s = c.stage.clone().unwrap_or_else(|| "-".into());
        if !stages.contains(&s) {
            stages.push(s);
        }
    }
    for (i, c) in ep.chunks.iter().enumerate() {
        let end = ep.chunks.get(i + 1).map(|n| n.step).unwrap_or(ep.steps) as f64;
        let s = c.stage.clone().unwrap_or_else(|| "-".into());
        let color = Palette99::pick(stages.iter().position(|x| *x == s).unwrap_or(0)).to_rgba();
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(c.step as f64, 0.0), (end, c.n_denoise_steps as f64)],
                color.mix(0.6).filled(),
            )))
            .map_err(&e)?;
    }
    for (i, s) in stages.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
            .map_err(&e)?
            .label(s.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
    }
    let na: Vec<(f64, f64)> = ep
        .chunks
        .iter()
        .flat_map(|c| [(c.step as f64, c.n_action_steps as f64)])
        .collect();
    chart
        .draw_series(LineSeries::new(na, BLACK.stroke_width(2)))
        .map_err(&e)?
        .label("N_a")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 12, y)], BLACK));
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}
