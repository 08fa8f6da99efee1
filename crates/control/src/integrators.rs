//! ODE integrators: adaptive Dormand–Prince 5(4) with error control, fixed-step RK4 and Euler.
//!
//! All integrators work on `&mut [f64]` state slices and a right-hand side closure
//! `f(t, y, dydt)`, and keep their stage buffers in a reusable [`Workspace`] so that the hot
//! loop (rollouts inside rewards and SQP iterations) never allocates.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why an integration stopped before reaching its end time.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum IntegrationError {
    /// A state or derivative became NaN or infinite.
    #[error("the state became non-finite (NaN or infinite) at t = {t:.6} s")]
    NonFinite { t: f64 },
    /// The state norm passed the divergence limit.
    #[error("the state diverged at t = {t:.6} s (|state| = {norm:.3e} > {limit:.1e})")]
    Diverged { t: f64, norm: f64, limit: f64 },
    /// The step size fell below the minimum: the problem is too stiff or singular here.
    #[error("the step size fell below {h_min:.1e} s at t = {t:.6} s (stiff or singular dynamics)")]
    StepSizeUnderflow { t: f64, h_min: f64 },
    /// More steps than allowed were taken.
    #[error("more than {max_steps} steps were needed to reach t = {t_end:.6} s")]
    TooManySteps { max_steps: usize, t_end: f64 },
}

/// Which integrator a rollout uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Adaptive Dormand–Prince 5(4) with error control (the default everywhere).
    #[default]
    Rk45,
    /// Classic fourth-order Runge–Kutta with a fixed number of substeps per interval.
    Rk4,
    /// Explicit Euler with a fixed number of substeps per interval.
    Euler,
}

/// Accuracy and safety settings for integration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tolerances {
    /// Relative tolerance of the local error estimate (RK45).
    pub rtol: f64,
    /// Absolute tolerance of the local error estimate (RK45).
    pub atol: f64,
    /// Smallest step allowed before giving up, s (RK45).
    pub h_min: f64,
    /// Most steps allowed in one call (RK45), or substeps per interval (RK4, Euler).
    pub max_steps: usize,
    /// Substeps per integration interval for the fixed-step methods.
    pub fixed_substeps: usize,
    /// Any state component beyond this magnitude counts as divergence.
    pub divergence_limit: f64,
}

impl Default for Tolerances {
    /// DESIGN.md §3: rtol 1e-8, atol 1e-10.
    fn default() -> Self {
        Self {
            rtol: 1e-8,
            atol: 1e-10,
            h_min: 1e-12,
            max_steps: 100_000,
            fixed_substeps: 50,
            divergence_limit: 1e6,
        }
    }
}

/// Counters of one integration call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    pub accepted: usize,
    pub rejected: usize,
    pub rhs_evals: usize,
}

impl Stats {
    fn add(&mut self, other: Stats) {
        self.accepted += other.accepted;
        self.rejected += other.rejected;
        self.rhs_evals += other.rhs_evals;
    }
}

/// Reusable stage buffers for a state of fixed dimension.
#[derive(Debug, Clone)]
pub struct Workspace {
    dim: usize,
    k: [Vec<f64>; 7],
    y_stage: Vec<f64>,
    y_new: Vec<f64>,
    /// Step size proposed by the last accepted RK45 step; carried into the next call.
    pub h_next: Option<f64>,
}

impl Workspace {
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            k: std::array::from_fn(|_| vec![0.0; dim]),
            y_stage: vec![0.0; dim],
            y_new: vec![0.0; dim],
            h_next: None,
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
}

// Dormand & Prince (1980), "A family of embedded Runge-Kutta formulae"; Hairer, Nørsett &
// Wanner, Solving ODEs I, Table 5.2 (DOPRI5). Row i holds a_{i,j}.
const C: [f64; 7] = [0.0, 1.0 / 5.0, 3.0 / 10.0, 4.0 / 5.0, 8.0 / 9.0, 1.0, 1.0];
const A: [[f64; 6]; 7] = [
    [0.0; 6],
    [1.0 / 5.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [3.0 / 40.0, 9.0 / 40.0, 0.0, 0.0, 0.0, 0.0],
    [44.0 / 45.0, -56.0 / 15.0, 32.0 / 9.0, 0.0, 0.0, 0.0],
    [
        19372.0 / 6561.0,
        -25360.0 / 2187.0,
        64448.0 / 6561.0,
        -212.0 / 729.0,
        0.0,
        0.0,
    ],
    [
        9017.0 / 3168.0,
        -355.0 / 33.0,
        46732.0 / 5247.0,
        49.0 / 176.0,
        -5103.0 / 18656.0,
        0.0,
    ],
    [
        35.0 / 384.0,
        0.0,
        500.0 / 1113.0,
        125.0 / 192.0,
        -2187.0 / 6784.0,
        11.0 / 84.0,
    ],
];
/// b5 − b4: the weights of the embedded error estimate (b5 is the last row of A: FSAL).
const E: [f64; 7] = [
    71.0 / 57600.0,
    0.0,
    -71.0 / 16695.0,
    71.0 / 1920.0,
    -17253.0 / 339200.0,
    22.0 / 525.0,
    -1.0 / 40.0,
];

fn check_state(t: f64, y: &[f64], limit: f64) -> Result<(), IntegrationError> {
    let mut norm = 0.0f64;
    for &v in y {
        if !v.is_finite() {
            return Err(IntegrationError::NonFinite { t });
        }
        norm = norm.max(v.abs());
    }
    if norm > limit {
        return Err(IntegrationError::Diverged { t, norm, limit });
    }
    Ok(())
}

/// One Dormand–Prince step of size `h` from (t, y) with k[0] = f(t, y) already set.
/// Writes the 5th-order solution to `ws.y_new`, k[6] = f(t + h, y_new) (FSAL), and returns the
/// scaled RMS error norm of Hairer et al. (II.4.11).
fn dopri5_step<F>(f: &mut F, t: f64, h: f64, y: &[f64], ws: &mut Workspace, tol: &Tolerances) -> f64
where
    F: FnMut(f64, &[f64], &mut [f64]),
{
    let n = ws.dim;
    for s in 1..7 {
        for i in 0..n {
            let mut acc = 0.0;
            for (j, a) in A[s].iter().enumerate().take(s) {
                acc += a * ws.k[j][i];
            }
            ws.y_stage[i] = y[i] + h * acc;
        }
        f(t + C[s] * h, &ws.y_stage, &mut ws.k[s]);
    }
    // The stage-7 argument is the 5th-order solution itself.
    ws.y_new.copy_from_slice(&ws.y_stage);
    let mut sum = 0.0;
    for i in 0..n {
        let mut err = 0.0;
        for (s, e) in E.iter().enumerate() {
            err += e * ws.k[s][i];
        }
        err *= h;
        let scale = tol.atol + tol.rtol * y[i].abs().max(ws.y_new[i].abs());
        sum += (err / scale) * (err / scale);
    }
    (sum / n as f64).sqrt()
}

/// Hairer's starting step-size heuristic (Solving ODEs I, II.4, "Automatic step size
/// control", algorithm for h_0), with k[0] = f(t0, y0) already set.
fn initial_step<F>(
    f: &mut F,
    t0: f64,
    y0: &[f64],
    span: f64,
    ws: &mut Workspace,
    tol: &Tolerances,
) -> f64
where
    F: FnMut(f64, &[f64], &mut [f64]),
{
    let n = ws.dim as f64;
    let mut d0 = 0.0;
    let mut d1 = 0.0;
    for (y, k) in y0.iter().zip(&ws.k[0]) {
        let sc = tol.atol + tol.rtol * y.abs();
        d0 += (y / sc).powi(2);
        d1 += (k / sc).powi(2);
    }
    let (d0, d1) = ((d0 / n).sqrt(), (d1 / n).sqrt());
    let h0 = if d0 < 1e-5 || d1 < 1e-5 {
        1e-6
    } else {
        0.01 * d0 / d1
    };
    let h0 = h0.min(span);
    for i in 0..ws.dim {
        ws.y_stage[i] = y0[i] + h0 * ws.k[0][i];
    }
    let (k0, rest) = ws.k.split_at_mut(1);
    f(t0 + h0, &ws.y_stage, &mut rest[0]);
    let mut d2 = 0.0;
    for i in 0..ws.dim {
        let sc = tol.atol + tol.rtol * y0[i].abs();
        d2 += ((rest[0][i] - k0[0][i]) / sc).powi(2);
    }
    let d2 = (d2 / n).sqrt() / h0;
    let h1 = if d1.max(d2) <= 1e-15 {
        (h0 * 1e-3).max(1e-6)
    } else {
        (0.01 / d1.max(d2)).powf(1.0 / 5.0)
    };
    (100.0 * h0).min(h1).min(span)
}

/// Integrates y' = f(t, y) from `t0` to `t1` in place with adaptive Dormand–Prince 5(4).
///
/// The last step is shortened to land exactly on `t1`. `observe(t, y, dydt)` is called at `t0`
/// and after every accepted step (for dense trajectories); pass `|_, _, _| {}` when not needed.
/// The proposed next step size is kept in `ws.h_next` so consecutive intervals start well.
pub fn dopri5<F, O>(
    mut f: F,
    t0: f64,
    t1: f64,
    y: &mut [f64],
    ws: &mut Workspace,
    tol: &Tolerances,
    mut observe: O,
) -> Result<Stats, IntegrationError>
where
    F: FnMut(f64, &[f64], &mut [f64]),
    O: FnMut(f64, &[f64], &[f64]),
{
    assert_eq!(
        y.len(),
        ws.dim,
        "state length must match the workspace dimension"
    );
    let mut stats = Stats::default();
    check_state(t0, y, tol.divergence_limit)?;
    let span = t1 - t0;
    if span <= 0.0 {
        return Ok(stats);
    }
    f(t0, y, &mut ws.k[0]);
    stats.rhs_evals += 1;
    check_state(t0, &ws.k[0], f64::INFINITY)?;
    observe(t0, y, &ws.k[0]);
    let mut h = match ws.h_next {
        Some(h) if h.is_finite() && h > 0.0 => h.min(span),
        _ => {
            stats.rhs_evals += 1;
            initial_step(&mut f, t0, y, span, ws, tol)
        }
    };
    let mut t = t0;
    // Step-size controller: Hairer's safety factor 0.9 with growth limited to [0.2, 10].
    let (safety, fac_min, fac_max) = (0.9, 0.2, 10.0);
    let mut last_rejected = false;
    loop {
        if stats.accepted + stats.rejected >= tol.max_steps {
            return Err(IntegrationError::TooManySteps {
                max_steps: tol.max_steps,
                t_end: t1,
            });
        }
        let remaining = t1 - t;
        // Land exactly on t1; also avoid leaving a sliver much smaller than the step.
        let landing = h >= remaining * (1.0 - 1e-12) || remaining - h < 1e-3 * h;
        let h_try = if landing { remaining } else { h };
        let err = dopri5_step(&mut f, t, h_try, y, ws, tol);
        stats.rhs_evals += 6;
        if !err.is_finite() {
            // A NaN stage: shrink hard and retry; if the step is already tiny, report it.
            if h_try < tol.h_min {
                return Err(IntegrationError::NonFinite { t });
            }
            h = h_try * fac_min;
            stats.rejected += 1;
            last_rejected = true;
            continue;
        }
        if err <= 1.0 {
            t = if landing { t1 } else { t + h_try };
            y.copy_from_slice(&ws.y_new);
            ws.k.swap(0, 6);
            stats.accepted += 1;
            check_state(t, y, tol.divergence_limit)?;
            observe(t, y, &ws.k[0]);
            let mut fac = safety * err.max(1e-10).powf(-0.2);
            fac = fac.clamp(fac_min, fac_max);
            if last_rejected {
                fac = fac.min(1.0);
            }
            last_rejected = false;
            // A landing step shortened to hit t1 says little about the step the dynamics allow:
            // keep the earlier proposal for the next interval then.
            if !(landing && h_try < h) {
                h = h_try * fac;
            }
            if landing {
                ws.h_next = Some(h);
                return Ok(stats);
            }
        } else {
            let fac = (safety * err.powf(-0.2)).clamp(fac_min, 1.0);
            h = h_try * fac;
            stats.rejected += 1;
            last_rejected = true;
            if h < tol.h_min {
                return Err(IntegrationError::StepSizeUnderflow {
                    t,
                    h_min: tol.h_min,
                });
            }
        }
    }
}

/// Integrates from `t0` to `t1` with `substeps` classic RK4 steps.
#[allow(clippy::too_many_arguments)]
pub fn rk4<F, O>(
    mut f: F,
    t0: f64,
    t1: f64,
    substeps: usize,
    y: &mut [f64],
    ws: &mut Workspace,
    tol: &Tolerances,
    mut observe: O,
) -> Result<Stats, IntegrationError>
where
    F: FnMut(f64, &[f64], &mut [f64]),
    O: FnMut(f64, &[f64], &[f64]),
{
    let n = ws.dim;
    let substeps = substeps.max(1);
    let h = (t1 - t0) / substeps as f64;
    let mut stats = Stats::default();
    check_state(t0, y, tol.divergence_limit)?;
    for step in 0..substeps {
        let t = t0 + step as f64 * h;
        let [k1, k2, k3, k4, ..] = &mut ws.k;
        f(t, y, k1);
        if step == 0 {
            observe(t, y, k1);
        }
        for i in 0..n {
            ws.y_stage[i] = y[i] + 0.5 * h * k1[i];
        }
        f(t + 0.5 * h, &ws.y_stage, k2);
        for i in 0..n {
            ws.y_stage[i] = y[i] + 0.5 * h * k2[i];
        }
        f(t + 0.5 * h, &ws.y_stage, k3);
        for i in 0..n {
            ws.y_stage[i] = y[i] + h * k3[i];
        }
        f(t + h, &ws.y_stage, k4);
        for i in 0..n {
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        stats.rhs_evals += 4;
        stats.accepted += 1;
        let t_next = if step + 1 == substeps { t1 } else { t + h };
        check_state(t_next, y, tol.divergence_limit)?;
        f(t_next, y, &mut ws.k[4]);
        observe(t_next, y, &ws.k[4]);
    }
    Ok(stats)
}

/// Integrates from `t0` to `t1` with `substeps` explicit Euler steps.
#[allow(clippy::too_many_arguments)]
pub fn euler<F, O>(
    mut f: F,
    t0: f64,
    t1: f64,
    substeps: usize,
    y: &mut [f64],
    ws: &mut Workspace,
    tol: &Tolerances,
    mut observe: O,
) -> Result<Stats, IntegrationError>
where
    F: FnMut(f64, &[f64], &mut [f64]),
    O: FnMut(f64, &[f64], &[f64]),
{
    let substeps = substeps.max(1);
    let h = (t1 - t0) / substeps as f64;
    let mut stats = Stats::default();
    check_state(t0, y, tol.divergence_limit)?;
    for step in 0..substeps {
        let t = t0 + step as f64 * h;
        f(t, y, &mut ws.k[0]);
        if step == 0 {
            observe(t, y, &ws.k[0]);
        }
        for (yi, ki) in y.iter_mut().zip(&ws.k[0]) {
            *yi += h * ki;
        }
        stats.rhs_evals += 1;
        stats.accepted += 1;
        let t_next = if step + 1 == substeps { t1 } else { t + h };
        check_state(t_next, y, tol.divergence_limit)?;
        f(t_next, y, &mut ws.k[1]);
        observe(t_next, y, &ws.k[1]);
    }
    Ok(stats)
}

/// Integrates from `t0` to `t1` with the chosen method.
#[allow(clippy::too_many_arguments)]
pub fn integrate<F, O>(
    method: Method,
    f: F,
    t0: f64,
    t1: f64,
    y: &mut [f64],
    ws: &mut Workspace,
    tol: &Tolerances,
    observe: O,
) -> Result<Stats, IntegrationError>
where
    F: FnMut(f64, &[f64], &mut [f64]),
    O: FnMut(f64, &[f64], &[f64]),
{
    match method {
        Method::Rk45 => dopri5(f, t0, t1, y, ws, tol, observe),
        Method::Rk4 => rk4(f, t0, t1, tol.fixed_substeps, y, ws, tol, observe),
        Method::Euler => euler(f, t0, t1, tol.fixed_substeps, y, ws, tol, observe),
    }
}

/// Accumulates integration counters over several calls.
pub fn accumulate(total: &mut Stats, part: Stats) {
    total.add(part);
}

#[cfg(test)]
mod tests;
