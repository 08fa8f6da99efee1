//! Experts against mathematics: literature values, optimality conditions, brute force.

use llmctrl_control::cost::{quadratic_cost, CostWeights, ViolationKind};
use llmctrl_control::experts::{self, lqr, pmp, Method};
use llmctrl_control::integrators::Tolerances;
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::{
    Detumbling, DoubleIntegrator, OrbitRaising, OrbitRaisingParams, VanDerPol, VanDerPolParams,
};
use nalgebra::{DMatrix, DVector};

fn cost_of(
    sys: &dyn System,
    sim: &Simulator,
    s0: &[f64],
    u: &[f64],
    target: &[f64],
    w: &CostWeights,
) -> f64 {
    let traj = sim.rollout(sys, s0, u).unwrap();
    quadratic_cost(sys, &traj, target, w)
}

fn precise() -> Simulator {
    Simulator {
        tol: Tolerances {
            rtol: 1e-12,
            atol: 1e-14,
            ..Tolerances::default()
        },
        ..Simulator::default()
    }
}

#[test]
fn double_integrator_lqr_matches_the_reference_value() {
    let di = DoubleIntegrator::default();
    let w = CostWeights::for_system(&di);
    let sol = experts::solve(&di, &[0.5, -0.3], None, &w).unwrap();
    assert_eq!(sol.method, Method::Lqr);
    assert!(
        (sol.metrics.cost - 0.71087).abs() < 5e-6,
        "J = {}",
        sol.metrics.cost
    );
}

#[test]
fn riccati_cost_to_go_equals_brute_force_minimum() {
    // J(u) is quadratic in u for a linear system: recover its Hessian and gradient from
    // simulations alone (second differences are exact for a quadratic) and solve H u = −g.
    let di = DoubleIntegrator::default();
    let w = CostWeights::for_system(&di);
    let sim = precise();
    let s0 = [0.7, 0.4];
    let zero = [0.0; 2];
    let nu = 10;
    let j = |u: &[f64]| cost_of(&di, &sim, &s0, u, &zero, &w);
    let j0 = j(&[0.0; 10]);
    let mut h = DMatrix::zeros(nu, nu);
    let mut g = DVector::zeros(nu);
    let e = |i: usize| {
        let mut u = [0.0; 10];
        u[i] = 1.0;
        u
    };
    for i in 0..nu {
        let (jp, jm) = (j(&e(i)), j(&e(i).map(|v| -v)));
        g[i] = (jp - jm) / 2.0;
        h[(i, i)] = jp + jm - 2.0 * j0;
    }
    for i in 0..nu {
        for k in (i + 1)..nu {
            let mut u = e(i);
            u[k] = 1.0;
            let hik = (j(&u) - j0 - g[i] - g[k] - 0.5 * (h[(i, i)] + h[(k, k)])) * 1.0;
            h[(i, k)] = hik;
            h[(k, i)] = hik;
        }
    }
    // J(u) = j0 + gᵀu + ½ uᵀ H u  ⇒  u* = −H⁻¹ g.
    let u_star = -h.clone().lu().solve(&g).unwrap();
    let j_star = j(u_star.as_slice());
    let (a, b) = lqr::zoh_discretization(&di, &zero, &[0.0], 0.0);
    let ric = lqr::dlqr(&a, &b, &w, 10).unwrap();
    let e0 = DVector::from_row_slice(&s0);
    let j_riccati = (e0.transpose() * &ric.cost_to_go[0] * &e0)[(0, 0)];
    assert!(
        (j_star - j_riccati).abs() < 1e-8,
        "brute force {j_star} vs Riccati {j_riccati}"
    );
    let sol = experts::lqr_saturated(&di, &s0, &zero, &w).unwrap();
    for (a, b) in sol.controls.iter().zip(u_star.iter()) {
        assert!((a - b).abs() < 1e-6, "LQR {a} vs brute force {b}");
    }
}

#[test]
fn zoh_discretization_is_exact_for_the_double_integrator() {
    let di = DoubleIntegrator::default();
    let (a, b) = lqr::zoh_discretization(&di, &[0.0, 0.0], &[0.0], 0.0);
    let dt = 0.5;
    let expected_a = DMatrix::from_row_slice(2, 2, &[1.0, dt, 0.0, 1.0]);
    let expected_b = DMatrix::from_row_slice(2, 1, &[dt * dt / 2.0, dt]);
    assert!((a - expected_a).amax() < 1e-14);
    assert!((b - expected_b).amax() < 1e-14);
}

/// Projected gradient of J(u) through the true rollout: zero where the bound is active and the
/// gradient pushes outward.
fn projected_gradient(sys: &dyn System, s0: &[f64], u: &[f64], w: &CostWeights) -> f64 {
    let sim = precise();
    let target = experts::target(sys, s0);
    let mut worst = 0.0f64;
    for i in 0..u.len() {
        let h = 1e-5;
        let mut up = u.to_vec();
        let mut um = u.to_vec();
        up[i] += h;
        um[i] -= h;
        let g = (cost_of(sys, &sim, s0, &up, &target, w) - cost_of(sys, &sim, s0, &um, &target, w))
            / (2.0 * h);
        let b = sys.controls()[i % sys.control_dim()].bounds;
        let pg = if u[i] <= b.lo + 1e-9 {
            g.min(0.0)
        } else if u[i] >= b.hi - 1e-9 {
            g.max(0.0)
        } else {
            g
        };
        worst = worst.max(pg.abs());
    }
    worst
}

#[test]
fn sqp_satisfies_first_order_optimality_on_van_der_pol() {
    let w = CostWeights::paper(2, 1);
    // Default bounds (rarely active) and a tight bound that is active at the start.
    for (limit, s0) in [(3.0, [0.8, -0.5]), (3.0, [-0.9, 0.9]), (0.3, [0.9, 0.8])] {
        let vdp = VanDerPol::new(VanDerPolParams {
            control_limit: limit,
            ..Default::default()
        });
        let sol = experts::solve(&vdp, &s0, Some(Method::Sqp), &w).unwrap();
        let pg = projected_gradient(&vdp, &s0, &sol.controls, &w);
        assert!(
            pg < 1e-5,
            "projected gradient {pg} from {s0:?} with |u| <= {limit}"
        );
        if limit < 1.0 {
            assert!(
                sol.controls.iter().any(|&u| (u.abs() - limit).abs() < 1e-9),
                "bound should be active"
            );
        }
        assert!(sol.controls.iter().all(|&u| u.abs() <= limit));
    }
}

#[test]
fn detumbling_pmp_meets_the_boundary_condition() {
    let d = Detumbling::default();
    let w = CostWeights::for_system(&d);
    for s0 in [[0.35, -0.52, 0.18], [-0.9, 0.8, 0.95], [0.01, 0.0, -0.02]] {
        let p = pmp::detumbling_pmp(&d, &s0, &w).unwrap();
        assert!(p.residual < 1e-8, "boundary residual {}", p.residual);
        let sol = experts::solve(&d, &s0, None, &w).unwrap();
        assert!(
            sol.metrics.final_error < 1e-6,
            "polished final error {}",
            sol.metrics.final_error
        );
        assert!(sol.controls.iter().all(|u| u.abs() <= 4.0));
    }
}

#[test]
fn orbit_raising_matches_bryson_and_ho() {
    let s0 = [1.0, 0.0, 1.0];
    let classic = OrbitRaising::new(OrbitRaisingParams {
        horizon_s: 3.32,
        ..Default::default()
    });
    let p = pmp::orbit_pmp(&classic, &s0).unwrap();
    assert!(
        (p.final_state[0] - 1.5254).abs() < 1e-3,
        "r_f = {}",
        p.final_state[0]
    );
    assert!(p.residual < 1e-8);
    let orbit = OrbitRaising::default();
    let p4 = pmp::orbit_pmp(&orbit, &s0).unwrap();
    assert!(
        (p4.final_state[0] - 1.7988).abs() < 1e-3,
        "r_f(T=4) = {}",
        p4.final_state[0]
    );
    let zoh = experts::orbit_max_radius(&orbit, &s0).unwrap();
    let r = zoh.final_state()[0];
    assert!((r - 1.7960).abs() < 1e-3, "10-angle ZOH r_f = {r}");
    // Ten held angles cannot beat continuous steering.
    assert!(r <= p4.final_state[0] + 1e-9);
    let f = zoh.final_state();
    assert!(
        f[1].abs() < 1e-7 && (f[2] - (1.0 / f[0]).sqrt()).abs() < 1e-7,
        "not circular: {f:?}"
    );
    assert_eq!(zoh.target, orbit.circular(r).to_vec());
}

/// Best J of saturated PD laws u = clip(−kp x − kd v) over a grid of gains.
fn best_pd_cost(sys: &dyn System, s0: &[f64], w: &CostWeights) -> f64 {
    let sim = Simulator::default();
    let lim = sys.controls()[0].bounds.hi;
    let mut best = f64::INFINITY;
    for kp in [0.2, 0.5, 1.0, 2.0, 4.0] {
        for kd in [0.2, 0.5, 1.0, 2.0, 4.0] {
            let mut s = s0.to_vec();
            let mut u = Vec::new();
            for k in 0..sys.steps() {
                let a = (-kp * s[0] - kd * s[1]).clamp(-lim, lim);
                u.push(a);
                let part: Vec<f64> = u
                    .iter()
                    .copied()
                    .chain(std::iter::repeat(0.0))
                    .take(sys.steps())
                    .collect();
                s = sim.rollout(sys, s0, &part).unwrap().state(k + 1).to_vec();
            }
            best = best.min(cost_of(sys, &sim, s0, &u, &[0.0, 0.0], w));
        }
    }
    best
}

#[test]
fn experts_beat_saturated_feedback_on_the_scalar_systems() {
    let w = CostWeights::paper(2, 1);
    let systems: [Box<dyn System>; 2] = [
        Box::new(DoubleIntegrator::default()),
        Box::new(VanDerPol::default()),
    ];
    for sys in &systems {
        for s0 in [[0.5, -0.3], [-1.0, 1.0], [0.9, 0.9]] {
            let sol = experts::solve(sys.as_ref(), &s0, None, &w).unwrap();
            let pd = best_pd_cost(sys.as_ref(), &s0, &w);
            assert!(
                sol.metrics.cost <= pd + 1e-9,
                "{}: expert {} vs PD {pd}",
                sys.name(),
                sol.metrics.cost
            );
        }
    }
}

#[test]
fn detumbling_expert_beats_feedback_that_also_stops_the_spin() {
    // Saturated rate damping u = clip(−k J ω) for N − 1 steps, then a last torque found by
    // Newton so that ω_N = 0 exactly: the same terminal condition as the expert.
    let d = Detumbling::default();
    let w = CostWeights::for_system(&d);
    let sim = precise();
    let s0 = [0.4, -0.6, 0.3];
    let expert = experts::solve(&d, &s0, None, &w).unwrap();
    let jm = d.params.inertia_kg_m2;
    for k_gain in [0.1, 0.2, 0.4] {
        let mut u = vec![0.0; 30];
        for k in 0..9 {
            let s = sim.rollout(&d, &s0, &u).unwrap().state(k).to_vec();
            for i in 0..3 {
                u[3 * k + i] = (-k_gain * jm[i] * s[i]).clamp(-4.0, 4.0);
            }
        }
        for _ in 0..20 {
            let end = sim.rollout(&d, &s0, &u).unwrap().final_state().to_vec();
            let mut jac = DMatrix::zeros(3, 3);
            for j in 0..3 {
                let mut up = u.clone();
                up[27 + j] += 1e-6;
                let e2 = sim.rollout(&d, &s0, &up).unwrap().final_state().to_vec();
                for i in 0..3 {
                    jac[(i, j)] = (e2[i] - end[i]) / 1e-6;
                }
            }
            let du = jac.lu().solve(&-DVector::from_row_slice(&end)).unwrap();
            for j in 0..3 {
                u[27 + j] += du[j];
            }
        }
        let end = sim.rollout(&d, &s0, &u).unwrap().final_state().to_vec();
        assert!(
            end.iter().all(|v| v.abs() < 1e-9),
            "comparator must stop the spin: {end:?}"
        );
        if u.iter().all(|v| v.abs() <= 4.0) {
            let j_fb = cost_of(&d, &sim, &s0, &u, &[0.0; 3], &w);
            assert!(
                expert.metrics.cost <= j_fb + 1e-9,
                "expert {} vs feedback {j_fb}",
                expert.metrics.cost
            );
        }
    }
}

#[test]
fn orbit_expert_beats_a_linear_steering_law_meeting_circularity() {
    // φ(t_k) = c0 + c1 t_k with (c0, c1) solved by Newton for u_r = 0, v = √(μ/r).
    let o = OrbitRaising::default();
    let s0 = [1.0, 0.0, 1.0];
    let sim = precise();
    let law = |c: &[f64]| -> Vec<f64> {
        (0..10)
            .map(|k| c[0] + c[1] * (k as f64 + 0.5) * 0.4)
            .collect()
    };
    let resid = |c: &[f64]| -> [f64; 2] {
        let f = sim
            .rollout(&o, &s0, &law(c))
            .unwrap()
            .final_state()
            .to_vec();
        [f[1], f[2] - (1.0 / f[0]).sqrt()]
    };
    let mut c = [0.3, 1.0];
    for _ in 0..30 {
        let r = resid(&c);
        let mut jac = DMatrix::zeros(2, 2);
        for j in 0..2 {
            let mut cp = c;
            cp[j] += 1e-7;
            let rp = resid(&cp);
            for i in 0..2 {
                jac[(i, j)] = (rp[i] - r[i]) / 1e-7;
            }
        }
        let d = jac.lu().solve(&-DVector::from_row_slice(&r)).unwrap();
        c[0] += d[0];
        c[1] += d[1];
    }
    let r = resid(&c);
    assert!(
        r[0].abs() < 1e-9 && r[1].abs() < 1e-9,
        "linear law must be circular: {r:?}"
    );
    let r_law = sim.rollout(&o, &s0, &law(&c)).unwrap().final_state()[0];
    let expert = experts::orbit_max_radius(&o, &s0).unwrap();
    assert!(
        expert.final_state()[0] >= r_law - 1e-9,
        "expert {} vs law {r_law}",
        expert.final_state()[0]
    );
}

#[test]
fn experts_keep_control_bounds_and_report_state_violations() {
    let di = DoubleIntegrator::default();
    let w = CostWeights::for_system(&di);
    // Moving outward at the position bound: the state box is left before braking takes hold.
    let sol = experts::solve(&di, &[1.0, 1.0], None, &w).unwrap();
    assert!(sol.controls.iter().all(|u| u.abs() <= 3.0));
    assert!(sol
        .metrics
        .violations
        .iter()
        .all(|v| v.kind == ViolationKind::State));
    assert!(
        sol.metrics
            .violations
            .iter()
            .any(|v| v.symbol == "x" && v.excess > 0.0),
        "{:?}",
        sol.metrics.violations
    );
    let vdp = VanDerPol::default();
    let d = Detumbling::default();
    for (sys, s0) in [
        (&vdp as &dyn System, vec![-1.0, -1.0]),
        (&d, vec![1.0, -1.0, 1.0]),
    ] {
        let w = CostWeights::for_system(sys);
        let sol = experts::solve(sys, &s0, None, &w).unwrap();
        let b = sys.controls()[0].bounds;
        assert!(
            sol.controls.iter().all(|&u| b.contains(u)),
            "{}",
            sys.name()
        );
    }
}

#[test]
fn unsupported_methods_are_refused_not_faked() {
    let di = DoubleIntegrator::default();
    let w = CostWeights::for_system(&di);
    assert!(matches!(
        experts::solve(&di, &[0.1, 0.1], Some(Method::Pmp), &w),
        Err(experts::ExpertError::Unsupported { .. })
    ));
    let o = OrbitRaising::default();
    assert!(matches!(
        experts::solve(&o, &[1.0, 0.0, 1.0], Some(Method::Lqr), &w),
        Err(experts::ExpertError::Unsupported { .. })
    ));
    assert!(matches!(
        experts::solve(&di, &[0.1], None, &w),
        Err(experts::ExpertError::StateDimension { .. })
    ));
}

/// The rest of a transfer is a transfer with a later clock: from the state at step k of the
/// expert's plan, the problem over the last N − k steps with t0 = k Δt has the mass
/// m0 − ṁ k Δt at its start, its plan's tail lands where the whole plan does (and with the
/// clock restarted at 0 it does not), and re-solving it gives that tail back (the principle of
/// optimality on the discrete problem), cold or warm-started from the tail.
#[test]
fn the_rest_of_an_orbit_transfer_is_solved_with_its_own_clock() {
    let full = OrbitRaising::default();
    let s0 = [1.0, 0.0, 1.0];
    let sol = experts::solve(&full, &s0, None, &CostWeights::for_system(&full)).unwrap();
    let dt = full.step_s();
    for k in [2usize, 5, 8] {
        let rest = |start_s| {
            OrbitRaising::new(OrbitRaisingParams {
                steps: 10 - k,
                horizon_s: (10 - k) as f64 * dt,
                start_s,
                ..Default::default()
            })
        };
        let (later, restarted) = (rest(k as f64 * dt), rest(0.0));
        assert!((later.mass(0.0) - (1.0 - 0.075 * k as f64 * dt)).abs() < 1e-15);
        let sk = sol.trajectory.state(k);
        let tail = &sol.controls[k..];
        let sim = Simulator::default();
        let end = sim.rollout(&later, sk, tail).unwrap();
        let wrong = sim.rollout(&restarted, sk, tail).unwrap();
        for i in 0..3 {
            assert!(
                (end.final_state()[i] - sol.final_state()[i]).abs() < 1e-8,
                "k = {k}"
            );
        }
        assert!((wrong.final_state()[0] - sol.final_state()[0]).abs() > 1e-3);
        let w = CostWeights::for_system(&later);
        let warm = experts::solve_from(&later, sk, tail, &w).unwrap();
        let cold = experts::solve(&later, sk, None, &w);
        // Where the cold solve converges: Pontryagin's shooting stalls from step 5 today
        // (the steering turns through π there), which is why the closed loop has the warm
        // start.
        for again in std::iter::once(warm).chain(cold) {
            for (a, b) in again.controls.iter().zip(tail) {
                assert!(
                    (a - b).abs() < 1e-5,
                    "k = {k}: {:?} vs {tail:?}",
                    again.controls
                );
            }
        }
    }
}
