//! Orbit raising's analysis of a start and of the transfer: the orbital energy, the radius
//! gained.

use llmctrl_control::system::System;
use llmctrl_control::systems::OrbitRaising;

use super::context::{f4, Context, Writer};
use crate::answer::fmt3;

pub(super) fn analysis<R: rand::Rng + ?Sized>(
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

/// The radius the transfer gains, and the mass it ends with.
pub(super) fn radius_gain<R: rand::Rng + ?Sized>(
    w: &mut Writer<R>,
    ctx: &Context,
    sys: &OrbitRaising,
) -> String {
    let r_n = ctx.trajectory.final_state()[0];
    w.pick(vec![
        format!(
            "The radius grows by {} to {}, while the mass drops to {}.",
            fmt3(r_n - ctx.s0[0]),
            fmt3(r_n),
            fmt3(sys.mass(sys.horizon_s()))
        ),
        format!(
            "The orbit is raised from {} to {} (a gain of {}).",
            fmt3(ctx.s0[0]),
            fmt3(r_n),
            fmt3(r_n - ctx.s0[0])
        ),
    ])
}
