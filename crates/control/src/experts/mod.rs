//! Optimal-control experts that write the demonstrations (DESIGN.md §4).
//!
//! - `lqr`: finite-horizon discrete LQR on the exact ZOH discretisation, saturated.
//! - `sqp`: direct multiple shooting SQP on the N ZOH controls.
//! - `pmp`: Pontryagin shooting for detumbling and orbit raising, sampled to N steps and
//!   polished by the SQP on the true discrete problem.

mod error;
pub mod lqr;
pub mod pmp;
pub mod qp;
pub mod sensitivity;
pub mod sqp;

use crate::cost::{evaluate, CostWeights, Metrics};
use crate::rollout::{Simulator, Trajectory};
use crate::system::System;
use crate::systems::{OrbitRaising, SystemKind};
use sqp::{solve_sqp, Hessian, Objective, Penalty, SqpOptions, Terminal};

pub use crate::problem::Method;
pub use error::ExpertError;

/// The method DESIGN.md §4 assigns to a system.
pub fn default_method(sys: &dyn System) -> Method {
    sys.expert_method()
}

/// The state the controller must reach from `s0`: the system's fixed target
/// ([`System::fixed_target`]), or the one its expert reaches: for orbit raising the circular
/// orbit at the final radius of the maximum-radius transfer, the start's own circular orbit
/// when no transfer is found.
pub fn target(sys: &dyn System, s0: &[f64]) -> Vec<f64> {
    if let Some(target) = sys.fixed_target(s0) {
        return target;
    }
    match SystemKind::of(sys) {
        SystemKind::OrbitRaising(o) => match orbit_max_radius(o, s0) {
            Ok(sol) => sol.target,
            Err(_) => o.circular(s0[0]).to_vec(),
        },
        // Every other system fixes its target; this is the trait's default.
        _ => vec![0.0; s0.len()],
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

/// Solves the control problem from `s0` with `method` (the system's default when `None`),
/// minimising J with weights `w`, or the system's own objective where it states one
/// ([`System::expert_objective`]), subject to its terminal condition
/// ([`System::terminal_condition`]).
pub fn solve(
    sys: &dyn System,
    s0: &[f64],
    method: Option<Method>,
    w: &CostWeights,
) -> Result<Solution, ExpertError> {
    check_state_dim(sys, s0)?;
    if let SystemKind::OrbitRaising(o) = SystemKind::of(sys) {
        return match method.unwrap_or(Method::Pmp) {
            Method::Pmp => orbit_max_radius(o, s0),
            Method::Sqp => orbit_sqp(o, s0, &tangential_guess(o), &bfgs_from_a_guess()),
            Method::Lqr => Err(ExpertError::Unsupported {
                method: "lqr",
                system: "orbit_raising",
                why: "the maximum-radius transfer has no equilibrium to linearise about",
            }),
        };
    }
    let target = target(sys, s0);
    match method.unwrap_or_else(|| default_method(sys)) {
        Method::Lqr => {
            let sol = lqr_saturated(sys, s0, &target, w)?;
            let saturated = sol.controls.iter().enumerate().any(|(i, &a)| {
                sys.controls()[i % sys.control_dim()]
                    .bounds
                    .excess(a * 1.000001)
                    > 0.0
            });
            let own_problem = sys.expert_objective().is_some()
                || !matches!(sys.terminal_condition(&target), Terminal::Free);
            if saturated || own_problem {
                // Clipped LQR is no longer optimal, and LQR knows neither another objective
                // nor a hard terminal condition: polish it on the true problem.
                optimise(
                    sys,
                    s0,
                    &target,
                    w,
                    &sol.controls,
                    Method::Lqr,
                    Penalty::Monotone,
                )
            } else {
                Ok(sol)
            }
        }
        Method::Sqp => {
            // A warm-start law is a rough guess (a swing-up's energy pumping ends anywhere near
            // upright): Powell's penalty rule, as for the orbit from its tangential guess. From
            // the LQR the settings stay those the demonstrations were made with.
            let (init, penalty) = match warm_start(sys, s0)? {
                Some(controls) => (controls, Penalty::Powell),
                None => (
                    lqr_saturated(sys, s0, &target, w)
                        .map(|s| s.controls)
                        .unwrap_or_else(|_| vec![0.0; sys.steps() * sys.control_dim()]),
                    Penalty::Monotone,
                ),
            };
            optimise(sys, s0, &target, w, &init, Method::Sqp, penalty)
        }
        Method::Pmp => {
            let SystemKind::Detumbling(d) = SystemKind::of(sys) else {
                return Err(ExpertError::Unsupported {
                    method: "pmp",
                    system: sys.name(),
                    why: "llmctrl has Pontryagin solvers for detumbling and orbit raising only",
                });
            };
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

/// The expert's problem from `s0` (as [`solve`] states it), solved by the SQP from the
/// controls `init` (row-major N × m) instead of the system's own start. A receding horizon
/// re-solves this way from the tail of its previous plan when the cold solve fails: orbit
/// raising's Pontryagin shooting can stall from a state part-way through the transfer (from
/// step 5 of the classic one, where the optimal steering turns through π), while the SQP from
/// the previous plan's last steps is already near the optimum the principle of optimality
/// says is that tail.
pub fn solve_from(
    sys: &dyn System,
    s0: &[f64],
    init: &[f64],
    w: &CostWeights,
) -> Result<Solution, ExpertError> {
    check_state_dim(sys, s0)?;
    if let SystemKind::OrbitRaising(o) = SystemKind::of(sys) {
        // The settings `orbit_max_radius` polishes Pontryagin's near-optimal angles with.
        return orbit_sqp(o, s0, init, &bfgs_from_near_optimum());
    }
    let target = target(sys, s0);
    optimise(sys, s0, &target, w, init, Method::Sqp, Penalty::Monotone)
}

/// The system's own warm-start law ([`System::warm_start_control`]) run in closed loop on the
/// zero-order hold, each control admitted to its bounds (clipped, angles wrapped); `None` when
/// the system has no law of its own.
pub fn warm_start(sys: &dyn System, s0: &[f64]) -> Result<Option<Vec<f64>>, ExpertError> {
    if sys.warm_start_control(0.0, s0).is_none() {
        return Ok(None);
    }
    let dt = sys.step_s();
    let m = sys.control_dim();
    Simulator::default()
        .closed_loop(sys, s0, |k, s| {
            // NaN (never reached: the law answered at step 0) fails the closed loop loudly.
            sys.warm_start_control(k as f64 * dt, s)
                .unwrap_or_else(|| vec![f64::NAN; m])
        })
        .map(Some)
        .map_err(|e| ExpertError::Simulation(format!("warm start closed loop: {e}")))
}

/// The SQP for an objective without curvature of its own (a final radius, a file's `maximize`)
/// from a rough guess: the BFGS Hessian, which learns the constraints' curvature as it goes,
/// and Powell's penalty rule, without which the orbit transfer from the tangential guess
/// takes 322 iterations from (1, 0, 1) and fails from 2 of 3 starts in the initial box. With
/// it, 60 of 60 converge, in 47 to 255 iterations.
/// SQP settings from near-optimal angles (Pontryagin's, or the rest of a previous plan): the
/// monotone penalty converges in about 50 iterations; these are the settings the built-in's
/// demonstrations were made with.
fn bfgs_from_near_optimum() -> SqpOptions {
    SqpOptions {
        hessian: Hessian::Bfgs,
        max_iterations: 200,
        ..SqpOptions::default()
    }
}

/// `s0` has the system's state dimension.
fn check_state_dim(sys: &dyn System, s0: &[f64]) -> Result<(), ExpertError> {
    if s0.len() != sys.state_dim() {
        return Err(ExpertError::StateDimension {
            expected: sys.state_dim(),
            got: s0.len(),
        });
    }
    Ok(())
}

fn bfgs_from_a_guess() -> SqpOptions {
    SqpOptions {
        hessian: Hessian::Bfgs,
        penalty: Penalty::Powell,
        max_iterations: 500,
        ..SqpOptions::default()
    }
}

/// The SQP from `init` on the system's own problem: its objective where it states one (with
/// the BFGS Hessian, since such an objective has no curvature model of its own, as for orbit
/// raising), J with weights `w` and the ℓ1 merit's `penalty` rule otherwise; its terminal
/// condition either way.
fn optimise(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    w: &CostWeights,
    init: &[f64],
    method: Method,
    penalty: Penalty,
) -> Result<Solution, ExpertError> {
    let (objective, opts) = match sys.expert_objective() {
        Some(objective) => (objective, bfgs_from_a_guess()),
        None => (
            Objective::Quadratic {
                weights: w.clone(),
                target: target.to_vec(),
            },
            SqpOptions {
                penalty,
                ..SqpOptions::default()
            },
        ),
    };
    sqp_solution(sys, s0, target, w, init, method, &objective, &opts, None)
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
    let opts = SqpOptions::default();
    sqp_solution(
        sys,
        s0,
        target,
        w,
        init,
        method,
        &objective,
        &opts,
        pmp_residual,
    )
}

/// The SQP from `init` on `objective` under the system's terminal condition, as a [`Solution`]
/// scored on J with weights `w` about `target`.
#[allow(clippy::too_many_arguments)]
fn sqp_solution(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    w: &CostWeights,
    init: &[f64],
    method: Method,
    objective: &Objective,
    opts: &SqpOptions,
    pmp_residual: Option<f64>,
) -> Result<Solution, ExpertError> {
    let terminal = sys.terminal_condition(target);
    let res = solve_sqp(sys, s0, init, objective, &terminal, opts)?;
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
fn orbit_sqp(
    sys: &OrbitRaising,
    s0: &[f64],
    init: &[f64],
    opts: &SqpOptions,
) -> Result<Solution, ExpertError> {
    let objective = Objective::MaximizeFinal { index: 0 };
    let terminal = sys.terminal_condition(&[]);
    let res = solve_sqp(sys, s0, init, &objective, &terminal, opts)?;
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
    let mut sol = orbit_sqp(sys, s0, &pmp.zoh_controls, &bfgs_from_near_optimum())?;
    sol.method = Method::Pmp;
    sol.pmp_residual = Some(pmp.residual);
    Ok(sol)
}
