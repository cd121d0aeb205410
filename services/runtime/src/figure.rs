//! Text for the project's pictures: plotters draws text only with a registered font, so every
//! PNG writer calls [`font`] first. The font (DejaVu Sans, free licence in
//! `assets/fonts/LICENSE`) is compiled in: no system font is needed on the machine that draws.

use std::sync::OnceLock;

/// The family name the figures use.
pub const FAMILY: &str = "sans-serif";

static READY: OnceLock<bool> = OnceLock::new();

/// Registers the bundled font once; false if it could not be (then text is missing, the rest of
/// the figure is drawn).
pub fn font() -> bool {
    *READY.get_or_init(|| {
        let bytes: &'static [u8] = include_bytes!("../../../assets/fonts/DejaVuSans.ttf");
        plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, bytes).is_ok()
    })
}

/// A line chart with a title, labelled axes and a legend.
pub struct LinePlot<'a> {
    /// Title, above the chart.
    pub title: &'a str,
    /// x axis label, with its unit.
    pub x_label: &'a str,
    /// y axis label, with its unit.
    pub y_label: &'a str,
    /// x range.
    pub x: core::ops::Range<f64>,
    /// y range.
    pub y: core::ops::Range<f64>,
    /// Named lines.
    pub lines: Vec<(String, Vec<(f64, f64)>)>,
    /// Named horizontal reference lines (drawn in red).
    pub levels: Vec<(String, f64)>,
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Draws `plot` into the PNG `path`, `size` pixels.
pub fn line_plot(path: &std::path::Path, size: (u32, u32), plot: &LinePlot) -> Result<(), String> {
    use plotters::prelude::*;
    font();
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(plot.title, (FAMILY, 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(plot.x.clone(), plot.y.clone())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(plot.x_label)
        .y_desc(plot.y_label)
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(err)?;
    for (name, y) in &plot.levels {
        let (x0, x1) = (plot.x.start, plot.x.end);
        chart
            .draw_series(LineSeries::new([(x0, *y), (x1, *y)], RED.stroke_width(2)))
            .map_err(err)?
            .label(name.as_str())
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED.stroke_width(2)));
    }
    let colours = [BLUE, GREEN, BLACK, MAGENTA, CYAN, RGBColor(230, 140, 0)];
    for ((name, pts), col) in plot.lines.iter().zip(colours.iter().cycle()) {
        let col = *col;
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), col.stroke_width(2)))
            .map_err(err)?
            .label(name.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .label_font((FAMILY, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerLeft)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

/// Latency histograms, one panel per (name, values in ms), stacked, with `title` on top; bins of
/// equal width from 0 to the largest value of all panels.
pub fn histograms(
    path: &std::path::Path,
    title: &str,
    panels: &[(String, Vec<f64>)],
) -> Result<(), String> {
    use plotters::prelude::*;
    font();
    let n = panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (900, 80 + 220 * n)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, (FAMILY, 22)).map_err(err)?;
    let top = panels
        .iter()
        .flat_map(|p| p.1.iter().copied())
        .filter(|v| v.is_finite())
        .fold(1.0f64, f64::max);
    let bins = 40usize;
    let width = top / bins as f64;
    for (area, (name, values)) in root.split_evenly((n as usize, 1)).iter().zip(panels) {
        let mut counts = vec![0u32; bins];
        for v in values.iter().filter(|v| v.is_finite() && **v >= 0.0) {
            counts[((v / width) as usize).min(bins - 1)] += 1;
        }
        let most = counts.iter().copied().max().unwrap_or(0).max(1);
        let q = |p: f64| {
            let mut s: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
            s.sort_by(f64::total_cmp);
            s.get(((s.len().max(1) - 1) as f64 * p).round() as usize)
                .copied()
                .unwrap_or(f64::NAN)
        };
        let caption = format!(
            "{name}: n {}, p50 {:.1} ms, p99 {:.1} ms",
            values.len(),
            q(0.5),
            q(0.99)
        );
        let mut chart = ChartBuilder::on(area)
            .caption(caption, (FAMILY, 16))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..top, 0u32..most + most / 10 + 1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("latency from capture (ms)")
            .y_desc("cycles")
            .label_style((FAMILY, 13))
            .axis_desc_style((FAMILY, 14))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(counts.iter().enumerate().map(|(i, c)| {
                let x0 = i as f64 * width;
                Rectangle::new([(x0, 0), (x0 + width * 0.9, *c)], BLUE.mix(0.7).filled())
            }))
            .map_err(err)?;
    }
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use plotters::prelude::*;

    #[test]
    fn the_bundled_font_draws_text() {
        assert!(super::font());
        let (w, h) = (200u32, 60u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.draw_text(
                "σ = 5 mm",
                &(super::FAMILY, 24).into_font().color(&BLACK),
                (10, 10),
            )
            .unwrap();
            root.present().unwrap();
        }
        let dark = buf.chunks(3).filter(|p| p[0] < 128).count();
        assert!(dark > 100, "only {dark} dark pixels: no text drawn");
    }

    #[test]
    fn charts_are_written() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("lines.png");
        super::line_plot(
            &p,
            (400, 300),
            &super::LinePlot {
                title: "success vs σ",
                x_label: "σ (mm)",
                y_label: "success",
                x: 0.0..20.0,
                y: 0.0..1.0,
                lines: vec![("bin 1".into(), vec![(0.0, 1.0), (20.0, 0.2)])],
                levels: vec![("τ".into(), 0.99)],
            },
        )
        .unwrap();
        let h = d.path().join("hist.png");
        super::histograms(
            &h,
            "latency",
            &[("a".into(), vec![1.0, 2.0, 2.5]), ("b".into(), vec![])],
        )
        .unwrap();
        for f in [p, h] {
            let bytes = std::fs::read(&f).unwrap();
            assert_eq!(&bytes[1..4], b"PNG", "{}", f.display());
        }
    }
}
