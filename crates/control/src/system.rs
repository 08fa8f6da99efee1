//! The `System` trait: what a controlled dynamical system tells the rest of llmctrl.

use serde::{Deserialize, Serialize};

use rand::RngExt;

use crate::problem::{CostWeights, Method, Objective, Terminal};

/// A closed interval [lo, hi] of allowed values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    pub const fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }

    pub fn contains(&self, x: f64) -> bool {
        x >= self.lo && x <= self.hi
    }

    pub fn clamp(&self, x: f64) -> f64 {
        x.clamp(self.lo, self.hi)
    }

    /// How far `x` lies outside the interval (0 inside).
    pub fn excess(&self, x: f64) -> f64 {
        if x < self.lo {
            self.lo - x
        } else if x > self.hi {
            x - self.hi
        } else {
            0.0
        }
    }

    /// Maps `x` into [lo, hi) by periodic wrapping (for angles).
    pub fn wrap(&self, x: f64) -> f64 {
        let span = self.hi - self.lo;
        let w = (x - self.lo).rem_euclid(span) + self.lo;
        // rem_euclid can round up to exactly `span` for tiny negative inputs.
        if w >= self.hi {
            self.lo
        } else {
            w
        }
    }
}

/// One scalar channel (a state variable or a control input), described for humans and prompts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Channel {
    /// Short symbol used in formulas and prompts, e.g. `omega_1`.
    pub symbol: String,
    /// Descriptive name, e.g. `angular velocity about body axis 1`.
    pub name: String,
    /// Physical unit, e.g. `rad/s`.
    pub unit: String,
    pub bounds: Interval,
    /// Whether the channel is an angle: values wrap around the bounds instead of clipping.
    pub periodic: bool,
}

impl Channel {
    pub fn new(symbol: &str, name: &str, unit: &str, bounds: Interval) -> Self {
        Self {
            symbol: symbol.into(),
            name: name.into(),
            unit: unit.into(),
            bounds,
            periodic: false,
        }
    }

    pub fn angle(symbol: &str, name: &str, bounds: Interval) -> Self {
        Self {
            periodic: true,
            ..Self::new(symbol, name, "rad", bounds)
        }
    }

    /// Brings a value into the admissible set: wraps angles, clips everything else.
    pub fn admit(&self, x: f64) -> f64 {
        if self.periodic {
            self.bounds.wrap(x)
        } else {
            self.bounds.clamp(x)
        }
    }
}

/// A controlled dynamical system ṡ = f(t, s, a) with a zero-order-hold horizon.
pub trait System: Send + Sync + 'static {
    /// The concrete system, for [`crate::systems::SystemKind::of`] only: code that needs the
    /// structure of one system (the PMP costate equations, a system's reasoning text) matches
    /// on that closed enum.
    fn as_any(&self) -> &dyn std::any::Any;
    /// Registry name, e.g. `double_integrator`.
    fn name(&self) -> &'static str;
    /// One line for humans, e.g. `double integrator ẍ = u`.
    fn description(&self) -> &'static str;
    fn states(&self) -> &[Channel];
    fn controls(&self) -> &[Channel];
    /// Physical parameters as (name, value) for tables and prompts.
    fn parameters(&self) -> Vec<(&'static str, f64)>;
    /// Total horizon T, s.
    fn horizon_s(&self) -> f64;
    /// Number of zero-order-hold control steps N.
    fn steps(&self) -> usize;
    /// ṡ = f(t, s, a), written into `ds`.
    fn dynamics(&self, t: f64, s: &[f64], a: &[f64], ds: &mut [f64]);
    /// ∂f/∂s (row-major n×n) and ∂f/∂a (row-major n×m) at (t, s, a).
    ///
    /// The default uses central differences; the built-in systems override it with the
    /// analytic Jacobian (tests compare the two).
    fn jacobians(&self, t: f64, s: &[f64], a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        jacobians_by_differences(self, t, s, a, dfds, dfda);
    }
    /// The state the controller must reach from `s0`, when the system fixes it before the
    /// expert solves (the origin unless the system says otherwise). `None` where the target is
    /// what the expert reaches (orbit raising's circular orbit of the largest radius): ask
    /// [`crate::experts::target`], which has the expert's solution.
    fn fixed_target(&self, s0: &[f64]) -> Option<Vec<f64>> {
        Some(vec![0.0; s0.len()])
    }

    /// A start drawn from the system's initial-state distribution (Gymnasium's `reset`;
    /// DESIGN.md §3), every number from `rng`.
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64>;

    /// A start near the state bounds, for recovery demonstrations, moved back by
    /// `reach` ∈ (0, 1] of the way from a start of the initial distribution (`reach = 1`:
    /// the boundary start itself).
    fn boundary_state(&self, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64>;

    /// The weights of J for this system's problem: the paper's (Q = I, R = 0.1·I,
    /// Qf = 10·I) unless the system states its own (a system file's `[cost]`).
    fn cost_weights(&self) -> CostWeights {
        CostWeights::paper(self.state_dim(), self.control_dim())
    }

    /// The expert DESIGN.md §4 assigns to the system: the SQP unless it says otherwise.
    fn expert_method(&self) -> Method {
        Method::Sqp
    }

    /// The hard condition on the final state of the expert's problem, for the state `target`
    /// it must reach: none by default; detumbling's s_N = target, orbit raising's circular
    /// orbit, a system file's `[expert] terminal`.
    fn terminal_condition(&self, _target: &[f64]) -> Terminal {
        Terminal::Free
    }

    /// What the generic expert (`experts::solve` on a system without a solver of its own)
    /// optimises, when it is not J with the caller's weights around the target: a system
    /// file's `[expert] objective`. `None` (the default) is J.
    fn expert_objective(&self) -> Option<Objective> {
        None
    }

    /// The control of the system's own warm-start law at time `t` (s) and state `s`, run in
    /// closed loop on the zero-order hold to give the generic expert's initial controls: a
    /// system file's `[expert] warm_start`. `None` (the default): the expert starts from the
    /// saturated LQR at the target.
    fn warm_start_control(&self, _t: f64, _s: &[f64]) -> Option<Vec<f64>> {
        None
    }

    /// Why `s` is not a state this system can start from, if it is not: a number that is not
    /// finite, a component a thousand times beyond its bound (far outside what the solvers,
    /// the prompts and the 3-decimal answers are made for), or a physically impossible value
    /// the system names (an orbit radius ≤ 0).
    fn check_state(&self, s: &[f64]) -> Result<(), String> {
        default_check_state(self, s)
    }

    fn state_dim(&self) -> usize {
        self.states().len()
    }
    fn control_dim(&self) -> usize {
        self.controls().len()
    }
    /// Duration of one control step, s.
    fn step_s(&self) -> f64 {
        self.horizon_s() / self.steps() as f64
    }
}

/// The checks every system's [`System::check_state`] makes: the count, finite numbers, and
/// each component within a thousand times its bound.
pub fn default_check_state<S: System + ?Sized>(sys: &S, s: &[f64]) -> Result<(), String> {
    if s.len() != sys.state_dim() {
        return Err(format!(
            "{} has {} state values, got {}",
            sys.name(),
            sys.state_dim(),
            s.len()
        ));
    }
    for (c, &x) in sys.states().iter().zip(s) {
        if !x.is_finite() {
            return Err(format!("{} = {x} is not a finite number", c.symbol));
        }
        let reach = 1e3 * c.bounds.lo.abs().max(c.bounds.hi.abs()).max(1.0);
        if !c.periodic && x.abs() > reach {
            return Err(format!(
                "{} = {x} {} is far outside the modelled range (|{}| <= {reach} {}; the bound is [{}, {}])",
                c.symbol, c.unit, c.symbol, c.unit, c.bounds.lo, c.bounds.hi
            ));
        }
    }
    Ok(())
}

/// A start uniform in the state box: each component from its bounds, in order.
pub fn uniform_in_bounds<S: System + ?Sized>(sys: &S, rng: &mut dyn rand::Rng) -> Vec<f64> {
    sys.states()
        .iter()
        .map(|c| rng.random_range(c.bounds.lo..c.bounds.hi))
        .collect()
}

/// A start of the initial distribution with one channel, drawn at random, moved to 85–97 % of
/// its half-range from the middle of its bounds (either side), or `reach` ∈ (0, 1] of the way
/// there.
pub fn near_a_bound<S: System + ?Sized>(sys: &S, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64> {
    let mut s = sys.initial_state(rng);
    let i = rng.random_range(0..s.len());
    let b = sys.states()[i].bounds;
    let frac = rng.random_range(0.85..0.97);
    let mid = 0.5 * (b.lo + b.hi);
    let half = 0.5 * (b.hi - b.lo);
    let near = if rng.random_bool(0.5) {
        mid + frac * half
    } else {
        mid - frac * half
    };
    s[i] = if reach >= 1.0 {
        near
    } else {
        s[i] + reach * (near - s[i])
    };
    s
}

/// Central-difference Jacobians of `sys.dynamics` (step ∝ ∛ε, the optimum for central differences).
pub fn jacobians_by_differences<S: System + ?Sized>(
    sys: &S,
    t: f64,
    s: &[f64],
    a: &[f64],
    dfds: &mut [f64],
    dfda: &mut [f64],
) {
    let (n, m) = (s.len(), a.len());
    let mut sp = s.to_vec();
    let mut ap = a.to_vec();
    let mut fp = vec![0.0; n];
    let mut fm = vec![0.0; n];
    for j in 0..n {
        let h = 6e-6 * (1.0 + s[j].abs());
        sp[j] = s[j] + h;
        sys.dynamics(t, &sp, a, &mut fp);
        sp[j] = s[j] - h;
        sys.dynamics(t, &sp, a, &mut fm);
        sp[j] = s[j];
        for i in 0..n {
            dfds[i * n + j] = (fp[i] - fm[i]) / (2.0 * h);
        }
    }
    for j in 0..m {
        let h = 6e-6 * (1.0 + a[j].abs());
        ap[j] = a[j] + h;
        sys.dynamics(t, s, &ap, &mut fp);
        ap[j] = a[j] - h;
        sys.dynamics(t, s, &ap, &mut fm);
        ap[j] = a[j];
        for i in 0..n {
            dfda[i * m + j] = (fp[i] - fm[i]) / (2.0 * h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn wrap_lands_in_the_interval(x in -1e4f64..1e4) {
            let i = Interval::new(0.0, std::f64::consts::TAU);
            let w = i.wrap(x);
            prop_assert!((0.0..std::f64::consts::TAU).contains(&w));
            let turns = (x - w) / std::f64::consts::TAU;
            prop_assert!((turns - turns.round()).abs() < 1e-9);
        }
    }

    #[test]
    fn excess_measures_distance_outside() {
        let i = Interval::new(-1.0, 1.0);
        assert_eq!(i.excess(0.5), 0.0);
        assert_eq!(i.excess(1.5), 0.5);
        assert_eq!(i.excess(-3.0), 2.0);
    }
}
