//! Orbit raising with constant thrust and a steerable thrust angle (Bryson & Ho, §2.5).
//!
//! State (r, u_r, v): radius, radial and tangential velocity in canonical units (μ = 1).
//! Control φ: thrust angle from the local horizontal, rad, periodic on [0, 2π).
//! ṙ = u_r, u̇_r = v²/r − μ/r² + T sin φ / m(t), v̇ = −u_r v / r + T cos φ / m(t),
//! m(t) = m0 − ṁ (t0 + t), with t0 = 0 unless the problem is the rest of a transfer that
//! started t0 earlier.

use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::problem::{Method, Terminal};
use crate::system::{default_check_state, Channel, Interval, System};

/// Parameters of the orbit-raising problem; `Default` holds the classic values (DESIGN.md §3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OrbitRaisingParams {
    /// Gravitational parameter μ (canonical units).
    pub mu: f64,
    /// Thrust T (canonical units).
    pub thrust: f64,
    /// Initial mass m0.
    pub mass0: f64,
    /// Mass flow ṁ: m(t) = m0 − ṁ t.
    pub mass_rate: f64,
    pub horizon_s: f64,
    pub steps: usize,
    /// Clock time at the start of this problem, TU: 0 for the transfer itself, t0 > 0 for
    /// what is left of it after t0 (a closed loop's replan), so that the mass is
    /// m0 − ṁ (t0 + t) along the remaining horizon. Not written when 0, so configs and
    /// demonstrations of the whole transfer read as before.
    #[serde(skip_serializing_if = "is_zero")]
    pub start_s: f64,
    pub radius_bounds: [f64; 2],
    pub radial_velocity_bounds: [f64; 2],
    pub tangential_velocity_bounds: [f64; 2],
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for OrbitRaisingParams {
    fn default() -> Self {
        Self {
            mu: 1.0,
            thrust: 0.1405,
            mass0: 1.0,
            mass_rate: 0.075,
            horizon_s: 4.0,
            steps: 10,
            start_s: 0.0,
            radius_bounds: [0.5, 2.0],
            radial_velocity_bounds: [-0.5, 0.5],
            tangential_velocity_bounds: [0.5, 1.5],
        }
    }
}

#[derive(Debug, Clone)]
pub struct OrbitRaising {
    pub params: OrbitRaisingParams,
    states: Vec<Channel>,
    controls: Vec<Channel>,
}

impl OrbitRaising {
    pub fn new(params: OrbitRaisingParams) -> Self {
        let b = |x: [f64; 2]| Interval::new(x[0], x[1]);
        Self {
            states: vec![
                Channel::new("r", "orbital radius", "DU", b(params.radius_bounds)),
                Channel::new(
                    "u",
                    "radial velocity",
                    "DU/TU",
                    b(params.radial_velocity_bounds),
                ),
                Channel::new(
                    "v",
                    "tangential velocity",
                    "DU/TU",
                    b(params.tangential_velocity_bounds),
                ),
            ],
            controls: vec![Channel::angle(
                "phi",
                "thrust angle from the local horizontal",
                Interval::new(0.0, std::f64::consts::TAU),
            )],
            params,
        }
    }

    /// Spacecraft mass at time t of this problem (clock time start_s + t): m0 − ṁ (t0 + t).
    pub fn mass(&self, t: f64) -> f64 {
        // With t0 = 0, 0 + t is t exactly: the whole transfer is unchanged bit for bit.
        self.params.mass0 - self.params.mass_rate * (self.params.start_s + t)
    }

    /// Thrust acceleration T / m(t).
    pub fn thrust_accel(&self, t: f64) -> f64 {
        self.params.thrust / self.mass(t)
    }

    /// Circular-orbit state (r, 0, √(μ/r)).
    pub fn circular(&self, r: f64) -> [f64; 3] {
        [r, 0.0, (self.params.mu / r).sqrt()]
    }

    /// Specific orbital energy (u² + v²)/2 − μ/r.
    pub fn specific_energy(&self, s: &[f64]) -> f64 {
        0.5 * (s[1] * s[1] + s[2] * s[2]) - self.params.mu / s[0]
    }

    /// The dynamics with the thrust direction given as (cos φ, sin φ), so that optimisers can
    /// steer a unit vector instead of a free angle.
    pub fn dynamics_dir(&self, t: f64, s: &[f64], cos_phi: f64, sin_phi: f64, ds: &mut [f64]) {
        let (r, u, v) = (s[0], s[1], s[2]);
        let mu = self.params.mu;
        let acc = self.thrust_accel(t);
        ds[0] = u;
        ds[1] = v * v / r - mu / (r * r) + acc * sin_phi;
        ds[2] = -u * v / r + acc * cos_phi;
    }
}

impl Default for OrbitRaising {
    fn default() -> Self {
        Self::new(OrbitRaisingParams::default())
    }
}

impl System for OrbitRaising {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        "orbit_raising"
    }
    fn description(&self) -> &'static str {
        "orbit raising: constant thrust, steered thrust angle, maximum final radius"
    }
    fn states(&self) -> &[Channel] {
        &self.states
    }
    fn controls(&self) -> &[Channel] {
        &self.controls
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        let p = &self.params;
        vec![
            ("mu", p.mu),
            ("T", p.thrust),
            ("m0", p.mass0),
            ("mdot", p.mass_rate),
        ]
    }
    fn horizon_s(&self) -> f64 {
        self.params.horizon_s
    }
    fn steps(&self) -> usize {
        self.params.steps
    }
    fn dynamics(&self, t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        let (sin_phi, cos_phi) = a[0].sin_cos();
        self.dynamics_dir(t, s, cos_phi, sin_phi, ds);
    }
    fn jacobians(&self, t: f64, s: &[f64], a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        let (r, u, v) = (s[0], s[1], s[2]);
        let mu = self.params.mu;
        let acc = self.thrust_accel(t);
        let (sin_phi, cos_phi) = a[0].sin_cos();
        dfds.copy_from_slice(&[
            0.0,
            1.0,
            0.0,
            -v * v / (r * r) + 2.0 * mu / (r * r * r),
            0.0,
            2.0 * v / r,
            u * v / (r * r),
            -v / r,
            -u / r,
        ]);
        dfda.copy_from_slice(&[0.0, acc * cos_phi, -acc * sin_phi]);
    }
    fn check_state(&self, s: &[f64]) -> Result<(), String> {
        // The shared checks first (count, finite, range), then the physics: gravity is
        // μ/r², so an orbit needs a positive radius.
        default_check_state(self, s)?;
        if s[0] <= 0.0 {
            return Err(format!(
                "r = {} DU: the orbital radius must be positive",
                s[0]
            ));
        }
        Ok(())
    }
    /// The maximum-radius transfer ends on a circular orbit of any radius (DESIGN.md §4):
    /// u_r = 0 and v = √(μ/r).
    fn terminal_condition(&self, _target: &[f64]) -> Terminal {
        Terminal::CircularOrbit { mu: self.params.mu }
    }
    /// The circular orbit the maximum-radius expert reaches from `s0` (DESIGN.md §3): known
    /// only once the expert has solved (`experts::target`).
    fn fixed_target(&self, _s0: &[f64]) -> Option<Vec<f64>> {
        None
    }
    /// Near a circular orbit of radius ≈ 1 (DESIGN.md §3): r ∈ [0.95, 1.05), u_r within
    /// ±0.03, v within ±3 % of the circular speed at r.
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64> {
        let r = rng.random_range(0.95..1.05);
        let u = rng.random_range(-0.03..0.03);
        let v = self.circular(r)[2] * (1.0 + rng.random_range(-0.03..0.03));
        vec![r, u, v]
    }
    /// A strongly eccentric start near radius 1: r ∈ [0.9, 1.1), |u_r| ∈ [0.05, 0.1) and v
    /// 3–6 % off the circular speed, either side (`reach` is not used: every such start is
    /// one the expert recovers from).
    fn boundary_state(&self, rng: &mut dyn rand::Rng, _reach: f64) -> Vec<f64> {
        let r = rng.random_range(0.9..1.1);
        let sign = |rng: &mut dyn rand::Rng| if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let u = sign(rng) * rng.random_range(0.05..0.1);
        let dv = sign(rng) * rng.random_range(0.03..0.06);
        vec![r, u, self.circular(r)[2] * (1.0 + dv)]
    }
    /// Pontryagin shooting, polished by the SQP (DESIGN.md §4).
    fn expert_method(&self) -> Method {
        Method::Pmp
    }
}
