//! Reasoning synthesis for demonstrations (DESIGN.md §4): a 150–250 word explanation written
//! from the state and the simulated trajectory of the demonstrated controls. Every idea has
//! several phrasings, chosen by the state (moving toward or away, fast or slow, which axis
//! dominates) and by the seeded RNG; the order of the analysis points and the layout (sections
//! with bullets, or prose) vary too. Every number in the text is a number of the problem: the
//! state, the target, the trajectory, its metrics, the zero-control baseline, the parameters.

use llmctrl_control::cost::{CostWeights, Metrics};
use llmctrl_control::rollout::Trajectory;
use llmctrl_control::system::System;
use llmctrl_control::systems::{Detumbling, FileSystem, OrbitRaising, VanDerPol};
use rand::seq::SliceRandom;
use rand::RngExt;

use crate::answer::{fmt3, fmt_bound, fmt_fixed, word_count};
use crate::strategy::{Strategy, Variant, ENERGY_R_SCALE, TIME_Q_SCALE};

/// Shortest and longest reasoning, in words.
pub const MIN_WORDS: usize = 150;
pub const MAX_WORDS: usize = 250;
/// The length the demonstrations are written to, well inside 150–250 words: trained on
/// demonstrations that end right at the maximum, the model wrote 251–257 words in 41 of 100
/// answers (docs/control-quality.md, row 16), and every word between the plan line and the
/// controls is distance the controls must look back across (row 20).
const WRITTEN_WORDS: std::ops::RangeInclusive<usize> = (MIN_WORDS + 10)..=185;

/// Everything the reasoning may speak about.
pub struct Context<'a> {
    pub sys: &'a dyn System,
    pub s0: &'a [f64],
    pub target: &'a [f64],
    pub strategy: Strategy,
    pub variant: Variant,
    pub params: &'a [(String, f64)],
    /// Simulation of the demonstrated (written) controls.
    pub trajectory: &'a Trajectory,
    pub metrics: &'a Metrics,
    /// Metrics of zero control from the same start.
    pub zero: &'a Metrics,
    /// Metrics of the optimal expert from the same start.
    pub expert: &'a Metrics,
}

fn f4(x: f64) -> String {
    fmt_fixed(x, 4)
}

fn f2(x: f64) -> String {
    fmt_fixed(x, 2)
}

fn param(params: &[(String, f64)], name: &str) -> f64 {
    params.iter().find(|(n, _)| n == name).map_or(0.0, |p| p.1)
}

struct Writer<'r, R: rand::Rng + ?Sized> {
    rng: &'r mut R,
}

impl<R: rand::Rng + ?Sized> Writer<'_, R> {
    fn pick(&mut self, options: Vec<String>) -> String {
        let i = self.rng.random_range(0..options.len());
        options.into_iter().nth(i).unwrap_or_default()
    }
    fn coin(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }
}

/// A piece of the text: sentences that must stay, and sentences that may go to fit the length.
struct Section {
    header: Option<String>,
    bullets: bool,
    core: Vec<String>,
    optional: Vec<String>,
}

impl Section {
    fn new(header: Option<String>, bullets: bool) -> Self {
        Self {
            header,
            bullets,
            core: Vec::new(),
            optional: Vec::new(),
        }
    }

    fn render(&self, optional: usize) -> String {
        let lines = self.core.iter().chain(self.optional.iter().take(optional));
        let body = if self.bullets {
            lines
                .map(|l| format!("- {l}"))
                .collect::<Vec<_>>()
                .join("\n")
        } else {
            lines.cloned().collect::<Vec<_>>().join(" ")
        };
        match &self.header {
            Some(h) => format!("{h}\n{body}"),
            None => body,
        }
    }
}

fn render(sections: &[Section], keep: &[usize]) -> String {
    sections
        .iter()
        .zip(keep)
        .map(|(s, &k)| s.render(k))
        .filter(|s| !s.trim().is_empty())
        .collect::<Vec<_>>()
        .join("\n\n")
}

/// Keeps optional sentences, dropping them from the last section backwards, until the text
/// fits `max_words`.
fn fit(sections: &[Section], max_words: usize) -> String {
    let mut keep: Vec<usize> = sections.iter().map(|s| s.optional.len()).collect();
    let mut text = render(sections, &keep);
    let mut i = sections.len();
    while word_count(&text) > max_words && i > 0 {
        if keep[i - 1] == 0 {
            i -= 1;
            continue;
        }
        keep[i - 1] -= 1;
        text = render(sections, &keep);
    }
    text
}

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
    if sys.as_any().is::<FileSystem>() {
        // The generic expert starts from the file's `[expert] warm_start` law where it has one.
        return if sys
            .warm_start_control(0.0, &vec![0.0; sys.state_dim()])
            .is_some()
        {
            "SQP warm-started by the file's own control law"
        } else {
            "SQP warm-started by LQR"
        };
    }
    match sys.name() {
        "double_integrator" => "finite-horizon LQR",
        "van_der_pol" => "SQP on the ten held controls",
        "orbit_raising" => "Pontryagin shooting polished by SQP",
        _ => "BVP optimal control",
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
    if let Some(f) = sys.as_any().downcast_ref::<FileSystem>() {
        let words = f.prompt_words();
        let (what, goal) = (&words.description, &words.goal);
        return w.pick(vec![
            format!("For {what}, the goal is to {goal} in {t} seconds with {n} held control steps."),
            format!("The system is {what}, starting from the state above. I need to {goal} within {t} s, using {n} zero-order-hold steps."),
            format!("Task for {what}: {goal} over a {t} s horizon split into {n} equal steps."),
            format!("We have {t} seconds, {n} piecewise-constant inputs, to {goal}."),
        ]);
    }
    let label = match sys.name() {
        "double_integrator" => "double integrator",
        "van_der_pol" => "Van der Pol oscillator",
        "orbit_raising" => "orbit raising maneuver",
        _ => "spacecraft detumbling maneuver",
    };
    let goal = match sys.name() {
        "orbit_raising" => format!(
            "end on the circular orbit of radius {} with the largest radius reachable",
            fmt3(ctx.target[0])
        ),
        "detumbling" => "bring the spacecraft to rest".to_string(),
        _ => "bring the state to the origin".to_string(),
    };
    w.pick(vec![
        format!("For this {label}, the goal is to {goal} in {t} seconds with {n} held control steps."),
        format!("The {label} starts from the state above. I need to {goal} within {t} s, using {n} zero-order-hold steps."),
        format!("Task for the {label}: {goal} over a {t} s horizon split into {n} equal steps."),
        format!("We have {t} seconds, {n} piecewise-constant inputs, to {goal} with this {label}."),
    ])
}

// The analyses state what follows from the start (distances, energies, signs), never a
// component of the start itself: the controls read the last statement of the start they see
// (docs/control-quality.md, rows 21-22), and only the plan line's is sure to be right.
fn analysis_double_integrator<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
) -> Vec<String> {
    let (x, v) = (ctx.s0[0], ctx.s0[1]);
    let u_max = ctx.sys.controls()[0].bounds.hi;
    let toward = x * v < 0.0;
    let dist = (x * x + v * v).sqrt();
    let stop = v * v / (2.0 * u_max);
    let mut out = Vec::new();
    out.push(w.pick(vec![
        format!(
            "The distance to the origin in the phase plane is {}.",
            fmt3(dist)
        ),
        format!(
            "Distance from target: {} (position and velocity together).",
            fmt3(dist)
        ),
        format!("The initial error norm is {}.", fmt3(dist)),
    ]));
    out.push(if toward {
        w.pick(vec![
            "The velocity already points toward the origin, so part of the work is braking before x crosses zero.".to_string(),
            "Position and velocity have opposite signs: the mass is moving toward the target and must not overshoot.".to_string(),
        ])
    } else if v == 0.0 {
        "The mass is at rest, so the first input must start the motion toward the origin.".to_string()
    } else {
        w.pick(vec![
            "The velocity points away from the origin, so the first inputs must reverse it.".to_string(),
            "Position and velocity share a sign: the mass drifts away and has to be turned around first.".to_string(),
        ])
    });
    out.push(if v.abs() > 0.6 {
        w.pick(vec![
            format!("At this speed even full braking needs {} m to stop, so the braking has to start early.", fmt3(stop)),
            format!("High speed: the stopping distance at {} m/s^2 is {} m, which calls for aggressive early braking.", fmt_bound(u_max), fmt3(stop)),
        ])
    } else if dist < 0.3 {
        w.pick(vec![
            "The state is already close to the target, so gentle inputs with minimal effort suffice.".to_string(),
            "This is a low-energy start; a gentle, smooth convergence is enough.".to_string(),
        ])
    } else {
        w.pick(vec![
            format!("The minimum stopping distance at full acceleration is {} m, well inside the bounds.", fmt3(stop)),
            format!("Kinetic energy per unit mass is {}, modest compared with what the actuator can remove.", fmt3(0.5 * v * v)),
        ])
    });
    out.push(w.pick(vec![
        "The dynamics are linear (x_dot = v, v_dot = u), so the zero-order-hold discretisation is exact for every step.".to_string(),
        "Because x'' = u is linear, the problem is a finite-horizon quadratic regulator.".to_string(),
    ]));
    out
}

fn analysis_van_der_pol<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
    sys: &VanDerPol,
) -> Vec<String> {
    let (x, v) = (ctx.s0[0], ctx.s0[1]);
    let mu = sys.params.mu;
    let damping = mu * (1.0 - x * x);
    let energy = 0.5 * (x * x + v * v);
    let mut out = Vec::new();
    out.push(w.pick(vec![
        format!("The oscillator energy (x^2 + v^2)/2 is {}.", fmt3(energy)),
        format!("Initial oscillator energy: {}.", fmt3(energy)),
    ]));
    out.push(if damping > 0.0 {
        w.pick(vec![
            format!("With mu = {} the local damping term mu*(1 - x^2) = {} is positive, so the system pumps energy in and drives toward its limit cycle.", fmt_fixed(mu, 1), fmt3(damping)),
            format!("Inside |x| < 1 the damping is negative: mu*(1 - x^2) = {} adds energy, and the controller has to remove it.", fmt3(damping)),
        ])
    } else {
        format!(
            "Here |x| exceeds 1, where the natural damping mu*(1 - x^2) = {} removes energy by itself.",
            fmt3(damping)
        )
    });
    out.push(w.pick(vec![
        "Left alone the trajectory would settle on the limit cycle of amplitude about 2, so active damping is required.".to_string(),
        "The uncontrolled system never reaches the origin: it converges to the limit cycle instead.".to_string(),
    ]));
    out.push(if x * v < 0.0 {
        w.pick(vec![
            "The velocity points back toward the origin, which helps.".to_string(),
            "The state is already heading toward the origin along x.".to_string(),
        ])
    } else {
        w.pick(vec![
            "The velocity carries x further from the origin at first.".to_string(),
            "The state is moving away from the origin along x and must be turned.".to_string(),
        ])
    });
    out
}

fn analysis_orbit<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
    sys: &OrbitRaising,
) -> Vec<String> {
    let s = ctx.s0;
    let mu = sys.params.mu;
    let eps0 = sys.specific_energy(s);
    let ke = 0.5 * (s[1] * s[1] + s[2] * s[2]);
    let pe = -mu / s[0];
    let eps_t = -mu / (2.0 * ctx.target[0]);
    let g = mu / (s[0] * s[0]);
    let cent = s[2] * s[2] / s[0];
    let gamma = s[1].atan2(s[2]);
    let mut out = Vec::new();
    out.push(w.pick(vec![
        format!(
            "Current orbital energy: epsilon_0 = {} (kinetic {}, potential {}).",
            f4(eps0),
            f4(ke),
            f4(pe)
        ),
        format!(
            "The specific energy is {}: kinetic part {} and potential part {}.",
            f4(eps0),
            f4(ke),
            f4(pe)
        ),
    ]));
    out.push(w.pick(vec![
        format!("The target circular orbit has energy -mu/(2*r_target) = {}, so {} units of specific energy must be added by thrust work.", f4(eps_t), f4(eps_t - eps0)),
        format!("Target energy {} requires an energy increase of {}.", f4(eps_t), f4(eps_t - eps0)),
    ]));
    out.push(if g > cent {
        w.pick(vec![
            format!("Gravity {} exceeds the centrifugal term v^2/r = {}, so without thrust the orbit would sink slightly.", f4(g), f4(cent)),
            format!("At this radius g = mu/r^2 = {} against v^2/r = {}: the spacecraft is slightly slower than circular.", f4(g), f4(cent)),
        ])
    } else {
        w.pick(vec![
            format!("The centrifugal term v^2/r = {} exceeds gravity {}, so the orbit is already opening outward.", f4(cent), f4(g)),
            format!("With v^2/r = {} above g = {}, the spacecraft is faster than circular here.", f4(cent), f4(g)),
        ])
    });
    out.push(if s[1].abs() > 0.05 {
        format!(
            "The radial velocity gives a flight-path angle of {} rad that the steering must correct.",
            fmt3(gamma)
        )
    } else {
        w.pick(vec![
            format!("The flight-path angle is only {} rad, close to circular.", fmt3(gamma)),
            format!("The start is nearly circular (flight-path angle {} rad).", fmt3(gamma)),
        ])
    });
    out.push(w.pick(vec![
        "Tangential thrust adds energy most efficiently; the radial component shapes the orbit so it ends circular.".to_string(),
        "Thrust along the horizontal raises the energy, while the radial part of the thrust controls eccentricity.".to_string(),
    ]));
    out
}

fn analysis_detumbling<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
    sys: &Detumbling,
) -> Vec<String> {
    let s = ctx.s0;
    let jd = sys.params.inertia_kg_m2;
    let k = sys.coupling();
    let norm = (s.iter().map(|x| x * x).sum::<f64>()).sqrt();
    let h = (0..3).map(|i| (jd[i] * s[i]).powi(2)).sum::<f64>().sqrt();
    let energy: f64 = (0..3).map(|i| 0.5 * jd[i] * s[i] * s[i]).sum();
    let dom = (0..3)
        .max_by(|&a, &b| s[a].abs().total_cmp(&s[b].abs()))
        .unwrap_or(0);
    let axis = ["X", "Y", "Z"][dom];
    let mut out = Vec::new();
    out.push(w.pick(vec![
        format!("Initial angular velocity magnitude: {} rad/s.", fmt3(norm)),
        format!("The body rate norm is {} rad/s.", fmt3(norm)),
    ]));
    out.push(w.pick(vec![
        format!("Dominant tumbling axis: {axis} (omega_{}).", dom + 1),
        format!("Most of the rotation is about axis {} ({axis}).", dom + 1),
    ]));
    out.push(w.pick(vec![
        format!("Coupling constants: K_1={}, K_2={}, K_3={}.", fmt3(k[0]), fmt3(k[1]), fmt3(k[2])),
        format!("The gyroscopic coupling constants (J2-J3)/J1, (J3-J1)/J2, (J1-J2)/J3 are {}, {} and {}.", fmt3(k[0]), fmt3(k[1]), fmt3(k[2])),
    ]));
    out.push(w.pick(vec![
        format!(
            "Angular momentum |J*omega| is {} N*m*s and rotational energy {} J.",
            fmt3(h),
            fmt3(energy)
        ),
        format!(
            "The rotational kinetic energy to remove is {} J (angular momentum {} N*m*s).",
            fmt3(energy),
            fmt3(h)
        ),
    ]));
    out.push(w.pick(vec![
        format!("Euler's equations with J = diag([{}, {}, {}]) couple the axes, so torques on one axis change the others.", fmt_fixed(jd[0], 1), fmt_fixed(jd[1], 1), fmt_fixed(jd[2], 1)),
        "The omega x J*omega term transfers momentum between axes, which the torque plan can exploit.".to_string(),
    ]));
    out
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
fn analysis_file<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Vec<String> {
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
fn strategy_file<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Option<Vec<String>> {
    let method = method_name(ctx.sys);
    let p = ctx.params;
    let expert_j = fmt3(ctx.expert.cost);
    let base = CostWeights::for_system(ctx.sys);
    let mut out = Vec::new();
    let own_objective = ctx.sys.as_any().downcast_ref::<FileSystem>().and_then(|f| {
        f.objective_text()
            .map(|(max, e)| (max, e.to_string(), f.terminal_text().map(|t| t.to_vec())))
    });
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

fn strategy_section<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Vec<String> {
    if ctx.sys.as_any().is::<FileSystem>() {
        if let Some(out) = strategy_file(w, ctx) {
            return out;
        }
    }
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
            let gains = if ctx.sys.name() == "detumbling" {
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
            let desc = if ctx.sys.name() == "detumbling" {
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
    if let Some(o) = sys.as_any().downcast_ref::<OrbitRaising>() {
        let r_n = traj.final_state()[0];
        optional.insert(
            0,
            w.pick(vec![
                format!(
                    "The radius grows by {} to {}, while the mass drops to {}.",
                    fmt3(r_n - ctx.s0[0]),
                    fmt3(r_n),
                    fmt3(o.mass(sys.horizon_s()))
                ),
                format!(
                    "The orbit is raised from {} to {} (a gain of {}).",
                    fmt3(ctx.s0[0]),
                    fmt3(r_n),
                    fmt3(r_n - ctx.s0[0])
                ),
            ]),
        );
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

    let mut facts = match ctx.sys.as_any() {
        a if a.is::<VanDerPol>() => {
            analysis_van_der_pol(&mut w, ctx, a.downcast_ref().expect("checked"))
        }
        a if a.is::<OrbitRaising>() => {
            analysis_orbit(&mut w, ctx, a.downcast_ref().expect("checked"))
        }
        a if a.is::<Detumbling>() => {
            analysis_detumbling(&mut w, ctx, a.downcast_ref().expect("checked"))
        }
        a if a.is::<FileSystem>() => analysis_file(&mut w, ctx),
        _ => analysis_double_integrator(&mut w, ctx),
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
