//! The double integrator's analysis of a start: the phase-plane distance, the velocity's
//! direction, the stopping distance.

use super::context::{Context, Writer};
use crate::answer::{fmt3, fmt_bound};

// The analyses state what follows from the start (distances, energies, signs), never a
// component of the start itself: the controls read the last statement of the start they see
// (docs/control-quality.md, rows 21-22), and only the plan line's is sure to be right.
pub(super) fn analysis<R: rand::Rng + ?Sized>(w: &mut Writer<R>, ctx: &Context) -> Vec<String> {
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
