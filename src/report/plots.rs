//! Plots (SVG, no system fonts needed): of training (loss curves, π(k) over
//! training as a heat map, loss per timestep bucket, trajectory weights) and
//! of evaluation (success vs latency, a stage timeline).
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use vadf_api::{Result, VadfError};
use vadf_runtime::rollout::EpisodeRecord;
use vadf_runtime::trainer::TrainSummary;

use super::tables::ReportRow;
use super::write::perr;

/// The training plots [`write_plots`] writes.
pub const TRAIN_PLOTS: [&str; 4] = [
    "loss.svg",
    "pi_heatmap.svg",
    "loss_per_timestep.svg",
    "trajectory_weights.svg",
];

/// Writes `loss.svg`, `pi_heatmap.svg`, `loss_per_timestep.svg` and
/// `trajectory_weights.svg` into `dir` (each only when it has data); returns
/// the files written.
pub fn write_plots(dir: &Path, s: &TrainSummary) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| VadfError::io(dir, e))?;
    let [loss, pi, buckets, weights] = TRAIN_PLOTS.map(|f| dir.join(f));
    let mut out = Vec::new();
    if !s.losses.is_empty() {
        let p = loss;
        loss_plot(&p, s)?;
        out.push(p);
    }
    if s.pi_history.len() >= 2 {
        let p = pi;
        pi_heatmap(&p, s)?;
        out.push(p);
    }
    if !s.loss_per_bucket.is_empty() {
        let p = buckets;
        let bars: Vec<(String, f64)> = s
            .loss_per_bucket
            .iter()
            .map(|&(lo, hi, l)| (format!("{lo}-{hi}"), l))
            .collect();
        bar_plot(
            &p,
            "loss per timestep bucket",
            "timestep k",
            "mean loss",
            &bars,
        )?;
        out.push(p);
    }
    if !s.trajectory_weights.is_empty() {
        let p = weights;
        let bars: Vec<(String, f64)> = s
            .trajectory_weights
            .iter()
            .enumerate()
            .map(|(i, &w)| {
                let ep = s.train_episodes.get(i).copied().unwrap_or(i);
                (format!("{ep}"), w as f64)
            })
            .collect();
        bar_plot(
            &p,
            "trajectory weights (end of training)",
            "episode",
            "weight",
            &bars,
        )?;
        out.push(p);
    }
    Ok(out)
}

fn loss_plot(path: &Path, s: &TrainSummary) -> Result<()> {
    let e = perr(path);
    let pts: Vec<(f64, f64)> = s
        .losses
        .iter()
        .enumerate()
        .map(|(i, &l)| ((s.start_step + i + 1) as f64, (l as f64).max(1e-12)))
        .collect();
    let w = (pts.len() / 50).max(1);
    let smooth: Vec<(f64, f64)> = pts
        .windows(w)
        .map(|win| {
            (
                win[win.len() - 1].0,
                win.iter().map(|p| p.1).sum::<f64>() / win.len() as f64,
            )
        })
        .collect();
    let val: Vec<(f64, f64)> = s
        .val_losses
        .iter()
        .map(|&(st, v)| (st as f64, v.max(1e-12)))
        .collect();
    let all = pts.iter().chain(&val).map(|p| p.1);
    let (lo, hi) = all.fold((f64::INFINITY, 0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if hi > lo {
        (lo * 0.9, hi * 1.1)
    } else {
        (lo * 0.5, lo * 2.0)
    };
    let x0 = s.start_step as f64;
    let x1 = (s.start_step + s.losses.len()) as f64 + 1.0;
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("training and validation loss", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("loss (log)")
        .draw()
        .map_err(&e)?;
    chart
        .draw_series(LineSeries::new(pts, RGBColor(170, 190, 230)))
        .map_err(&e)?;
    chart
        .draw_series(LineSeries::new(smooth, BLUE.stroke_width(2)))
        .map_err(&e)?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    if !val.is_empty() {
        chart
            .draw_series(LineSeries::new(val.clone(), RED.stroke_width(2)))
            .map_err(&e)?
            .label("validation")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        chart
            .draw_series(val.iter().map(|&p| Circle::new(p, 3, RED.filled())))
            .map_err(&e)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

/// Dark blue → teal → yellow for `v` in [0, 1].
fn heat(v: f64) -> RGBColor {
    let stops = [
        (68.0, 1.0, 84.0),
        (33.0, 145.0, 140.0),
        (253.0, 231.0, 37.0),
    ];
    let v = v.clamp(0.0, 1.0) * 2.0;
    let i = (v.floor() as usize).min(1);
    let f = v - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    let m = |x: f64, y: f64| (x + (y - x) * f).round() as u8;
    RGBColor(m(a.0, b.0), m(a.1, b.1), m(a.2, b.2))
}

fn pi_heatmap(path: &Path, s: &TrainSummary) -> Result<()> {
    let e = perr(path);
    let k = s.pi_history[0].1.len().max(1);
    let pmax = s
        .pi_history
        .iter()
        .flat_map(|(_, p)| p.iter())
        .fold(0f32, |a, &b| a.max(b)) as f64;
    // colour scale: 0 → dark, uniform (1/K) → middle, ≥ 2/K (or the max) → bright
    let top = pmax.max(2.0 / k as f64);
    let n = s.pi_history.len();
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "timestep sampler π(k) over training (uniform 1/K = {:.4}, max {pmax:.4})",
                1.0 / k as f64
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..n as f64, 0f64..k as f64)
        .map_err(&e)?;
    let steps: Vec<usize> = s.pi_history.iter().map(|h| h.0).collect();
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("step")
        .y_desc("timestep k")
        .x_label_formatter(&|x| {
            let i = (*x as usize).min(steps.len() - 1);
            format!("{}", steps[i])
        })
        .draw()
        .map_err(&e)?;
    let cells = s.pi_history.iter().enumerate().flat_map(|(i, (_, p))| {
        p.iter().enumerate().map(move |(j, &v)| {
            let c = heat(v as f64 / top);
            Rectangle::new(
                [(i as f64, j as f64), (i as f64 + 1.0, j as f64 + 1.0)],
                c.filled(),
            )
        })
    });
    chart.draw_series(cells).map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

fn bar_plot(
    path: &Path,
    title: &str,
    xdesc: &str,
    ydesc: &str,
    bars: &[(String, f64)],
) -> Result<()> {
    let e = perr(path);
    let hi = bars.iter().map(|b| b.1).fold(0f64, f64::max);
    let hi = if hi > 0.0 { hi * 1.1 } else { 1.0 };
    let n = bars.len();
    let root = SVGBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..n as f64, 0f64..hi)
        .map_err(&e)?;
    let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
    chart
        .configure_mesh()
        .x_desc(xdesc)
        .y_desc(ydesc)
        .x_labels(n.min(20))
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            labels.get(i).cloned().unwrap_or_default()
        })
        .draw()
        .map_err(&e)?;
    chart
        .draw_series(bars.iter().enumerate().map(|(i, b)| {
            Rectangle::new(
                [(i as f64 + 0.1, 0.0), (i as f64 + 0.9, b.1.max(0.0))],
                RGBColor(70, 110, 180).filled(),
            )
        }))
        .map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}

/// Success rate against control-thread time per episode (policy +
/// scheduler, what the per-episode speedup compares), one point per variant.
pub(crate) fn success_vs_latency(path: &Path, rows: &[ReportRow]) -> Result<()> {
    let e = perr(path);
    let root = SVGBackend::new(path, (720, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let xmax = rows.iter().map(|r| r.control_ms.mean).fold(1.0, f64::max) * 1.15;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "success vs control-thread time per episode",
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..xmax, 0.0..105.0)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc("control-thread time per episode (ms): policy + scheduler")
        .y_desc("success (%)")
        .draw()
        .map_err(&e)?;
    for (i, r) in rows.iter().enumerate() {
        let c = Palette99::pick(i).to_rgba();
        let pt = (r.control_ms.mean, 100.0 * r.success.mean);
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
/// The stages an episode went through, with N_d and N_a per chunk.
pub(crate) fn stage_timeline(path: &Path, label: &str, ep: &EpisodeRecord) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_are_written_and_non_empty() {
        let d = tempfile::tempdir().unwrap();
        let s = TrainSummary {
            steps: 30,
            start_step: 0,
            losses: (0..30).map(|i| 1.0 / (1.0 + i as f32)).collect(),
            final_loss: 0.03,
            val_losses: vec![(10, 0.2), (20, 0.1), (30, 0.05)],
            final_val_loss: Some(0.05),
            pi_history: (0..4)
                .map(|i| {
                    (
                        i * 10,
                        (0..10).map(|k| (1 + k * i) as f32 / 100.0).collect(),
                    )
                })
                .collect(),
            loss_per_bucket: (0..10)
                .map(|b| (b * 10, b * 10 + 9, 0.1 * b as f64))
                .collect(),
            trajectory_weights: vec![0.5, 1.5, 1.0],
            train_episodes: vec![0, 2, 3],
            trajectory_labels: Vec::new(),
            val_episodes: vec![1],
            world_size: 1,
            mean_step_ms: 1.0,
            last_checkpoint: None,
        };
        let files = write_plots(d.path(), &s).unwrap();
        assert_eq!(files.len(), 4);
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            assert!(
                text.starts_with("<svg") && text.len() > 1000,
                "{}",
                f.display()
            );
            assert!(text.contains("<text"), "{} has labels", f.display());
        }
        let heat = std::fs::read_to_string(d.path().join("pi_heatmap.svg")).unwrap();
        assert!(
            heat.matches("<rect").count() >= 40,
            "one cell per (snapshot, k)"
        );
    }
}

/// A table as a heat map: `values[r][c]` = (the value colouring the cell,
/// its label); colours span the values' range.
pub fn heat_table(
    path: &Path,
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<(f64, String)>],
) -> Result<()> {
    let e = perr(path);
    let finite = || {
        values
            .iter()
            .flatten()
            .map(|v| v.0)
            .filter(|v| v.is_finite())
    };
    let (lo, hi) = (
        finite().fold(f64::INFINITY, f64::min),
        finite().fold(f64::NEG_INFINITY, f64::max),
    );
    let span = if hi > lo { hi - lo } else { 1.0 };
    let root = SVGBackend::new(path, (900, 120 + 110 * rows.len() as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(&e)?;
    let (nr, nc) = (rows.len().max(1) as f64, cols.len().max(1) as f64);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(90)
        .build_cartesian_2d(0f64..nc, 0f64..nr)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(cols.len())
        .y_labels(rows.len())
        .x_label_formatter(&|x| cols.get(*x as usize).cloned().unwrap_or_default())
        .y_label_formatter(&|y| rows.get(*y as usize).cloned().unwrap_or_default())
        .draw()
        .map_err(&e)?;
    let cells = values.iter().enumerate().flat_map(|(r, row)| {
        row.iter().enumerate().map(move |(c, (v, _))| {
            let colour = if v.is_finite() {
                heat((v - lo) / span)
            } else {
                RGBColor(200, 200, 200)
            };
            Rectangle::new(
                [(c as f64, r as f64), (c as f64 + 1.0, r as f64 + 1.0)],
                colour.filled(),
            )
        })
    });
    chart.draw_series(cells).map_err(&e)?;
    let labels = values.iter().enumerate().flat_map(|(r, row)| {
        row.iter().enumerate().map(move |(c, (_, text))| {
            Text::new(
                text.clone(),
                (c as f64 + 0.1, r as f64 + 0.55),
                ("sans-serif", 18).into_font().color(&BLACK),
            )
        })
    });
    chart.draw_series(labels).map_err(&e)?;
    root.present().map_err(&e)?;
    Ok(())
}
