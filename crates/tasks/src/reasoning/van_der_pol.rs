//! The Van der Pol oscillator's analysis of a start: its energy, the sign of the local
//! damping, the limit cycle it would settle on.

use llmctrl_control::systems::VanDerPol;

use super::context::{Context, Writer};
use crate::answer::{fmt3, fmt_fixed};

pub(super) fn analysis<R: rand::Rng + ?Sized>(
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
