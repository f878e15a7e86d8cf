//! Plain SVG charts for reports: line charts (with optional shaded bands) and heat maps,
//! written by hand as text so that a report needs no plotting runtime.

use std::fmt::Write as _;

const PALETTE: [&str; 6] = [
    "#1b6ca8", "#d1495b", "#2e8540", "#edae49", "#6a4c93", "#555555",
];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// A line chart: one polyline per series, axes with their ranges, a legend.
pub fn line_chart(
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> String {
    let banded: Vec<BandSeries> = series
        .iter()
        .map(|(n, p)| (n.clone(), p.iter().map(|(x, y)| (*x, *y, *y, *y)).collect()))
        .collect();
    band_chart(title, xlabel, ylabel, &banded)
}

/// A named series of points (x, y, low, high).
pub type BandSeries = (String, Vec<(f64, f64, f64, f64)>);

/// [`line_chart`] with a shaded band around each line: points (x, y, low, high).
pub fn band_chart(title: &str, xlabel: &str, ylabel: &str, series: &[BandSeries]) -> String {
    let (w, h, l, r, t, b) = (780.0, 420.0, 70.0, 250.0, 40.0, 50.0);
    let pts = series.iter().flat_map(|(_, p)| p.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y, lo, hi) in pts {
        let (lo, hi) = (lo.min(*y), hi.max(*y));
        (x0, x1, y0, y1) = (x0.min(*x), x1.max(*x), y0.min(lo), y1.max(hi));
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        (y0, y1) = (y0 - 1.0, y1 + 1.0);
    }
    let sx = |x: f64| l + (x - x0) / (x1 - x0) * (w - l - r);
    let sy = |y: f64| h - b - (y - y0) / (y1 - y0) * (h - t - b);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{l}\" y=\"24\" font-size=\"14\">{}</text>\n\
         <line x1=\"{l}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>\n\
         <line x1=\"{l}\" y1=\"{t}\" x2=\"{l}\" y2=\"{}\" stroke=\"black\"/>\n",
        esc(title),
        h - b,
        w - r,
        h - b,
        h - b
    );
    for (v, anchor) in [(x0, "start"), (x1, "end")] {
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"{anchor}\">{v:.0}</text>",
            sx(v),
            h - b + 16.0
        );
    }
    // Enough digits to tell the two ends apart.
    let digits = (2.0 - (y1 - y0).log10().floor()).clamp(0.0, 6.0) as usize;
    for v in [y0, y1] {
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{v:.digits$}</text>",
            l - 6.0,
            sy(v) + 4.0
        );
    }
    let _ = writeln!(
        s,
        "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>\n\
         <text x=\"16\" y=\"{:.1}\" transform=\"rotate(-90 16 {:.1})\" text-anchor=\"middle\">{}</text>",
        (l + w - r) / 2.0,
        h - 12.0,
        esc(xlabel),
        (t + h - b) / 2.0,
        (t + h - b) / 2.0,
        esc(ylabel)
    );
    // Every band first, so that no band hides another series' line.
    for (i, (_, p)) in series.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        if p.iter().any(|(_, _, lo, hi)| lo < hi) {
            let band: Vec<String> = p
                .iter()
                .map(|(x, _, _, hi)| format!("{:.1},{:.1}", sx(*x), sy(*hi)))
                .chain(
                    p.iter()
                        .rev()
                        .map(|(x, _, lo, _)| format!("{:.1},{:.1}", sx(*x), sy(*lo))),
                )
                .collect();
            let _ = writeln!(
                s,
                "<polygon fill=\"{}\" stroke=\"none\" points=\"{}\"/>",
                tint(c, 0.2),
                band.join(" ")
            );
        }
    }
    for (i, (name, p)) in series.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        let path: Vec<String> = p
            .iter()
            .map(|(x, y, _, _)| format!("{:.1},{:.1}", sx(*x), sy(*y)))
            .collect();
        let _ = writeln!(
            s,
            "<polyline fill=\"none\" stroke=\"{c}\" stroke-width=\"2\" points=\"{}\"/>",
            path.join(" ")
        );
        // Markers, so that a series of one point shows too.
        for (x, y, _, _) in p {
            let _ = writeln!(
                s,
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"{c}\"/>",
                sx(*x),
                sy(*y)
            );
        }
        let ly = t + 18.0 * i as f64;
        let _ = writeln!(
            s,
            "<line x1=\"{}\" y1=\"{ly}\" x2=\"{}\" y2=\"{ly}\" stroke=\"{c}\" stroke-width=\"3\"/>\
             <text x=\"{}\" y=\"{:.1}\">{}</text>",
            w - r + 12.0,
            w - r + 32.0,
            w - r + 38.0,
            ly + 4.0,
            esc(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// `#rrggbb` mixed with white, `share` of the colour kept: an opaque pale shade (some
/// SVG renderers ignore opacity).
fn tint(hex: &str, share: f64) -> String {
    let channel = |i: usize| u8::from_str_radix(&hex[1 + 2 * i..3 + 2 * i], 16).unwrap_or(0);
    let mix = |v: u8| (255.0 - (255.0 - v as f64) * share).round() as u8;
    format!(
        "#{:02x}{:02x}{:02x}",
        mix(channel(0)),
        mix(channel(1)),
        mix(channel(2))
    )
}

/// A heat map of `values[row][col]` with the value written in each cell.
pub fn heatmap(
    title: &str,
    rows: &[String],
    cols: &[String],
    values: &[Vec<Option<f64>>],
) -> String {
    let (cw, ch, l, t) = (90.0, 40.0, 70.0, 60.0);
    let (w, h) = (
        l + cw * cols.len() as f64 + 20.0,
        t + ch * rows.len() as f64 + 20.0,
    );
    let flat: Vec<f64> = values.iter().flatten().flatten().copied().collect();
    let (lo, hi) = flat
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"10\" y=\"22\" font-size=\"14\">{}</text>\n",
        esc(title)
    );
    for (j, c) in cols.iter().enumerate() {
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            l + cw * (j as f64 + 0.5),
            t - 8.0,
            esc(c)
        );
    }
    for (i, r) in rows.iter().enumerate() {
        let y = t + ch * i as f64;
        let _ = writeln!(
            s,
            "<text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            l - 8.0,
            y + ch / 2.0 + 4.0,
            esc(r)
        );
        for (j, v) in values[i].iter().enumerate() {
            let x = l + cw * j as f64;
            let (fill, label) = match v {
                Some(v) => {
                    let f = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
                    // White (low) to blue (high).
                    let c = |a: f64, b: f64| (a + (b - a) * f).round() as u8;
                    (
                        format!(
                            "rgb({},{},{})",
                            c(247.0, 27.0),
                            c(251.0, 108.0),
                            c(255.0, 168.0)
                        ),
                        format!("{v:.1}"),
                    )
                }
                None => ("#eeeeee".to_string(), "–".to_string()),
            };
            let _ = writeln!(
                s,
                "<rect x=\"{x}\" y=\"{y}\" width=\"{cw}\" height=\"{ch}\" fill=\"{fill}\" stroke=\"white\"/>\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{label}</text>",
                x + cw / 2.0,
                y + ch / 2.0 + 4.0
            );
        }
    }
    s.push_str("</svg>\n");
    s
}
