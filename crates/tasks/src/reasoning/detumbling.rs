//! Detumbling's analysis of a start: the rates, the dominant axis, the gyroscopic coupling.

use llmctrl_control::systems::Detumbling;

use super::context::{Context, Writer};
use crate::answer::{fmt3, fmt_fixed};

pub(super) fn analysis<R: rand::Rng + ?Sized>(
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
