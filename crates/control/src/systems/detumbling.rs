//! Spacecraft detumbling, Euler's rotational equations Jω̇ = −ω × (Jω) + u (DESIGN.md §3).

use serde::{Deserialize, Serialize};

use crate::problem::{Method, Terminal};
use crate::system::{near_a_bound, uniform_in_bounds, Channel, Interval, System};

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
    /// Uniform in the state box (DESIGN.md §3).
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64> {
        uniform_in_bounds(self, rng)
    }
    /// One axis at 85–97 % of its rate bound.
    fn boundary_state(&self, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64> {
        near_a_bound(self, rng, reach)
    }
    /// Pontryagin shooting, polished by the SQP (DESIGN.md §4).
    fn expert_method(&self) -> Method {
        Method::Pmp
    }
}

/// A rigid body whose inertia tensor J is a full symmetric 3×3 matrix: the true plant of an
/// off-nominal detumbling evaluation, whose body axes are not exactly the principal axes (the
/// products of inertia of a real spacecraft are not zero). Euler's equations
/// J ω̇ = τ − ω × (J ω) are solved with the whole tensor. States, controls, bounds and horizon
/// are the [`Detumbling`] problem's it is built from; the expert and the prompts keep the
/// diagonal model, so this type has no expert of its own.
#[derive(Debug, Clone)]
pub struct FullInertiaDetumbling {
    base: Detumbling,
    /// J, kg·m², symmetric positive definite.
    inertia_kg_m2: [[f64; 3]; 3],
    /// J⁻¹, 1/(kg·m²).
    inverse: [[f64; 3]; 3],
}

impl FullInertiaDetumbling {
    /// `base`'s problem on a body with inertia tensor `j` (kg·m², row-major rows). `j` must be
    /// finite, symmetric (to 1e-12 relative) and positive definite, and its principal moments
    /// must satisfy the triangle inequality J_a + J_b ≥ J_c that every rigid body's do
    /// (J_c = ∫(x_a² + x_b²) dm ≤ J_a + J_b); the error names the entry or the moments at fault.
    pub fn new(base: Detumbling, j: [[f64; 3]; 3]) -> Result<Self, String> {
        if let Some((r, c)) = (0..9)
            .map(|i| (i / 3, i % 3))
            .find(|&(r, c)| !j[r][c].is_finite())
        {
            return Err(format!("J[{r}][{c}] = {} is not a finite number", j[r][c]));
        }
        let scale = j.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
        for (r, c) in [(0, 1), (0, 2), (1, 2)] {
            if (j[r][c] - j[c][r]).abs() > 1e-12 * scale {
                return Err(format!(
                    "the inertia tensor is not symmetric: J[{r}][{c}] = {} but J[{c}][{r}] = {}",
                    j[r][c], j[c][r]
                ));
            }
        }
        // The rounding-level asymmetry the check lets through is removed, so that the
        // energy ½ωᵀJω the torque-free motion conserves is that of the tensor used.
        let j: [[f64; 3]; 3] =
            std::array::from_fn(|r| std::array::from_fn(|c| 0.5 * (j[r][c] + j[c][r])));
        let m = nalgebra::Matrix3::from_fn(|r, c| j[r][c]);
        let mut moments = nalgebra::SymmetricEigen::new(m).eigenvalues;
        moments
            .as_mut_slice()
            .sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        let [lo, mid, hi] = [moments[0], moments[1], moments[2]];
        if lo <= 0.0 {
            return Err(format!(
                "the inertia tensor is not positive definite: its principal moments are {lo:.6}, {mid:.6}, {hi:.6} kg*m^2"
            ));
        }
        // A tolerance for the rounding of the eigenvalues: a flat plate (J_a + J_b = J_c)
        // is a rigid body.
        if lo + mid < hi * (1.0 - 1e-12) {
            return Err(format!(
                "no rigid body has the principal moments {lo:.6}, {mid:.6}, {hi:.6} kg*m^2: the two smaller sum to less than the largest"
            ));
        }
        let inv = m
            .cholesky()
            .ok_or_else(|| "the inertia tensor is not positive definite".to_string())?
            .inverse();
        Ok(Self {
            base,
            inertia_kg_m2: j,
            inverse: std::array::from_fn(|r| std::array::from_fn(|c| inv[(r, c)])),
        })
    }

    /// The inertia tensor J, kg·m².
    pub fn inertia_kg_m2(&self) -> [[f64; 3]; 3] {
        self.inertia_kg_m2
    }

    /// This body over `steps` held controls and `horizon_s` seconds (what a closed loop
    /// simulates up to a replan).
    pub fn with_horizon(&self, steps: usize, horizon_s: f64) -> Self {
        let params = DetumblingParams {
            steps,
            horizon_s,
            ..self.base.params.clone()
        };
        Self {
            base: Detumbling::new(params),
            ..self.clone()
        }
    }

    /// Angular momentum J ω, N·m·s.
    pub fn momentum(&self, w: &[f64]) -> [f64; 3] {
        let j = &self.inertia_kg_m2;
        std::array::from_fn(|r| j[r][0] * w[0] + j[r][1] * w[1] + j[r][2] * w[2])
    }

    /// Rotational kinetic energy ½ ωᵀ J ω, J.
    pub fn kinetic_energy(&self, w: &[f64]) -> f64 {
        let h = self.momentum(w);
        0.5 * (w[0] * h[0] + w[1] * h[1] + w[2] * h[2])
    }
}

impl System for FullInertiaDetumbling {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        "detumbling"
    }
    fn description(&self) -> &'static str {
        "spacecraft detumbling with a full inertia tensor J*omega_dot = -omega x (J*omega) + u"
    }
    fn states(&self) -> &[Channel] {
        self.base.states()
    }
    fn controls(&self) -> &[Channel] {
        self.base.controls()
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        let j = &self.inertia_kg_m2;
        vec![
            ("J11", j[0][0]),
            ("J22", j[1][1]),
            ("J33", j[2][2]),
            ("J12", j[0][1]),
            ("J13", j[0][2]),
            ("J23", j[1][2]),
        ]
    }
    fn horizon_s(&self) -> f64 {
        self.base.horizon_s()
    }
    fn steps(&self) -> usize {
        self.base.steps()
    }
    /// ω̇ = J⁻¹ (τ − ω × (J ω)).
    fn dynamics(&self, _t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        let h = self.momentum(s);
        let rhs = [
            a[0] - (s[1] * h[2] - s[2] * h[1]),
            a[1] - (s[2] * h[0] - s[0] * h[2]),
            a[2] - (s[0] * h[1] - s[1] * h[0]),
        ];
        let inv = &self.inverse;
        for (r, d) in ds.iter_mut().enumerate().take(3) {
            *d = inv[r][0] * rhs[0] + inv[r][1] * rhs[1] + inv[r][2] * rhs[2];
        }
    }
    /// ∂ω̇/∂ω = −J⁻¹ ([ω]× J − [J ω]×), since ∂(ω × J ω)/∂ω = [ω]× J − [J ω]×; ∂ω̇/∂τ = J⁻¹.
    fn jacobians(&self, _t: f64, s: &[f64], _a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        let cross = |v: [f64; 3]| [[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]];
        let (wx, hx) = (cross([s[0], s[1], s[2]]), cross(self.momentum(s)));
        let j = &self.inertia_kg_m2;
        // d = ∂(ω × J ω)/∂ω.
        let d: [[f64; 3]; 3] = std::array::from_fn(|r| {
            std::array::from_fn(|c| (0..3).map(|k| wx[r][k] * j[k][c]).sum::<f64>() - hx[r][c])
        });
        let inv = &self.inverse;
        for r in 0..3 {
            for c in 0..3 {
                dfds[r * 3 + c] = -(0..3).map(|k| inv[r][k] * d[k][c]).sum::<f64>();
                dfda[r * 3 + c] = inv[r][c];
            }
        }
    }
    fn terminal_condition(&self, target: &[f64]) -> Terminal {
        self.base.terminal_condition(target)
    }
    /// Uniform in the state box, as the diagonal body's.
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64> {
        uniform_in_bounds(self, rng)
    }
    /// One axis at 85–97 % of its rate bound.
    fn boundary_state(&self, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64> {
        near_a_bound(self, rng, reach)
    }
    /// Pontryagin shooting, polished by the SQP (DESIGN.md §4); llmctrl has it for the diagonal inertia only.
    fn expert_method(&self) -> Method {
        Method::Pmp
    }
}
