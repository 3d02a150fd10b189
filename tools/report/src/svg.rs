//! The frame every vocam plot shares: an SVG page on white, the legend box, and the file
//! written under a temporary name and renamed, so no reader ever sees half a plot; the
//! latency-distribution plot (percentile axis) of the run report and the benchmarks; and
//! the final-error distributions of the evaluations.

use std::path::Path;

use anyhow::Context;
use hdrhistogram::Histogram;
use plotters::coord::Shift;
use plotters::prelude::*;

pub type Page<'a> = DrawingArea<SVGBackend<'a>, Shift>;

/// A plotters error as an anyhow error (their error types carry no `std::error::Error`
/// bound for every backend).
pub fn plot_error(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow::anyhow!("{e:?}")
}

/// Draws `size` pixels with `draw` on a white page and writes them to `path` atomically.
pub fn write_svg(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Page) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = path.with_extension("partial.svg");
    {
        let page = SVGBackend::new(&tmp, size).into_drawing_area();
        page.fill(&WHITE).map_err(plot_error)?;
        draw(&page)?;
        page.present().map_err(plot_error)?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// The legend of the chart's labelled series, in a framed box at `position`.
pub fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_error)
}

/// Final errors (m, drawn in cm up to `max_cm`) as cumulative distributions, one line per
/// `(label, errors, colour)`; `items` names what was counted ("goals", "episodes").
pub fn plot_error_distributions(
    path: &Path,
    caption: &str,
    items: &str,
    series: &[(&str, &[f64], RGBColor)],
    max_cm: f64,
) -> anyhow::Result<()> {
    write_svg(path, (900, 540), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(caption, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0f64..max_cm * 1.02, 0.0f64..100.0)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("final error (cm)")
            .y_desc(format!("{items} with at most this error (%)"))
            .draw()
            .map_err(plot_error)?;
        for &(label, errors, color) in series {
            let mut sorted = errors.to_vec();
            sorted.sort_by(f64::total_cmp);
            let n = sorted.len().max(1) as f64;
            let points = sorted
                .iter()
                .enumerate()
                .map(|(k, e)| ((100.0 * e).min(max_cm), 100.0 * (k + 1) as f64 / n));
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(plot_error)?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        draw_legend(&mut chart, SeriesLabelPosition::LowerRight)
    })
}

/// Latency against percentile, on HdrHistogram's "number of nines" axis, as SVG.
pub fn plot_latency_distributions(
    title: &str,
    histograms: &[(String, Histogram<u64>)],
    path: &Path,
) -> anyhow::Result<()> {
    write_svg(path, (900, 540), |root| {
        let max_us = histograms
            .iter()
            .map(|(_, h)| h.max() as f64 / 1000.0)
            .fold(10.0, f64::max);
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0f64..5.0, (1.0f64..max_us * 1.5).log_scale())
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_desc("percentile")
            .x_labels(6)
            .y_desc("latency (us)")
            .x_label_formatter(&|x| {
                let p = 100.0 * (1.0 - 10f64.powf(-x));
                format!("{p}%")
            })
            .draw()
            .map_err(plot_error)?;
        let colors = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
        for (k, (name, h)) in histograms.iter().enumerate() {
            let color = colors[k % colors.len()];
            let points: Vec<(f64, f64)> = (0..=250)
                .map(|i| {
                    let x = i as f64 / 50.0;
                    let q = (1.0 - 10f64.powf(-x)).min(1.0);
                    (x, (h.value_at_quantile(q) as f64 / 1000.0).max(1.0))
                })
                .collect();
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(plot_error)?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })
}
