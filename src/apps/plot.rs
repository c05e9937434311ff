//! Small PNG plotting helpers on top of `plotters`: 2-D state-space panels (heat map of a field with
//! obstacles, arrows, paths) and line charts. The font is embedded, so pictures render the same on
//! machines without system fonts.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static FONT_INIT: Once = Once::new();

fn init_fonts() {
    FONT_INIT.call_once(|| {
        // The embedded font parses; failure would only mean text-less pictures.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A plotting failure (drawing or encoding the PNG).
#[derive(Debug, thiserror::Error)]
#[error("plotting {path}: {why}")]
pub struct PlotError {
    /// The file being drawn.
    pub path: String,
    /// What failed.
    pub why: String,
}

fn err<E: std::fmt::Display>(path: &Path) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError {
        path: path.display().to_string(),
        why: e.to_string(),
    }
}

/// A heat map over a 2-D box: `values` on a `cells[0] × cells[1]` grid, axis 0 fastest; NaN cells
/// are drawn as obstacles (dark grey).
#[derive(Debug, Clone, Default)]
pub struct Heat {
    /// Cells per axis.
    pub cells: [usize; 2],
    /// Values, axis 0 fastest.
    pub values: Vec<f64>,
}

/// One 2-D state-space panel.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    /// Panel title.
    pub title: String,
    /// Lower corner of the box.
    pub lower: [f64; 2],
    /// Upper corner of the box.
    pub upper: [f64; 2],
    /// Optional background field.
    pub heat: Option<Heat>,
    /// Arrows (start, vector), drawn to scale.
    pub arrows: Vec<([f64; 2], [f64; 2])>,
    /// Polylines (e.g. plant paths).
    pub paths: Vec<Vec<[f64; 2]>>,
    /// Marked points (e.g. start and target) with a label.
    pub points: Vec<([f64; 2], String)>,
}

/// A perceptual-ish colour map from dark blue through teal to yellow, t in [0, 1].
pub fn colour(t: f64) -> RGBColor {
    const STOPS: [(f64, (f64, f64, f64)); 5] = [
        (0.0, (68.0, 1.0, 84.0)),
        (0.25, (59.0, 82.0, 139.0)),
        (0.5, (33.0, 145.0, 140.0)),
        (0.75, (94.0, 201.0, 98.0)),
        (1.0, (253.0, 231.0, 37.0)),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    for w in STOPS.windows(2) {
        let (t0, c0) = w[0];
        let (t1, c1) = w[1];
        if t <= t1 {
            let f = (t - t0) / (t1 - t0);
            let mix = |a: f64, b: f64| (a + f * (b - a)).round() as u8;
            return RGBColor(mix(c0.0, c1.0), mix(c0.1, c1.1), mix(c0.2, c1.2));
        }
    }
    RGBColor(253, 231, 37)
}

fn draw_panel(area: &DrawingArea<BitMapBackend, Shift>, p: &Panel) -> Result<(), String> {
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(p.lower[0]..p.upper[0], p.lower[1]..p.upper[1])
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("q1")
        .y_desc("q2")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| e.to_string())?;
    if let Some(h) = &p.heat {
        let finite = h.values.iter().filter(|v| v.is_finite());
        let lo = finite.clone().cloned().fold(f64::INFINITY, f64::min);
        let hi = finite.cloned().fold(f64::NEG_INFINITY, f64::max);
        let span = if hi > lo { hi - lo } else { 1.0 };
        let dx = (p.upper[0] - p.lower[0]) / h.cells[0] as f64;
        let dy = (p.upper[1] - p.lower[1]) / h.cells[1] as f64;
        chart
            .draw_series(
                (0..h.cells[1])
                    .flat_map(|y| (0..h.cells[0]).map(move |x| (x, y)))
                    .map(|(x, y)| {
                        let v = h.values[y * h.cells[0] + x];
                        let c = if v.is_finite() {
                            colour((v - lo) / span)
                        } else {
                            RGBColor(60, 60, 60)
                        };
                        let x0 = p.lower[0] + x as f64 * dx;
                        let y0 = p.lower[1] + y as f64 * dy;
                        Rectangle::new([(x0, y0), (x0 + dx, y0 + dy)], c.filled())
                    }),
            )
            .map_err(|e| e.to_string())?;
    }
    for path in &p.paths {
        chart
            .draw_series(LineSeries::new(
                path.iter().map(|q| (q[0], q[1])),
                RED.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
    }
    for (start, v) in &p.arrows {
        let end = (start[0] + v[0], start[1] + v[1]);
        let s = (start[0], start[1]);
        chart
            .draw_series(std::iter::once(PathElement::new(vec![s, end], BLACK)))
            .map_err(|e| e.to_string())?;
        // arrow head: two short strokes at ±25° from the shaft
        let len = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if len > 0.0 {
            let (ux, uy) = (v[0] / len, v[1] / len);
            let head = 0.3 * len;
            for ang in [0.44f64, -0.44] {
                let (c, sn) = (ang.cos(), ang.sin());
                let hx = -(ux * c - uy * sn) * head;
                let hy = -(ux * sn + uy * c) * head;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![end, (end.0 + hx, end.1 + hy)],
                        BLACK,
                    )))
                    .map_err(|e| e.to_string())?;
            }
        }
    }
    for (q, label) in &p.points {
        chart
            .draw_series(std::iter::once(Circle::new((q[0], q[1]), 5, RED.filled())))
            .map_err(|e| e.to_string())?;
        chart
            .draw_series(std::iter::once(Text::new(
                label.clone(),
                (q[0], q[1]),
                ("sans-serif", 14).into_font().color(&WHITE),
            )))
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Draws `panels` in a `rows × cols` layout into a PNG of `panel_px` pixels per panel side.
pub fn panels(
    path: &Path,
    title: &str,
    rows: usize,
    cols: usize,
    panel_px: u32,
    panels: &[Panel],
) -> Result<(), PlotError> {
    init_fonts();
    let w = panel_px * cols as u32;
    let h = panel_px * rows as u32 + 40;
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(err(path))?;
    let (top, body) = root.split_vertically(40);
    top.titled(title, ("sans-serif", 22)).map_err(err(path))?;
    let areas = body.split_evenly((rows, cols));
    for (area, p) in areas.iter().zip(panels) {
        draw_panel(area, p).map_err(err(path))?;
    }
    root.present().map_err(err(path))?;
    Ok(())
}

/// One named series of (x, y) points.
#[derive(Debug, Clone, Default)]
pub struct Series {
    /// Legend name.
    pub name: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Draw markers instead of a line.
    pub markers: bool,
}

/// A line chart with a legend.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), PlotError> {
    init_fonts();
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err(path))?;
    let all = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in all {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(*x);
            x1 = x1.max(*x);
            y0 = y0.min(*y);
            y1 = y1.max(*y);
        }
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(err(path))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(err(path))?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
    ];
    for (k, s) in series.iter().enumerate() {
        let c = palette[k % palette.len()];
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .cloned()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let anno = if s.markers {
            chart
                .draw_series(pts.iter().map(|p| Circle::new(*p, 4, c.filled())))
                .map_err(err(path))?
        } else {
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(err(path))?
        };
        anno.label(s.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err(path))?;
    root.present().map_err(err(path))?;
    Ok(())
}
