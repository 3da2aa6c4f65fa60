//! The results table: one row per variant, mean ± std over checkpoints.
use serde::{Deserialize, Serialize};
use vadf_runtime::eval::interval::wilson;
use vadf_runtime::eval::{EvalSummary, MeanStd};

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
    /// Successes over all checkpoints' episodes.
    #[serde(default)]
    pub successes: usize,
    /// Wilson's 95% interval of the pooled success rate (all episodes of all checkpoints).
    #[serde(default)]
    pub success_ci: [f64; 2],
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
    /// Scheduler time on the control thread per chunk, ms (a blocking oracle's classification).
    #[serde(default)]
    pub scheduler_ms: MeanStd,
    /// Control-thread time per episode (policy + scheduler), ms.
    #[serde(default)]
    pub control_ms: MeanStd,
    /// Chunks per episode.
    #[serde(default)]
    pub chunks_per_episode: MeanStd,
    /// Chunks per second of policy time.
    pub chunk_hz: MeanStd,
    /// Baseline chunk latency / this one.
    pub speedup: MeanStd,
    /// Baseline control-thread time per episode / this one.
    pub episode_speedup: MeanStd,
}

impl ReportRow {
    /// Aggregates one variant's summaries over checkpoints.
    pub fn from_summaries(s: &[&EvalSummary]) -> Self {
        let f = |g: &dyn Fn(&EvalSummary) -> f64| {
            MeanStd::of(&s.iter().map(|x| g(x)).collect::<Vec<_>>())
        };
        let successes = s.iter().map(|x| x.successes).sum();
        let episodes: usize = s.iter().map(|x| x.episodes).sum();
        ReportRow {
            label: s[0].label.clone(),
            checkpoints: s.len(),
            episodes: s[0].episodes,
            success: f(&|x| x.success_rate),
            successes,
            success_ci: wilson(successes, episodes),
            early_success: f(&|x| x.early_success_rate),
            mean_denoise_steps: f(&|x| x.mean_denoise_steps),
            mean_action_steps: f(&|x| x.mean_action_steps),
            chunk_latency_ms: f(&|x| x.chunk_latency_ms.mean),
            episode_latency_ms: f(&|x| x.episode_latency_ms.mean),
            scheduler_ms: f(&|x| x.scheduler_ms.mean),
            control_ms: f(&|x| x.control_ms.mean),
            chunks_per_episode: f(&|x| x.chunks_per_episode),
            chunk_hz: f(&|x| x.chunk_hz),
            speedup: f(&|x| x.speedup.unwrap_or(1.0)),
            episode_speedup: f(&|x| x.episode_speedup.unwrap_or(1.0)),
        }
    }
}

/// A success rate as Markdown: mean (± std over checkpoints when several)
/// and the pooled Wilson 95% interval.
pub fn success_cell(r: &ReportRow) -> String {
    let [lo, hi] = r.success_ci;
    let spread = if r.checkpoints > 1 {
        format!(" ± {:.1}", 100.0 * r.success.std)
    } else {
        String::new()
    };
    format!(
        "{:.1}{spread}% [{:.1}, {:.1}]",
        100.0 * r.success.mean,
        100.0 * lo,
        100.0 * hi
    )
}

/// The results table in Markdown (what report.md shows of `rows`).
pub fn rows_markdown(rows: &[ReportRow]) -> String {
    let mut s = String::from(
        "| variant | ckpts × episodes | success [95% CI] | early success | mean N_d | mean N_a | chunks / episode | policy / chunk (ms) | scheduler / chunk (ms) | control / episode (ms) | chunk Hz | speedup / chunk | speedup / episode |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let pct = |m: &MeanStd| format!("{:.1} ± {:.1}%", 100.0 * m.mean, 100.0 * m.std);
    for r in rows {
        s.push_str(&format!(
            "| {} | {} × {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.2} | {:.2} | {:.0} | {:.1} | {:.2}× | {:.2}× |\n",
            r.label,
            r.checkpoints,
            r.episodes,
            success_cell(r),
            pct(&r.early_success),
            r.mean_denoise_steps.mean,
            r.mean_action_steps.mean,
            r.chunks_per_episode.mean,
            r.chunk_latency_ms.mean,
            r.scheduler_ms.mean,
            r.control_ms.mean,
            r.chunk_hz.mean,
            r.speedup.mean,
            r.episode_speedup.mean,
        ));
    }
    s.push_str("\nLatencies are wall time on the control thread: the policy's `predict` per chunk, the scheduler's `plan` + `observe` per chunk (a blocking stage oracle classifies there), their sum per episode (the robot's own stepping excluded). Speedups: the first row's figure / this row's.\n");
    s
}
