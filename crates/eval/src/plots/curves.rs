//! Training and robustness curves: the GRPO reward, the SFT loss, and the degradation
//! with the size of a perturbation.

use std::path::Path;

use super::figure::{color, Figure, Line, Panel};
use super::PlotFiles;
use crate::error::EvalError;
use crate::logs::{GrpoStep, SftLog};
use crate::stats::moving_average;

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
