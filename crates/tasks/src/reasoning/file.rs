//! The reasoning of a system file: its own words for the task, its weights and objective, the
//! analysis of a start in terms of its states' ranges, its LQR-gain practical laws.

use llmctrl_control::cost::CostWeights;
use llmctrl_control::system::System;
use llmctrl_control::systems::{FileSystem, SystemKind};

use super::context::{f2, param, Context, Writer};
use crate::answer::{fmt3, fmt_bound, fmt_fixed};
use crate::strategy::{Variant, ENERGY_R_SCALE, TIME_Q_SCALE};

/// The expert's name: the generic SQP, from the file's `[expert] warm_start` law where it has
/// one.
pub(super) fn method_name(sys: &dyn System) -> &'static str {
    if sys
        .warm_start_control(0.0, &vec![0.0; sys.state_dim()])
        .is_some()
    {
        "SQP warm-started by the file's own control law"
    } else {
        "SQP warm-started by LQR"
    }
}

/// The opening sentence in the file's own words (`description`, `goal`).
pub(super) fn opening<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    f: &FileSystem,
    t: &str,
    n: usize,
) -> String {
    let words = f.prompt_words();
    let (what, goal) = (&words.description, &words.goal);
    w.pick(vec![
        format!("For {what}, the goal is to {goal} in {t} seconds with {n} held control steps."),
        format!("The system is {what}, starting from the state above. I need to {goal} within {t} s, using {n} zero-order-hold steps."),
        format!("Task for {what}: {goal} over a {t} s horizon split into {n} equal steps."),
        format!("We have {t} seconds, {n} piecewise-constant inputs, to {goal}."),
    ])
}

/// `diag(1, 0.1)`, or `0.1*I` when every weight is the same.
fn diagonal(weights: &[f64]) -> String {
    match weights.first() {
        Some(&first) if weights.iter().all(|&x| x == first) => format!("{}*I", fmt_bound(first)),
        _ => format!(
            "diag({})",
            weights
                .iter()
                .map(|&x| fmt_bound(x))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// `Q = diag(1, 0.1), R = 0.01*I and Qf = diag(10, 1)`.
fn weights_text(w: &CostWeights) -> String {
    format!(
        "Q = {}, R = {} and Qf = {}",
        diagonal(&w.q),
        diagonal(&w.r),
        diagonal(&w.qf)
    )
}

/// The analysis of a system file's start: the distance to the target and the state farthest
/// from it, where the state drifts without input, what zero control would do, and how hard
/// the largest input pushes.
pub(super) fn analysis<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Vec<String> {
    let sys = ctx.sys;
    let (states, controls) = (sys.states(), sys.controls());
    let (n, m) = (sys.state_dim(), sys.control_dim());
    let e: Vec<f64> = ctx.s0.iter().zip(ctx.target).map(|(s, t)| s - t).collect();
    let dist = e.iter().map(|x| x * x).sum::<f64>().sqrt();
    // Deviation as a share of each state's half-range, so that metres and radians compare.
    let share = |i: usize| {
        let b = states[i].bounds;
        e[i].abs() / (0.5 * (b.hi - b.lo)).max(f64::MIN_POSITIVE)
    };
    let dom = (0..n)
        .max_by(|&a, &b| share(a).total_cmp(&share(b)))
        .unwrap_or(0);
    let d = &states[dom];
    let mut out = Vec::new();
    out.push(w.pick(vec![
        format!(
            "The distance to the target is {} (all {n} states together).",
            fmt3(dist)
        ),
        format!("Initial error norm: {} from the target.", fmt3(dist)),
        format!("The state starts {} away from the target.", fmt3(dist)),
    ]));
    // Which state, and how far in its own range, but not its value: the plan line is the one
    // statement of the start (see the note above `analysis_double_integrator`).
    out.push(w.pick(vec![
        format!(
            "The dominant error is the {} {}, {} % of its half-range from its target.",
            d.name,
            d.symbol,
            fmt_fixed(100.0 * share(dom), 0)
        ),
        format!("Most of the error sits in {} ({}).", d.symbol, d.name),
    ]));
    // The drift: the dynamics at the start under zero input.
    let mut drift = vec![0.0; n];
    sys.dynamics(0.0, ctx.s0, &vec![0.0; m], &mut drift);
    let closing: f64 = e.iter().zip(&drift).map(|(a, b)| a * b).sum();
    let fastest = (0..n)
        .max_by(|&a, &b| {
            (drift[a].abs() * share_scale(states, a))
                .total_cmp(&(drift[b].abs() * share_scale(states, b)))
        })
        .unwrap_or(0);
    let f = &states[fastest];
    // The direction of the drift, not its rate: `theta_dot = omega` would restate the start.
    out.push(if closing < 0.0 {
        w.pick(vec![
            format!("Without input the state already moves toward the target, fastest in {}.", f.symbol),
            format!("The natural motion helps at first: the state drifts back toward the target, {} fastest.", f.symbol),
        ])
    } else {
        w.pick(vec![
            format!("Without input the state moves away from the target, fastest in {}, so the first inputs must turn it.", f.symbol),
            format!("The natural motion works against the goal here (the state drifts away, {} fastest), and the controller has to oppose it.", f.symbol),
        ])
    });
    let zero = ctx.zero.final_error;
    out.push(if zero > dist {
        w.pick(vec![
            format!(
                "Left alone, the error would grow from {} to {} by the end of the horizon.",
                fmt3(dist),
                fmt3(zero)
            ),
            format!(
                "Zero control is not an option: the error would reach {} instead of shrinking.",
                fmt3(zero)
            ),
        ])
    } else {
        w.pick(vec![
            format!(
                "Left alone, the error would only shrink to {}, not to zero.",
                fmt3(zero)
            ),
            format!(
                "The uncontrolled system ends {} from the target, so control is still needed.",
                fmt3(zero)
            ),
        ])
    });
    // Control authority: the state rate each control's full range moves most, at the target.
    let mut dfds = vec![0.0; n * n];
    let mut dfda = vec![0.0; n * m];
    sys.jacobians(0.0, ctx.target, &vec![0.0; m], &mut dfds, &mut dfda);
    // An angle's reach is not its magnitude: periodic controls are left out.
    let strongest = (0..m)
        .filter(|&j| !controls[j].periodic)
        .map(|j| {
            let i = (0..n)
                .max_by(|&a, &b| dfda[a * m + j].abs().total_cmp(&dfda[b * m + j].abs()))
                .unwrap_or(0);
            (j, i)
        })
        .max_by(|&(ja, ia), &(jb, ib)| {
            let reach = |j: usize, i: usize| {
                dfda[i * m + j].abs() * controls[j].bounds.hi.abs().max(controls[j].bounds.lo.abs())
            };
            reach(ja, ia).total_cmp(&reach(jb, ib))
        });
    if let Some((j, i)) = strongest {
        let c = &controls[j];
        let u_max = c.bounds.hi.abs().max(c.bounds.lo.abs());
        out.push(w.pick(vec![
            format!(
                "The largest control, {} = {} {}, changes {}_dot by up to {} near the target.",
                c.symbol,
                fmt_bound(u_max),
                c.unit,
                states[i].symbol,
                fmt3(dfda[i * m + j] * u_max)
            ),
            format!(
                "At full {} ({} {}) the input moves {} at a rate of {} per second.",
                c.name,
                fmt_bound(u_max),
                c.unit,
                states[i].symbol,
                fmt3((dfda[i * m + j] * u_max).abs())
            ),
        ]));
    }
    out
}

/// 1 / half-range of state `i`: rates compared in shares of each state's range.
fn share_scale(states: &[llmctrl_control::system::Channel], i: usize) -> f64 {
    let b = states[i].bounds;
    1.0 / (0.5 * (b.hi - b.lo)).max(f64::MIN_POSITIVE)
}

/// The strategy sentences of a system file where they differ from the built-ins': its own
/// weights and its LQR-gain practical laws (`None`: the built-in sentences fit).
pub(super) fn strategy<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
) -> Option<Vec<String>> {
    let method = method_name(ctx.sys);
    let p = ctx.params;
    let expert_j = fmt3(ctx.expert.cost);
    let base = CostWeights::for_system(ctx.sys);
    let mut out = Vec::new();
    let own_objective = match SystemKind::of(ctx.sys) {
        SystemKind::File(f) => f
            .objective_text()
            .map(|(max, e)| (max, e.to_string(), f.terminal_text().map(|t| t.to_vec()))),
        _ => None,
    };
    match ctx.variant {
        Variant::Expert if own_objective.is_some() => {
            // `[expert] objective`: the plan optimises that, not J.
            let (max, expr, terminal) = own_objective?;
            let verb = if max { "maximise" } else { "minimise" };
            let conditions = match terminal.as_deref() {
                None => String::new(),
                Some([]) => " with the final state at the target".to_string(),
                Some(t) => {
                    let zeros: Vec<String> = t.iter().map(|c| format!("{c} = 0")).collect();
                    format!(" subject to {} at the end", zeros.join(" and "))
                }
            };
            out.push(w.pick(vec![
                format!("Strategy: optimal. I use {method} to {verb} {expr} at the final time{conditions}."),
                format!("Strategy: optimal ({method}): {verb} {expr} at the end of the horizon{conditions}."),
            ]));
            out.push(
                "The weights of J do not shape this plan; J and the final error are measured against the target."
                    .to_string(),
            );
        }
        Variant::Expert => {
            out.push(w.pick(vec![
                format!("Strategy: optimal. I use {method} on the cost with {}.", weights_text(&base)),
                format!("Strategy: optimal ({method}), minimising the quadratic state and control cost."),
            ]));
            out.push(w.pick(vec![
                "The trade-off is balanced: the terminal weight dominates, while the control weight keeps the inputs moderate.".to_string(),
                "This balances accuracy against effort; the large terminal weight makes the final error small.".to_string(),
            ]));
        }
        Variant::EnergyEfficient => {
            let scaled = base.with_control_scale(ENERGY_R_SCALE);
            out.push(w.pick(vec![
                format!("Strategy: alternative (energy-efficient). The control weight is scaled by {} to R = {}, so inputs stay small.", fmt_bound(param(p, "r_scale")), diagonal(&scaled.r)),
                format!("Strategy: alternative, energy-efficient: I penalise control {} times more (R = {}) than the nominal cost.", fmt_bound(param(p, "r_scale")), diagonal(&scaled.r)),
            ]));
            out.push(format!(
                "The trade-off is slower convergence for lower effort; the optimal cost would be {expert_j}."
            ));
        }
        Variant::TimeOptimal => {
            let scaled = base.with_state_scale(TIME_Q_SCALE);
            out.push(w.pick(vec![
                format!("Strategy: alternative (time-optimal). State weights are scaled by {}: Q = {} and Qf = {}.", fmt_bound(param(p, "q_scale")), diagonal(&scaled.q), diagonal(&scaled.qf)),
                format!("Strategy: alternative, time-optimal: the state error is weighted {} times more (Q = {}, Qf = {}) to converge fast.", fmt_bound(param(p, "q_scale")), diagonal(&scaled.q), diagonal(&scaled.qf)),
            ]));
            out.push(format!(
                "The trade-off is more control effort for faster convergence; on the nominal cost the optimum is {expert_j}."
            ));
        }
        Variant::SaturatedPd => {
            let g = f2(param(p, "gain_scale"));
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical. A saturated feedback u = -{g}*K*(s - s_target), with K the LQR gain of the linearisation at the target, clipped to the bounds and evaluated at the start of each step."),
                format!("Strategy: suboptimal, practical: a detuned linear feedback, {g} times the LQR gain at the target, saturated and sampled every step."),
            ]));
            out.push(format!(
                "It is robust and easy to verify but not optimal: the optimal cost is {expert_j}."
            ));
        }
        Variant::BangOffBang => {
            let desc = format!(
                "{} of the full input wherever -K*(s - s_target) asks for that much (K the LQR gain at the target), half of it below, and none inside a dead band of {} of the full input",
                f2(param(p, "level")),
                f2(param(p, "dead_band"))
            );
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical bang-off-bang control: {desc}."),
                format!("Strategy: suboptimal, a bang-off-bang rule ({desc})."),
            ]));
            out.push(format!("Simple switching is easy to implement but costs more than the optimum of {expert_j}."));
        }
        Variant::MoveBlocking => {
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical. No linear feedback holds this target (it is not an equilibrium), so I take the optimal plan of {method} and hold each input over two steps, the mean of the pair."),
                format!("Strategy: suboptimal, move blocking: the {method} plan with the command changed only every second step."),
            ]));
            out.push(format!(
                "Half as many distinct commands are simpler to fly, at a cost above the optimum of {expert_j}."
            ));
        }
        // Recovery reads the same for every system; the orbit's laws never run on a file.
        Variant::BoundaryStart | Variant::RadialDamping | Variant::PitchProgram => return None,
    }
    Some(out)
}
