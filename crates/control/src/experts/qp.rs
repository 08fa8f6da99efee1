//! Dense convex quadratic programs with equality constraints and box bounds:
//!
//!   min ½ xᵀHx + gᵀx   s.t.   E x = e,   lo ≤ x ≤ hi,
//!
//! solved by the primal-dual active-set method (Hintermüller, Ito & Kunisch 2002, "The
//! primal-dual active set strategy as a semismooth Newton method"): guess the active bounds
//! from x + z/c, solve the equality-constrained KKT system on the free variables, repeat
//! until the active set no longer changes. The SQP's subproblems have at most 30 variables.

use nalgebra::{DMatrix, DVector};
use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum QpError {
    #[error(
        "the QP's KKT system is singular (constraints dependent or infeasible with these bounds)"
    )]
    Singular,
    #[error("the active-set iteration did not settle in {0} iterations")]
    NoConvergence(usize),
}

/// The solution with its multipliers: λ for E x = e, z for the bounds (z > 0 at an upper bound,
/// z < 0 at a lower one), so that H x + g + Eᵀλ + z = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct QpSolution {
    pub x: DVector<f64>,
    pub lambda: DVector<f64>,
    pub z: DVector<f64>,
    pub iterations: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Bound {
    Free,
    Lower,
    Upper,
}

/// Solves the QP; `h` must be positive definite on the null space of the active constraints.
pub fn solve_qp(
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    e_mat: &DMatrix<f64>,
    e_rhs: &DVector<f64>,
    lo: &[f64],
    hi: &[f64],
) -> Result<QpSolution, QpError> {
    let n = g.len();
    let p = e_rhs.len();
    let mut state = vec![Bound::Free; n];
    let mut x = DVector::zeros(n);
    let mut z = DVector::zeros(n);
    let mut lambda = DVector::zeros(p);
    let max_iter = 8 * n + 20;
    for iter in 0..max_iter {
        let free: Vec<usize> = (0..n).filter(|&i| state[i] == Bound::Free).collect();
        for i in 0..n {
            match state[i] {
                Bound::Lower => x[i] = lo[i],
                Bound::Upper => x[i] = hi[i],
                Bound::Free => {}
            }
        }
        // KKT on the free variables: [H_FF E_Fᵀ; E_F 0] [x_F; λ] = [−g_F − H_FA x_A; e − E_A x_A].
        let nf = free.len();
        let mut kkt = DMatrix::zeros(nf + p, nf + p);
        let mut rhs = DVector::zeros(nf + p);
        for (a, &i) in free.iter().enumerate() {
            let mut r = -g[i];
            for j in 0..n {
                if state[j] != Bound::Free {
                    r -= h[(i, j)] * x[j];
                }
            }
            rhs[a] = r;
            for (b, &j) in free.iter().enumerate() {
                kkt[(a, b)] = h[(i, j)];
            }
            for c in 0..p {
                kkt[(a, nf + c)] = e_mat[(c, i)];
                kkt[(nf + c, a)] = e_mat[(c, i)];
            }
        }
        for c in 0..p {
            let mut r = e_rhs[c];
            for j in 0..n {
                if state[j] != Bound::Free {
                    r -= e_mat[(c, j)] * x[j];
                }
            }
            rhs[nf + c] = r;
        }
        // Every variable at a bound and no equality: nothing left to solve (nalgebra's LU
        // does not accept an empty system).
        let sol = if nf + p == 0 {
            DVector::zeros(0)
        } else {
            kkt.lu().solve(&rhs).ok_or(QpError::Singular)?
        };
        if sol.iter().any(|v| !v.is_finite()) {
            return Err(QpError::Singular);
        }
        for (a, &i) in free.iter().enumerate() {
            x[i] = sol[a];
        }
        for c in 0..p {
            lambda[c] = sol[nf + c];
        }
        // Bound multipliers from stationarity: z = −(Hx + g + Eᵀλ) on the active set.
        let grad = h * &x + g + e_mat.transpose() * &lambda;
        for i in 0..n {
            z[i] = if state[i] == Bound::Free {
                0.0
            } else {
                -grad[i]
            };
        }
        let scale = 1.0 + x.amax().max(z.amax());
        let eps = 1e-12 * scale;
        let mut changed = false;
        for i in 0..n {
            let probe = x[i] + z[i];
            let next = if probe > hi[i] + eps {
                Bound::Upper
            } else if probe < lo[i] - eps {
                Bound::Lower
            } else {
                Bound::Free
            };
            if next != state[i] {
                changed = true;
                state[i] = next;
            }
        }
        if !changed {
            return Ok(QpSolution {
                x,
                lambda,
                z,
                iterations: iter + 1,
            });
        }
    }
    if p == 0 {
        // PDAS can cycle when H is not an M-matrix; the primal active-set method cannot.
        return solve_box_qp_primal(h, g, lo, hi);
    }
    Err(QpError::NoConvergence(max_iter))
}

/// The primal active-set method for a box-constrained strictly convex QP (Nocedal & Wright,
/// Algorithm 16.3), from the feasible point nearest the origin. Slower than PDAS but finite.
fn solve_box_qp_primal(
    h: &DMatrix<f64>,
    g: &DVector<f64>,
    lo: &[f64],
    hi: &[f64],
) -> Result<QpSolution, QpError> {
    let n = g.len();
    let mut x = DVector::from_iterator(n, (0..n).map(|i| 0.0f64.clamp(lo[i], hi[i])));
    let mut state: Vec<Bound> = (0..n)
        .map(|i| {
            if x[i] <= lo[i] {
                Bound::Lower
            } else if x[i] >= hi[i] {
                Bound::Upper
            } else {
                Bound::Free
            }
        })
        .collect();
    let max_iter = 50 * n + 50;
    // After a full step that no bound blocked, x minimises the QP on the working set: the
    // next step is zero in exact arithmetic, but computed it is rounding noise of the size
    // cond(H)·ε·|x|, which can exceed any fixed threshold and would be taken again and again.
    let mut at_minimum = false;
    for iter in 0..max_iter {
        let grad = h * &x + g;
        let free: Vec<usize> = (0..n).filter(|&i| state[i] == Bound::Free).collect();
        let mut step = DVector::zeros(n);
        if !free.is_empty() && !at_minimum {
            let hff = DMatrix::from_fn(free.len(), free.len(), |a, b| h[(free[a], free[b])]);
            let rhs = DVector::from_iterator(free.len(), free.iter().map(|&i| -grad[i]));
            let pf = hff.cholesky().ok_or(QpError::Singular)?.solve(&rhs);
            for (a, &i) in free.iter().enumerate() {
                step[i] = pf[a];
            }
        }
        if at_minimum || step.amax() <= 1e-14 * (1.0 + x.amax()) {
            at_minimum = false;
            // At the minimiser on the working set: release the bound whose multiplier has
            // the wrong sign (a lower bound wants grad ≥ 0, an upper bound grad ≤ 0).
            let mut worst: Option<(usize, f64)> = None;
            for i in 0..n {
                let wrong = match state[i] {
                    Bound::Lower => -grad[i],
                    Bound::Upper => grad[i],
                    Bound::Free => 0.0,
                };
                if wrong > 1e-12 && worst.is_none_or(|(_, w)| wrong > w) {
                    worst = Some((i, wrong));
                }
            }
            match worst {
                Some((i, _)) => state[i] = Bound::Free,
                None => {
                    let z = DVector::from_iterator(
                        n,
                        (0..n).map(|i| {
                            if state[i] == Bound::Free {
                                0.0
                            } else {
                                -grad[i]
                            }
                        }),
                    );
                    return Ok(QpSolution {
                        x,
                        lambda: DVector::zeros(0),
                        z,
                        iterations: iter + 1,
                    });
                }
            }
            continue;
        }
        let mut alpha = 1.0;
        let mut blocking = None;
        for &i in &free {
            let limit = if step[i] < 0.0 {
                (lo[i] - x[i]) / step[i]
            } else if step[i] > 0.0 {
                (hi[i] - x[i]) / step[i]
            } else {
                f64::INFINITY
            };
            if limit < alpha {
                alpha = limit;
                blocking = Some((
                    i,
                    if step[i] < 0.0 {
                        Bound::Lower
                    } else {
                        Bound::Upper
                    },
                ));
            }
        }
        x += &step * alpha;
        match blocking {
            Some((i, b)) => {
                x[i] = if b == Bound::Lower { lo[i] } else { hi[i] };
                state[i] = b;
            }
            None => at_minimum = true,
        }
    }
    Err(QpError::NoConvergence(max_iter))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kkt_residual(h: &DMatrix<f64>, g: &DVector<f64>, e: &DMatrix<f64>, s: &QpSolution) -> f64 {
        (h * &s.x + g + e.transpose() * &s.lambda + &s.z).amax()
    }

    #[test]
    fn box_qp_matches_the_projection_for_a_diagonal_hessian() {
        // With H = I the solution is the projection of −g onto the box.
        let h = DMatrix::identity(3, 3);
        let g = DVector::from_vec(vec![-5.0, 0.5, 2.0]);
        let e = DMatrix::zeros(0, 3);
        let s = solve_qp(&h, &g, &e, &DVector::zeros(0), &[-1.0; 3], &[1.0; 3]).unwrap();
        assert_eq!(s.x.as_slice(), &[1.0, -0.5, -1.0]);
        assert!(kkt_residual(&h, &g, &e, &s) < 1e-12);
        assert!(s.z[0] > 0.0 && s.z[2] < 0.0 && s.z[1] == 0.0);
    }

    #[test]
    fn primal_active_set_solves_a_dense_box_qp() {
        // A dense, non-M-matrix Hessian with many active bounds.
        let n = 8;
        let h = DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                3.0
            } else {
                1.0 + 0.3 * ((i + 2 * j) % 3) as f64 - 0.3
            }
        });
        let h = (&h + h.transpose()) * 0.5;
        let g = DVector::from_fn(n, |i, _| 4.0 * (i as f64 - 3.5));
        let s = solve_box_qp_primal(&h, &g, &[-0.3; 8], &[0.3; 8]).unwrap();
        let grad = &h * &s.x + &g;
        for i in 0..n {
            let x = s.x[i];
            assert!((-0.3..=0.3).contains(&x));
            if x > -0.3 + 1e-12 && x < 0.3 - 1e-12 {
                assert!(grad[i].abs() < 1e-10);
            } else if x <= -0.3 + 1e-12 {
                assert!(grad[i] >= -1e-10);
            } else {
                assert!(grad[i] <= 1e-10);
            }
        }
    }

    #[test]
    fn primal_active_set_stops_on_an_unstable_systems_hessian() {
        // The condensed Hessian of J for an unstable scalar system s_{k+1} = a s_k + u_k held
        // over 16 steps: H = 2 (TᵀT + r I) with T_ij = a^(i−j) below the diagonal, a = e^0.78
        // (the upright pendulum's growth over 0.25 s), so its condition number grows like
        // a^(2(n−1)), about 1e10. After a
        // full step the recomputed step on the working set is rounding noise far above a
        // fixed 1e-14, which the method once took again and again until it ran out of
        // iterations.
        let (n, a, r) = (16, 0.78f64.exp(), 0.01);
        let t = DMatrix::from_fn(
            n,
            n,
            |i, j| if i >= j { a.powi((i - j) as i32) } else { 0.0 },
        );
        let h = (t.transpose() * &t + DMatrix::identity(n, n) * r) * 2.0;
        // The gradient of J at u = 0 from s_0 = 3: 2 Tᵀ (a^(k+1) s_0)_k.
        let g = t.transpose() * DVector::from_fn(n, |i, _| 2.0 * a.powi(i as i32 + 1) * 3.0);
        let (lo, hi) = ([-6.0; 16], [6.0; 16]);
        let s = solve_box_qp_primal(&h, &g, &lo, &hi).unwrap();
        let grad = &h * &s.x + &g;
        let tol = 1e-9 * (g.amax() + h.amax() * s.x.amax());
        for i in 0..n {
            let x = s.x[i];
            assert!((-6.0..=6.0).contains(&x), "x[{i}] = {x}");
            if x > -6.0 && x < 6.0 {
                assert!(grad[i].abs() < tol, "free x[{i}]: gradient {}", grad[i]);
            } else if x == -6.0 {
                assert!(grad[i] >= -tol, "x[{i}] at its lower bound: {}", grad[i]);
            } else {
                assert!(grad[i] <= tol, "x[{i}] at its upper bound: {}", grad[i]);
            }
        }
    }

    #[test]
    fn equality_and_bounds_together_satisfy_kkt() {
        // min ½‖x‖² − x₀ s.t. x₀ + x₁ + x₂ = 2, 0 ≤ x ≤ 0.8.
        let h = DMatrix::from_row_slice(3, 3, &[2.0, 0.5, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let g = DVector::from_vec(vec![-1.0, 0.0, 0.0]);
        let e = DMatrix::from_row_slice(1, 3, &[1.0, 1.0, 1.0]);
        let rhs = DVector::from_vec(vec![2.0]);
        let s = solve_qp(&h, &g, &e, &rhs, &[0.0; 3], &[0.8; 3]).unwrap();
        assert!((s.x.sum() - 2.0).abs() < 1e-12);
        assert!(s.x.iter().all(|&v| (-1e-12..=0.8 + 1e-12).contains(&v)));
        assert!(kkt_residual(&h, &g, &e, &s) < 1e-10);
        for i in 0..3 {
            if s.z[i] > 1e-12 {
                assert!((s.x[i] - 0.8).abs() < 1e-12);
            }
            if s.z[i] < -1e-12 {
                assert!(s.x[i].abs() < 1e-12);
            }
        }
    }
}
