//! Reasoning synthesis for demonstrations (DESIGN.md §4): a 150–250 word explanation written
//! from the state and the simulated trajectory of the demonstrated controls. Every idea has
//! several phrasings, chosen by the state (moving toward or away, fast or slow, which axis
//! dominates) and by the seeded RNG; the order of the analysis points and the layout (sections
//! with bullets, or prose) vary too. Every number in the text is a number of the problem: the
//! state, the target, the trajectory, its metrics, the zero-control baseline, the parameters.

//!
//! This file writes what every system shares (the opening, the strategy, the prediction, the
//! plan line); each system's own analysis of a start is in its file here
//! (`double_integrator.rs`, …, `file.rs` for system files), chosen by [`SystemKind`].

mod context;
mod detumbling;
mod double_integrator;
mod file;
mod orbit_raising;
mod van_der_pol;

use llmctrl_control::system::System;
use llmctrl_control::systems::SystemKind;
use rand::seq::SliceRandom;

use crate::answer::{fmt3, fmt_bound, word_count};
use crate::strategy::Variant;
pub use context::Context;
use context::{f2, fit, param, Section, Writer};

/// Shortest and longest reasoning, in words.
pub const MIN_WORDS: usize = 150;
pub const MAX_WORDS: usize = 250;
/// The length the demonstrations are written to, well inside 150–250 words: trained on
/// demonstrations that end right at the maximum, the model wrote 251–257 words in 41 of 100
/// answers (docs/control-quality.md, row 16), and every word between the plan line and the
/// controls is distance the controls must look back across (row 20).
const WRITTEN_WORDS: std::ops::RangeInclusive<usize> = (MIN_WORDS + 10)..=185;

/// A predicted state: `x = 0.168, v = -0.010`.
fn predicted_state(sys: &dyn System, s: &[f64]) -> String {
    sys.states()
        .iter()
        .zip(s)
        .map(|(c, x)| format!("{} = {}", c.symbol, fmt3(*x)))
        .collect::<Vec<_>>()
        .join(", ")
}

fn method_name(sys: &dyn System) -> &'static str {
    match SystemKind::of(sys) {
        SystemKind::File(_) => file::method_name(sys),
        SystemKind::DoubleIntegrator(_) => "finite-horizon LQR",
        SystemKind::VanDerPol(_) => "SQP on the ten held controls",
        SystemKind::OrbitRaising(_) => "Pontryagin shooting polished by SQP",
        SystemKind::Detumbling(_) | SystemKind::FullInertiaDetumbling(_) => "BVP optimal control",
    }
}

/// The peak control magnitude and the (1-based) step where it occurs.
fn peak_control(ctx: &Context) -> (f64, usize) {
    let m = ctx.sys.control_dim();
    let mut best = (0.0, 1);
    for k in 0..ctx.trajectory.steps() {
        let a = ctx.trajectory.control(k);
        let mag = if m == 1 {
            a[0].abs()
        } else {
            a.iter().map(|x| x * x).sum::<f64>().sqrt()
        };
        if mag > best.0 {
            best = (mag, k + 1);
        }
    }
    best
}

/// The opening sentence: the task, without the start. The plan line just before it is the
/// one place an answer names the start: restated here, a wrong copy (written 20 tokens after
/// a right plan line) was what the controls read (docs/control-quality.md, row 21).
fn opening<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> String {
    let sys = ctx.sys;
    let t = f2(sys.horizon_s());
    let n = sys.steps();
    let origin = || "bring the state to the origin".to_string();
    let (label, goal) = match SystemKind::of(sys) {
        SystemKind::File(f) => return file::opening(w, f, &t, n),
        SystemKind::DoubleIntegrator(_) => ("double integrator", origin()),
        SystemKind::VanDerPol(_) => ("Van der Pol oscillator", origin()),
        SystemKind::OrbitRaising(_) => (
            "orbit raising maneuver",
            format!(
                "end on the circular orbit of radius {} with the largest radius reachable",
                fmt3(ctx.target[0])
            ),
        ),
        SystemKind::Detumbling(_) | SystemKind::FullInertiaDetumbling(_) => (
            "spacecraft detumbling maneuver",
            "bring the spacecraft to rest".to_string(),
        ),
    };
    w.pick(vec![
        format!("For this {label}, the goal is to {goal} in {t} seconds with {n} held control steps."),
        format!("The {label} starts from the state above. I need to {goal} within {t} s, using {n} zero-order-hold steps."),
        format!("Task for the {label}: {goal} over a {t} s horizon split into {n} equal steps."),
        format!("We have {t} seconds, {n} piecewise-constant inputs, to {goal} with this {label}."),
    ])
}

fn strategy_section<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Vec<String> {
    let kind = SystemKind::of(ctx.sys);
    if let SystemKind::File(_) = kind {
        if let Some(out) = file::strategy(w, ctx) {
            return out;
        }
    }
    let detumbling = matches!(
        kind,
        SystemKind::Detumbling(_) | SystemKind::FullInertiaDetumbling(_)
    );
    let method = method_name(ctx.sys);
    let p = ctx.params;
    let expert_j = fmt3(ctx.expert.cost);
    let mut out = Vec::new();
    match ctx.variant {
        Variant::Expert => {
            out.push(w.pick(vec![
                format!("Strategy: optimal. I use {method} on the cost with Q = I, R = 0.1*I and Qf = 10*I."),
                format!("Strategy: optimal ({method}), minimising the quadratic state and control cost."),
            ]));
            out.push(w.pick(vec![
                "The trade-off is balanced: the terminal weight dominates, while the control weight keeps torques or accelerations moderate.".to_string(),
                "This balances accuracy against effort; the large terminal weight makes the final error small.".to_string(),
            ]));
        }
        Variant::BoundaryStart => {
            out.push(w.pick(vec![
                format!("Strategy: recovery. The start lies near the state bounds, so I use {method} and keep the early inputs decisive to stay inside the constraints."),
                format!("Strategy: recovery from a start close to the constraint boundary, solved with {method}."),
            ]));
            out.push(w.pick(vec![
                "The priority is to move away from the boundary first; accuracy at the end comes second but is still high.".to_string(),
                "Trade-off: a larger early effort buys margin from the state limits.".to_string(),
            ]));
        }
        Variant::EnergyEfficient => {
            out.push(w.pick(vec![
                format!("Strategy: alternative (energy-efficient). The control weight R is scaled by {} to R = {}*I, so inputs stay small.", fmt_bound(param(p, "r_scale")), fmt_bound(param(p, "r"))),
                format!("Strategy: alternative, energy-efficient: I penalise control {} times more (R = {}*I) than the nominal cost.", fmt_bound(param(p, "r_scale")), fmt_bound(param(p, "r"))),
            ]));
            out.push(format!(
                "The trade-off is slower convergence for lower effort; the optimal cost would be {expert_j}."
            ));
        }
        Variant::TimeOptimal => {
            out.push(w.pick(vec![
                format!("Strategy: alternative (time-optimal). State weights are scaled by {}: Q = {}*I and Qf = {}*I.", fmt_bound(param(p, "q_scale")), fmt_bound(param(p, "q")), fmt_bound(param(p, "qf"))),
                format!("Strategy: alternative, time-optimal: the state error is weighted {} times more (Q = {}*I, Qf = {}*I) to converge fast.", fmt_bound(param(p, "q_scale")), fmt_bound(param(p, "q")), fmt_bound(param(p, "qf"))),
            ]));
            out.push(format!(
                "The trade-off is more control effort for faster convergence; on the nominal cost the optimum is {expert_j}."
            ));
        }
        Variant::SaturatedPd => {
            let gains = if detumbling {
                format!("u = -{}*J*omega", f2(param(p, "kd")))
            } else {
                format!("u = -{}*x - {}*v", f2(param(p, "kp")), f2(param(p, "kd")))
            };
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical. A saturated feedback law {gains}, clipped to the bounds, is evaluated at the start of each step."),
                format!("Strategy: suboptimal, practical: a simple saturated PD law {gains} sampled every step."),
            ]));
            out.push(format!(
                "It is robust and easy to verify but not optimal: the optimal cost is {expert_j}."
            ));
        }
        Variant::BangOffBang => {
            let desc = if detumbling {
                format!(
                    "{} of the maximum torque against each fast axis, half of it below, none inside a dead band of {} rad/s",
                    f2(param(p, "torque_fraction")),
                    f2(param(p, "dead_band"))
                )
            } else {
                format!(
                    "a fixed acceleration of {} against the sign of x + {}*v, and none inside a dead band of {}",
                    f2(param(p, "level")),
                    f2(param(p, "tau")),
                    f2(param(p, "dead_band"))
                )
            };
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical bang-off-bang control: {desc}."),
                format!("Strategy: suboptimal, a bang-off-bang rule ({desc})."),
            ]));
            out.push(format!("Simple switching is easy to implement but costs more than the optimum of {expert_j}."));
        }
        Variant::RadialDamping => {
            let k = f2(param(p, "k_radial"));
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical: thrust nearly tangential, tilted against the radial velocity by phi = atan(-{k}*u) at each step."),
                format!("Strategy: suboptimal, a simple feedback law phi = atan(-{k}*u) that keeps thrust horizontal while damping the radial velocity."),
            ]));
            out.push("It adds energy steadily and is easy to fly, but it does not shape the orbit optimally, so the final orbit stays somewhat eccentric.".to_string());
        }
        Variant::MoveBlocking => {
            out.push(format!("Strategy: suboptimal, move blocking: the {method} plan with each input held over two steps."));
            out.push(format!("Half as many distinct commands are simpler to fly, at a cost above the optimum of {expert_j}."));
        }
        Variant::PitchProgram => {
            let (a, b, c) = (
                f2(param(p, "pitch_start_rad")),
                f2(param(p, "pitch_end_rad")),
                f2(param(p, "pitch_down_rad")),
            );
            out.push(w.pick(vec![
                format!("Strategy: suboptimal but practical: a two-phase pitch programme, sweeping the thrust angle from {a} to {b} rad above the horizontal over the first half, then holding it {c} rad below to circularise."),
                format!("Strategy: suboptimal, a fixed schedule: pitch outward from {a} rad to {b} rad, then hold {c} rad inward for the second half."),
            ]));
            out.push("An open-loop schedule is simple to fly but cannot adapt, so the final orbit misses the target somewhat.".to_string());
        }
    }
    out
}

fn prediction<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
) -> (Vec<String>, Vec<String>) {
    let sys = ctx.sys;
    let traj = ctx.trajectory;
    let n = traj.steps();
    let mid = n / 2;
    let peak_step = peak_control(ctx).1;
    // Predicted states are written `x = 0.168, v = -0.010`, unlike the start (`x=0.302`) that
    // the plan line copies: with one form for both, the copy took the nearest bracket, a
    // predicted state, instead of the start.
    let mid_state = predicted_state(sys, traj.state(mid));
    let final_state = predicted_state(sys, traj.final_state());
    let t_mid = f2(mid as f64 * sys.step_s());
    let m = ctx.metrics;
    let mut core = Vec::new();
    let mut optional = Vec::new();
    // No control value is stated before the answer: a demonstration that writes its first
    // input here teaches the model to copy it into the controls, so the map from the state to
    // the controls is learned where the plan line (below) puts it, next to the answer.
    let front = if peak_step == 1 {
        "front-loaded"
    } else {
        "built up over the first steps"
    };
    core.push(w.pick(vec![
        format!("The effort is {front}, with the largest input at step {peak_step}."),
        format!("The largest input comes at step {peak_step}; the effort is {front}."),
        format!("Input profile: {front}, peaking at step {peak_step}."),
    ]));
    core.push(w.pick(vec![
        format!("By t = {t_mid} s the state is {mid_state}, and at the end {final_state}."),
        format!("Halfway (step {mid}) the simulation gives {mid_state}; the final state is {final_state}."),
        format!("Predicted trajectory: {mid_state} after {mid} steps, {final_state} at t = {} s.", f2(sys.horizon_s())),
    ]));
    core.push(w.pick(vec![
        format!(
            "Final error {} with cost J = {}.",
            fmt3(m.final_error),
            fmt3(m.cost)
        ),
        format!(
            "This ends {} from the target at a cost of {}.",
            fmt3(m.final_error),
            fmt3(m.cost)
        ),
        format!(
            "Expected final state error: {}; quadratic cost J = {}.",
            fmt3(m.final_error),
            fmt3(m.cost)
        ),
    ]));
    optional.push(w.pick(vec![
        format!(
            "For comparison, zero control would cost {} and end {} away.",
            fmt3(ctx.zero.cost),
            fmt3(ctx.zero.final_error)
        ),
        format!(
            "Doing nothing would leave an error of {} (cost {}).",
            fmt3(ctx.zero.final_error),
            fmt3(ctx.zero.cost)
        ),
    ]));
    optional.push(w.pick(vec![
        format!("Total control effort is {}.", fmt3(m.effort)),
        format!("The effort sum of squared inputs is {}.", fmt3(m.effort)),
    ]));
    if let SystemKind::OrbitRaising(o) = SystemKind::of(sys) {
        optional.insert(0, orbit_raising::radius_gain(w, ctx, o));
    }
    if m.violations.is_empty() {
        optional.push(w.pick(vec![
            "All states and inputs stay within their bounds.".to_string(),
            "No constraint is violated along the way.".to_string(),
        ]));
    }
    (core, optional)
}

/// Writes the reasoning for one demonstration.
pub fn synthesize<R: rand::Rng + ?Sized>(ctx: &Context, rng: &mut R) -> String {
    let mut w = Writer { rng };
    let sectioned = w.coin(0.5);
    let header = |w: &mut Writer<R>, options: &[&str]| -> Option<String> {
        if sectioned {
            Some(w.pick(options.iter().map(|s| s.to_string()).collect()))
        } else {
            None
        }
    };

    let mut intro = Section::new(None, false);
    intro.core.push(opening(&mut w, ctx));

    let mut facts = match SystemKind::of(ctx.sys) {
        SystemKind::VanDerPol(s) => van_der_pol::analysis(&mut w, ctx, s),
        SystemKind::OrbitRaising(s) => orbit_raising::analysis(&mut w, ctx, s),
        SystemKind::Detumbling(s) => detumbling::analysis(&mut w, ctx, s),
        SystemKind::File(_) => file::analysis(&mut w, ctx),
        // The full-inertia body is an off-nominal plant that `prompt::encode` refuses: no
        // demonstration is written for it, and it keeps the fallback it always had.
        SystemKind::DoubleIntegrator(_) | SystemKind::FullInertiaDetumbling(_) => {
            double_integrator::analysis(&mut w, ctx)
        }
    };
    // The first point stays first (it names the key quantity); the rest come in any order.
    if facts.len() > 2 {
        facts[1..].shuffle(w.rng);
    }
    let h = header(
        &mut w,
        &["Analysis:", "State analysis:", "Key observations:"],
    );
    let bullets = sectioned && w.coin(0.7);
    let mut analysis = Section::new(h, bullets);
    let keep_core = facts.len().min(3);
    analysis.optional = facts.split_off(keep_core);
    analysis.core = facts;

    // No section is headed `Plan:`: that word opens the plan line alone.
    let h = header(&mut w, &["Approach:", "Method:", "Control design:"]);
    let mut strategy = Section::new(h, false);
    let mut s = strategy_section(&mut w, ctx);
    strategy.optional = s.split_off(1);
    strategy.core = s;

    let h = header(
        &mut w,
        &["Predicted behaviour:", "Expected result:", "Prediction:"],
    );
    let mut predicted = Section::new(h, sectioned && w.coin(0.5));
    let (core, optional) = prediction(&mut w, ctx);
    predicted.core = core;
    predicted.optional = optional;

    let mut sections = vec![intro, analysis, strategy, predicted];
    let closing = w.pick(vec![
        "This plan respects the actuator limits while steering the state where it has to go.".to_string(),
        "The sequence below implements this plan step by step.".to_string(),
        "The controls below follow from this analysis and were checked in simulation.".to_string(),
        "Each value is held for one step, and the whole sequence was verified by simulation against the bounds.".to_string(),
    ]);
    let mut outro = Section::new(None, false);
    outro.optional.push(closing);
    sections.push(outro);
    let plan = plan_line(ctx.sys, ctx.variant, ctx.params, ctx.s0);
    let reserve = word_count(&plan);
    let text = fit(&sections, WRITTEN_WORDS.end() - reserve);
    if word_count(&text) + reserve >= *WRITTEN_WORDS.start() {
        return format!("{plan}\n{text}");
    }
    // Short texts (terse phrasings) gain general remarks until they reach the minimum.
    let remarks = [
        format!(
            "The horizon of {} s is divided into {} steps of {} s, and each input is held constant over its step.",
            f2(ctx.sys.horizon_s()),
            ctx.sys.steps(),
            f2(ctx.sys.step_s())
        ),
        "Zero-order hold means the commanded value stays fixed until the next decision point, so early choices shape the whole trajectory.".to_string(),
        "Every value is kept within the actuator bounds, and the resulting states were checked against the state limits.".to_string(),
        "The quadratic cost sums the squared state error at each step, the squared inputs weighted by R, and a heavily weighted terminal error.".to_string(),
        "Smooth inputs make the plan robust to small modelling errors, since no single step carries the whole correction.".to_string(),
    ];
    let mut text = text;
    for r in remarks {
        if word_count(&text) + reserve >= *WRITTEN_WORDS.start() {
            break;
        }
        text.push(' ');
        text.push_str(&r);
    }
    format!("{plan}\n{text}")
}

/// The control law a plan line names: the expert's map for optimal and recovery
/// demonstrations (both are the expert's solution), the variant and its numbers otherwise.
fn law(variant: Variant, params: &[(String, f64)]) -> String {
    let name = match variant {
        Variant::Expert | Variant::BoundaryStart => return "optimal".to_string(),
        Variant::EnergyEfficient => "energy-efficient",
        Variant::TimeOptimal => "time-optimal",
        Variant::SaturatedPd => "saturated PD",
        Variant::BangOffBang => "bang-off-bang",
        Variant::RadialDamping => "radial damping",
        Variant::PitchProgram => "pitch program",
        Variant::MoveBlocking => "move blocking",
    };
    let numbers = params
        .iter()
        .map(|(n, v)| format!("{n}={}", fmt_bound(*v)))
        .collect::<Vec<_>>()
        .join(", ");
    format!("{name} ({numbers})")
}

/// The first line of every reasoning: the law and the start it is applied to, in one fixed
/// form. The controls follow from exactly these numbers, so this line is also the whole
/// reasoning of the compact pretraining corpus ([`crate::corpus`]): the map from state to
/// controls that pretraining teaches is used here unchanged.
///
/// It comes first because the built-in model copies the start from the prompt right only
/// at the distance pretraining trains, just after the prompt. Written last, some 300 tokens
/// on, the copy was wrong in 100 of 100 held-out answers (docs/control-quality.md, rows 11,
/// 14 and 16), with or without restatements of the start in between. First, it leaves the
/// controls one hop to make: to read the values of the one line that names the start.
pub fn plan_line(
    sys: &dyn System,
    variant: Variant,
    params: &[(String, f64)],
    s0: &[f64],
) -> String {
    format!(
        "Plan: {} from {}.",
        law(variant, params),
        crate::prompt::state_words(sys, s0)
    )
}
