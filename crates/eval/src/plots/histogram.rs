//! The histogram of final errors, one panel per controller.

use std::path::Path;

use super::figure::{color, Figure, Line, Panel, GREY};
use super::PlotFiles;
use crate::error::EvalError;
use crate::evaluate::Evaluation;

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
