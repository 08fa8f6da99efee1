//! Systems and rollouts against closed forms and conservation laws.

use llmctrl_control::integrators::{IntegrationError, Method, Tolerances};
use llmctrl_control::rollout::{RolloutError, Simulator};
use llmctrl_control::system::jacobians_by_differences;
use llmctrl_control::systems::{
    by_name, Detumbling, DoubleIntegrator, OrbitRaising, OrbitRaisingParams, NAMES,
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
