//! Bar charts in panels (linear-probes' R² plots): PNG and SVG, like the learning curves.
use anyhow::Result;
use plotters::prelude::*;
use std::path::Path;

/// One bar: (its group, its category, the bar's height, the whisker's low and high ends).
pub type Bar<'a> = (&'a str, &'a str, f64, f64, f64);

/// Writes `stem.png` and `stem.svg`: one panel per `(caption, bars)`, 3 to a row (1200 px wide, 300 px a row), the
/// `categories` along x (written as their `labels`), a bar per group side by side in the group's colour with its
/// whisker; y from the lowest low end (at most 0, at least -0.5) to 1.
pub fn panels(
    stem: &Path,
    title: &str,
    (categories, labels): (&[&str], &[&str]),
    groups: &[(&str, RGBColor)],
    panels: &[(String, Vec<Bar<'_>>)],
) -> Result<()> {
    let h = 300 * panels.len().div_ceil(3).max(1) as u32 + 40;
    let (png, svg) = (stem.with_extension("png"), stem.with_extension("svg"));
    let axis = (categories, labels);
    draw(
        BitMapBackend::new(&png, (1200, h)).into_drawing_area(),
        title,
        axis,
        groups,
        panels,
    )
    .map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", png.display()))?;
    draw(
        SVGBackend::new(&svg, (1200, h)).into_drawing_area(),
        title,
        axis,
        groups,
        panels,
    )
    .map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", svg.display()))?;
    Ok(())
}

/// [`panels`] on one backend.
fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    title: &str,
    (categories, labels): (&[&str], &[&str]),
    groups: &[(&str, RGBColor)],
    panels: &[(String, Vec<Bar<'_>>)],
) -> Result<(), Box<dyn std::error::Error>>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 20))?;
    let cols = 3.min(panels.len()).max(1);
    let rows = panels.len().div_ceil(cols);
    let areas = root.split_evenly((rows, cols));
    for ((caption, bars), area) in panels.iter().zip(areas) {
        let lo = bars.iter().map(|b| b.3).fold(0.0f64, f64::min).max(-0.5);
        let mut chart = ChartBuilder::on(&area)
            .caption(caption, ("sans-serif", 15))
            .margin(8)
            .x_label_area_size(60)
            .y_label_area_size(40)
            .build_cartesian_2d(0f64..categories.len() as f64, lo..1.0f64)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(categories.len() + 1)
            .x_label_formatter(&|x| {
                let i = x.floor() as usize;
                if (x - x.floor()).abs() < 1e-9 && i < labels.len() {
                    labels[i].to_string()
                } else {
                    String::new()
                }
            })
            .draw()?;
        for &(group, category, height, min, max) in bars {
            let i = categories.iter().position(|c| *c == category).unwrap_or(0) as f64;
            let g = groups.iter().position(|x| x.0 == group).unwrap_or(0);
            let (x0, color) = (i + (0.1 + 0.4 * g as f64), groups[g].1);
            let top = height.max(lo);
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x0, lo.max(0.0f64.min(top))), (x0 + 0.38, top)],
                color.filled(),
            )))?;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(x0 + 0.19, min.max(lo)), (x0 + 0.19, max.max(lo))],
                BLACK.stroke_width(1),
            )))?;
        }
    }
    root.present()?;
    Ok(())
}
