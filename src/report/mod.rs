//! Reports a researcher would publish: `report.md` and `report.json` written
//! from the same data (so the tables match), plus SVG plots.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vadf_api::{Result, VadfError};
use vadf_runtime::eval::{self, VariantResult};
use vadf_runtime::Composition;

pub mod plots;
pub mod tables;
pub mod video;
mod write;

pub use tables::{rows_markdown, ReportRow};
pub use write::{write_json, write_text};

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
    /// Episode videos written (`[eval] videos`; relative to the output folder).
    #[serde(default)]
    pub videos: Vec<Video>,
}

/// One episode video of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Video {
    /// The variant.
    pub variant: String,
    /// The episode's reset seed.
    pub seed: u64,
    /// The GIF, relative to the output folder.
    pub path: String,
}

/// `Episode videos` of report.md: each video under its variant and seed.
pub fn videos_markdown(videos: &[Video]) -> String {
    if videos.is_empty() {
        return String::new();
    }
    let mut s = String::from("\n## Episode videos\n\n");
    for v in videos {
        s.push_str(&format!(
            "{} (seed {}):\n\n![{}, seed {}]({})\n\n",
            v.variant, v.seed, v.variant, v.seed, v.path
        ));
    }
    s
}

/// `label` as a file name: lowercase ASCII letters and digits, `-` between words.
fn slug(label: &str) -> String {
    let mut s = String::new();
    for c in label.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('-') && !s.is_empty() {
            s.push('-');
        }
    }
    s.trim_end_matches('-').to_string()
}

/// Evaluates each checkpoint with every variant and writes `eval.json`,
/// `report.md`, `report.json` and plots into `dir`.
pub fn evaluate_checkpoints(
    comp: &Composition,
    checkpoints: &[PathBuf],
    dir: &Path,
) -> Result<EvalReport> {
    evaluate_checkpoints_with(comp, checkpoints, dir, &|robot| Ok(robot))
}

/// [`evaluate_checkpoints`] with each robot passed through `wrap`
/// ([`vadf_runtime::eval::evaluate_with`]).
pub fn evaluate_checkpoints_with(
    comp: &Composition,
    checkpoints: &[PathBuf],
    dir: &Path,
    wrap: &dyn Fn(Box<dyn vadf_api::RobotIo>) -> vadf_runtime::Result<Box<dyn vadf_api::RobotIo>>,
) -> Result<EvalReport> {
    std::fs::create_dir_all(dir).map_err(|e| VadfError::io(dir, e))?;
    let opts = eval::eval_options(comp)?;
    let n_variants = opts.variants.len().max(1);
    let bar = indicatif::ProgressBar::new((checkpoints.len() * n_variants * opts.episodes) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "eval {bar:30} {pos}/{len} episodes [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // `[eval] videos`: the first seeds of every variant, on the first checkpoint.
    let film = video::Film::new(opts.first_seed..opts.first_seed + opts.videos as u64);
    let mut videos: Vec<Video> = Vec::new();
    let mut video_error: Option<VadfError> = None;
    let mut per_checkpoint = Vec::new();
    for (k, ckpt) in checkpoints.iter().enumerate() {
        let mut ok = 0usize;
        let mut n = 0usize;
        let filming = k == 0 && opts.videos > 0;
        let hz = std::sync::OnceLock::new();
        let film_wrap = |robot: Box<dyn vadf_api::RobotIo>| -> vadf_runtime::Result<Box<dyn vadf_api::RobotIo>> {
            let robot = wrap(robot)?;
            hz.get_or_init(|| robot.spec().control_hz);
            Ok(if filming {
                Box::new(video::Filming::new(robot, film.clone()))
            } else {
                robot
            })
        };
        let results = eval::evaluate_with(comp, ckpt, &film_wrap, |label, rec| {
            n += 1;
            ok += rec.success as usize;
            bar.set_message(format!("{label}: {ok}/{n} success"));
            bar.inc(1);
            let Some(frames) = film.take(rec.seed) else {
                return;
            };
            let path = format!("videos/{}-seed{}.gif", slug(label), rec.seed);
            let hz = hz.get().copied().unwrap_or(10.0);
            let written = std::fs::create_dir_all(dir.join("videos"))
                .map_err(|e| VadfError::io(dir.join("videos"), e))
                .and_then(|()| video::write_gif(&dir.join(&path), label, rec, &frames, hz));
            match written {
                Ok(()) => videos.push(Video {
                    variant: label.to_string(),
                    seed: rec.seed,
                    path,
                }),
                Err(e) => {
                    video_error.get_or_insert(e);
                }
            }
        })?;
        per_checkpoint.push((ckpt.clone(), results));
    }
    bar.finish_and_clear();
    if let Some(e) = video_error {
        return Err(e);
    }
    let mut report = build_report(dir, per_checkpoint)?;
    report.videos = videos;
    let batched = match opts.batch {
        1 => String::new(),
        n => format!(
            "Episodes ran {n} side by side per worker (`[eval] batch`): the latencies and \
             speedups below are the batched calls', not one chunk's; measure latency with \
             `batch = 1`.\n\n"
        ),
    };
    let md = format!(
        "# Evaluation: {}\n\nCheckpoints: {}\n\nEpisodes per variant: {} (reset seeds {}..{}); robot `{}`.\n\n{batched}{}\n{}",
        comp.config.name,
        checkpoints.iter().map(|c| format!("`{}`", c.display())).collect::<Vec<_>>().join(", "),
        opts.episodes,
        opts.first_seed,
        opts.first_seed + opts.episodes as u64,
        comp.table("robot").and_then(|t| t.get("kind")).and_then(|k| k.as_str()).unwrap_or("?"),
        report.table_markdown,
        report.plots.iter().map(|p| format!("![{p}]({p})\n")).collect::<String>(),
    ) + &videos_markdown(&report.videos);
    write_text(&dir.join("report.md"), &md)?;
    write_json(
        &dir.join("report.json"),
        &serde_json::json!({ "rows": report.rows, "plots": report.plots, "videos": report.videos }),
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
        plots::success_vs_latency(&dir.join(p), &rows)?;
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
                plots::stage_timeline(&dir.join(p), &v.summary.label, ep)?;
                plots.push(p.to_string());
            }
        }
    }
    let report = EvalReport {
        table_markdown: rows_markdown(&rows),
        rows,
        per_checkpoint,
        plots,
        videos: Vec::new(),
    };
    write_json(&dir.join("eval.json"), &report)?;
    Ok(report)
}
