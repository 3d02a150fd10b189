//! The frame every vocam plot shares: an SVG page on white, the legend box, and the file
//! written under a temporary name and renamed, so no reader ever sees half a plot.

use std::path::Path;

use anyhow::Context;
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
