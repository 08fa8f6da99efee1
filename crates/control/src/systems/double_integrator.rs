//! Double integrator ẍ = u: the canonical linear benchmark (DESIGN.md §3).

use serde::{Deserialize, Serialize};

use crate::problem::Method;
use crate::system::{near_a_bound, uniform_in_bounds, Channel, Interval, System};

/// Parameters of the double integrator; `Default` holds the paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DoubleIntegratorParams {
    /// Horizon T, s.
    pub horizon_s: f64,
    /// Control steps N.
    pub steps: usize,
    /// Bound on |x| (m) and |ẋ| (m/s).
    pub state_limit: f64,
    /// Bound on |u|, m/s².
    pub control_limit: f64,
}

impl Default for DoubleIntegratorParams {
    fn default() -> Self {
        Self {
            horizon_s: 5.0,
            steps: 10,
            state_limit: 1.0,
            control_limit: 3.0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct DoubleIntegrator {
    pub params: DoubleIntegratorParams,
    states: Vec<Channel>,
    controls: Vec<Channel>,
}

impl DoubleIntegrator {
    pub fn new(params: DoubleIntegratorParams) -> Self {
        let sb = Interval::new(-params.state_limit, params.state_limit);
        let cb = Interval::new(-params.control_limit, params.control_limit);
        Self {
            states: vec![
                Channel::new("x", "position", "m", sb),
                Channel::new("v", "velocity", "m/s", sb),
            ],
            controls: vec![Channel::new("u", "acceleration", "m/s^2", cb)],
            params,
        }
    }
}

impl Default for DoubleIntegrator {
    fn default() -> Self {
        Self::new(DoubleIntegratorParams::default())
    }
}

impl System for DoubleIntegrator {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        "double_integrator"
    }
    fn description(&self) -> &'static str {
        "double integrator x'' = u"
    }
    fn states(&self) -> &[Channel] {
        &self.states
    }
    fn controls(&self) -> &[Channel] {
        &self.controls
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
    fn horizon_s(&self) -> f64 {
        self.params.horizon_s
    }
    fn steps(&self) -> usize {
        self.params.steps
    }
    fn dynamics(&self, _t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        ds[0] = s[1];
        ds[1] = a[0];
    }
    fn jacobians(&self, _t: f64, _s: &[f64], _a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        dfds.copy_from_slice(&[0.0, 1.0, 0.0, 0.0]);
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
    /// Finite-horizon LQR (DESIGN.md §4).
    fn expert_method(&self) -> Method {
        Method::Lqr
    }
}
