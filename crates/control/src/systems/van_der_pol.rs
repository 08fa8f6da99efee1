//! Van der Pol oscillator ẍ − μ(1 − x²)ẋ + x = u: a limit cycle to be damped (DESIGN.md §3).

use serde::{Deserialize, Serialize};

use crate::system::{near_a_bound, uniform_in_bounds, Channel, Interval, System};

/// Parameters of the forced Van der Pol oscillator; `Default` holds the paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VanDerPolParams {
    /// Nonlinear damping μ (dimensionless).
    pub mu: f64,
    pub horizon_s: f64,
    pub steps: usize,
    /// Bound on |x| and |ẋ|.
    pub state_limit: f64,
    /// Bound on |u|.
    pub control_limit: f64,
}

impl Default for VanDerPolParams {
    fn default() -> Self {
        Self {
            mu: 1.0,
            horizon_s: 5.0,
            steps: 10,
            state_limit: 1.0,
            control_limit: 3.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct VanDerPol {
    pub params: VanDerPolParams,
    states: Vec<Channel>,
    controls: Vec<Channel>,
}

impl VanDerPol {
    pub fn new(params: VanDerPolParams) -> Self {
        let sb = Interval::new(-params.state_limit, params.state_limit);
        let cb = Interval::new(-params.control_limit, params.control_limit);
        Self {
            states: vec![
                Channel::new("x", "position", "-", sb),
                Channel::new("v", "velocity", "1/s", sb),
            ],
            controls: vec![Channel::new("u", "forcing", "1/s^2", cb)],
            params,
        }
    }
}

impl Default for VanDerPol {
    fn default() -> Self {
        Self::new(VanDerPolParams::default())
    }
}

impl System for VanDerPol {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        "van_der_pol"
    }
    fn description(&self) -> &'static str {
        "Van der Pol oscillator x'' - mu(1 - x^2)x' + x = u"
    }
    fn states(&self) -> &[Channel] {
        &self.states
    }
    fn controls(&self) -> &[Channel] {
        &self.controls
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        vec![("mu", self.params.mu)]
    }
    fn horizon_s(&self) -> f64 {
        self.params.horizon_s
    }
    fn steps(&self) -> usize {
        self.params.steps
    }
    fn dynamics(&self, _t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        let (x, v) = (s[0], s[1]);
        ds[0] = v;
        ds[1] = self.params.mu * (1.0 - x * x) * v - x + a[0];
    }
    fn jacobians(&self, _t: f64, s: &[f64], _a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        let (x, v, mu) = (s[0], s[1], self.params.mu);
        dfds.copy_from_slice(&[0.0, 1.0, -2.0 * mu * x * v - 1.0, mu * (1.0 - x * x)]);
        dfda.copy_from_slice(&[0.0, 1.0]);
    }
    /// Uniform in the state box (DESIGN.md §3).
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64> {
        uniform_in_bounds(self, rng)
    }
    /// One channel at 85–97 % of its bound.
    fn boundary_state(&self, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64> {
        near_a_bound(self, rng, reach)
    }
}
