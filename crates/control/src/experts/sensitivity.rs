//! One zero-order-hold step together with its sensitivities, by the variational equations.
//!
//! For ṡ = f(t, s, a) over [t0, t1] with a held: Φ = ∂s(t1)/∂s(t0) and Ψ = ∂s(t1)/∂a obey
//! Φ̇ = f_s Φ, Φ(t0) = I and Ψ̇ = f_s Ψ + f_a, Ψ(t0) = 0 (Hairer et al., Solving ODEs I, I.14).
//! Integrating them with the state gives exact (to tolerance) derivatives for the SQP, which
//! finite differences through an adaptive integrator cannot.

use crate::integrators::{dopri5, IntegrationError, Tolerances, Workspace};
use crate::system::System;

/// The end state of one step and its Jacobians (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct StepSensitivity {
    /// s(t1), n values.
    pub end: Vec<f64>,
    /// ∂s(t1)/∂s(t0), n × n.
    pub a: Vec<f64>,
    /// ∂s(t1)/∂a, n × m.
    pub b: Vec<f64>,
}

/// Integrates one step from `s0` with control `a` held on [t0, t1] and returns its sensitivities.
pub fn step_sensitivity(
    sys: &dyn System,
    t0: f64,
    t1: f64,
    s0: &[f64],
    a: &[f64],
    tol: &Tolerances,
) -> Result<StepSensitivity, IntegrationError> {
    let (n, m) = (s0.len(), a.len());
    let dim = n + n * n + n * m;
    let mut y = vec![0.0; dim];
    y[..n].copy_from_slice(s0);
    for i in 0..n {
        y[n + i * n + i] = 1.0;
    }
    let mut fs = vec![0.0; n * n];
    let mut fa = vec![0.0; n * m];
    let mut ws = Workspace::new(dim);
    dopri5(
        |t, y, dy| {
            let (s, rest) = y.split_at(n);
            let (phi, psi) = rest.split_at(n * n);
            sys.dynamics(t, s, a, &mut dy[..n]);
            sys.jacobians(t, s, a, &mut fs, &mut fa);
            let (dphi, dpsi) = dy[n..].split_at_mut(n * n);
            for i in 0..n {
                for j in 0..n {
                    let mut acc = 0.0;
                    for k in 0..n {
                        acc += fs[i * n + k] * phi[k * n + j];
                    }
                    dphi[i * n + j] = acc;
                }
                for j in 0..m {
                    let mut acc = fa[i * m + j];
                    for k in 0..n {
                        acc += fs[i * n + k] * psi[k * m + j];
                    }
                    dpsi[i * m + j] = acc;
                }
            }
        },
        t0,
        t1,
        &mut y,
        &mut ws,
        tol,
        |_, _, _| {},
    )?;
    Ok(StepSensitivity {
        end: y[..n].to_vec(),
        a: y[n..n + n * n].to_vec(),
        b: y[n + n * n..].to_vec(),
    })
}
