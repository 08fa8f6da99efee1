//! Optimal-control experts that write the demonstrations (DESIGN.md §4).
//!
//! - `lqr`: finite-horizon discrete LQR on the exact ZOH discretisation, saturated.
//! - `sqp`: direct multiple shooting SQP on the N ZOH controls.
//! - `pmp`: Pontryagin shooting for detumbling and orbit raising, sampled to N steps and
//!   polished by the SQP on the true discrete problem.

pub mod lqr;
pub mod pmp;
pub mod qp;
pub mod sensitivity;
pub mod sqp;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::cost::{evaluate, CostWeights, Metrics};
use crate::rollout::{Simulator, Trajectory};
use crate::system::System;
use crate::systems::{Detumbling, OrbitRaising};
use sqp::{solve_sqp, Hessian, Objective, SqpOptions, Terminal};

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ExpertError {
    #[error("the {method} expert does not apply to {system}: {why}")]
    Unsupported {
        method: &'static str,
        system: &'static str,
        why: &'static str,
    },
    #[error("simulation failed: {0}")]
    Simulation(String),
    #[error("solver did not converge: {0}")]
    NotConverged(String),
    #[error("expected a state of {expected} values, got {got}")]
    StateDimension { expected: usize, got: usize },
}

/// Which expert solver to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Lqr,
    Sqp,
    Pmp,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Lqr => "lqr",
            Method::Sqp => "sqp",
            Method::Pmp => "pmp",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "lqr" => Some(Method::Lqr),
            "sqp" => Some(Method::Sqp),
            "pmp" => Some(Method::Pmp),
            _ => None,
        }
    }
}

/// The method DESIGN.md §4 assigns to a system.
pub fn default_method(sys: &dyn System) -> Method {
    match sys.name() {
        "double_integrator" => Method::Lqr,
        "orbit_raising" | "detumbling" => Method::Pmp,
        _ => Method::Sqp,
    }
}

/// An expert's answer: the controls, their simulation and its metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub method: Method,
    /// Row-major N × m.
    pub controls: Vec<f64>,
    pub trajectory: Trajectory,
    pub target: Vec<f64>,
    pub metrics: Metrics,
    /// SQP iterations of the polish (0 when none ran).
    pub sqp_iterations: usize,
    /// Boundary residual of the Pontryagin solution, when one was solved.
    pub pmp_residual: Option<f64>,
}

impl Solution {
    pub fn final_state(&self) -> &[f64] {
        self.trajectory.final_state()
    }
}

/// The hard terminal condition of a system's problem, if it has one.
pub fn terminal_condition(sys: &dyn System, target: &[f64]) -> Terminal {
    if sys.as_any().is::<Detumbling>() {
        Terminal::State(target.to_vec())
    } else if let Some(o) = sys.as_any().downcast_ref::<OrbitRaising>() {
        Terminal::CircularOrbit { mu: o.params.mu }
    } else {
        Terminal::Free
    }
}

/// Solves the control problem from `s0` with `method` (the system's default when `None`),
/// minimising J with weights `w`.
pub fn solve(
    sys: &dyn System,
    s0: &[f64],
    method: Option<Method>,
    w: &CostWeights,
) -> Result<Solution, ExpertError> {
    if s0.len() != sys.state_dim() {
        return Err(ExpertError::StateDimension {
            expected: sys.state_dim(),
            got: s0.len(),
        });
    }
    if let Some(o) = sys.as_any().downcast_ref::<OrbitRaising>() {
        return match method.unwrap_or(Method::Pmp) {
            Method::Pmp => orbit_max_radius(o, s0),
            Method::Sqp => orbit_sqp(o, s0, &tangential_guess(o)),
            Method::Lqr => Err(ExpertError::Unsupported {
                method: "lqr",
                system: "orbit_raising",
                why: "the maximum-radius transfer has no equilibrium to linearise about",
            }),
        };
    }
    let target = sys.target(s0);
    match method.unwrap_or_else(|| default_method(sys)) {
        Method::Lqr => {
            let sol = lqr_saturated(sys, s0, &target, w)?;
            let saturated = sol.controls.iter().enumerate().any(|(i, &a)| {
                sys.controls()[i % sys.control_dim()]
                    .bounds
                    .excess(a * 1.000001)
                    > 0.0
            });
            if saturated || !matches!(terminal_condition(sys, &target), Terminal::Free) {
                // Clipped LQR is no longer optimal: polish it on the true problem.
                polish(sys, s0, &target, w, &sol.controls, Method::Lqr, None)
            } else {
                Ok(sol)
            }
        }
        Method::Sqp => {
            let init = lqr_saturated(sys, s0, &target, w)
                .map(|s| s.controls)
                .unwrap_or_else(|_| vec![0.0; sys.steps() * sys.control_dim()]);
            polish(sys, s0, &target, w, &init, Method::Sqp, None)
        }
        Method::Pmp => {
            let d = sys
                .as_any()
                .downcast_ref::<Detumbling>()
                .ok_or(ExpertError::Unsupported {
                    method: "pmp",
                    system: sys.name(),
                    why: "llmctrl has Pontryagin solvers for detumbling and orbit raising only",
                })?;
            let pmp = pmp::detumbling_pmp(d, s0, w)?;
            polish(
                sys,
                s0,
                &target,
                w,
                &pmp.zoh_controls,
                Method::Pmp,
                Some(pmp.residual),
            )
        }
    }
}

/// Saturated finite-horizon LQR about the target, run in closed loop on the true dynamics.
pub fn lqr_saturated(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    w: &CostWeights,
) -> Result<Solution, ExpertError> {
    let (n, m, steps) = (sys.state_dim(), sys.control_dim(), sys.steps());
    let zero = vec![0.0; m];
    let mut f_ref = vec![0.0; n];
    sys.dynamics(0.0, target, &zero, &mut f_ref);
    if f_ref.iter().any(|v| v.abs() > 1e-9) {
        return Err(ExpertError::Unsupported {
            method: "lqr",
            system: sys.name(),
            why: "the target is not an equilibrium under zero control",
        });
    }
    let (a, b) = lqr::zoh_discretization(sys, target, &zero, 0.0);
    let ric = lqr::dlqr(&a, &b, w, steps)
        .ok_or_else(|| ExpertError::NotConverged("Riccati recursion lost definiteness".into()))?;
    let controls = Simulator::default()
        .closed_loop(sys, s0, |k, s| {
            let e = nalgebra::DVector::from_iterator(n, s.iter().zip(target).map(|(a, b)| a - b));
            (-&ric.gains[k] * e).iter().copied().collect()
        })
        .map_err(|e| ExpertError::Simulation(format!("LQR closed loop: {e}")))?;
    solution(sys, s0, Method::Lqr, controls, target.to_vec(), w, 0, None)
}

#[allow(clippy::too_many_arguments)]
fn solution(
    sys: &dyn System,
    s0: &[f64],
    method: Method,
    controls: Vec<f64>,
    target: Vec<f64>,
    w: &CostWeights,
    sqp_iterations: usize,
    pmp_residual: Option<f64>,
) -> Result<Solution, ExpertError> {
    let trajectory = Simulator::default()
        .rollout(sys, s0, &controls)
        .map_err(|e| ExpertError::Simulation(e.to_string()))?;
    let metrics = evaluate(sys, &trajectory, &target, w);
    Ok(Solution {
        method,
        controls,
        trajectory,
        target,
        metrics,
        sqp_iterations,
        pmp_residual,
    })
}

/// Polishes `init` with the SQP on the true discrete J (and the system's terminal condition).
pub fn polish(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    w: &CostWeights,
    init: &[f64],
    method: Method,
    pmp_residual: Option<f64>,
) -> Result<Solution, ExpertError> {
    let objective = Objective::Quadratic {
        weights: w.clone(),
        target: target.to_vec(),
    };
    let terminal = terminal_condition(sys, target);
    let res = solve_sqp(sys, s0, init, &objective, &terminal, &SqpOptions::default())?;
    solution(
        sys,
        s0,
        method,
        res.controls,
        target.to_vec(),
        w,
        res.iterations,
        pmp_residual,
    )
}

/// A constant tangential-ish steering guess for the orbit SQP without a Pontryagin start.
fn tangential_guess(sys: &OrbitRaising) -> Vec<f64> {
    (0..sys.steps())
        .map(|k| {
            sys.controls()[0]
                .bounds
                .wrap(0.6 - 1.4 * k as f64 / sys.steps() as f64)
        })
        .collect()
}

/// The 10-angle maximum-radius transfer by SQP from `init`, with circular terminal conditions.
fn orbit_sqp(sys: &OrbitRaising, s0: &[f64], init: &[f64]) -> Result<Solution, ExpertError> {
    let objective = Objective::MaximizeFinal { index: 0 };
    let terminal = Terminal::CircularOrbit { mu: sys.params.mu };
    let opts = SqpOptions {
        hessian: Hessian::Bfgs,
        max_iterations: 200,
        ..SqpOptions::default()
    };
    let res = solve_sqp(sys, s0, init, &objective, &terminal, &opts)?;
    let traj = Simulator::default()
        .rollout(sys, s0, &res.controls)
        .map_err(|e| ExpertError::Simulation(e.to_string()))?;
    let target = sys.circular(traj.final_state()[0]).to_vec();
    solution(
        sys,
        s0,
        Method::Sqp,
        res.controls,
        target,
        &CostWeights::for_system(sys),
        res.iterations,
        None,
    )
}

/// Orbit raising's expert: the Pontryagin maximum-radius transfer sampled to N thrust angles,
/// polished by the SQP on the discrete maximum-radius problem. The target is the circular
/// orbit it reaches.
pub fn orbit_max_radius(sys: &OrbitRaising, s0: &[f64]) -> Result<Solution, ExpertError> {
    let pmp = pmp::orbit_pmp(sys, s0)?;
    let mut sol = orbit_sqp(sys, s0, &pmp.zoh_controls)?;
    sol.method = Method::Pmp;
    sol.pmp_residual = Some(pmp.residual);
    Ok(sol)
}
