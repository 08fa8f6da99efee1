//! The paper's figures for a run, each as PNG and SVG: the GRPO reward curve, the SFT loss, the
//! state and control trajectories of sample eval states (model against expert in one panel) and
//! the histogram of final errors.
//!
//! Text is drawn with the DejaVu Sans embedded from `assets/` (plotters' `ab_glyph` backend), so
//! plots render the same on a headless machine without fontconfig or system fonts.

use std::path::{Path, PathBuf};
use std::sync::Once;

use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::{Channel, System};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::EvalError;
use crate::evaluate::Evaluation;
use crate::logs::{GrpoStep, SftLog};
use crate::per_state::StateResult;
use crate::stats::moving_average;

static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        for family in ["sans-serif", "serif", "monospace"] {
            // The embedded file is a valid TrueType font: registration cannot fail.
            let _ = plotters::style::register_font(family, FontStyle::Normal, FONT_BYTES);
        }
    });
}

/// One figure written as `<name>.png` and `<name>.svg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlotFiles {
    /// File stem, e.g. `double_integrator_states_grpo`.
    pub name: String,
    /// What the figure shows, for the report.
    pub title: String,
    pub png: PathBuf,
    pub svg: PathBuf,
    /// Panels drawn.
    pub panels: usize,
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

fn color(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

const GREY: RGBColor = RGBColor(120, 120, 120);

/// A polyline in a panel.
#[derive(Debug, Clone)]
struct Line {
    points: Vec<(f64, f64)>,
    color: RGBColor,
    width: u32,
    dashed: bool,
    alpha: f64,
    label: Option<String>,
    /// A dot at every point (sparse data, such as one value per perturbation size).
    dots: bool,
}

impl Line {
    fn new(points: Vec<(f64, f64)>, color: RGBColor) -> Self {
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
    fn dots(mut self) -> Self {
        self.dots = true;
        self
    }
    fn width(mut self, w: u32) -> Self {
        self.width = w;
        self
    }
    fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
    fn alpha(mut self, a: f64) -> Self {
        self.alpha = a;
        self
    }
    fn label(mut self, l: impl Into<String>) -> Self {
        self.label = Some(l.into());
        self
    }
}

/// A closed polygon, its colour and its legend label.
type Band = (Vec<(f64, f64)>, RGBColor, String);

/// One chart: lines, a scatter, a shaded band, bars and reference levels.
#[derive(Debug, Clone, Default)]
struct Panel {
    title: String,
    x_label: String,
    y_label: String,
    lines: Vec<Line>,
    /// Small grey dots (e.g. every reward of a GRPO group).
    scatter: Vec<(f64, f64)>,
    scatter_label: Option<String>,
    /// Closed polygon, shaded (e.g. mean ± std).
    band: Option<Band>,
    /// Bars (x0, x1, height) in one colour.
    bars: Vec<(f64, f64, f64)>,
    bar_color: Option<RGBColor>,
    /// Thin horizontal reference levels (bounds).
    levels: Vec<f64>,
    /// Marks (x, y) drawn as circles, with a label.
    marks: Vec<(f64, f64)>,
    marks_label: Option<String>,
    /// x values are log10 of the quantity: ticks print 10^x.
    x_log10: bool,
    /// y values are log10 of the quantity: ticks print 10^y.
    y_log10: bool,
    /// y counts things: only whole-number ticks are labelled.
    y_integer: bool,
    y_range: Option<(f64, f64)>,
}

impl Panel {
    fn new(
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
struct Figure {
    title: String,
    panels: Vec<Panel>,
    cols: usize,
    panel_size: (u32, u32),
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
    fn save(&self, dir: &Path, name: &str) -> Result<PlotFiles, EvalError> {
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

/// Window of the moving averages: about a twentieth of the run, at least 1.
pub fn smoothing_window(n: usize) -> usize {
    (n as f64 / 20.0).round().max(1.0) as usize
}

/// The GRPO reward curve: every group reward (dots), the step mean, its moving average and the
/// moving mean ± moving std band; a second panel with the moving average of each reward
/// component when the log has them.
pub fn grpo_reward_curve(log: &[GrpoStep], dir: &Path, name: &str) -> Result<PlotFiles, EvalError> {
    let steps: Vec<f64> = log.iter().map(|s| s.step as f64).collect();
    let means: Vec<f64> = log.iter().map(|s| s.reward_mean).collect();
    let stds: Vec<f64> = log
        .iter()
        .map(|s| {
            s.reward_std.unwrap_or_else(|| {
                let n = s.rewards.len().max(1) as f64;
                let m = s.rewards.iter().sum::<f64>() / n;
                (s.rewards.iter().map(|r| (r - m) * (r - m)).sum::<f64>() / n).sqrt()
            })
        })
        .collect();
    let w = smoothing_window(log.len());
    let ma = moving_average(&means, w);
    let ms = moving_average(&stds, w);
    let mut reward = Panel::new(
        format!("reward per step (moving average over {w} steps)"),
        "GRPO step",
        "reward (dimensionless)",
    );
    reward.scatter = log
        .iter()
        .flat_map(|s| s.rewards.iter().map(move |&r| (s.step as f64, r)))
        .collect();
    reward.scatter_label = Some("group rewards".into());
    let upper = steps
        .iter()
        .zip(ma.iter().zip(&ms))
        .map(|(&x, (&m, &s))| (x, m + s));
    let lower = steps
        .iter()
        .zip(ma.iter().zip(&ms))
        .map(|(&x, (&m, &s))| (x, m - s));
    let mut poly: Vec<(f64, f64)> = upper.collect();
    poly.extend(lower.collect::<Vec<_>>().into_iter().rev());
    reward.band = Some((poly, color(0), "moving mean ± std".into()));
    reward.lines.push(
        Line::new(
            steps.iter().copied().zip(means.iter().copied()).collect(),
            color(0),
        )
        .width(1)
        .alpha(0.45)
        .label("mean of group"),
    );
    reward.lines.push(
        Line::new(
            steps.iter().copied().zip(ma.iter().copied()).collect(),
            color(0),
        )
        .width(3)
        .label("moving average"),
    );
    let mut panels = vec![reward];
    let mut names: Vec<&String> = log.iter().flat_map(|s| s.components.keys()).collect();
    names.sort();
    names.dedup();
    if !names.is_empty() {
        let mut comp = Panel::new(
            "reward components (weighted, moving average)",
            "GRPO step",
            "component (dimensionless)",
        );
        for (i, c) in names.iter().enumerate() {
            let v: Vec<f64> = log
                .iter()
                .map(|s| s.components.get(*c).copied().unwrap_or(f64::NAN))
                .collect();
            let m = moving_average(&v, w);
            comp.lines.push(
                Line::new(steps.iter().copied().zip(m).collect(), color(i + 1)).label(c.as_str()),
            );
        }
        panels.push(comp);
    }
    Figure {
        title: "GRPO reward".into(),
        panels,
        cols: 1,
        panel_size: (1100, 420),
    }
    .save(dir, name)
}

/// The SFT loss: the training loss per step, its moving average and the eval loss; a second
/// panel with format compliance and parse success when the log has them.
pub fn sft_loss_curve(log: &SftLog, dir: &Path, name: &str) -> Result<PlotFiles, EvalError> {
    let pts: Vec<(f64, f64)> = log.train.iter().map(|t| (t.step as f64, t.loss)).collect();
    let w = smoothing_window(pts.len());
    let ma = moving_average(&pts.iter().map(|p| p.1).collect::<Vec<_>>(), w);
    let mut loss = Panel::new(
        format!("training loss (moving average over {w} steps)"),
        "SFT step",
        "loss (nats / token)",
    );
    loss.lines.push(
        Line::new(pts.clone(), color(0))
            .width(1)
            .alpha(0.4)
            .label("train loss"),
    );
    loss.lines.push(
        Line::new(pts.iter().map(|p| p.0).zip(ma).collect(), color(0))
            .width(3)
            .label("moving average"),
    );
    loss.marks = log
        .eval
        .iter()
        .filter_map(|e| Some((e.step as f64, e.eval_loss?)))
        .collect();
    loss.marks_label = Some("eval loss".into());
    let mut panels = vec![loss];
    let fc: Vec<(f64, f64)> = log
        .eval
        .iter()
        .filter_map(|e| Some((e.step as f64, e.format_compliance?)))
        .collect();
    let ps: Vec<(f64, f64)> = log
        .eval
        .iter()
        .filter_map(|e| Some((e.step as f64, e.parse_success?)))
        .collect();
    if !fc.is_empty() || !ps.is_empty() {
        let mut q = Panel::new("answers on eval states", "SFT step", "fraction of answers");
        q.y_range = Some((-0.03, 1.05));
        q.levels = vec![0.95];
        q.lines
            .push(Line::new(fc, color(2)).label("format compliance"));
        q.lines
            .push(Line::new(ps, color(1)).dashed().label("parse success"));
        panels.push(q);
    }
    Figure {
        title: "SFT loss".into(),
        panels,
        cols: 1,
        panel_size: (1100, 400),
    }
    .save(dir, name)
}

fn axis_label(ch: &Channel) -> String {
    if ch.unit.is_empty() {
        ch.symbol.clone()
    } else {
        format!("{} [{}]", ch.symbol, ch.unit)
    }
}

/// The first `sample` states answered by both `controller` and the expert.
fn sample_pairs<'a>(
    eval: &'a Evaluation,
    controller: &str,
    sample: usize,
) -> Vec<(&'a StateResult, &'a StateResult)> {
    let expert = eval.of("expert");
    eval.of(controller)
        .into_iter()
        .filter_map(|r| Some((r, *expert.iter().find(|e| e.record_id == r.record_id)?)))
        .take(sample)
        .collect()
}

fn fmt_state(s: &[f64]) -> String {
    let v: Vec<String> = s.iter().map(|x| format!("{x:.2}")).collect();
    format!("({})", v.join(", "))
}

/// The state and control trajectories of `sample` eval states, `controller` (solid) against the
/// expert (dashed) in each panel: one panel per state variable and one per control input.
pub fn trajectories(
    sys: &dyn System,
    eval: &Evaluation,
    controller: &str,
    sample: usize,
    dir: &Path,
) -> Result<Vec<PlotFiles>, EvalError> {
    let pairs = sample_pairs(eval, controller, sample);
    let sim = Simulator::default();
    let n = sys.state_dim();
    let mut states: Vec<Panel> = sys
        .states()
        .iter()
        .map(|ch| Panel::new(ch.name.clone(), "t [s]", axis_label(ch)))
        .collect();
    let mut controls: Vec<Panel> = sys
        .controls()
        .iter()
        .map(|ch| {
            let mut p = Panel::new(ch.name.clone(), "t [s]", axis_label(ch));
            if !ch.periodic {
                p.levels = vec![ch.bounds.lo, ch.bounds.hi];
            }
            p
        })
        .collect();
    let dt = sys.step_s();
    for (k, (model, expert)) in pairs.iter().enumerate() {
        let c = color(k);
        for (who, r, dashed) in [(controller, model, false), ("expert", expert, true)] {
            let flat: Vec<f64> = r.controls.concat();
            if let Ok((_, fine)) = sim.rollout_fine(sys, &r.initial_state, &flat, 20) {
                for (i, panel) in states.iter_mut().enumerate() {
                    let pts: Vec<(f64, f64)> = fine
                        .times
                        .iter()
                        .enumerate()
                        .map(|(j, &t)| (t, fine.state(j)[i]))
                        .collect();
                    let mut line = Line::new(pts, c);
                    if dashed {
                        line = line.dashed();
                    }
                    if i == 0 {
                        line = line.label(format!("s0 = {} {who}", fmt_state(&r.initial_state)));
                    }
                    panel.lines.push(line);
                }
            }
            for (j, panel) in controls.iter_mut().enumerate() {
                // Zero-order hold: a staircase.
                let mut pts = Vec::with_capacity(2 * r.controls.len());
                for (step, row) in r.controls.iter().enumerate() {
                    let a = row.get(j).copied().unwrap_or(f64::NAN);
                    pts.push((step as f64 * dt, a));
                    pts.push(((step + 1) as f64 * dt, a));
                }
                let mut line = Line::new(pts, c);
                if dashed {
                    line = line.dashed();
                }
                if j == 0 {
                    line = line.label(format!("s0 = {} {who}", fmt_state(&r.initial_state)));
                }
                panel.lines.push(line);
            }
        }
        // The target of this state, thin, in its colour.
        for (i, p) in states.iter_mut().enumerate() {
            let t = model.target[i];
            p.lines.push(
                Line::new(vec![(0.0, t), (sys.horizon_s(), t)], c)
                    .width(1)
                    .alpha(0.35),
            );
        }
    }
    let cols = if n > 2 { 1 } else { n.max(1) };
    let states_fig = Figure {
        title: format!(
            "{}: state trajectories, {controller} (solid) vs expert (dashed), thin lines = target",
            sys.name()
        ),
        panels: states,
        cols,
        panel_size: if cols == 1 { (1100, 330) } else { (700, 460) },
    }
    .save(dir, &format!("{}_states_{controller}", sys.name()))?;
    let controls_fig = Figure {
        title: format!(
            "{}: controls (zero-order hold), {controller} (solid) vs expert (dashed), grey = bounds",
            sys.name()
        ),
        panels: controls,
        cols: 1,
        panel_size: (1100, 330),
    }
    .save(dir, &format!("{}_controls_{controller}", sys.name()))?;
    Ok(vec![states_fig, controls_fig])
}

/// Histogram of final errors, one panel per controller, on shared log-spaced bins.
pub fn final_error_histogram(eval: &Evaluation, dir: &Path) -> Result<PlotFiles, EvalError> {
    const FLOOR: f64 = 1e-8;
    let controllers = eval.controllers();
    let logs: Vec<Vec<f64>> = controllers
        .iter()
        .map(|c| {
            eval.of(c)
                .iter()
                .filter_map(|r| r.metrics.as_ref())
                .map(|m| m.final_error.max(FLOOR).log10())
                .filter(|x| x.is_finite())
                .collect()
        })
        .collect();
    let all = logs.iter().flatten();
    let lo = all.clone().copied().fold(f64::MAX, f64::min);
    let hi = all.copied().fold(f64::MIN, f64::max);
    let (lo, hi) = if lo > hi {
        (-3.0, 0.0)
    } else if hi - lo < 1e-9 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    };
    let bins = 24usize;
    let width = (hi - lo) / bins as f64;
    let panels = controllers
        .iter()
        .zip(&logs)
        .enumerate()
        .map(|(k, (c, v))| {
            let mut counts = vec![0usize; bins];
            for &x in v {
                let b = (((x - lo) / width).floor() as usize).min(bins - 1);
                counts[b] += 1;
            }
            let mut p = Panel::new(
                format!("{c} ({} states)", v.len()),
                "final error ‖s_N − s*‖ (state units, log scale)",
                "states",
            );
            p.x_log10 = true;
            p.y_integer = true;
            p.bars = counts
                .iter()
                .enumerate()
                .filter(|(_, &n)| n > 0)
                .map(|(b, &n)| {
                    let x0 = lo + b as f64 * width;
                    (x0 + 0.04 * width, x0 + 0.96 * width, n as f64)
                })
                .collect();
            p.bar_color = Some(color(k));
            let ymax = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
            p.y_range = Some((0.0, ymax * 1.1));
            // Keep the shared x range on every panel.
            p.lines
                .push(Line::new(vec![(lo, 0.0), (hi, 0.0)], GREY).width(1));
            p
        })
        .collect();
    Figure {
        title: format!("{}: final error per controller", eval.summary.system),
        panels,
        cols: 1,
        panel_size: (1100, 260),
    }
    .save(dir, &format!("{}_final_error_hist", eval.summary.system))
}

/// One controller in one loop across perturbation sizes: (size, value) points.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    pub label: String,
    /// Replanned in a closed loop (drawn dashed), or open loop (solid).
    pub closed_loop: bool,
    pub points: Vec<(f64, f64)>,
}

/// Final error and J ratio against the size of the perturbation, one curve per controller
/// and loop (open loop solid, closed loop dashed), both on log scales: `<system>_degradation`.
pub fn degradation(
    system: &str,
    size_label: &str,
    final_error: &[Curve],
    cost_ratio: &[Curve],
    dir: &Path,
) -> Result<PlotFiles, EvalError> {
    // A final error of exactly 0 has no logarithm: it is drawn at the floor.
    const FLOOR: f64 = 1e-8;
    let panel = |title: &str, y_label: &str, curves: &[Curve]| {
        let mut p = Panel::new(title, size_label, y_label);
        p.y_log10 = true;
        for (i, c) in curves.iter().enumerate() {
            let pts = c
                .points
                .iter()
                .map(|&(x, y)| (x, y.max(FLOOR).log10()))
                .collect();
            let mut line = Line::new(pts, color(i)).label(c.label.as_str()).dots();
            if c.closed_loop {
                line = line.dashed();
            }
            p.lines.push(line);
        }
        p
    };
    Figure {
        title: format!("{system}: degradation with the size of the perturbation"),
        panels: vec![
            panel("mean final error", "‖s_N − s*‖ (log scale)", final_error),
            panel(
                "mean J / J* (J* of the open-loop expert on the same plant)",
                "J / J* (log scale)",
                cost_ratio,
            ),
        ],
        cols: 1,
        panel_size: (1100, 420),
    }
    .save(dir, &format!("{system}_degradation"))
}
