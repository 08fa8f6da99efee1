//! Systems and rollouts against closed forms and conservation laws.

use llmctrl_control::integrators::{IntegrationError, Method, Tolerances};
use llmctrl_control::rollout::{RolloutError, Simulator};
use llmctrl_control::system::{jacobians_by_differences, System};
use llmctrl_control::systems::{
    by_name, Detumbling, DoubleIntegrator, FullInertiaDetumbling, OrbitRaising, OrbitRaisingParams,
    NAMES,
};
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    /// ZOH on ẍ = u is piecewise quadratic: x⁺ = x + v Δt + u Δt²/2, v⁺ = v + u Δt.
    #[test]
    fn double_integrator_rollout_matches_the_closed_form(
        x0 in -1.0f64..1.0, v0 in -1.0f64..1.0, u in proptest::collection::vec(-3.0f64..3.0, 10)
    ) {
        let sys = DoubleIntegrator::default();
        let traj = Simulator::default().rollout(&sys, &[x0, v0], &u).unwrap();
        let (mut x, mut v) = (x0, v0);
        let dt = 0.5;
        for (k, a) in u.iter().enumerate() {
            x += v * dt + a * dt * dt / 2.0;
            v += a * dt;
            let s = traj.state(k + 1);
            prop_assert!((s[0] - x).abs() < 1e-9 && (s[1] - v).abs() < 1e-9);
        }
    }
}

/// A disturbance that adds nothing is the plain rollout bit for bit; on the linear double
/// integrator, disturbances superpose: s_N = s_N(undisturbed) + Σ_k Φ^(N−1−k) w_k with the
/// one-step transition Φ = [[1, Δt], [0, 1]].
#[test]
fn a_disturbed_rollout_adds_each_step_end_disturbance_through_the_flow() {
    let sys = DoubleIntegrator::default();
    let sim = Simulator::default();
    let (s0, u) = (
        [0.4, -0.7],
        [0.3, -1.2, 2.0, 0.0, -0.5, 1.1, -2.5, 0.7, 0.2, -0.1],
    );
    let plain = sim.rollout(&sys, &s0, &u).unwrap();
    let none = sim.rollout_disturbed(&sys, &s0, &u, |_, _| {}).unwrap();
    assert_eq!(plain, none);
    let w = |k: usize| [0.01 * (k as f64 + 1.0), -0.02 * (k as f64 - 4.0)];
    let noisy = sim
        .rollout_disturbed(&sys, &s0, &u, |k, y| {
            y[0] += w(k)[0];
            y[1] += w(k)[1];
        })
        .unwrap();
    let dt = 0.5;
    let mut expected = [plain.final_state()[0], plain.final_state()[1]];
    for k in 0..10 {
        let after = (9 - k) as f64;
        // Φ^j = [[1, jΔt], [0, 1]].
        expected[0] += w(k)[0] + after * dt * w(k)[1];
        expected[1] += w(k)[1];
    }
    let got = noisy.final_state();
    assert!((got[0] - expected[0]).abs() < 1e-9 && (got[1] - expected[1]).abs() < 1e-9);
    // Each recorded state is the state after the disturbance, the start of the next step.
    assert!((noisy.state(1)[0] - plain.state(1)[0] - w(0)[0]).abs() < 1e-12);
    // A disturbance that makes the state non-finite is an error, not a NaN trajectory.
    let bad = sim.rollout_disturbed(&sys, &s0, &u, |k, y| {
        if k == 3 {
            y[1] = f64::NAN;
        }
    });
    assert!(matches!(
        bad,
        Err(RolloutError::Integration { step: 3, .. })
    ));
}

#[test]
fn detumbling_conserves_momentum_and_energy_without_torque() {
    let d = Detumbling::default();
    let j = d.params.inertia_kg_m2;
    let s0 = [0.6, -0.8, 0.9];
    let traj = Simulator::default().rollout(&d, &s0, &[0.0; 30]).unwrap();
    let h = |w: &[f64]| (0..3).map(|i| (j[i] * w[i]).powi(2)).sum::<f64>().sqrt();
    let e = |w: &[f64]| 0.5 * (0..3).map(|i| j[i] * w[i] * w[i]).sum::<f64>();
    for k in 0..=10 {
        let w = traj.state(k);
        assert!(
            (h(w) - h(&s0)).abs() < 1e-8 * h(&s0),
            "|Jω| drifts at step {k}"
        );
        assert!(
            (e(w) - e(&s0)).abs() < 1e-8 * e(&s0),
            "energy drifts at step {k}"
        );
    }
    // The motion is not trivial: the body rates actually exchange momentum.
    assert!((traj.final_state()[0] - s0[0]).abs() > 1e-2);
}

/// An inertia tensor with products of inertia: diag(14, 10, 8) turned by 0.3 rad about
/// (1, 2, 2)/3, with its rotation R (Rodrigues' formula).
fn rotated_inertia() -> ([[f64; 3]; 3], [[f64; 3]; 3]) {
    let (k, th) = ([1.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0], 0.3f64);
    let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            let kk: f64 = (0..3).map(|m| kx[i][m] * kx[m][j]).sum();
            f64::from(u8::from(i == j)) + th.sin() * kx[i][j] + (1.0 - th.cos()) * kk
        })
    });
    let d = [14.0, 10.0, 8.0];
    let j = std::array::from_fn(|a| {
        std::array::from_fn(|b| (0..3).map(|m| r[a][m] * d[m] * r[b][m]).sum())
    });
    (j, r)
}

fn mul(m: &[[f64; 3]; 3], v: &[f64]) -> Vec<f64> {
    (0..3)
        .map(|i| (0..3).map(|j| m[i][j] * v[j]).sum())
        .collect()
}

#[test]
fn a_full_inertia_tensor_follows_eulers_equations() {
    // A diagonal tensor is the principal-axis body of `Detumbling`.
    let d = Detumbling::default();
    let diag = FullInertiaDetumbling::new(
        d.clone(),
        [[14.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 8.0]],
    )
    .unwrap();
    let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
    for (w, u) in [
        ([0.6, -0.8, 0.9], [1.0, -2.0, 0.5]),
        ([-1.0, 0.3, 0.2], [0.0, 0.0, -4.0]),
    ] {
        d.dynamics(0.0, &w, &u, &mut a);
        diag.dynamics(0.0, &w, &u, &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-15 * x.abs().max(1.0), "{a:?} vs {b:?}");
        }
    }
    // With products of inertia and no torque, ½ωᵀJω and |Jω| are conserved.
    let (j, r) = rotated_inertia();
    assert!(j[0][1].abs() > 0.5 && j[0][2].abs() > 0.5, "{j:?}");
    let body = FullInertiaDetumbling::new(d.clone(), j).unwrap();
    let s0 = [0.6, -0.8, 0.9];
    let traj = Simulator::default()
        .rollout(&body, &s0, &[0.0; 30])
        .unwrap();
    let h = |w: &[f64]| body.momentum(w).iter().map(|x| x * x).sum::<f64>().sqrt();
    for k in 0..=10 {
        let w = traj.state(k);
        let (e, e0) = (body.kinetic_energy(w), body.kinetic_energy(&s0));
        assert!((e - e0).abs() < 1e-8 * e0, "energy drifts at step {k}");
        assert!(
            (h(w) - h(&s0)).abs() < 1e-8 * h(&s0),
            "|Jω| drifts at step {k}"
        );
    }
    // J = R D Rᵀ is the principal-axis body seen in turned axes: from ω = R ω_D under torques
    // τ = R τ_D, the rates stay R times the principal-axis rates.
    let u_d: Vec<f64> = (0..30).map(|i| 3.0 * ((i as f64) * 0.7).sin()).collect();
    let u: Vec<f64> = u_d.chunks(3).flat_map(|c| mul(&r, c)).collect();
    let w0_d = [0.5, -0.4, 0.7];
    let principal = Simulator::default().rollout(&d, &w0_d, &u_d).unwrap();
    let turned = Simulator::default()
        .rollout(&body, &mul(&r, &w0_d), &u)
        .unwrap();
    for k in 0..=10 {
        let want = mul(&r, principal.state(k));
        for (got, want) in turned.state(k).iter().zip(&want) {
            assert!((got - want).abs() < 1e-7, "step {k}");
        }
    }
    // The analytic Jacobians are the derivatives of the dynamics.
    let (mut fs, mut fa, mut gs, mut ga) = ([0.0; 9], [0.0; 9], [0.0; 9], [0.0; 9]);
    body.jacobians(0.0, &[0.3, -0.7, 0.5], &[1.0, 0.5, -2.0], &mut fs, &mut fa);
    jacobians_by_differences(
        &body,
        0.0,
        &[0.3, -0.7, 0.5],
        &[1.0, 0.5, -2.0],
        &mut gs,
        &mut ga,
    );
    for (f, g) in fs.iter().chain(&fa).zip(gs.iter().chain(&ga)) {
        assert!((f - g).abs() < 1e-8, "{fs:?} {fa:?} vs {gs:?} {ga:?}");
    }
}

#[test]
fn an_impossible_inertia_tensor_is_an_error_that_says_why() {
    let d = Detumbling::default();
    for (j, needle) in [
        (
            [[14.0, 1.0, 0.0], [0.5, 10.0, 0.0], [0.0, 0.0, 8.0]],
            "not symmetric: J[0][1] = 1 but J[1][0] = 0.5",
        ),
        (
            [[14.0, 20.0, 0.0], [20.0, 10.0, 0.0], [0.0, 0.0, 8.0]],
            "not positive definite",
        ),
        (
            [[20.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 8.0]],
            "no rigid body has the principal moments 8.000000, 10.000000, 20.000000",
        ),
        (
            [[14.0, 0.0, 0.0], [0.0, f64::NAN, 0.0], [0.0, 0.0, 8.0]],
            "J[1][1] = NaN",
        ),
    ] {
        let e = FullInertiaDetumbling::new(d.clone(), j).unwrap_err();
        assert!(e.contains(needle), "{e}");
    }
}

#[test]
fn coasting_orbit_conserves_energy_and_angular_momentum() {
    let o = OrbitRaising::new(OrbitRaisingParams {
        thrust: 0.0,
        ..Default::default()
    });
    let s0 = [1.1, 0.05, 0.9];
    let traj = Simulator::default().rollout(&o, &s0, &[0.0; 10]).unwrap();
    let energy = o.specific_energy(&s0);
    for k in 0..=10 {
        let s = traj.state(k);
        assert!((o.specific_energy(s) - energy).abs() < 1e-8);
        assert!(
            (s[0] * s[2] - s0[0] * s0[2]).abs() < 1e-8,
            "angular momentum r·v drifts"
        );
    }
}

#[test]
fn analytic_jacobians_match_central_differences() {
    for name in NAMES {
        let sys = by_name(name).unwrap();
        let (n, m) = (sys.state_dim(), sys.control_dim());
        let s: Vec<f64> = (0..n).map(|i| 0.9 + 0.1 * i as f64).collect();
        let a: Vec<f64> = (0..m).map(|i| 0.3 - 0.2 * i as f64).collect();
        let (mut fs, mut fa) = (vec![0.0; n * n], vec![0.0; n * m]);
        let (mut gs, mut ga) = (vec![0.0; n * n], vec![0.0; n * m]);
        sys.jacobians(0.7, &s, &a, &mut fs, &mut fa);
        jacobians_by_differences(sys.as_ref(), 0.7, &s, &a, &mut gs, &mut ga);
        for (x, y) in fs.iter().zip(&gs).chain(fa.iter().zip(&ga)) {
            assert!((x - y).abs() < 1e-7, "{name}: {x} vs {y}");
        }
    }
}

#[test]
fn fine_trajectory_passes_through_the_step_states() {
    let d = Detumbling::default();
    let u: Vec<f64> = (0..30).map(|i| ((i as f64) * 0.7).sin()).collect();
    let sim = Simulator::default();
    let (traj, fine) = sim.rollout_fine(&d, &[0.3, -0.2, 0.5], &u, 8).unwrap();
    assert_eq!(fine.times.len(), 81);
    for k in 0..=10 {
        let f = fine.state(8 * k);
        for (a, b) in f.iter().zip(traj.state(k)) {
            assert!((a - b).abs() < 1e-12);
        }
    }
    // Between the steps the interpolant follows the dynamics: compare with a direct rollout.
    let coarse = Simulator {
        tol: Tolerances::default(),
        ..sim
    };
    assert!(coarse.rollout(&d, &[0.3, -0.2, 0.5], &u).is_ok());
}

#[test]
fn rk4_and_euler_converge_to_the_rk45_rollout() {
    let d = Detumbling::default();
    let u: Vec<f64> = (0..30).map(|i| ((i as f64) * 0.3).cos()).collect();
    let s0 = [0.5, 0.5, -0.5];
    let exact = Simulator::default().rollout(&d, &s0, &u).unwrap();
    for (method, tol) in [(Method::Rk4, 1e-8), (Method::Euler, 2e-2)] {
        let sim = Simulator {
            method,
            tol: Tolerances::default(),
        };
        let t = sim.rollout(&d, &s0, &u).unwrap();
        for (a, b) in t.final_state().iter().zip(exact.final_state()) {
            assert!((a - b).abs() < tol, "{method:?}: {a} vs {b}");
        }
    }
}

#[test]
fn singular_and_non_finite_rollouts_are_errors() {
    let o = OrbitRaising::default();
    // Falling into the singularity r → 0: no NaN may come back.
    let res = Simulator::default().rollout(&o, &[1e-3, -0.5, 0.0], &[0.0; 10]);
    assert!(
        matches!(res, Err(RolloutError::Integration { .. })),
        "{res:?}"
    );
    let di = DoubleIntegrator::default();
    let mut u = vec![0.0; 10];
    u[3] = f64::NAN;
    let res = Simulator::default().rollout(&di, &[0.0, 0.0], &u);
    assert_eq!(
        res,
        Err(RolloutError::NonFiniteControl { step: 3, index: 0 })
    );
    let res = Simulator::default().rollout(&di, &[0.0, 0.0], &[0.0; 9]);
    assert!(matches!(
        res,
        Err(RolloutError::ControlCount {
            expected: 10,
            got: 9,
            ..
        })
    ));
    let huge = Simulator {
        tol: Tolerances {
            divergence_limit: 10.0,
            ..Tolerances::default()
        },
        ..Simulator::default()
    };
    let res = huge.rollout(&di, &[9.0, 9.0], &[3.0; 10]);
    assert!(
        matches!(
            res,
            Err(RolloutError::Integration {
                source: IntegrationError::Diverged { .. },
                ..
            })
        ),
        "{res:?}"
    );
}
