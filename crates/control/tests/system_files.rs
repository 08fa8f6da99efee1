//! System files (issue 17): the built-ins re-expressed as files behave like the built-in code,
//! the automatic Jacobians agree with central differences for every example, and the examples
//! follow their physics. What a bad file gets is in `system_file_errors.rs`.

use std::path::PathBuf;

use llmctrl_control::cost::{evaluate, signed_angle, CostWeights};
use llmctrl_control::experts::sqp::Terminal;
use llmctrl_control::experts::{self, Method};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::{jacobians_by_differences, System};
use llmctrl_control::systems::{by_name, FileSystem};

fn examples_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples/systems")
}

fn example(file: &str) -> FileSystem {
    let path = examples_dir().join(file);
    FileSystem::from_path(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// Every example file, loaded.
fn all_examples() -> Vec<FileSystem> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(examples_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    paths.sort();
    assert!(
        paths.len() >= 8,
        "expected the eight example files, found {paths:?}"
    );
    paths
        .iter()
        .map(|p| FileSystem::from_path(p).unwrap_or_else(|e| panic!("{e}")))
        .collect()
}

/// SplitMix64 (Steele, Lea & Flood 2014): a seeded source of test points, no dependency.
struct Rng(u64);

impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn in_range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
    /// A state inside the bounds of `sys` (shrunk 10 % toward the middle).
    fn state(&mut self, sys: &dyn System) -> Vec<f64> {
        sys.states()
            .iter()
            .map(|c| {
                let (mid, half) = (
                    0.5 * (c.bounds.lo + c.bounds.hi),
                    0.45 * (c.bounds.hi - c.bounds.lo),
                );
                self.in_range(mid - half, mid + half)
            })
            .collect()
    }
    fn controls(&mut self, sys: &dyn System, count: usize) -> Vec<f64> {
        (0..count)
            .flat_map(|_| sys.controls().to_vec())
            .map(|c| self.in_range(c.bounds.lo, c.bounds.hi))
            .collect()
    }
}

/// The built-in each re-expressed file mirrors.
const MIRRORS: [(&str, &str); 4] = [
    ("double_integrator.toml", "double_integrator"),
    ("van_der_pol.toml", "van_der_pol"),
    ("detumbling.toml", "detumbling"),
    ("orbit_raising.toml", "orbit_raising"),
];

fn assert_relative(got: &[f64], want: &[f64], rel: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= rel * w.abs().max(g.abs()),
            "{what}[{i}]: {g} vs {w} (relative tolerance {rel})"
        );
    }
}

#[test]
fn builtins_as_files_describe_the_same_problem() {
    for (file, name) in MIRRORS {
        let f = example(file);
        let b = by_name(name).unwrap();
        assert_eq!(f.name(), format!("{name}_file"));
        assert_eq!(f.states(), b.states(), "{file}");
        assert_eq!(f.controls(), b.controls(), "{file}");
        assert_eq!(f.parameters(), b.parameters(), "{file}");
        assert_eq!(
            (f.horizon_s(), f.steps()),
            (b.horizon_s(), b.steps()),
            "{file}"
        );
        assert_eq!(
            CostWeights::for_system(&f),
            CostWeights::for_system(b.as_ref()),
            "{file}"
        );
    }
}

#[test]
fn builtins_as_files_give_the_same_rollouts() {
    let sim = Simulator::default();
    let mut rng = Rng(17);
    for (file, name) in MIRRORS {
        let f = example(file);
        let b = by_name(name).unwrap();
        for _ in 0..20 {
            let s0 = rng.state(b.as_ref());
            let u = rng.controls(b.as_ref(), b.steps());
            let tf = sim.rollout(&f, &s0, &u).unwrap();
            let tb = sim.rollout(b.as_ref(), &s0, &u).unwrap();
            assert_relative(&tf.states, &tb.states, 1e-12, file);
            assert_eq!(
                tf.stats, tb.stats,
                "{file}: the integrator took other steps"
            );
        }
    }
}

#[test]
fn builtins_as_files_give_the_analytic_jacobians() {
    let mut rng = Rng(1717);
    for (file, name) in MIRRORS {
        let f = example(file);
        let b = by_name(name).unwrap();
        let (n, m) = (b.state_dim(), b.control_dim());
        for _ in 0..50 {
            let s = rng.state(b.as_ref());
            let a = rng.controls(b.as_ref(), 1);
            let t = rng.in_range(0.0, b.horizon_s());
            let (mut fs, mut fa) = (vec![0.0; n * n], vec![0.0; n * m]);
            let (mut bs, mut ba) = (vec![0.0; n * n], vec![0.0; n * m]);
            f.jacobians(t, &s, &a, &mut fs, &mut fa);
            b.jacobians(t, &s, &a, &mut bs, &mut ba);
            for (g, w) in fs.iter().chain(&fa).zip(bs.iter().chain(&ba)) {
                assert!(
                    (g - w).abs() <= 1e-10 * w.abs().max(1.0),
                    "{file}: {g} vs {w}"
                );
            }
        }
    }
}

/// J of the file's expert and the built-in's from the same start, and the largest difference
/// in their controls.
fn expert_costs(
    f: &FileSystem,
    b: &dyn System,
    s0: &[f64],
    method: Option<Method>,
) -> (f64, f64, f64) {
    let sf = experts::solve(f, s0, None, &CostWeights::for_system(f))
        .unwrap_or_else(|e| panic!("{} from {s0:?}: {e}", f.name()));
    let sb = experts::solve(b, s0, method, &CostWeights::for_system(b))
        .unwrap_or_else(|e| panic!("{} from {s0:?}: {e}", b.name()));
    let du = sf
        .controls
        .iter()
        .zip(&sb.controls)
        .map(|(x, y)| signed_angle(x - y).abs())
        .fold(0.0, f64::max);
    // The built-in's target can depend on the start (orbit raising: the circular orbit its
    // expert reaches); J is measured against it for both.
    let jf = evaluate(f, &sf.trajectory, &sb.target, &CostWeights::for_system(b)).cost;
    (jf, sb.metrics.cost, du)
}

#[test]
fn builtins_as_files_get_the_same_expert_cost() {
    // Double integrator and Van der Pol: the files get the generic expert (SQP warm-started
    // by the saturated LQR); the built-in's is the saturated LQR and the same SQP.
    // Detumbling: the file states s_N = target as a hard condition ([expert] terminal); the
    // built-in solves the same problem by Pontryagin shooting polished by the SQP.
    let mut rng = Rng(99);
    for (file, name) in MIRRORS[..3].iter().copied() {
        let f = example(file);
        let b = by_name(name).unwrap();
        let mut starts = vec![vec![0.5, -0.3, 0.2][..b.state_dim()].to_vec()];
        starts.extend((0..4).map(|_| rng.state(b.as_ref())));
        for s0 in starts {
            let (jf, jb, du) = expert_costs(&f, b.as_ref(), &s0, None);
            eprintln!(
                "{file} from {s0:?}: J {jf} vs {jb} (difference {:.1e}, controls {du:.1e})",
                jf - jb
            );
            assert!(
                (jf - jb).abs() <= 1e-8,
                "{file} from {s0:?}: J {jf} vs {jb}"
            );
        }
    }
    // The DESIGN.md §4 reference value.
    let f = example("double_integrator.toml");
    let j = experts::solve(&f, &[0.5, -0.3], None, &CostWeights::for_system(&f))
        .unwrap()
        .metrics
        .cost;
    assert!((j - 0.71087).abs() < 5e-6, "J = {j}");
}

#[test]
fn the_orbit_file_gets_the_built_in_maximum_radius_transfer() {
    // The file maximises r(T) on a circular final orbit from the tangential guess written as
    // a warm-start law: the built-in's `Method::Sqp` path from the same guess, so the same J
    // from every start. The built-in's default path starts the same SQP from Pontryagin
    // shooting instead.
    let f = example("orbit_raising.toml");
    let b = by_name("orbit_raising").unwrap();
    let w = CostWeights::for_system(&f);
    let mut rng = Rng(2024);
    // Starts as the built-in draws them (DESIGN.md §3: v within 3 % of circular), and starts
    // from the file's wider box (v in [0.95, 1.05] whatever r).
    let mut builtin_starts = vec![vec![1.0, 0.0, 1.0]];
    builtin_starts.extend((0..4).map(|_| {
        let r = rng.in_range(0.95, 1.05);
        vec![
            r,
            rng.in_range(-0.03, 0.03),
            (1.0 / r).sqrt() * rng.in_range(0.97, 1.03),
        ]
    }));
    let box_starts: Vec<Vec<f64>> = (0..4)
        .map(|_| {
            f.initial_box()
                .iter()
                .map(|i| rng.in_range(i.lo, i.hi))
                .collect()
        })
        .collect();
    for (s0, from_builtin_draw) in builtin_starts
        .iter()
        .map(|s| (s, true))
        .chain(box_starts.iter().map(|s| (s, false)))
    {
        let sf = experts::solve(&f, s0, None, &w).unwrap_or_else(|e| panic!("{s0:?}: {e}"));
        let s = sf.final_state();
        assert!(
            s[1].abs() < 1e-8 && (s[2] - (1.0 / s[0]).sqrt()).abs() < 1e-8,
            "not circular: {s:?}"
        );
        let (jf, jb, du) = expert_costs(&f, b.as_ref(), s0, Some(Method::Sqp));
        eprintln!(
            "orbit from {s0:?} vs the built-in SQP: J {jf} vs {jb} (difference {:.1e}, controls {du:.1e})",
            jf - jb
        );
        assert!((jf - jb).abs() <= 1e-8, "{s0:?}: J {jf} vs {jb}");
        assert!(du <= 1e-8, "{s0:?}: controls differ by {du}");

        let pmp = experts::solve(b.as_ref(), s0, None, &w).unwrap();
        let (jf, jb, du) = expert_costs(&f, b.as_ref(), s0, None);
        let dr = s[0] - pmp.final_state()[0];
        eprintln!(
            "orbit from {s0:?} vs the built-in default (Pontryagin + SQP): r(T) difference {dr:.1e}, J {jf} vs {jb} (difference {:.1e}, controls {du:.1e})",
            jf - jb
        );
        // Pontryagin's is the maximum: no start gives more.
        assert!(
            dr <= 1e-10,
            "{s0:?}: r(T) {} above {}",
            s[0],
            pmp.final_state()[0]
        );
        if from_builtin_draw {
            // The same maximum of r(T). J is not what either maximises: r(T) is so flat at
            // its maximum that control differences of 1e-5 change it by less than the
            // shooting's integration error, and both SQPs stop there (each re-polished by the
            // other stays put), so J, not flat there, differs at about 1e-6.
            assert!(
                dr.abs() <= 1e-10,
                "{s0:?}: r(T) {} vs {}",
                s[0],
                pmp.final_state()[0]
            );
            assert!((jf - jb).abs() <= 1e-5, "{s0:?}: J {jf} vs {jb}");
            assert!(du <= 1e-4, "{s0:?}: controls differ by {du}");
        }
    }
    // DESIGN.md §4: from (1, 0, 1) with 10 held angles and T = 4, r_f ≈ 1.7960.
    let sf = experts::solve(&f, &[1.0, 0.0, 1.0], None, &w).unwrap();
    assert!(
        (sf.final_state()[0] - 1.7960).abs() < 5e-4,
        "{:?}",
        sf.final_state()
    );
}

#[test]
fn expert_expressions_compute_what_they_say_with_exact_jacobians() {
    // orbit_raising.toml's terminal ["u", "v - sqrt(mu/r)"] against the built-in circular
    // orbit condition, and both Jacobians against central differences.
    let f = example("orbit_raising.toml");
    let b = by_name("orbit_raising").unwrap();
    assert_eq!(f.objective_text(), Some((true, "r")));
    assert_eq!(
        f.terminal_text(),
        Some(&["u".to_string(), "v - sqrt(mu/r)".to_string()][..])
    );
    let (file_term, builtin_term) = (f.terminal_condition(&[]), b.terminal_condition(&[]));
    assert!(matches!(file_term, Terminal::Expressions(_)));
    let mut rng = Rng(31);
    for _ in 0..50 {
        let s = rng.state(b.as_ref());
        let (cf, jf) = file_term.eval(4.0, &s);
        let (cb, jb) = builtin_term.eval(4.0, &s);
        assert_relative(&cf, &cb, 1e-15, "terminal values");
        assert_relative(&jf, &jb, 1e-14, "terminal Jacobians");
        for j in 0..3 {
            let h = 1e-6;
            let (mut sp, mut sm) = (s.clone(), s.clone());
            sp[j] += h;
            sm[j] -= h;
            let (cp, cm) = (file_term.eval(4.0, &sp).0, file_term.eval(4.0, &sm).0);
            for r in 0..2 {
                let cd = (cp[r] - cm[r]) / (2.0 * h);
                assert!(
                    (jf[r * 3 + j] - cd).abs() < 1e-8,
                    "dc{r}/ds{j}: {} vs {cd}",
                    jf[r * 3 + j]
                );
            }
        }
    }
    // Another plant recompiles the expressions with its parameters: v - sqrt(mu/r) at mu = 2.
    let heavy = f.with_parameters(&[("mu", 2.0)]).unwrap();
    let (c, _) = heavy.terminal_condition(&[]).eval(4.0, &[1.5, 0.1, 0.9]);
    assert!(
        (c[1] - (0.9 - (2.0f64 / 1.5).sqrt())).abs() < 1e-15,
        "{c:?}"
    );
    // The warm start is tangential_guess's 0.6 - 1.4 k/N: t/T = k/N at each step's start,
    // and the angle is wrapped into [0, 2 pi).
    let init = experts::warm_start(&f, &[1.0, 0.0, 1.0]).unwrap().unwrap();
    for (k, phi) in init.iter().enumerate() {
        let want = (0.6 - 1.4 * k as f64 / 10.0).rem_euclid(std::f64::consts::TAU);
        assert!((phi - want).abs() < 1e-14, "step {k}: {phi} vs {want}");
    }
    // detumbling.toml: the final state equals the target.
    let d = example("detumbling.toml");
    assert_eq!(
        d.terminal_condition(&[0.0; 3]),
        Terminal::State(vec![0.0; 3])
    );
    assert_eq!(d.warm_start_text(), None);
    // A file without [expert] keeps the generic problem: J, a free final state, the LQR.
    let p = example("pendulum.toml");
    assert_eq!(p.terminal_condition(&[0.0; 2]), Terminal::Free);
    assert!(p.expert_objective().is_none() && p.warm_start_control(0.0, &[0.1, 0.0]).is_none());
}

#[test]
fn the_swing_up_warm_start_pumps_energy_by_its_formula() {
    let sys = example("pendulum_swingup.toml");
    let p: std::collections::HashMap<_, _> = sys.parameters().into_iter().collect();
    let (m, l, g, b) = (p["m"], p["l"], p["g"], p["b"]);
    let energy = |s: &[f64]| 0.5 * m * l * l * s[1] * s[1] + m * g * l * (s[0].cos() - 1.0);
    // The torque bound is below m g l: it cannot hold the pendulum horizontal.
    let u_max = sys.controls()[0].bounds.hi;
    assert!(u_max < 0.7 * m * g * l && u_max > 0.5 * m * g * l);
    let mut rng = Rng(8);
    for _ in 0..20 {
        let s = rng.state(&sys);
        let law = sys.warm_start_control(0.0, &s).unwrap()[0];
        let want = 6.0 * (-energy(&s) / (m * g * l) * (s[1] + 1.0)).tanh();
        assert!((law - want).abs() < 1e-13, "{law} vs {want} at {s:?}");
        // dE/dt = u omega - b omega^2 (the dynamics' own energy balance).
        let mut ds = [0.0; 2];
        sys.dynamics(0.0, &s, &[law], &mut ds);
        let de = m * l * l * s[1] * ds[1] - m * g * l * s[0].sin() * ds[0];
        assert!(
            (de - (law * s[1] - b * s[1] * s[1])).abs() < 1e-12,
            "dE/dt = {de}"
        );
    }
}

#[test]
fn the_swing_up_expert_brings_the_pendulum_upright_from_its_initial_box() {
    let sys = example("pendulum_swingup.toml");
    let w = CostWeights::for_system(&sys);
    let b = sys.initial_box().to_vec();
    let mut starts: Vec<Vec<f64>> = vec![
        vec![std::f64::consts::PI, 0.0],
        vec![b[0].lo, b[1].lo],
        vec![b[0].lo, b[1].hi],
        vec![b[0].hi, b[1].lo],
        vec![b[0].hi, b[1].hi],
    ];
    let mut rng = Rng(77);
    starts.extend((0..5).map(|_| {
        vec![
            rng.in_range(b[0].lo, b[0].hi),
            rng.in_range(b[1].lo, b[1].hi),
        ]
    }));
    for s0 in starts {
        let sol = experts::solve(&sys, &s0, None, &w).unwrap_or_else(|e| panic!("{s0:?}: {e}"));
        eprintln!(
            "swing-up from {s0:?}: final {:?}, error {:.1e}, J {:.2}, {} SQP iterations",
            sol.final_state(),
            sol.metrics.final_error,
            sol.metrics.cost,
            sol.sqp_iterations
        );
        // Upright at rest: ||s_N - (0, 0)|| (the final_error metric), within 0.01.
        assert!(
            sol.metrics.final_error < 0.01,
            "{s0:?}: final {:?}",
            sol.final_state()
        );
        assert!(
            sol.metrics.satisfies_constraints(),
            "{s0:?}: {:?}",
            sol.metrics.violations
        );
        // It had to swing: from hanging the angle crosses pi/2 only with speed, so some step
        // boundary before the last sees the pendulum moving fast.
        let fastest = (0..sol.trajectory.steps())
            .map(|k| sol.trajectory.state(k)[1].abs())
            .fold(0.0, f64::max);
        assert!(fastest > 1.0, "{s0:?}: at most {fastest} rad/s");
        // The SQP improves on its start.
        let init = experts::warm_start(&sys, &s0).unwrap().unwrap();
        let traj = Simulator::default().rollout(&sys, &s0, &init).unwrap();
        assert!(sol.metrics.cost < evaluate(&sys, &traj, &[0.0, 0.0], &w).cost);
    }
}

#[test]
fn automatic_jacobians_agree_with_central_differences_for_every_example() {
    let mut rng = Rng(4242);
    for sys in all_examples() {
        let (n, m) = (sys.state_dim(), sys.control_dim());
        for _ in 0..100 {
            let s = rng.state(&sys);
            let a = rng.controls(&sys, 1);
            let t = rng.in_range(0.0, sys.horizon_s());
            let (mut ads, mut ada) = (vec![0.0; n * n], vec![0.0; n * m]);
            let (mut cds, mut cda) = (vec![0.0; n * n], vec![0.0; n * m]);
            sys.jacobians(t, &s, &a, &mut ads, &mut ada);
            jacobians_by_differences(&sys, t, &s, &a, &mut cds, &mut cda);
            // Central differences are O(h²) accurate with h ∝ ∛ε: about 1e-10 relative to the
            // function's scale, which for the satellite's wheel row is large.
            let mut f = vec![0.0; n];
            sys.dynamics(t, &s, &a, &mut f);
            let scale = f.iter().fold(1.0f64, |acc, x| acc.max(x.abs()));
            for (g, w) in ads.iter().chain(&ada).zip(cds.iter().chain(&cda)) {
                assert!(
                    (g - w).abs() <= 1e-6 * scale.max(w.abs()),
                    "{}: AD {g} vs CD {w} at s = {s:?}, a = {a:?}",
                    sys.name()
                );
            }
        }
    }
}

#[test]
fn the_cart_pole_file_conserves_energy_unforced() {
    // With F = 0 the cart-pole is conservative: E = ½(m_c + m_p)v² + m_p l v ω cos θ
    // + ½ m_p l² ω² + m_p g l cos θ is constant, which checks the file's equations of motion.
    let sys = example("cart_pole.toml");
    let p: std::collections::HashMap<_, _> = sys.parameters().into_iter().collect();
    let (mc, mp, l, g) = (p["m_c"], p["m_p"], p["l"], p["g"]);
    let energy = |s: &[f64]| {
        let (v, th, om) = (s[1], s[2], s[3]);
        0.5 * (mc + mp) * v * v
            + mp * l * v * om * th.cos()
            + 0.5 * mp * l * l * om * om
            + mp * g * l * th.cos()
    };
    let s0 = [0.1, -0.2, 0.15, 0.3];
    let traj = Simulator::default().rollout(&sys, &s0, &[0.0; 10]).unwrap();
    for k in 0..=10 {
        let e = energy(traj.state(k));
        assert!(
            (e - energy(&s0)).abs() < 1e-7,
            "step {k}: E = {e} vs {}",
            energy(&s0)
        );
    }
}

#[test]
fn the_reaction_wheel_file_exchanges_momentum_with_its_wheel() {
    // The motor and the bearing friction are internal torques: the total pitch momentum
    // H = J_b q + h changes only by the gravity-gradient torque.
    let sys = example("reaction_wheel_satellite.toml");
    let p: std::collections::HashMap<_, _> = sys.parameters().into_iter().collect();
    let mut rng = Rng(5);
    for _ in 0..20 {
        let s = rng.state(&sys);
        let a = rng.controls(&sys, 1);
        let mut ds = [0.0; 3];
        sys.dynamics(0.0, &s, &a, &mut ds);
        let dh = p["Jb"] * ds[1] + ds[2];
        let gravity = -1.5 * p["n"].powi(2) * (p["Jx"] - p["Jz"]) * (2.0 * s[0]).sin();
        assert!((dh - gravity).abs() < 1e-15, "dH/dt = {dh} vs {gravity}");
    }
}

#[test]
fn the_generic_expert_controls_the_new_examples() {
    // SQP warm-started by the LQR at the target, on each file's own weights.
    let cases: [(&str, Vec<f64>, Vec<f64>); 3] = [
        ("pendulum.toml", vec![0.38, -0.45], vec![1e-3, 1e-3]),
        (
            "cart_pole.toml",
            vec![0.3, 0.1, 0.15, -0.1],
            vec![0.1, 0.3, 0.01, 0.3],
        ),
        (
            "reaction_wheel_satellite.toml",
            vec![0.25, 0.002, 0.1],
            vec![1e-3, 1e-4, 1.0],
        ),
    ];
    for (file, s0, tol) in cases {
        let sys = example(file);
        let sol = experts::solve(&sys, &s0, None, &CostWeights::for_system(&sys))
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(
            sol.metrics.satisfies_constraints(),
            "{file}: {:?}",
            sol.metrics.violations
        );
        for ((x, t), tol) in sol
            .final_state()
            .iter()
            .zip(sys.fixed_target(&s0).unwrap())
            .zip(tol)
        {
            assert!((x - t).abs() < tol, "{file}: final {:?}", sol.final_state());
        }
    }
}

#[test]
fn a_file_system_with_other_parameters_follows_its_equation() {
    // omega_dot = (m g l sin(theta) - b omega + u) / (m l^2): with m doubled every term but
    // gravity's halves; the Jacobians are the new program's, not the nominal one's.
    let sys = example("pendulum.toml");
    let heavy = sys.with_parameters(&[("m", 2.0)]).unwrap();
    let p: std::collections::HashMap<_, _> = heavy.parameters().into_iter().collect();
    assert_eq!((p["m"], p["l"]), (2.0, 1.0));
    let (s, a) = ([0.3, -0.4], [5.0]);
    let (mut f0, mut f1) = ([0.0; 2], [0.0; 2]);
    sys.dynamics(0.0, &s, &a, &mut f0);
    heavy.dynamics(0.0, &s, &a, &mut f1);
    let (g, b) = (p["g"], p["b"]);
    let want = (2.0 * g * s[0].sin() - b * s[1] + a[0]) / 2.0;
    assert!((f1[1] - want).abs() < 1e-14, "{} vs {want}", f1[1]);
    assert!(
        f1[1] < f0[1],
        "a heavier bob accelerates less under the same torque"
    );
    let (mut ds, mut da) = ([0.0; 4], [0.0; 2]);
    heavy.jacobians(0.0, &s, &a, &mut ds, &mut da);
    assert!(
        (da[1] - 0.5).abs() < 1e-15,
        "d omega_dot / du = 1/(m l^2) = {}",
        da[1]
    );
    // The nominal system is untouched.
    assert_eq!(sys.parameters()[0], ("m", 1.0));
    for (bad, needle) in [
        (
            ("mass", 2.0),
            "`mass` is not a parameter of pendulum; expected one of: m, l, g, b",
        ),
        (("m", f64::NAN), "expected a finite number"),
        (("m", 0.0), "not finite at the target"),
    ] {
        let e = sys.with_parameters(&[bad]).unwrap_err().to_string();
        assert!(e.contains(needle), "{bad:?}: {e}");
    }
}

#[test]
fn a_file_system_brings_its_own_weights_target_and_initial_box() {
    let sys = example("cart_pole.toml");
    let w = CostWeights::for_system(&sys);
    assert_eq!(w.q, vec![1.0, 0.1, 10.0, 0.1]);
    assert_eq!(w.r, vec![0.01]);
    assert_eq!(sys.fixed_target(&[0.3, 0.0, 0.1, 0.0]), Some(vec![0.0; 4]));
    assert_eq!(sys.initial_box()[2].hi, 0.2);
    assert_eq!(
        sys.initial_state_at(&[0.5, 0.0, 1.0, 0.25]),
        vec![0.0, -0.2, 0.2, -0.1]
    );
    let pend = example("pendulum.toml");
    assert!(pend.prompt_words().goal.contains("upright"));
    assert_eq!(pend.fixed_target(&[0.1, 0.0]), Some(vec![0.0, 0.0]));
    assert_eq!(
        pend.prompt_words().state_units,
        vec!["radians", "radians per second"]
    );
    assert_eq!(
        pend.dynamics_text()[0],
        ("theta_dot".to_string(), "omega".to_string())
    );
    let orbit = example("orbit_raising.toml");
    assert!(orbit.controls()[0].periodic);
}
