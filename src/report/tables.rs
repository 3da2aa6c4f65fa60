//! The results table: one row per variant, mean ± std over checkpoints.
use serde::{Deserialize, Serialize};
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
