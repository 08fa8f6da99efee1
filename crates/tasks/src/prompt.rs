//! The prompt encoder: a state as the system and user prompts of the paper's "Prompt and
//! Response Format" section (system type, state with units and descriptive names, target,
//! horizon and steps, bounds, the answer format). One function per built-in system and one
//! for every system file, worded from its `[prompt]` section.

use llmctrl_control::system::{Channel, System};
use llmctrl_control::systems::{
    Detumbling, DoubleIntegrator, FileSystem, OrbitRaising, SystemKind, VanDerPol,
};
use serde::{Deserialize, Serialize};

use crate::answer::{fmt3, fmt_bound, fmt_fixed};
use crate::error::TaskError;

/// The two prompts of one problem instance.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Prompt {
    /// What the model is and how it must answer (the same for every state of a system).
    pub system: String,
    /// The problem instance: this state, this target.
    pub user: String,
}

impl Prompt {
    /// System and user prompt as one text, the `prompt` field of a dataset record.
    pub fn text(&self) -> String {
        prompt_text(&self.system, &self.user)
    }
}

/// System and user prompt joined by a blank line: a record's `prompt` field.
pub fn prompt_text(system: &str, user: &str) -> String {
    format!("{system}\n\n{user}")
}

/// The separator between the prompt and the answer: the answer starts on its own line.
pub const PROMPT_SEPARATOR: &str = "\n";

/// The model's input text for a plain (non-chat) prompt: the prompt, then the separator the
/// answer follows. Training encodes this text and evaluation feeds it, so both see the same ids.
pub fn render_prompt(prompt: &str) -> String {
    format!("{prompt}{PROMPT_SEPARATOR}")
}

const ANSWER_TAGS: &str = "Explain your approach between <REASONING> and </REASONING>.";

fn interval(ch: &Channel) -> String {
    format!("[{}, {}]", fmt_bound(ch.bounds.lo), fmt_bound(ch.bounds.hi))
}

/// `|x| <= 1 m` for symmetric bounds, `0.5 <= r <= 2 DU` otherwise.
fn constraint(ch: &Channel) -> String {
    let (lo, hi) = (ch.bounds.lo, ch.bounds.hi);
    if lo == -hi {
        format!("|{}| <= {} {}", ch.symbol, fmt_bound(hi), ch.unit)
    } else {
        format!(
            "{} <= {} <= {} {}",
            fmt_bound(lo),
            ch.symbol,
            fmt_bound(hi),
            ch.unit
        )
    }
}

fn scalar_answer_format(n: usize, what: &str) -> String {
    format!(
        "{ANSWER_TAGS}\nThen provide exactly {n} {what} as comma-separated values between <CONTROLS> and </CONTROLS>.\nFormat each value with 3 decimal places."
    )
}

/// The prompt for the double integrator ẍ = u, driven to the origin.
pub fn double_integrator(sys: &DoubleIntegrator, s0: &[f64]) -> Prompt {
    let (n, t) = (sys.steps(), fmt_fixed(sys.horizon_s(), 2));
    let [x, v] = [&sys.states()[0], &sys.states()[1]];
    let u = &sys.controls()[0];
    let system = format!(
        "You are a control systems expert.\n\n\
         Given a double integrator system (x'' = u) with initial {} and {} [x, v], generate a sequence of {n} control inputs ({}) to drive the system to the origin (x = 0, v = 0) in exactly {t} seconds.\n\n\
         DYNAMICS: x_dot = v, v_dot = u\n\n\
         CONSTRAINTS: {}, {},\n            {}\n\n{}",
        x.name, v.name, u.name,
        constraint(x), constraint(v), constraint(u),
        scalar_answer_format(n, "control inputs"),
    );
    let user = format!(
        "Control a double integrator with initial {} to reach the origin (x = 0, v = 0) in {t} seconds using {n} steps.\n\
         Keep {} within {} {}, {} within {} {} and the {} within {} {}.",
        state_words(sys, s0),
        x.name, interval(x), x.unit, v.name, interval(v), v.unit, u.name, interval(u), u.unit,
    );
    Prompt { system, user }
}

/// The prompt for the Van der Pol oscillator, whose limit cycle must be damped to the origin.
pub fn van_der_pol(sys: &VanDerPol, s0: &[f64]) -> Prompt {
    let (n, t) = (sys.steps(), fmt_fixed(sys.horizon_s(), 2));
    let mu = fmt_fixed(sys.params.mu, 1);
    let [x, v] = [&sys.states()[0], &sys.states()[1]];
    let u = &sys.controls()[0];
    let system = format!(
        "You are a nonlinear control systems expert.\n\n\
         Given a Van der Pol oscillator (x'' - mu*(1 - x^2)*x' + x = u, mu = {mu}) with initial {} and {} [x, v], generate a sequence of {n} control inputs ({}) to suppress the limit cycle and bring the oscillator to rest at the origin (x = 0, v = 0) in exactly {t} seconds.\n\n\
         DYNAMICS: x_dot = v, v_dot = mu*(1 - x^2)*v - x + u     with mu = {mu}\n\n\
         CONSTRAINTS: {}, {},\n            {}\n\n{}",
        x.name, v.name, u.name,
        constraint(x), constraint(v), constraint(u),
        scalar_answer_format(n, "control inputs"),
    );
    let user = format!(
        "Control a Van der Pol oscillator (mu = {mu}) with initial {} to reach the origin (x = 0, v = 0) in {t} seconds using {n} steps.\n\
         Keep {} within {} {}, {} within {} {} and the {} within {} {}.",
        state_words(sys, s0),
        x.name, interval(x), x.unit, v.name, interval(v), v.unit, u.name, interval(u), u.unit,
    );
    Prompt { system, user }
}

/// The prompt for the maximum-radius orbit transfer; `target` is the circular orbit to end on.
pub fn orbit_raising(sys: &OrbitRaising, s0: &[f64], target: &[f64]) -> Prompt {
    let (n, t) = (sys.steps(), fmt_fixed(sys.horizon_s(), 2));
    let p = &sys.params;
    let [r, u, v] = [&sys.states()[0], &sys.states()[1], &sys.states()[2]];
    let system = format!(
        "You are a spacecraft trajectory optimization expert.\n\n\
         Given a spacecraft orbit raising maneuver with initial state [r, u, v] ({}, {}, {}) in canonical units (mu = {}), generate a sequence of {n} thrust angles phi to reach the largest possible orbital radius at t = {t} time units while ending on a circular orbit (u = 0, v = sqrt(mu/r)).\n\n\
         DYNAMICS: r_dot = u, u_dot = v^2/r - mu/r^2 + (T/m)*sin(phi), v_dot = -u*v/r + (T/m)*cos(phi)     with T = {}, m = {} - {}*t\n\n\
         CONSTRAINTS: {}, {}, {},\n            0 <= phi < 2*pi rad ({})\n\n{}",
        r.name, u.name, v.name, fmt_bound(p.mu),
        // The mass at this problem's t = 0: m0 itself for the whole transfer, what is left of
        // it at a closed loop's replan.
        fmt_bound(p.thrust), fmt_bound(sys.mass(0.0)), fmt_bound(p.mass_rate),
        constraint(r), constraint(u), constraint(v), sys.controls()[0].name,
        scalar_answer_format(n, "thrust angles in radians"),
    );
    let user = format!(
        "Control a spacecraft orbit raising maneuver from initial {} over {t} time units using {n} steps.\n\
         Target: circular orbit of radius r={} {} (u = {}, v = {} {}).\n\
         Keep the {} within {} {}, the {} within {} {} and the {} within {} {}; thrust angles are taken modulo 2*pi.",
        state_words(sys, s0),
        fmt3(target[0]), r.unit, fmt3(target[1]), fmt3(target[2]), v.unit,
        r.name, interval(r), r.unit, u.name, interval(u), u.unit, v.name, interval(v), v.unit,
    );
    Prompt { system, user }
}

/// The prompt for spacecraft detumbling, in the paper's own words.
pub fn detumbling(sys: &Detumbling, s0: &[f64]) -> Prompt {
    let (n, t) = (sys.steps(), fmt_fixed(sys.horizon_s(), 2));
    let j = sys.params.inertia_kg_m2.map(|x| fmt_fixed(x, 1)).join(", ");
    let w = &sys.states()[0];
    let u = &sys.controls()[0];
    let system = format!(
        "You are a spacecraft control systems expert.\n\n\
         Given a spacecraft detumbling maneuver with initial angular velocities [omega_1, omega_2, omega_3], generate a sequence of {n} 3D torque vectors to bring the spacecraft to rest (omega = [0,0,0]) in exactly {t} seconds.\n\n\
         DYNAMICS: omega_dot = -J^(-1)(omega x J*omega) + J^(-1)*u     with J = diag([{j}])\n\n\
         CONSTRAINTS: |omega_i| <= {} {}, \n            |u_i| <= {} {}\n\n\
         {ANSWER_TAGS}\nThen provide exactly {n} torque vectors as comma-separated values between <CONTROLS> and </CONTROLS>.\n\
         Format each torque vector as [u1, u2, u3] with 3 decimal places.",
        fmt_bound(w.bounds.hi), w.unit, fmt_bound(u.bounds.hi), u.unit,
    );
    let user = format!(
        "Control a spacecraft detumbling maneuver with initial {} to bring the spacecraft to rest (omega = [0,0,0]) in {t} seconds using {n} steps. Inertia matrix: J = diag([{j}]) kg*m^2.\n\
         Keep angular velocities within {} {} and torques within {} {}.",
        state_words(sys, s0), interval(w), w.unit, interval(u), u.unit,
    );
    Prompt { system, user }
}

/// `theta = 0, omega = 0`: a state with each channel's symbol.
fn assignments(channels: &[Channel], values: &[f64]) -> String {
    channels
        .iter()
        .zip(values)
        .map(|(c, x)| format!("{} = {}", c.symbol, fmt_bound(*x)))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `a, b and c`.
fn and_list(parts: &[String]) -> String {
    match parts.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} and {last}", rest.join(", ")),
        _ => parts.join(""),
    }
}

/// The prompt for a system read from a file: its description and goal from `[prompt]`, the
/// dynamics as written, its parameters, target and bounds.
pub fn file_system(sys: &FileSystem, s0: &[f64], target: &[f64]) -> Prompt {
    let (n, t) = (sys.steps(), fmt_fixed(sys.horizon_s(), 2));
    let words = sys.prompt_words();
    let (states, controls) = (sys.states(), sys.controls());
    let m = controls.len();
    let named_states: Vec<String> = states
        .iter()
        .zip(&words.state_units)
        .map(|(c, w)| format!("{} {} in {w}", c.name, c.symbol))
        .collect();
    let named_controls: Vec<String> = controls
        .iter()
        .zip(&words.control_units)
        .map(|(c, w)| format!("{} {} in {w}", c.name, c.symbol))
        .collect();
    let symbols = |chs: &[Channel]| {
        chs.iter()
            .map(|c| c.symbol.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let dynamics = sys
        .dynamics_text()
        .iter()
        .map(|(lhs, rhs)| format!("{lhs} = {rhs}"))
        .collect::<Vec<_>>()
        .join(", ");
    let parameters = sys
        .parameters()
        .iter()
        .map(|(k, v)| format!("{k} = {}", fmt_bound(*v)))
        .collect::<Vec<_>>()
        .join(", ");
    let with = if parameters.is_empty() {
        String::new()
    } else {
        format!("     with {parameters}")
    };
    let constraints = |chs: &[Channel]| chs.iter().map(constraint).collect::<Vec<_>>().join(", ");
    let answer = if m == 1 {
        scalar_answer_format(n, "control inputs")
    } else {
        format!(
            "{ANSWER_TAGS}\nThen provide exactly {n} control vectors, one per line, between <CONTROLS> and </CONTROLS>.\nFormat each control vector as [{}] with 3 decimal places.",
            symbols(controls)
        )
    };
    let goal = &words.goal;
    let target_text = assignments(states, target);
    let system = format!(
        "You are a control systems expert.\n\n\
         Given {} with initial {} [{}], generate a sequence of {n} {} ({}) to {goal} in exactly {t} seconds, ending at the target {target_text}.\n\n\
         DYNAMICS: {dynamics}{with}\n\n\
         CONSTRAINTS: {},\n            {}\n\n{answer}",
        words.description,
        and_list(&named_states),
        symbols(states),
        if m == 1 { "control inputs" } else { "control vectors" },
        and_list(&named_controls),
        constraints(states),
        constraints(controls),
    );
    let keep: Vec<String> = states
        .iter()
        .chain(controls)
        .map(|c| format!("the {} within {} {}", c.name, interval(c), c.unit))
        .collect();
    let user = format!(
        "Control {} with initial {} to {goal} in {t} seconds using {n} steps.\n\
         Target: {target_text}.\n\
         Keep {}.",
        words.description,
        state_words(sys, s0),
        and_list(&keep),
    );
    Prompt { system, user }
}

/// The state as the user prompt words it: `position x=0.302 m and velocity v=0.162 m/s`,
/// `angular velocities [omega_1=0.300, omega_2=-0.100, omega_3=0.050] rad/s`.
///
/// The reasoning names the start in these same words wherever it restates it (the opening,
/// before the strategy and the prediction, and in the plan line before the answer): the one
/// copy the built-in model learns in pretraining is of this form, from the prompt.
pub fn state_words(sys: &dyn System, s0: &[f64]) -> String {
    let ch = sys.states();
    // The three rates share a name and a unit: the paper's bracketed vector.
    if ch.len() > 2
        && ch
            .iter()
            .all(|c| c.unit == ch[0].unit && c.name.starts_with("angular velocity"))
    {
        let omegas = ch
            .iter()
            .zip(s0)
            .map(|(c, x)| format!("{}={}", c.symbol, fmt3(*x)))
            .collect::<Vec<_>>()
            .join(", ");
        return format!("angular velocities [{omegas}] {}", ch[0].unit);
    }
    let parts: Vec<String> = ch
        .iter()
        .zip(s0)
        .map(|(c, x)| format!("{} {}={} {}", c.name, c.symbol, fmt3(*x), c.unit))
        .collect();
    and_list(&parts)
}

/// The prompt of any built-in or file system. `target` is only read by systems whose target depends on
/// the start (orbit raising).
pub fn encode(sys: &dyn System, s0: &[f64], target: &[f64]) -> Result<Prompt, TaskError> {
    if s0.len() != sys.state_dim() || target.len() != sys.state_dim() {
        return Err(TaskError::StateDimension {
            system: sys.name(),
            expected: sys.state_dim(),
            got: s0.len(),
        });
    }
    Ok(match SystemKind::of(sys) {
        SystemKind::DoubleIntegrator(s) => double_integrator(s, s0),
        SystemKind::VanDerPol(s) => van_der_pol(s, s0),
        SystemKind::OrbitRaising(s) => orbit_raising(s, s0, target),
        SystemKind::Detumbling(s) => detumbling(s, s0),
        SystemKind::File(s) => file_system(s, s0, target),
        // No prompt is written for an off-nominal plant: it is simulated, never shown.
        SystemKind::FullInertiaDetumbling(_) => {
            return Err(TaskError::UnknownSystem(sys.name().to_string()))
        }
    })
}
