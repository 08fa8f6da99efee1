//! The drawing every figure shares: the embedded font, the palette, a [`Panel`] of lines,
//! dots, bands and bars, and a titled grid of panels ([`Figure`]) saved as PNG and SVG.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::PlotFiles;
use crate::error::EvalError;

static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        for family in ["sans-serif", "serif", "monospace"] {
            // The embedded file is a valid TrueType font: registration cannot fail.
            let _ = plotters::style::register_font(family, FontStyle::Normal, FONT_BYTES);
        }
    });
}

/// Tableau 10: distinguishable, colour-blind-friendlier than the primaries.
const PALETTE: [(u8, u8, u8); 10] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
];

pub(super) fn color(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

pub(super) const GREY: RGBColor = RGBColor(120, 120, 120);

/// A polyline in a panel.
#[derive(Debug, Clone)]
pub(super) struct Line {
    pub(super) points: Vec<(f64, f64)>,
    pub(super) color: RGBColor,
    pub(super) width: u32,
    pub(super) dashed: bool,
    pub(super) alpha: f64,
    pub(super) label: Option<String>,
    /// A dot at every point (sparse data, such as one value per perturbation size).
    pub(super) dots: bool,
}

impl Line {
    pub(super) fn new(points: Vec<(f64, f64)>, color: RGBColor) -> Self {
        Self {
            points,
            color,
            width: 2,
            dashed: false,
            alpha: 1.0,
            label: None,
            dots: false,
        }
    }
    pub(super) fn dots(mut self) -> Self {
        self.dots = true;
        self
    }
    pub(super) fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
    pub(super) fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
    pub(super) fn alpha(mut self, a: f64) -> Self {
        self.alpha = a;
        self
    }
    pub(super) fn label(mut self, l: impl Into<String>) -> Self {
        self.label = Some(l.into());
        self
    }
}

/// A closed polygon, its colour and its legend label.
pub(super) type Band = (Vec<(f64, f64)>, RGBColor, String);

/// One chart: lines, a scatter, a shaded band, bars and reference levels.
#[derive(Debug, Clone, Default)]
pub(super) struct Panel {
    pub(super) title: String,
    pub(super) x_label: String,
    pub(super) y_label: String,
    pub(super) lines: Vec<Line>,
    /// Small grey dots (e.g. every reward of a GRPO group).
    pub(super) scatter: Vec<(f64, f64)>,
    pub(super) scatter_label: Option<String>,
    /// Closed polygon, shaded (e.g. mean ± std).
    pub(super) band: Option<Band>,
    /// Bars (x0, x1, height) in one colour.
    pub(super) bars: Vec<(f64, f64, f64)>,
    pub(super) bar_color: Option<RGBColor>,
    /// Thin horizontal reference levels (bounds).
    pub(super) levels: Vec<f64>,
    /// Marks (x, y) drawn as circles, with a label.
    pub(super) marks: Vec<(f64, f64)>,
    pub(super) marks_label: Option<String>,
    /// x values are log10 of the quantity: ticks print 10^x.
    pub(super) x_log10: bool,
    /// y values are log10 of the quantity: ticks print 10^y.
    pub(super) y_log10: bool,
    /// y counts things: only whole-number ticks are labelled.
    pub(super) y_integer: bool,
    pub(super) y_range: Option<(f64, f64)>,
}

impl Panel {
    pub(super) fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            ..Default::default()
        }
    }

    fn all_points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.lines
            .iter()
            .flat_map(|l| l.points.iter().copied())
            .chain(self.scatter.iter().copied())
            .chain(self.band.iter().flat_map(|b| b.0.iter().copied()))
            .chain(
                self.bars
                    .iter()
                    .flat_map(|&(x0, x1, h)| [(x0, 0.0), (x1, h)]),
            )
            .chain(self.marks.iter().copied())
            .filter(|p| p.0.is_finite() && p.1.is_finite())
    }

    fn ranges(&self) -> ((f64, f64), (f64, f64)) {
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (x, y) in self.all_points() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        for &l in &self.levels {
            y0 = y0.min(l);
            y1 = y1.max(l);
        }
        if x0 > x1 {
            (x0, x1) = (0.0, 1.0);
        }
        if y0 > y1 {
            (y0, y1) = (0.0, 1.0);
        }
        let x = if x1 - x0 < 1e-12 {
            (x0 - 0.5, x1 + 0.5)
        } else {
            (x0, x1)
        };
        (x, self.y_range.unwrap_or_else(|| padded(y0, y1)))
    }
}

/// [lo, hi] widened by 6 % (and to a visible span when flat).
fn padded(lo: f64, hi: f64) -> (f64, f64) {
    let span = hi - lo;
    if span < 1e-9 {
        let d = (lo.abs() * 0.1).max(1e-3);
        (lo - d, hi + d)
    } else {
        (lo - 0.06 * span, hi + 0.06 * span)
    }
}

/// A tick label with as many decimals as an axis of width `span` needs (about 8 ticks), and
/// rounding noise such as −5.6e−17 shown as 0.
fn tick_label(v: f64, span: f64) -> String {
    let span = if span > 0.0 && span.is_finite() {
        span
    } else {
        1.0
    };
    if v.abs() < span * 1e-9 {
        return "0".into();
    }
    let big = v.abs().max(span);
    if big >= 1e5 || span < 1e-4 {
        return format!("{v:.1e}");
    }
    let step = span / 8.0;
    let decimals = (-step.log10().floor()).clamp(0.0, 6.0) as usize;
    format!("{v:.decimals$}")
}

/// The label of a tick at log10 value `v` on an axis `decades` wide: powers of ten across
/// several decades, three significant digits on a narrow axis (a J ratio between 0.96 and
/// 1.03 would otherwise read "1e0" at every tick).
fn log_tick_label(v: f64, decades: f64) -> String {
    let x = 10f64.powf(v);
    if decades > 2.0 {
        format!("{x:.0e}")
    } else {
        let digits = (2.0 - x.log10().floor()).clamp(0.0, 12.0) as usize;
        format!("{x:.digits$}")
    }
}

/// Text of a plotters error.
trait PlotResult<T> {
    fn msg(self) -> Result<T, String>;
}

impl<T, E: std::fmt::Display> PlotResult<T> for Result<T, E> {
    fn msg(self) -> Result<T, String> {
        self.map_err(|e| e.to_string())
    }
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, p: &Panel) -> Result<(), String> {
    let ((x0, x1), (y0, y1)) = p.ranges();
    let x_fmt = |v: &f64| {
        if p.x_log10 {
            format!("{:.0e}", 10f64.powf(*v))
        } else {
            tick_label(*v, x1 - x0)
        }
    };
    let y_fmt = |v: &f64| {
        if p.y_log10 {
            log_tick_label(*v, y1 - y0)
        } else if p.y_integer {
            // Counts: label whole numbers only.
            if (v - v.round()).abs() < 1e-9 {
                format!("{:.0}", v)
            } else {
                String::new()
            }
        } else {
            tick_label(*v, y1 - y0)
        }
    };
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(72)
        .build_cartesian_2d(x0..x1, y0..y1)
        .msg()?;
    chart
        .configure_mesh()
        .x_desc(p.x_label.as_str())
        .y_desc(p.y_label.as_str())
        .x_label_formatter(&x_fmt)
        .y_label_formatter(&y_fmt)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .light_line_style(RGBColor(235, 235, 235))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .msg()?;
    let mut labelled = false;
    for &l in &p.levels {
        chart
            .draw_series(LineSeries::new(
                [(x0, l), (x1, l)],
                GREY.mix(0.6).stroke_width(1),
            ))
            .msg()?;
    }
    if let Some((poly, c, label)) = &p.band {
        let c = *c;
        chart
            .draw_series(std::iter::once(Polygon::new(
                poly.clone(),
                c.mix(0.18).filled(),
            )))
            .msg()?
            .label(label.as_str())
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 20, y + 5)], c.mix(0.18).filled())
            });
        labelled = true;
    }
    if !p.bars.is_empty() {
        let c = p.bar_color.unwrap_or(color(0));
        chart
            .draw_series(
                p.bars
                    .iter()
                    .map(|&(a, b, h)| Rectangle::new([(a, 0.0), (b, h)], c.mix(0.75).filled())),
            )
            .msg()?;
    }
    if !p.scatter.is_empty() {
        let s = chart
            .draw_series(
                p.scatter
                    .iter()
                    .map(|&pt| Circle::new(pt, 2, GREY.mix(0.35).filled())),
            )
            .msg()?;
        if let Some(l) = &p.scatter_label {
            s.label(l.as_str())
                .legend(|(x, y)| Circle::new((x + 10, y), 3, GREY.mix(0.6).filled()));
            labelled = true;
        }
    }
    for line in &p.lines {
        let style = line.color.mix(line.alpha).stroke_width(line.width);
        let pts = line
            .points
            .iter()
            .copied()
            .filter(|q| q.0.is_finite() && q.1.is_finite());
        if line.dots {
            let c = line.color.mix(line.alpha);
            chart
                .draw_series(
                    line.points
                        .iter()
                        .filter(|q| q.0.is_finite() && q.1.is_finite())
                        .map(|&q| Circle::new(q, 4, c.filled())),
                )
                .msg()?;
        }
        let anno = if line.dashed {
            chart
                .draw_series(DashedLineSeries::new(pts, 8, 5, style))
                .msg()?
        } else {
            chart.draw_series(LineSeries::new(pts, style)).msg()?
        };
        if let Some(label) = &line.label {
            let dashed = line.dashed;
            anno.label(label.as_str()).legend(move |(x, y)| {
                if dashed {
                    PathElement::new(vec![(x, y), (x + 7, y)], style)
                } else {
                    PathElement::new(vec![(x, y), (x + 20, y)], style)
                }
            });
            labelled = true;
        }
    }
    if !p.marks.is_empty() {
        let c = color(3);
        let s = chart
            .draw_series(p.marks.iter().map(|&pt| Circle::new(pt, 4, c.filled())))
            .msg()?;
        if let Some(l) = &p.marks_label {
            s.label(l.as_str())
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
            labelled = true;
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .msg()?;
    }
    Ok(())
}

/// A titled grid of panels, `cols` wide.
pub(super) struct Figure {
    pub(super) title: String,
    pub(super) panels: Vec<Panel>,
    pub(super) cols: usize,
    pub(super) panel_size: (u32, u32),
}

impl Figure {
    fn size(&self) -> (u32, u32) {
        let cols = self.cols.max(1);
        let rows = self.panels.len().div_ceil(cols).max(1);
        (
            self.panel_size.0 * cols as u32,
            self.panel_size.1 * rows as u32 + 50,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        root.fill(&WHITE).msg()?;
        let body = root.titled(&self.title, ("sans-serif", 24)).msg()?;
        let cols = self.cols.max(1);
        let rows = self.panels.len().div_ceil(cols).max(1);
        let areas = body.split_evenly((rows, cols));
        for (p, a) in self.panels.iter().zip(areas.iter()) {
            draw_panel(a, p)?;
        }
        root.present().msg()
    }

    /// Writes `<dir>/<name>.png` and `<dir>/<name>.svg`.
    pub(super) fn save(&self, dir: &Path, name: &str) -> Result<PlotFiles, EvalError> {
        register_font();
        std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
        let png = dir.join(format!("{name}.png"));
        let svg = dir.join(format!("{name}.svg"));
        let size = self.size();
        let fail = |path: &Path, why: String| EvalError::Plot {
            path: path.display().to_string(),
            why,
        };
        // Both files appear whole or not at all: the PNG is drawn to a temporary file (its
        // extension tells the encoder the format) and renamed; the SVG is drawn in memory.
        let tmp = dir.join(format!(
            "{}.png",
            llmctrl_tasks::atomic::temp_name(&format!("{name}.png"))
        ));
        let drawn = {
            let root = BitMapBackend::new(&tmp, size).into_drawing_area();
            self.draw(&root).map_err(|w| fail(&png, w))
        };
        if let Err(e) =
            drawn.and_then(|()| std::fs::rename(&tmp, &png).map_err(|e| EvalError::io(&png, e)))
        {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
            self.draw(&root).map_err(|w| fail(&svg, w))?;
        }
        crate::output::write_atomic(&svg, text.as_bytes())?;
        Ok(PlotFiles {
            name: name.to_string(),
            title: self.title.clone(),
            png,
            svg,
            panels: self.panels.len(),
        })
    }
}
