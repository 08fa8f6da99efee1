//! Pontryagin boundary-value problems solved by shooting: Newton on the initial costates,
//! integrating state and costate together (Bryson & Ho, Applied Optimal Control, §2.5 and
//! ch. 7; Kirk, Optimal Control Theory, §5.3).

use super::error::ExpertError;
use crate::cost::CostWeights;
use crate::integrators::{dopri5, Tolerances, Workspace};
use crate::system::System;
use crate::systems::{Detumbling, OrbitRaising};

/// A converged shooting solution.
#[derive(Debug, Clone, PartialEq)]
pub struct PmpSolution {
    /// λ(0) found by Newton.
    pub costate0: Vec<f64>,
    /// Largest boundary residual at the solution.
    pub residual: f64,
    /// s(T) of the continuous optimal trajectory.
    pub final_state: Vec<f64>,
    /// The continuous control averaged over each of the N steps (row-major N × m), the
    /// starting point of the discrete polish.
    pub zoh_controls: Vec<f64>,
    pub newton_iterations: usize,
}

/// Tight tolerances for the shooting integrations: the boundary residual must reach 1e-8.
fn shooting_tolerances() -> Tolerances {
    Tolerances {
        rtol: 1e-12,
        atol: 1e-14,
        ..Tolerances::default()
    }
}

/// Damped Newton on r(x) = 0 with a forward-difference Jacobian and backtracking on ‖r‖.
fn newton<F>(
    mut residual: F,
    x0: &[f64],
    tol: f64,
    max_iter: usize,
) -> Result<(Vec<f64>, f64, usize), ExpertError>
where
    F: FnMut(&[f64]) -> Result<Vec<f64>, ExpertError>,
{
    let n = x0.len();
    let mut x = x0.to_vec();
    let mut r = residual(&x)?;
    let norm = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>().sqrt();
    for iter in 0..max_iter {
        let rn = norm(&r);
        if rn < tol {
            return Ok((x, r.iter().map(|v| v.abs()).fold(0.0, f64::max), iter));
        }
        let mut jac = nalgebra::DMatrix::zeros(r.len(), n);
        for j in 0..n {
            let h = 1e-7 * (1.0 + x[j].abs());
            let mut xp = x.clone();
            xp[j] += h;
            let rp = residual(&xp)?;
            for i in 0..r.len() {
                jac[(i, j)] = (rp[i] - r[i]) / h;
            }
        }
        let rhs = nalgebra::DVector::from_iterator(r.len(), r.iter().map(|v| -v));
        let dx = jac
            .lu()
            .solve(&rhs)
            .ok_or_else(|| ExpertError::NotConverged("shooting Jacobian is singular".into()))?;
        let mut alpha = 1.0;
        loop {
            let xn: Vec<f64> = x
                .iter()
                .zip(dx.iter())
                .map(|(a, d)| a + alpha * d)
                .collect();
            if let Ok(rn_new) = residual(&xn) {
                if norm(&rn_new) < (1.0 - 1e-4 * alpha) * rn || alpha < 1e-6 {
                    x = xn;
                    r = rn_new;
                    break;
                }
            }
            alpha *= 0.5;
            if alpha < 1e-6 {
                return Err(ExpertError::NotConverged(format!(
                    "shooting Newton stalled at iteration {iter} with residual {rn:.3e}"
                )));
            }
        }
    }
    let rn = norm(&r);
    if rn < tol {
        Ok((x, r.iter().map(|v| v.abs()).fold(0.0, f64::max), max_iter))
    } else {
        Err(ExpertError::NotConverged(format!(
            "shooting did not converge in {max_iter} iterations (residual {rn:.3e})"
        )))
    }
}

// ---------------------------------------------------------------------------------------------
// Detumbling: min ∫ (ωᵀQω + uᵀRu) dt subject to Jω̇ = −ω×(Jω) + u, |u_i| ≤ u_max, ω(T) = 0.
// H = ωᵀQω + uᵀRu + λᵀf. Minimising H over the box gives u_i = clip(−λ_i / (2 R_i J_i)),
// exact because H is separable and convex in each u_i; λ̇ = −(2Qω + f_ωᵀλ).

fn detumbling_control(sys: &Detumbling, w: &CostWeights, lambda: &[f64], u: &mut [f64]) {
    let j = sys.params.inertia_kg_m2;
    let lim = sys.params.torque_limit_n_m;
    for i in 0..3 {
        u[i] = (-lambda[i] / (2.0 * w.r[i] * j[i])).clamp(-lim, lim);
    }
}

/// Integrates [ω, λ, ∫u] from λ(0); returns the augmented end state and per-step control sums.
fn detumbling_flow(
    sys: &Detumbling,
    w: &CostWeights,
    s0: &[f64],
    lambda0: &[f64],
) -> Result<(Vec<f64>, Vec<f64>), ExpertError> {
    let steps = sys.steps();
    let dt = sys.step_s();
    let tol = shooting_tolerances();
    let mut y = vec![0.0; 9];
    y[..3].copy_from_slice(s0);
    y[3..6].copy_from_slice(lambda0);
    let mut ws = Workspace::new(9);
    let mut averages = Vec::with_capacity(steps * 3);
    let (mut fs, mut fa) = ([0.0; 9], [0.0; 9]);
    for k in 0..steps {
        y[6..9].fill(0.0);
        dopri5(
            |t, y, dy| {
                let (om, lam) = (&y[..3], &y[3..6]);
                let mut u = [0.0; 3];
                detumbling_control(sys, w, lam, &mut u);
                sys.dynamics(t, om, &u, &mut dy[..3]);
                sys.jacobians(t, om, &u, &mut fs, &mut fa);
                for i in 0..3 {
                    let ft_l: f64 = (0..3).map(|r| fs[r * 3 + i] * lam[r]).sum();
                    dy[3 + i] = -(2.0 * w.q[i] * om[i] + ft_l);
                }
                dy[6..9].copy_from_slice(&u);
            },
            k as f64 * dt,
            (k + 1) as f64 * dt,
            &mut y,
            &mut ws,
            &tol,
            |_, _, _| {},
        )
        .map_err(|e| ExpertError::Simulation(format!("detumbling costate flow: {e}")))?;
        averages.extend(y[6..9].iter().map(|v| v / dt));
    }
    Ok((y, averages))
}

/// Solves the detumbling BVP with the hard terminal condition ω(T) = 0.
pub fn detumbling_pmp(
    sys: &Detumbling,
    s0: &[f64],
    w: &CostWeights,
) -> Result<PmpSolution, ExpertError> {
    // Initial guess: each axis decoupled and unsaturated, J_i ω̇ = u, which is linear with
    // ω(t) = ω0 (cosh kt − coth(kT) sinh kt), k = √(q / (r J²)), λ(0) = 2 r J² k ω0 coth(kT).
    let t_end = sys.horizon_s();
    let j = sys.params.inertia_kg_m2;
    let guess: Vec<f64> = (0..3)
        .map(|i| {
            let k = (w.q[i] / (w.r[i] * j[i] * j[i])).sqrt();
            2.0 * w.r[i] * j[i] * j[i] * k * s0[i] / (k * t_end).tanh()
        })
        .collect();
    let (lambda0, residual, iters) = newton(
        |l| detumbling_flow(sys, w, s0, l).map(|(y, _)| y[..3].to_vec()),
        &guess,
        1e-10,
        60,
    )?;
    let (y, zoh) = detumbling_flow(sys, w, s0, &lambda0)?;
    Ok(PmpSolution {
        costate0: lambda0,
        residual,
        final_state: y[..3].to_vec(),
        zoh_controls: zoh,
        newton_iterations: iters,
    })
}

// ---------------------------------------------------------------------------------------------
// Orbit raising (Bryson & Ho §2.5): maximise r(T) with u_r(T) = 0, v(T) = √(μ/r(T)).
// H = λᵀf is maximised by (cos φ, sin φ) = (λ_v, λ_u)/‖(λ_u, λ_v)‖, so the steering is a unit
// vector and never a free angle. λ̇ = −f_sᵀλ. The costate equations are homogeneous in λ,
// so λ(0) = (a, b, 1) leaves two unknowns for the two circularity conditions; the
// transversality condition λ_r(T) − λ_v(T)√μ/(2 r^{3/2}) > 0 then fixes the (positive) scale.

fn orbit_flow(
    sys: &OrbitRaising,
    s0: &[f64],
    lambda0: &[f64],
    tol: &Tolerances,
) -> Result<(Vec<f64>, Vec<f64>), ExpertError> {
    let steps = sys.steps();
    let dt = sys.step_s();
    let mut y = vec![0.0; 8];
    y[..3].copy_from_slice(s0);
    y[3..6].copy_from_slice(lambda0);
    let mut ws = Workspace::new(8);
    let mut angles = Vec::with_capacity(steps);
    let (mut fs, mut fa) = ([0.0; 9], [0.0; 3]);
    for k in 0..steps {
        y[6] = 0.0;
        y[7] = 0.0;
        dopri5(
            |t, y, dy| {
                let (s, lam) = (&y[..3], &y[3..6]);
                let norm = lam[1].hypot(lam[2]).max(1e-300);
                let (c, sn) = (lam[2] / norm, lam[1] / norm);
                sys.dynamics_dir(t, s, c, sn, &mut dy[..3]);
                sys.jacobians(t, s, &[sn.atan2(c)], &mut fs, &mut fa);
                for i in 0..3 {
                    dy[3 + i] = -(0..3).map(|r| fs[r * 3 + i] * lam[r]).sum::<f64>();
                }
                dy[6] = c;
                dy[7] = sn;
            },
            k as f64 * dt,
            (k + 1) as f64 * dt,
            &mut y,
            &mut ws,
            tol,
            |_, _, _| {},
        )
        .map_err(|e| ExpertError::Simulation(format!("orbit costate flow: {e}")))?;
        // The angle of the mean thrust direction over the step, wrapped to [0, 2π).
        angles.push(sys.controls()[0].bounds.wrap(y[7].atan2(y[6])));
    }
    Ok((y, angles))
}

fn orbit_residual(sys: &OrbitRaising, y: &[f64]) -> Vec<f64> {
    let mu = sys.params.mu;
    vec![y[1], y[2] - (mu / y[0]).sqrt()]
}

/// Solves the continuous maximum-radius transfer from `s0` over the system's horizon.
pub fn orbit_pmp(sys: &OrbitRaising, s0: &[f64]) -> Result<PmpSolution, ExpertError> {
    let coarse = Tolerances {
        rtol: 1e-6,
        atol: 1e-9,
        ..Tolerances::default()
    };
    let fine = shooting_tolerances();
    let solve = |start: &[f64]| {
        newton(
            |x| {
                orbit_flow(sys, s0, &[x[0], x[1], 1.0], &fine).map(|(y, _)| orbit_residual(sys, &y))
            },
            start,
            1e-10,
            60,
        )
    };
    // Starts near the nominal circular orbit have costates close to the nominal transfer's:
    // Newton from those first, the grid search only when that fails. The nominal costates are
    // a pure function of the parameters, so the result does not depend on the order of solves.
    if s0 != NOMINAL_START {
        if let Some(warm) = nominal_costates(sys) {
            if let Ok(sol) =
                solve(&warm).and_then(|(ab, res, it)| orbit_finish(sys, s0, &ab, res, it, &fine))
            {
                return Ok(sol);
            }
        }
    }
    // Coarse grid over (λ_r/λ_v, tan φ0) for a starting point inside Newton's basin.
    let mut best: Option<(f64, [f64; 2])> = None;
    for ia in 0..13 {
        let a = -3.0 + 0.5 * ia as f64;
        for ib in 0..9 {
            let b = (0.05 + 0.17 * ib as f64).tan();
            if let Ok((y, _)) = orbit_flow(sys, s0, &[a, b, 1.0], &coarse) {
                let r = orbit_residual(sys, &y);
                let norm = r[0].hypot(r[1]);
                if best.is_none_or(|(bn, _)| norm < bn) {
                    best = Some((norm, [a, b]));
                }
            }
        }
    }
    let (_, start) = best.ok_or_else(|| {
        ExpertError::Simulation("no orbit costate guess could be integrated".into())
    })?;
    let (ab, residual, iters) = solve(&start)?;
    orbit_finish(sys, s0, &ab, residual, iters, &fine)
}

/// The classic start: the circular orbit of radius 1.
const NOMINAL_START: [f64; 3] = [1.0, 0.0, 1.0];

/// (λ_r/λ_v, λ_u/λ_v) at t = 0 of the transfer from [`NOMINAL_START`], per parameter set.
static NOMINAL_COSTATES: std::sync::Mutex<Vec<(String, Option<[f64; 2]>)>> =
    std::sync::Mutex::new(Vec::new());

fn nominal_costates(sys: &OrbitRaising) -> Option<[f64; 2]> {
    let key = format!("{:?}", sys.params);
    let mut cache = NOMINAL_COSTATES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, ab)) = cache.iter().find(|(k, _)| *k == key) {
        return *ab;
    }
    let ab = orbit_pmp(sys, &NOMINAL_START)
        .ok()
        .map(|p| [p.costate0[0], p.costate0[1]]);
    cache.push((key, ab));
    ab
}

/// Checks the transversality sign of a converged shooting solution and packages it.
fn orbit_finish(
    sys: &OrbitRaising,
    s0: &[f64],
    ab: &[f64],
    residual: f64,
    iters: usize,
    fine: &Tolerances,
) -> Result<PmpSolution, ExpertError> {
    let lambda0 = vec![ab[0], ab[1], 1.0];
    let (y, angles) = orbit_flow(sys, s0, &lambda0, fine)?;
    let scale = y[3] - y[5] * sys.params.mu.sqrt() / (2.0 * y[0].powf(1.5));
    if scale <= 0.0 {
        return Err(ExpertError::NotConverged(
            "orbit shooting converged to a minimum-radius extremal (transversality sign)".into(),
        ));
    }
    Ok(PmpSolution {
        costate0: lambda0,
        residual,
        final_state: y[..3].to_vec(),
        zoh_controls: angles,
        newton_iterations: iters,
    })
}
