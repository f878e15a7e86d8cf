//! The charts of reports and runs, drawn by `plotters` as SVG: line charts with a shaded
//! band per series (a 95 % interval) over a grid with its ticks, each series told apart
//! by colour, marker and dash; and heat maps with the value in each cell. SVG leaves the
//! text to the viewer's fonts, so drawing needs no font; a PNG copy ([`svg_to_png`]) is
//! the SVG rasterised by `resvg` with the fonts the system has.

use anyhow::{Context, anyhow, bail};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

const PALETTE: [RGBColor; 6] = [
    RGBColor(0x1b, 0x6c, 0xa8),
    RGBColor(0xd1, 0x49, 0x5b),
    RGBColor(0x2e, 0x85, 0x40),
    RGBColor(0xed, 0xae, 0x49),
    RGBColor(0x6a, 0x4c, 0x93),
    RGBColor(0x55, 0x55, 0x55),
];

/// A named series of points (x, y, low, high).
pub type BandSeries = (String, Vec<(f64, f64, f64, f64)>);

/// A line chart, one line per series (no bands).
pub fn line_chart(
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> anyhow::Result<String> {
    let banded: Vec<BandSeries> = series
        .iter()
        .map(|(n, p)| (n.clone(), p.iter().map(|(x, y)| (*x, *y, *y, *y)).collect()))
        .collect();
    band_chart(title, xlabel, ylabel, &banded)
}

/// The range of `values` with a twentieth of its width either side (a unit where it is
/// a single value), so that no point sits on the frame.
fn padded(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if lo > hi {
        return 0.0..1.0;
    }
    let pad = if hi > lo { (hi - lo) / 20.0 } else { 1.0 };
    lo - pad..hi + pad
}

/// Decimals enough to tell apart about eight ticks over `range` (none for steps).
fn tick_digits(range: &std::ops::Range<f64>) -> usize {
    let step = (range.end - range.start) / 8.0;
    (1.0 - step.log10().floor()).clamp(0.0, 6.0) as usize
}

fn draw_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow!("drawing a chart: {e}")
}

/// [`line_chart`] with a shaded band around each line: points (x, y, low, high).
pub fn band_chart(
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[BandSeries],
) -> anyhow::Result<String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (820, 460)).into_drawing_area();
        draw_bands(&root, title, xlabel, ylabel, series).map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

fn draw_bands<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[BandSeries],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let points = || series.iter().flat_map(|(_, p)| p.iter());
    let xs = padded(points().map(|p| p.0));
    let ys = padded(points().flat_map(|p| [p.1, p.2, p.3]));
    let (x_digits, y_digits) = (tick_digits(&xs), tick_digits(&ys));
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 16))
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(64)
        .build_cartesian_2d(xs, ys)?;
    chart
        .configure_mesh()
        .x_desc(xlabel)
        .y_desc(ylabel)
        .x_labels(8)
        .y_labels(8)
        .x_label_formatter(&|v| format!("{v:.x_digits$}"))
        .y_label_formatter(&|v| format!("{v:.y_digits$}"))
        .bold_line_style(RGBColor(0xdd, 0xdd, 0xdd))
        .light_line_style(RGBColor(0xf2, 0xf2, 0xf2))
        .draw()?;
    // Every band first, so that no band hides another series' line.
    for (i, (_, p)) in series.iter().enumerate() {
        if p.iter().any(|(_, _, lo, hi)| lo < hi) {
            let outline: Vec<(f64, f64)> = p
                .iter()
                .map(|&(x, _, _, hi)| (x, hi))
                .chain(p.iter().rev().map(|&(x, _, lo, _)| (x, lo)))
                .collect();
            let shade = PALETTE[i % PALETTE.len()].mix(0.18).filled();
            chart.draw_series(std::iter::once(Polygon::new(outline, shade)))?;
        }
    }
    for (i, (name, p)) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let line = color.stroke_width(2);
        let xy: Vec<(f64, f64)> = p.iter().map(|&(x, y, _, _)| (x, y)).collect();
        // Past the palette, the dash tells the series apart.
        if i / PALETTE.len() % 2 == 1 {
            chart.draw_series(DashedLineSeries::new(xy.iter().copied(), 8, 5, line))?;
        } else {
            chart.draw_series(LineSeries::new(xy.iter().copied(), line))?;
        }
        // Markers, a shape per series, so that a series of one point shows too; the
        // legend shows line and marker.
        let fill = color.filled();
        macro_rules! marked {
            ($marker:expr) => {
                chart
                    .draw_series(xy.iter().map(|&p| $marker(p)))?
                    .label(name.as_str())
                    .legend(move |(x, y)| {
                        EmptyElement::at((x, y))
                            + PathElement::new(vec![(-12, 0), (12, 0)], line)
                            + $marker((0, 0))
                    })
            };
        }
        match i % 4 {
            0 => marked!(|p| Circle::new(p, 3, fill)),
            1 => marked!(|p| TriangleMarker::new(p, 4, fill)),
            2 => marked!(|p| Cross::new(p, 4, color.stroke_width(2))),
            _ => marked!(|p| Circle::new(p, 4, color.stroke_width(2))),
        };
    }
    if series.iter().any(|(n, _)| !n.is_empty()) {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(0xbb, 0xbb, 0xbb))
            .draw()?;
    }
    Ok(())
}

/// A heat map of `values[row][col]` (white low to blue high) with the value written in
/// each cell, "–" where there is none.
pub fn heatmap(
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<Option<f64>>],
) -> anyhow::Result<String> {
    let (cw, ch, left, top) = (90i32, 40i32, 90i32, 64i32);
    let size = (
        (left + cw * cols.len() as i32 + 20) as u32,
        (top + ch * rows.len() as i32 + 20) as u32,
    );
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        let draw = || -> Result<(), DrawingAreaErrorKind<_>> {
            root.fill(&WHITE)?;
            let text = ("sans-serif", 13).into_font();
            let centred = text
                .clone()
                .into_text_style(&root)
                .pos(Pos::new(HPos::Center, VPos::Center));
            root.draw(&Text::new(title, (10, 14), ("sans-serif", 16)))?;
            let flat: Vec<f64> = values.iter().flatten().flatten().copied().collect();
            let (lo, hi) = flat
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
            for (j, c) in cols.iter().enumerate() {
                let x = left + cw * j as i32 + cw / 2;
                root.draw(&Text::new(c.as_str(), (x, top - 12), centred.clone()))?;
            }
            for (i, r) in rows.iter().enumerate() {
                let y = top + ch * i as i32;
                let right = text
                    .clone()
                    .into_text_style(&root)
                    .pos(Pos::new(HPos::Right, VPos::Center));
                root.draw(&Text::new(r.as_str(), (left - 8, y + ch / 2), right))?;
                for (j, v) in values[i].iter().enumerate() {
                    let x = left + cw * j as i32;
                    let (fill, label) = match v {
                        Some(v) => {
                            let f = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
                            let c = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
                            let rgb = RGBColor(c(247.0, 27.0), c(251.0, 108.0), c(255.0, 168.0));
                            (rgb, format!("{v:.1}"))
                        }
                        None => (RGBColor(0xee, 0xee, 0xee), "–".to_string()),
                    };
                    root.draw(&Rectangle::new([(x, y), (x + cw, y + ch)], fill.filled()))?;
                    root.draw(&Rectangle::new([(x, y), (x + cw, y + ch)], WHITE))?;
                    let at = (x + cw / 2, y + ch / 2);
                    root.draw(&Text::new(label, at, centred.clone()))?;
                }
            }
            Ok(())
        };
        draw().map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// `svg` as a PNG image, its text set in the system's fonts (DejaVu Sans where present,
/// else the first sans-serif family installed). Without any font the text is left out and
/// a warning says so.
pub fn svg_to_png(svg: &str) -> anyhow::Result<Vec<u8>> {
    use resvg::{tiny_skia, usvg};
    let mut options = usvg::Options::default();
    let fonts = options.fontdb_mut();
    fonts.load_system_fonts();
    let families: Vec<String> = fonts
        .faces()
        .flat_map(|f| f.families.iter().map(|(name, _)| name.clone()))
        .collect();
    match families
        .iter()
        .find(|f| f.as_str() == "DejaVu Sans")
        .or(families.first())
    {
        Some(family) => fonts.set_sans_serif_family(family.clone()),
        None => tracing::warn!(
            "no fonts found on this system: the PNG has no text (install a TrueType font, \
             e.g. Debian's fonts-dejavu-core)"
        ),
    }
    let tree = usvg::Tree::from_str(svg, &options).context("reading the chart's SVG")?;
    let size = tree.size().to_int_size();
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| anyhow!("a chart of {}×{} pixels", size.width(), size.height()))?;
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    pixmap.encode_png().context("encoding the chart as PNG")
}

/// `svg` as the file `path` asks for: SVG as it is, PNG rasterised ([`svg_to_png`]),
/// written whole or not at all.
pub fn write_chart(path: &std::path::Path, svg: &str) -> anyhow::Result<()> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let bytes = match ext.to_ascii_lowercase().as_str() {
        "svg" => svg.as_bytes().to_vec(),
        "png" => svg_to_png(svg)?,
        _ => bail!("{}: a chart is written as .svg or .png", path.display()),
    };
    use std::io::Write as _;
    cobimo_store::write_atomic(path, |f| f.write_all(&bytes))
        .with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(svg: &str, what: &str) -> usize {
        svg.matches(what).count()
    }

    /// Each series draws its band, its line, a marker per point and its legend entry, over
    /// a grid with tick labels between the ends of the range.
    #[test]
    fn bands_lines_markers_legend_and_grid() {
        let series: Vec<BandSeries> = vec![
            (
                "cobimo (n = 5)".into(),
                vec![(0.0, 1.0, 0.5, 1.5), (10.0, 3.0, 2.0, 4.0)],
            ),
            (
                "none (n = 5)".into(),
                vec![(0.0, 2.0, 2.0, 2.0), (10.0, 2.5, 2.5, 2.5)],
            ),
        ];
        let svg = band_chart("t & <title>", "step", "score", &series).unwrap();
        assert!(svg.contains("cobimo (n = 5)") && svg.contains("none (n = 5)"));
        assert!(svg.contains("t &amp; &lt;title&gt;"), "text is escaped");
        if let Some(path) = std::env::var_os("COBIMO_CHART_SAMPLE") {
            std::fs::write(path, &svg).unwrap();
        }
        // One band (the second series has none), shaded; two lines; the second series'
        // triangles (two points and its legend's).
        assert_eq!(count(&svg, "opacity=\"0.18\""), 1, "{svg}");
        assert_eq!(count(&svg, "<polygon"), 1 + 3, "{svg}");
        assert!(count(&svg, "<polyline") >= 2);
        // Gridlines and more tick labels than the two ends.
        assert!(count(&svg, "<line") > 10);
        assert!(count(&svg, "<text") > 12);
        // The first series' markers are circles (two points and its legend's).
        assert_eq!(count(&svg, "<circle"), 3, "{svg}");
    }

    #[test]
    fn a_single_point_still_draws_and_a_heat_map_writes_every_cell() {
        let svg = line_chart("one", "x", "y", &[("a".into(), vec![(1.0, 1.0)])]).unwrap();
        assert!(svg.contains("<circle"));
        let map = heatmap(
            "grid",
            &["k1=1".into(), "k1=5".into()],
            &["k2=1".into(), "k2=5".into()],
            &[vec![Some(1.0), Some(2.5)], vec![None, Some(-3.0)]],
        )
        .unwrap();
        for cell in ["1.0", "2.5", "–", "-3.0", "k1=5", "k2=5"] {
            assert!(map.contains(cell), "{cell}");
        }
    }
}
