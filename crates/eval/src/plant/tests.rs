use super::*;

#[test]
fn perturbation_keys_are_checked() {
    let p = Plant::from_toml("van_der_pol", "[plant]\nmu = 1.6\n[actuator]\ngain = 0.9\n").unwrap();
    assert!(matches!(p.spec(), Some(SystemSpec::VanDerPol(v)) if v.mu == 1.6));
    assert_eq!(p.actuator.gain, 0.9);
    let sized = Plant::from_toml("van_der_pol", "size = 0.6\n[plant]\nmu = 1.6\n").unwrap();
    assert_eq!(sized.size, Some(0.6));
    for (bad, needle) in [
        ("size = nan\n", "size = NaN: expected a finite number"),
        ("size = \"big\"\n", "size"),
        (
            "[plant]\nmu = 1.6\nsize = 0.6\n",
            "`size` is a top-level key: write it before the first [table]",
        ),
        ("[plant]\nmuu = 1.6\n", "muu"),
        ("[actuator]\ngian = 0.9\n", "gian"),
        ("[plants]\nmu = 1.0\n", "plants"),
        ("[plant]\nsteps = 5\n", "steps"),
        ("[actuator]\ndelay_steps = 10\n", "delay_steps"),
        ("[actuator]\ngain = -1.0\n", "gain"),
    ] {
        let e = Plant::from_toml("van_der_pol", bad).unwrap_err();
        assert!(e.contains(needle), "{bad}: {e}");
    }
}

#[test]
fn a_detumbling_plant_takes_a_full_inertia_tensor() {
    let diag = "[plant]\ninertia_matrix_kg_m2 = [[16.8, 0, 0], [0, 8.0, 0], [0, 0, 9.6]]\n";
    let principal = "[plant]\ninertia_kg_m2 = [16.8, 8.0, 9.6]\n";
    assert_eq!(
        Plant::from_toml("detumbling", diag).unwrap(),
        Plant::from_toml("detumbling", principal).unwrap()
    );
    let full = Plant::from_toml(
            "detumbling",
            "[plant]\ninertia_matrix_kg_m2 = [[14, 0.7, -0.4], [0.7, 10, 0.3], [-0.4, 0.3, 8]]\nhorizon_s = 5.0\n",
        );
    assert!(full.unwrap_err().contains("horizon_s"));
    let full = Plant::from_toml(
        "detumbling",
        "[plant]\ninertia_matrix_kg_m2 = [[14, 0.7, -0.4], [0.7, 10, 0.3], [-0.4, 0.3, 8]]\n",
    )
    .unwrap();
    assert!(matches!(full.model, PlantModel::FullInertia(_)));
    let sys = full.system();
    assert_eq!(sys.name(), "detumbling");
    assert_eq!(
        &sys.parameters()[3..],
        &[("J12", 0.7), ("J13", -0.4), ("J23", 0.3)]
    );
    // The closed loop's first steps are the same body.
    let first = full.first_steps(3).unwrap();
    assert_eq!(first.steps(), 3);
    assert_eq!(first.parameters(), sys.parameters());
    assert!((first.step_s() - sys.step_s()).abs() < 1e-15);
    for (system, bad, needle) in [
            (
                "van_der_pol",
                "[plant]\ninertia_matrix_kg_m2 = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n",
                "only detumbling has an inertia tensor, not van_der_pol",
            ),
            (
                "detumbling",
                "[plant]\ninertia_kg_m2 = [14, 10, 8]\ninertia_matrix_kg_m2 = [[14, 0, 0], [0, 10, 0], [0, 0, 8]]\n",
                "both set the inertia",
            ),
            (
                "detumbling",
                "[plant]\ninertia_matrix_kg_m2 = [14, 10, 8]\n",
                "expected three rows of three numbers",
            ),
            (
                "detumbling",
                "[plant]\ninertia_matrix_kg_m2 = [[14, 0, 0], [0, 10, \"x\"], [0, 0, 8]]\n",
                "expected three rows of three numbers",
            ),
            (
                "detumbling",
                "[plant]\ninertia_matrix_kg_m2 = [[14, 1, 0], [0, 10, 0], [0, 0, 8]]\n",
                "[plant] inertia_matrix_kg_m2: the inertia tensor is not symmetric: J[0][1] = 1 but J[1][0] = 0",
            ),
            (
                "detumbling",
                "[plant]\ninertia_matrix_kg_m2 = [[14, 0, 0], [0, -10, 0], [0, 0, 8]]\n",
                "not positive definite",
            ),
        ] {
            let e = Plant::from_toml(system, bad).unwrap_err();
            assert!(e.contains(needle), "{bad}: {e}");
        }
}

#[test]
fn process_noise_is_checked_and_seeded() {
    let p = Plant::from_toml(
        "van_der_pol",
        "[noise]\nprocess_std = [0.01, 0.02]\nseed = 4\n",
    )
    .unwrap();
    assert_eq!(p.noise.process_std, vec![0.01, 0.02]);
    for (bad, needle) in [
        ("[noise]\nprocess = 0.1\n", "process"),
        (
            "[noise]\nprocess_std = [0.1]\n",
            "process_std has 1 values; van_der_pol has 2 states: x",
        ),
        (
            "[noise]\nprocess_std = [0.1, -0.1]\n",
            "process_std[1] = -0.1 (v)",
        ),
        (
            "[noise]\nprocess_std = [0.1, nan]\n",
            "process_std[1] = NaN",
        ),
    ] {
        let e = Plant::from_toml("van_der_pol", bad).unwrap_err();
        assert!(e.contains(needle), "{bad}: {e}");
    }
    // The same seed draws the same disturbances; another seed others; a prefix of the
    // horizon draws what the whole horizon draws in those steps.
    let sys = p.system();
    let u = [0.5; 10];
    let run = |p: &Plant, index| p.rollout(sys.as_ref(), &[0.3, -0.2], &u, index).unwrap();
    assert_eq!(run(&p, 2), run(&p, 2));
    assert_ne!(run(&p, 2).final_state(), run(&p, 3).final_state());
    let mut q = p.clone();
    q.noise.seed = 5;
    assert_ne!(run(&p, 2).final_state(), run(&q, 2).final_state());
    // Over many states and steps, w_k has mean 0 and standard deviation σ per state, and
    // the two states' draws are uncorrelated (5 % and 0.05 are ~3.5 standard errors at
    // 8000 draws).
    let draws: Vec<[f64; 2]> = (0..800)
        .flat_map(|i| (0..10).map(move |k| (i, k)))
        .map(|(i, k)| {
            let mut y = [0.0, 0.0];
            p.noise.disturb(i, k, &mut y);
            y
        })
        .collect();
    let n = draws.len() as f64;
    for (j, sd) in [0.01, 0.02].into_iter().enumerate() {
        let mean = draws.iter().map(|d| d[j]).sum::<f64>() / n;
        let var = draws.iter().map(|d| (d[j] - mean).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 0.05 * sd, "state {j}: mean {mean}");
        assert!(
            (var.sqrt() / sd - 1.0).abs() < 0.05,
            "state {j}: sd {}",
            var.sqrt()
        );
    }
    let corr = draws.iter().map(|d| d[0] * d[1]).sum::<f64>() / n / (0.01 * 0.02);
    assert!(corr.abs() < 0.05, "correlation {corr}");
}

#[test]
fn a_system_file_plant_sets_or_scales_its_parameters() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../examples/systems/pendulum.toml"
    );
    let sys = FileSystem::from_path(path).unwrap();
    let p = Plant::from_toml_for(
        &sys,
        "[plant]\nm = 2\nl = { scale = 1.5 }\n[actuator]\ngain = 0.9\n",
    )
    .unwrap();
    let params = p.system().parameters();
    assert_eq!(&params[..2], &[("m", 2.0), ("l", 1.5)]);
    assert_eq!(p.actuator.gain, 0.9);
    assert!(p.spec().is_none());
    // An empty file is the nominal file.
    let same = Plant::from_toml_for(&sys, "").unwrap();
    assert_eq!(same.system().parameters(), sys.parameters());
    for (bad, needle) in [
        (
            "[plant]\nmass = 2.0\n",
            "[plant] mass: not a parameter of pendulum",
        ),
        ("[plant]\nm = \"2\"\n", "expected a number"),
        ("[plant]\nm = { scal = 2.0 }\n", "{ scale = factor }"),
        ("[plant]\nm = { scale = \"x\" }\n", "m.scale"),
        ("[plant]\nsteps = 5\n", "steps"),
        ("[plant]\nm = 0.0\n", "not finite at the target"),
        ("[actuator]\ndelay_steps = 10\n", "delay_steps"),
    ] {
        let e = Plant::from_toml_for(&sys, bad).unwrap_err();
        assert!(e.contains(needle), "{bad}: {e}");
    }
}

#[test]
fn the_actuator_scales_delays_and_bounds() {
    let p = Plant::from_toml(
        "double_integrator",
        "[actuator]\ngain = 2.0\ndelay_steps = 2\n",
    )
    .unwrap();
    let plan: Vec<f64> = (0..10).map(|k| 0.1 * k as f64 + 1.0).collect();
    let got = p.actuate(p.system().as_ref(), &plan, 0);
    assert_eq!(&got[..2], &[0.0, 0.0]);
    assert!((got[2] - 2.0).abs() < 1e-12);
    // 2 × 1.5 = 3.0 is the bound; 2 × 1.7 is clipped to it.
    assert!((got[9] - 3.0).abs() < 1e-12);
    // The nominal plant changes nothing.
    let n = Plant::nominal("double_integrator").unwrap();
    assert_eq!(n.actuate(n.system().as_ref(), &[0.5; 10], 3), vec![0.5; 10]);
}
