//! The state and control trajectories of sample eval states, model against expert.

use std::path::Path;

use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::{Channel, System};

use super::figure::{color, Figure, Line, Panel};
use super::PlotFiles;
use crate::error::EvalError;
use crate::evaluate::Evaluation;
use crate::per_state::StateResult;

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
