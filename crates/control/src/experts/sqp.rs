//! Sequential quadratic programming on the N zero-order-hold controls, by direct multiple
//! shooting (Bock & Plitt 1984; Nocedal & Wright, Numerical Optimization, ch. 18).
//!
//! Variables z = (s_1 … s_N, a_0 … a_{N−1}); the node states are free and tied together by the
//! defects d_k = F(s_k, a_k) − s_{k+1} = 0, where F integrates one step with RK45 and its
//! sensitivities (A_k, B_k) come from the variational equations. Each iteration condenses the
//! linearised defects into a dense QP in the control steps (box bounds, optional terminal
//! equality), solves it with the primal-dual active-set method, and takes a step along it
//! with a backtracking line search on the ℓ1 merit function φ + ν‖constraints‖₁.
//! The Hessian is the exact Hessian of the quadratic cost (Gauss–Newton: constraint curvature
//! dropped) or a damped BFGS approximation of the Lagrangian's (Powell 1978) for objectives
//! without curvature of their own, such as the final radius of orbit raising.
//!
//! Long because it is one numeric solver (condensing, QP, merit line search, Hessian update)
//! whose steps share the same iterate and only check out read together.

use nalgebra::{DMatrix, DVector};

use super::error::ExpertError;
use super::qp::solve_qp;
use super::sensitivity::{step_sensitivity, StepSensitivity};
use crate::cost::signed_angle;
use crate::rollout::Simulator;
use crate::system::System;

pub use crate::problem::{Objective, Terminal};

/// Which Hessian approximation the QP subproblems use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hessian {
    GaussNewton,
    Bfgs,
}

/// How the ℓ1 merit function's penalty ν follows the multipliers λ of each QP step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Penalty {
    /// ν = max(ν, 1.5‖λ‖∞): never decreases.
    Monotone,
    /// ν = max(1.5‖λ‖∞, (ν + 1.5‖λ‖∞)/2): may halve towards the current multipliers
    /// (Powell 1978, "A fast algorithm for nonlinearly constrained optimization"). Where the
    /// first QPs of a BFGS model still untrained give multipliers far above the optimum's, a
    /// monotone ν stays that large, weights the constraint violation of every full step
    /// heavily enough for the line search to cut it to 1/100 for hundreds of iterations
    /// (orbit raising from the tangential guess: 322 iterations from (1, 0, 1), no convergence
    /// in 500 from 2 of 3 starts in the initial box); this rule converges in about 50.
    Powell,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SqpOptions {
    pub max_iterations: usize,
    /// Stop when the control step and the constraint violation are both below this.
    pub tolerance: f64,
    pub hessian: Hessian,
    pub penalty: Penalty,
    /// Integration settings of the shooting steps.
    pub sim: Simulator,
}

impl Default for SqpOptions {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            tolerance: 1e-9,
            hessian: Hessian::GaussNewton,
            penalty: Penalty::Monotone,
            // Tighter than the rollouts' 1e-8: the line search compares merits that differ
            // by less than the integration noise near convergence.
            sim: Simulator {
                tol: crate::integrators::Tolerances {
                    rtol: 1e-11,
                    atol: 1e-13,
                    ..Default::default()
                },
                ..Default::default()
            },
        }
    }
}

/// A converged SQP result.
#[derive(Debug, Clone, PartialEq)]
pub struct SqpResult {
    /// Row-major N × m.
    pub controls: Vec<f64>,
    pub iterations: usize,
    /// Largest defect or terminal residual at the end.
    pub constraint_violation: f64,
    /// Largest control step of the last iteration.
    pub last_step: f64,
}

/// The problem data that does not change between iterations.
struct Problem<'a> {
    sys: &'a dyn System,
    s0: &'a [f64],
    objective: &'a Objective,
    terminal: &'a Terminal,
    n: usize,
    m: usize,
    steps: usize,
    lo: Vec<f64>,
    hi: Vec<f64>,
    periodic: Vec<bool>,
}

/// The linearisation of the constraints at one iterate.
struct Linearization {
    sens: Vec<StepSensitivity>,
    /// d_k = F(s_k, a_k) − s_{k+1}, row-major N × n.
    defects: Vec<f64>,
    term: Vec<f64>,
    term_jac: Vec<f64>,
}

impl Problem<'_> {
    fn nz(&self) -> usize {
        self.steps * (self.n + self.m)
    }
    fn s_off(&self, k: usize) -> usize {
        (k - 1) * self.n
    }
    fn a_off(&self, k: usize) -> usize {
        self.steps * self.n + k * self.m
    }
    /// T, the time of the final state.
    fn t_final(&self) -> f64 {
        self.sys.horizon_s()
    }
    fn node<'z>(&'z self, z: &'z [f64], k: usize) -> &'z [f64] {
        if k == 0 {
            self.s0
        } else {
            &z[self.s_off(k)..self.s_off(k) + self.n]
        }
    }

    fn linearize(&self, z: &[f64], opts: &SqpOptions) -> Result<Linearization, ExpertError> {
        let dt = self.sys.step_s();
        let mut sens = Vec::with_capacity(self.steps);
        let mut defects = Vec::with_capacity(self.steps * self.n);
        for k in 0..self.steps {
            let a = &z[self.a_off(k)..self.a_off(k) + self.m];
            let s = step_sensitivity(
                self.sys,
                k as f64 * dt,
                (k + 1) as f64 * dt,
                self.node(z, k),
                a,
                &opts.sim.tol,
            )
            .map_err(|e| ExpertError::Simulation(format!("shooting step {k}: {e}")))?;
            let next = self.node(z, k + 1);
            defects.extend(s.end.iter().zip(next).map(|(f, s)| f - s));
            sens.push(s);
        }
        let (term, term_jac) = self.terminal.eval(self.t_final(), self.node(z, self.steps));
        Ok(Linearization {
            sens,
            defects,
            term,
            term_jac,
        })
    }

    /// Defects only (no sensitivities), for the line search.
    fn violation(&self, z: &[f64], opts: &SqpOptions) -> Result<f64, ExpertError> {
        let dt = self.sys.step_s();
        let mut total = 0.0;
        for k in 0..self.steps {
            let a = &z[self.a_off(k)..self.a_off(k) + self.m];
            let mut y = self.node(z, k).to_vec();
            let mut ws = crate::integrators::Workspace::new(self.n);
            crate::integrators::integrate(
                opts.sim.method,
                |t, s, ds| self.sys.dynamics(t, s, a, ds),
                k as f64 * dt,
                (k + 1) as f64 * dt,
                &mut y,
                &mut ws,
                &opts.sim.tol,
                |_, _, _| {},
            )
            .map_err(|e| ExpertError::Simulation(format!("shooting step {k}: {e}")))?;
            total += y
                .iter()
                .zip(self.node(z, k + 1))
                .map(|(f, s)| (f - s).abs())
                .sum::<f64>();
        }
        let (term, _) = self.terminal.eval(self.t_final(), self.node(z, self.steps));
        Ok(total + term.iter().map(|c| c.abs()).sum::<f64>())
    }

    /// The same controls with the node states of their single-shooting rollout (zero defects).
    fn resimulate(&self, z: &[f64], opts: &SqpOptions) -> Option<Vec<f64>> {
        let controls = &z[self.a_off(0)..];
        let traj = opts.sim.rollout(self.sys, self.s0, controls).ok()?;
        let mut out = traj.states[self.n..].to_vec();
        out.extend_from_slice(controls);
        Some(out)
    }

    fn control_value(&self, i: usize, a: f64) -> f64 {
        if self.periodic[i] {
            signed_angle(a)
        } else {
            a
        }
    }

    fn objective(&self, z: &[f64]) -> f64 {
        match self.objective {
            Objective::Quadratic { weights, target } => {
                let mut j = 0.0;
                for k in 1..=self.steps {
                    let w = if k == self.steps {
                        &weights.qf
                    } else {
                        &weights.q
                    };
                    for (i, (s, t)) in self.node(z, k).iter().zip(target).enumerate() {
                        j += w[i] * (s - t) * (s - t);
                    }
                }
                for k in 0..self.steps {
                    for i in 0..self.m {
                        let a = self.control_value(i, z[self.a_off(k) + i]);
                        j += weights.r[i] * a * a;
                    }
                }
                j
            }
            Objective::MaximizeFinal { index } => -self.node(z, self.steps)[*index],
            Objective::FinalExpression { program, maximize } => {
                let mut phi = [0.0];
                program.eval(self.t_final(), self.node(z, self.steps), &[], &mut phi);
                if *maximize {
                    -phi[0]
                } else {
                    phi[0]
                }
            }
        }
    }

    fn gradient(&self, z: &[f64]) -> DVector<f64> {
        let mut g = DVector::zeros(self.nz());
        match self.objective {
            Objective::Quadratic { weights, target } => {
                for k in 1..=self.steps {
                    let w = if k == self.steps {
                        &weights.qf
                    } else {
                        &weights.q
                    };
                    for i in 0..self.n {
                        g[self.s_off(k) + i] = 2.0 * w[i] * (self.node(z, k)[i] - target[i]);
                    }
                }
                for k in 0..self.steps {
                    for i in 0..self.m {
                        let a = self.control_value(i, z[self.a_off(k) + i]);
                        g[self.a_off(k) + i] = 2.0 * weights.r[i] * a;
                    }
                }
            }
            Objective::MaximizeFinal { index } => g[self.s_off(self.steps) + index] = -1.0,
            Objective::FinalExpression { program, maximize } => {
                let n = self.n;
                let (mut phi, mut grad) = ([0.0], vec![0.0; n]);
                program.eval_jacobian(
                    self.t_final(),
                    self.node(z, self.steps),
                    &[],
                    &mut phi,
                    &mut grad,
                    &mut [],
                );
                let sign = if *maximize { -1.0 } else { 1.0 };
                for (i, d) in grad.iter().enumerate() {
                    g[self.s_off(self.steps) + i] = sign * d;
                }
            }
        }
        g
    }

    fn objective_hessian(&self) -> DMatrix<f64> {
        let mut h = DMatrix::zeros(self.nz(), self.nz());
        if let Objective::Quadratic { weights, .. } = self.objective {
            for k in 1..=self.steps {
                let w = if k == self.steps {
                    &weights.qf
                } else {
                    &weights.q
                };
                for i in 0..self.n {
                    h[(self.s_off(k) + i, self.s_off(k) + i)] = 2.0 * w[i];
                }
            }
            for k in 0..self.steps {
                for i in 0..self.m {
                    h[(self.a_off(k) + i, self.a_off(k) + i)] = 2.0 * weights.r[i];
                }
            }
        }
        h
    }

    /// ∇_z of the Lagrangian φ + Σ λ_kᵀ d_k + μᵀ c at the linearisation point.
    fn lagrangian_gradient(
        &self,
        z: &[f64],
        lin: &Linearization,
        lambda: &[f64],
        mu: &[f64],
    ) -> DVector<f64> {
        let (n, m) = (self.n, self.m);
        let mut g = self.gradient(z);
        for k in 0..self.steps {
            let lk = &lambda[k * n..(k + 1) * n];
            let s = &lin.sens[k];
            // d_k depends on s_k through A_k (k ≥ 1), on a_k through B_k, and on s_{k+1} as −I.
            if k >= 1 {
                for j in 0..n {
                    g[self.s_off(k) + j] += (0..n).map(|i| s.a[i * n + j] * lk[i]).sum::<f64>();
                }
            }
            for j in 0..m {
                g[self.a_off(k) + j] += (0..n).map(|i| s.b[i * m + j] * lk[i]).sum::<f64>();
            }
            for i in 0..n {
                g[self.s_off(k + 1) + i] -= lk[i];
            }
        }
        let rows = mu.len();
        for j in 0..n {
            g[self.s_off(self.steps) + j] += (0..rows)
                .map(|r| lin.term_jac[r * n + j] * mu[r])
                .sum::<f64>();
        }
        g
    }
}

/// The QP step: dz, the defect multipliers λ (N × n) and the terminal multipliers μ.
struct Step {
    dz: DVector<f64>,
    lambda: Vec<f64>,
    mu: Vec<f64>,
}

fn qp_step(
    p: &Problem,
    z: &[f64],
    lin: &Linearization,
    hess: &DMatrix<f64>,
) -> Result<Step, ExpertError> {
    let (n, m, steps) = (p.n, p.m, p.steps);
    let nu = steps * m;
    let nz = p.nz();
    // Condensing: ds_k = Σ_j M_kj da_j + w_k with ds_0 = 0, w_{k+1} = A_k w_k + d_k.
    // T maps da to dz = T da + o.
    let mut t = DMatrix::zeros(nz, nu);
    let mut o = DVector::zeros(nz);
    let mut w_prev = vec![0.0; n];
    let mut m_prev = DMatrix::<f64>::zeros(n, nu);
    for k in 0..steps {
        let s = &lin.sens[k];
        let a_k = DMatrix::from_row_slice(n, n, &s.a);
        let b_k = DMatrix::from_row_slice(n, m, &s.b);
        let mut m_next = &a_k * &m_prev;
        for i in 0..n {
            for j in 0..m {
                m_next[(i, k * m + j)] += b_k[(i, j)];
            }
        }
        let w_next: Vec<f64> = (0..n)
            .map(|i| {
                (0..n).map(|j| s.a[i * n + j] * w_prev[j]).sum::<f64>() + lin.defects[k * n + i]
            })
            .collect();
        let off = p.s_off(k + 1);
        for i in 0..n {
            o[off + i] = w_next[i];
            for j in 0..nu {
                t[(off + i, j)] = m_next[(i, j)];
            }
        }
        w_prev = w_next;
        m_prev = m_next;
    }
    for j in 0..nu {
        t[(p.a_off(0) + j, j)] = 1.0;
    }
    let grad = p.gradient(z);
    let ht = hess * &t;
    let hc = t.transpose() * &ht;
    let gc = t.transpose() * (hess * &o + &grad);
    let rows = lin.term.len();
    let mut e = DMatrix::zeros(rows, nu);
    let mut e_rhs = DVector::zeros(rows);
    for r in 0..rows {
        let mut cw = 0.0;
        for i in 0..n {
            let c = lin.term_jac[r * n + i];
            cw += c * w_prev[i];
            for j in 0..nu {
                e[(r, j)] += c * m_prev[(i, j)];
            }
        }
        e_rhs[r] = -lin.term[r] - cw;
    }
    let mut lo = vec![f64::NEG_INFINITY; nu];
    let mut hi = vec![f64::INFINITY; nu];
    for k in 0..steps {
        for i in 0..m {
            if !p.periodic[i] {
                let a = z[p.a_off(k) + i];
                lo[k * m + i] = p.lo[i] - a;
                hi[k * m + i] = p.hi[i] - a;
            }
        }
    }
    let sol = solve_qp(&hc, &gc, &e, &e_rhs, &lo, &hi)
        .map_err(|e| ExpertError::NotConverged(format!("QP subproblem: {e}")))?;
    let dz = &t * &sol.x + &o;
    // Multipliers of the defects by the backward recursion of the stationarity conditions
    // in the node states: λ_{N−1} = g_{s_N} + Cᵀμ, λ_{k−1} = g_{s_k} + A_kᵀ λ_k.
    let gq = hess * &dz + &grad;
    let mu: Vec<f64> = sol.lambda.iter().copied().collect();
    let mut lambda = vec![0.0; steps * n];
    for i in 0..n {
        let cm: f64 = (0..rows).map(|r| lin.term_jac[r * n + i] * mu[r]).sum();
        lambda[(steps - 1) * n + i] = gq[p.s_off(steps) + i] + cm;
    }
    for k in (1..steps).rev() {
        let s = &lin.sens[k];
        for j in 0..n {
            let at_l: f64 = (0..n).map(|i| s.a[i * n + j] * lambda[k * n + i]).sum();
            lambda[(k - 1) * n + j] = gq[p.s_off(k) + j] + at_l;
        }
    }
    Ok(Step { dz, lambda, mu })
}

/// Minimises `objective` over the control steps from `s0`, starting at `init` (N × m).
pub fn solve_sqp(
    sys: &dyn System,
    s0: &[f64],
    init: &[f64],
    objective: &Objective,
    terminal: &Terminal,
    opts: &SqpOptions,
) -> Result<SqpResult, ExpertError> {
    let (n, m, steps) = (sys.state_dim(), sys.control_dim(), sys.steps());
    let p = Problem {
        sys,
        s0,
        objective,
        terminal,
        n,
        m,
        steps,
        lo: sys.controls().iter().map(|c| c.bounds.lo).collect(),
        hi: sys.controls().iter().map(|c| c.bounds.hi).collect(),
        periodic: sys.controls().iter().map(|c| c.periodic).collect(),
    };
    // Start from the rollout of the (admitted) initial controls: defects zero at iteration 0.
    let mut controls: Vec<f64> = init
        .iter()
        .enumerate()
        .map(|(i, &a)| sys.controls()[i % m].admit(a))
        .collect();
    let traj = opts
        .sim
        .rollout(sys, s0, &controls)
        .map_err(|e| ExpertError::Simulation(format!("initial guess: {e}")))?;
    let mut z = Vec::with_capacity(p.nz());
    z.extend_from_slice(&traj.states[n..]);
    z.append(&mut controls);

    let mut hess = initial_hessian(&p, opts.hessian);
    let mut bfgs_reset = false;
    let mut nu_pen = 1.0;
    let mut lin = p.linearize(&z, opts)?;
    let mut last_step = f64::INFINITY;
    for iter in 0..opts.max_iterations {
        let step = qp_step(&p, &z, &lin, &hess)?;
        let da_max = (0..steps * m)
            .map(|j| step.dz[p.a_off(0) + j].abs())
            .fold(0.0, f64::max);
        let viol = lin
            .defects
            .iter()
            .chain(&lin.term)
            .map(|v| v.abs())
            .fold(0.0, f64::max);
        last_step = da_max;
        if da_max < opts.tolerance && viol < opts.tolerance {
            return Ok(finish(&p, &z, iter, viol, da_max));
        }
        // ℓ1 merit line search (Nocedal & Wright 18.3).
        let mult_max = step
            .lambda
            .iter()
            .chain(&step.mu)
            .map(|v| v.abs())
            .fold(0.0, f64::max);
        let wanted = 1.5 * mult_max + 1e-3;
        nu_pen = match opts.penalty {
            Penalty::Monotone => f64::max(nu_pen, wanted),
            Penalty::Powell => f64::max(wanted, 0.5 * (nu_pen + wanted)),
        };
        let viol1: f64 = lin.defects.iter().chain(&lin.term).map(|v| v.abs()).sum();
        let merit0 = p.objective(&z) + nu_pen * viol1;
        let grad = p.gradient(&z);
        let slope = grad.dot(&step.dz) - nu_pen * viol1;
        let mut alpha = 1.0;
        let mut z_new;
        loop {
            z_new = z.clone();
            for (zi, d) in z_new.iter_mut().zip(step.dz.iter()) {
                *zi += alpha * d;
            }
            wrap_angles(&p, &mut z_new);
            let accept = |zt: &[f64]| match p.violation(zt, opts) {
                Ok(v) => p.objective(zt) + nu_pen * v <= merit0 + 1e-4 * alpha * slope.min(0.0),
                Err(_) => false,
            };
            if accept(&z_new) {
                break;
            }
            // Second-order correction against the Maratos effect: close the defects by
            // re-simulating the node states from the trial controls, then test again.
            if let Some(zc) = (alpha == 1.0).then(|| p.resimulate(&z_new, opts)).flatten() {
                if accept(&zc) {
                    z_new = zc;
                    break;
                }
            }
            alpha *= 0.5;
            if alpha < 1e-8 {
                break;
            }
        }
        if alpha < 1e-8 && opts.hessian == Hessian::Bfgs && !bfgs_reset {
            // A stale quasi-Newton model is the usual cause: restart it once from the initial one.
            bfgs_reset = true;
            hess = initial_hessian(&p, opts.hessian);
            continue;
        }
        if alpha < 1e-8 {
            // No descent along the QP step: near the optimum the merit change of a step this
            // small is below the integration noise. Accept the point when it is feasible and
            // the remaining step is negligible (1e-4 in the controls' units).
            if viol < 1e-8 && da_max < 1e-4 {
                return Ok(finish(&p, &z, iter, viol, da_max));
            }
            return Err(ExpertError::NotConverged(format!(
                "SQP line search failed at iteration {iter} (step {da_max:.2e}, violation {viol:.2e})"
            )));
        }
        let lin_new = p.linearize(&z_new, opts)?;
        if opts.hessian == Hessian::Bfgs {
            let g_old = p.lagrangian_gradient(&z, &lin, &step.lambda, &step.mu);
            let g_new = p.lagrangian_gradient(&z_new, &lin_new, &step.lambda, &step.mu);
            let s = DVector::from_iterator(p.nz(), z_new.iter().zip(&z).map(|(a, b)| a - b));
            // Angles may have wrapped: use the unwrapped step for the update.
            let s = if p.periodic.iter().any(|&x| x) {
                &step.dz * alpha
            } else {
                s
            };
            damped_bfgs(&mut hess, &s, &(g_new - g_old));
        }
        z = z_new;
        lin = lin_new;
    }
    let viol = lin
        .defects
        .iter()
        .chain(&lin.term)
        .map(|v| v.abs())
        .fold(0.0, f64::max);
    if viol < 1e-8 && last_step < 1e-4 {
        return Ok(finish(&p, &z, opts.max_iterations, viol, last_step));
    }
    Err(ExpertError::NotConverged(format!(
        "SQP did not converge in {} iterations (step {last_step:.2e}, violation {viol:.2e})",
        opts.max_iterations
    )))
}

fn initial_hessian(p: &Problem, kind: Hessian) -> DMatrix<f64> {
    let mut hess = p.objective_hessian();
    if kind == Hessian::Bfgs {
        // Scale-free start: the objective's own curvature plus a unit diagonal.
        for i in 0..p.nz() {
            hess[(i, i)] += 1.0;
        }
    }
    hess
}

fn wrap_angles(p: &Problem, z: &mut [f64]) {
    for k in 0..p.steps {
        for i in 0..p.m {
            if p.periodic[i] {
                let j = p.a_off(k) + i;
                z[j] = p.sys.controls()[i].bounds.wrap(z[j]);
            }
        }
    }
}

fn finish(p: &Problem, z: &[f64], iterations: usize, viol: f64, last_step: f64) -> SqpResult {
    let mut controls = z[p.a_off(0)..].to_vec();
    for (j, a) in controls.iter_mut().enumerate() {
        // The active-set solution can sit a rounding error outside a bound.
        *a = p.sys.controls()[j % p.m].admit(*a);
    }
    SqpResult {
        controls,
        iterations,
        constraint_violation: viol,
        last_step,
    }
}

/// Powell's damped BFGS update, which keeps the approximation positive definite.
fn damped_bfgs(h: &mut DMatrix<f64>, s: &DVector<f64>, y: &DVector<f64>) {
    let hs = &*h * s;
    let shs = s.dot(&hs);
    if shs <= 1e-16 {
        return;
    }
    let sy = s.dot(y);
    let theta = if sy >= 0.2 * shs {
        1.0
    } else {
        0.8 * shs / (shs - sy)
    };
    let r = y * theta + &hs * (1.0 - theta);
    let sr = s.dot(&r);
    if sr <= 1e-16 {
        return;
    }
    *h += &r * r.transpose() / sr - &hs * hs.transpose() / shs;
}
