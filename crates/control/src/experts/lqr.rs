//! Finite-horizon discrete LQR on the exact zero-order-hold discretisation.
//!
//! The continuous linearisation ṡ = A s + B a at the target is discretised exactly:
//! exp([A B; 0 0]·Δt) = [A_d B_d; 0 I] (Van Loan 1978). The backward Riccati recursion
//! (Anderson & Moore, Optimal Control: Linear Quadratic Methods, §2.3)
//!   P_N = Qf,  K_k = (R + B_dᵀ P_{k+1} B_d)⁻¹ B_dᵀ P_{k+1} A_d,  P_k = Q + A_dᵀ P_{k+1} (A_d − B_d K_k)
//! gives the optimal J = e_0ᵀ P_0 e_0 of DESIGN.md §3 for the linear system.

use nalgebra::DMatrix;

use crate::cost::CostWeights;
use crate::system::System;

/// The exact ZOH discretisation (A_d, B_d) of the linearisation of `sys` at (s_ref, a_ref).
pub fn zoh_discretization(
    sys: &dyn System,
    s_ref: &[f64],
    a_ref: &[f64],
    t: f64,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let (n, m) = (sys.state_dim(), sys.control_dim());
    let mut fs = vec![0.0; n * n];
    let mut fa = vec![0.0; n * m];
    sys.jacobians(t, s_ref, a_ref, &mut fs, &mut fa);
    let dt = sys.step_s();
    let mut aug = DMatrix::zeros(n + m, n + m);
    for i in 0..n {
        for j in 0..n {
            aug[(i, j)] = fs[i * n + j] * dt;
        }
        for j in 0..m {
            aug[(i, n + j)] = fa[i * m + j] * dt;
        }
    }
    let e = aug.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, m)).into_owned(),
    )
}

/// Time-varying gains K_0 … K_{N−1} and the cost-to-go matrices P_0 … P_N.
#[derive(Debug, Clone, PartialEq)]
pub struct RiccatiSolution {
    pub gains: Vec<DMatrix<f64>>,
    pub cost_to_go: Vec<DMatrix<f64>>,
}

/// One backward Riccati step: (K_k, P_k) from P_{k+1}.
pub fn riccati_step(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p_next: &DMatrix<f64>,
) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let btp = b.transpose() * p_next;
    let s = r + &btp * b;
    let k = s.cholesky()?.solve(&(&btp * a));
    let p = q + a.transpose() * p_next * (a - b * &k);
    // Symmetrise against rounding drift.
    let p = (&p + p.transpose()) * 0.5;
    Some((k, p))
}

/// The finite-horizon discrete LQR for `steps` steps.
pub fn dlqr(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    w: &CostWeights,
    steps: usize,
) -> Option<RiccatiSolution> {
    let q = DMatrix::from_diagonal(&w.q.clone().into());
    let r = DMatrix::from_diagonal(&w.r.clone().into());
    let mut p = DMatrix::from_diagonal(&w.qf.clone().into());
    let mut gains = Vec::with_capacity(steps);
    let mut cost_to_go = vec![p.clone()];
    for _ in 0..steps {
        let (k, p_prev) = riccati_step(a, b, &q, &r, &p)?;
        gains.push(k);
        cost_to_go.push(p_prev.clone());
        p = p_prev;
    }
    gains.reverse();
    cost_to_go.reverse();
    Some(RiccatiSolution { gains, cost_to_go })
}
