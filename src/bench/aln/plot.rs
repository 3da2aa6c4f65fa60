//! `curves.svg`: one panel per schedule (success vs training steps, each
//! arm's mean over seeds with a mean ± std band) and a last panel with the
//! validation loss (log scale), in the same colours.
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use vadf_api::{Result, VadfError};

use super::report::AlnBenchReport;
use crate::bench::stats::MeanStd;

/// A drawing operation's result on the SVG backend.
type PlotResult<T> = std::result::Result<T, DrawingAreaErrorKind<std::io::Error>>;

/// Draws `curves.svg`; errors name the file.
pub fn curves(path: &Path, r: &AlnBenchReport) -> Result<()> {
    draw(path, r).map_err(|e| VadfError::invalid(format!("plot {}", path.display()), e.to_string()))
}

fn draw(path: &Path, r: &AlnBenchReport) -> PlotResult<()> {
    let panels = r.schedules.len() + 1;
    let root = SVGBackend::new(path, (1000, 420 * panels as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((panels, 1));
    let x1 = r.steps.max(1) as f64;
    for (i, name) in r.schedules.iter().enumerate() {
        let series: Vec<(&str, &[(usize, MeanStd)])> = r
            .arms
            .iter()
            .filter_map(|a| {
                a.schedules
                    .get(i)
                    .map(|s| (a.name.as_str(), s.curve.as_slice()))
            })
            .collect();
        let caption = format!(
            "success vs steps, {name} (band: mean ± std over {} seeds)",
            r.seeds.len()
        );
        success_panel(&areas[i], &caption, x1, &series, i == 0)?;
    }
    let val: Vec<(&str, &[(usize, MeanStd)])> = r
        .arms
        .iter()
        .map(|a| (a.name.as_str(), a.val_curve.as_slice()))
        .collect();
    loss_panel(&areas[panels - 1], x1, &val)?;
    root.present()?;
    Ok(())
}

/// Upper then reversed lower edge of a mean ± std band, `y` mapped by `f`.
fn band(c: &[(usize, MeanStd)], f: impl Fn(f64) -> f64) -> Vec<(f64, f64)> {
    let up = c.iter().map(|(s, m)| (*s as f64, f(m.mean + m.std)));
    let down = c.iter().rev().map(|(s, m)| (*s as f64, f(m.mean - m.std)));
    up.chain(down).collect()
}

fn success_panel(
    area: &DrawingArea<SVGBackend, Shift>,
    caption: &str,
    x1: f64,
    series: &[(&str, &[(usize, MeanStd)])],
    legend: bool,
) -> PlotResult<()> {
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..x1, 0f64..1f64)?;
    chart
        .configure_mesh()
        .x_desc("training step")
        .y_desc("success rate")
        .draw()?;
    for (i, (name, c)) in series.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        let clamp = |y: f64| y.clamp(0.0, 1.0);
        chart.draw_series([Polygon::new(band(c, clamp), colour.mix(0.12).filled())])?;
        let pts: Vec<(f64, f64)> = c.iter().map(|(s, m)| (*s as f64, m.mean)).collect();
        let line = chart.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?;
        if legend {
            line.label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
    }
    if legend {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    Ok(())
}

fn loss_panel(
    area: &DrawingArea<SVGBackend, Shift>,
    x1: f64,
    series: &[(&str, &[(usize, MeanStd)])],
) -> PlotResult<()> {
    let all = || {
        series
            .iter()
            .flat_map(|(_, c)| c.iter().map(|p| p.1.mean))
            .filter(|v| v.is_finite() && *v > 0.0)
    };
    let (lo, hi) = (
        all().fold(f64::INFINITY, f64::min),
        all().fold(0f64, f64::max),
    );
    let (lo, hi) = if hi > lo {
        (lo * 0.8, hi * 1.2)
    } else {
        (1e-3, 1.0)
    };
    let mut chart = ChartBuilder::on(area)
        .caption(
            "validation loss (band: mean ± std over seeds)",
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..x1, (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("training step")
        .y_desc("val loss (log)")
        .draw()?;
    for (i, (_, c)) in series.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        let clamp = |y: f64| y.clamp(lo, hi);
        chart.draw_series([Polygon::new(band(c, clamp), colour.mix(0.12).filled())])?;
        let pts: Vec<(f64, f64)> = c.iter().map(|(s, m)| (*s as f64, clamp(m.mean))).collect();
        chart.draw_series(LineSeries::new(pts, colour.stroke_width(2)))?;
    }
    Ok(())
}
