//! Spacecraft detumbling, Euler's rotational equations Jω̇ = −ω × (Jω) + u (DESIGN.md §3).

use serde::{Deserialize, Serialize};

use crate::experts::sqp::Terminal;
use crate::system::{Channel, Interval, System};

/// Parameters of the rigid-body detumbling problem; `Default` holds the paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetumblingParams {
    /// Principal moments of inertia J1, J2, J3, kg·m².
    pub inertia_kg_m2: [f64; 3],
    pub horizon_s: f64,
    pub steps: usize,
    /// Bound on |ω_i|, rad/s.
    pub omega_limit_rad_s: f64,
    /// Bound on |u_i|, N·m.
    pub torque_limit_n_m: f64,
}

impl Default for DetumblingParams {
    fn default() -> Self {
        Self {
            inertia_kg_m2: [14.0, 10.0, 8.0],
            horizon_s: 5.0,
            steps: 10,
            omega_limit_rad_s: 1.0,
            torque_limit_n_m: 4.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Detumbling {
    pub params: DetumblingParams,
    states: Vec<Channel>,
    controls: Vec<Channel>,
}

impl Detumbling {
    pub fn new(params: DetumblingParams) -> Self {
        let sb = Interval::new(-params.omega_limit_rad_s, params.omega_limit_rad_s);
        let cb = Interval::new(-params.torque_limit_n_m, params.torque_limit_n_m);
        let states = (1..=3)
            .map(|i| {
                let name = format!("angular velocity about body axis {i}");
                Channel::new(&format!("omega_{i}"), &name, "rad/s", sb)
            })
            .collect();
        let controls = (1..=3)
            .map(|i| {
                let name = format!("torque about body axis {i}");
                Channel::new(&format!("u_{i}"), &name, "N*m", cb)
            })
            .collect();
        Self {
            params,
            states,
            controls,
        }
    }

    /// Gyroscopic coupling constants K1 = (J2 − J3)/J1, K2 = (J3 − J1)/J2, K3 = (J1 − J2)/J3,
    /// so that ω̇_1 = K1 ω_2 ω_3 + u_1/J1 and cyclically.
    pub fn coupling(&self) -> [f64; 3] {
        let [j1, j2, j3] = self.params.inertia_kg_m2;
        [(j2 - j3) / j1, (j3 - j1) / j2, (j1 - j2) / j3]
    }
}

impl Default for Detumbling {
    fn default() -> Self {
        Self::new(DetumblingParams::default())
    }
}

impl System for Detumbling {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        "detumbling"
    }
    fn description(&self) -> &'static str {
        "spacecraft detumbling J*omega_dot = -omega x (J*omega) + u"
    }
    fn states(&self) -> &[Channel] {
        &self.states
    }
    fn controls(&self) -> &[Channel] {
        &self.controls
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        let [j1, j2, j3] = self.params.inertia_kg_m2;
        vec![("J1", j1), ("J2", j2), ("J3", j3)]
    }
    fn horizon_s(&self) -> f64 {
        self.params.horizon_s
    }
    fn steps(&self) -> usize {
        self.params.steps
    }
    fn dynamics(&self, _t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        let [j1, j2, j3] = self.params.inertia_kg_m2;
        let (w1, w2, w3) = (s[0], s[1], s[2]);
        ds[0] = ((j2 - j3) * w2 * w3 + a[0]) / j1;
        ds[1] = ((j3 - j1) * w3 * w1 + a[1]) / j2;
        ds[2] = ((j1 - j2) * w1 * w2 + a[2]) / j3;
    }
    fn jacobians(&self, _t: f64, s: &[f64], _a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        let [k1, k2, k3] = self.coupling();
        let [j1, j2, j3] = self.params.inertia_kg_m2;
        let (w1, w2, w3) = (s[0], s[1], s[2]);
        dfds.copy_from_slice(&[
            0.0,
            k1 * w3,
            k1 * w2,
            k2 * w3,
            0.0,
            k2 * w1,
            k3 * w2,
            k3 * w1,
            0.0,
        ]);
        dfda.copy_from_slice(&[1.0 / j1, 0.0, 0.0, 0.0, 1.0 / j2, 0.0, 0.0, 0.0, 1.0 / j3]);
    }
    /// "Bring the spacecraft to rest in exactly T" (DESIGN.md §4): s_N = target, hard.
    fn terminal_condition(&self, target: &[f64]) -> Terminal {
        Terminal::State(target.to_vec())
    }
}
