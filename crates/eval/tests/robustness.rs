//! Off-nominal evaluation (issue 16): perturbed plants, the closed loop (receding horizon),
//! the shield judging each replan, process noise and the degradation report, on the expert and
//! zero control (and an untrained model where the shield needs one to replace).

use std::path::PathBuf;

use llmctrl_control::systems::by_name;
use llmctrl_eval::closed_loop::ClosedLoop;
use llmctrl_eval::plant::Plant;
use llmctrl_eval::smoke::{check_svg, is_png};
use llmctrl_eval::{evaluate, write, Controller, EvalOptions, Evaluation, ModelPolicy};
use llmctrl_lm::candle_core::Device;

mod common;

use common::{records, temp_dir};

/// The evaluation of `controllers` on `recs` with `plant` (the nominal model when `None`),
/// open loop or replanning every `every` steps with a perfect sensor.
fn run_on(
    system: &str,
    recs: &[llmctrl_tasks::Record],
    controllers: &[Controller],
    plant: Option<Plant>,
    every: Option<usize>,
) -> Evaluation {
    let sys = by_name(system).unwrap();
    let opts = EvalOptions {
        plant,
        closed_loop: every.map(|k| ClosedLoop {
            every: k,
            sensor_noise: 0.0,
            seed: 0,
        }),
        ..EvalOptions::default()
    };
    evaluate(sys.as_ref(), recs, controllers, &opts).unwrap()
}

/// The expert's mean final error in `e`.
fn expert_error(e: &Evaluation) -> f64 {
    e.summary
        .controller("expert")
        .unwrap()
        .final_error
        .as_ref()
        .unwrap()
        .mean
}

#[test]
fn a_perturbed_plant_changes_the_outcome_and_the_nominal_one_does_not() {
    let recs = records("van_der_pol", 6);
    let run =
        |plant: Option<Plant>| run_on("van_der_pol", &recs, &[Controller::Expert], plant, None);
    let nominal = run(None);
    let same = run(Some(Plant::from_toml("van_der_pol", "").unwrap()));
    assert_eq!(nominal.results, same.results);
    for text in [
        "[plant]\nmu = 2.0\n",
        "[actuator]\ngain = 0.7\n",
        "[actuator]\ndelay_steps = 1\n",
        "[actuator]\nnoise = 0.2\nseed = 3\n",
    ] {
        let off = run(Some(Plant::from_toml("van_der_pol", text).unwrap()));
        assert!(
            expert_error(&off) > 3.0 * expert_error(&nominal),
            "{text}: {} vs {}",
            expert_error(&off),
            expert_error(&nominal)
        );
    }
}

/// Receding horizon: with K = N, a perfect sensor and the nominal plant, the closed loop is the
/// open loop exactly; under a perturbation, the expert replanning every step does better than
/// its open-loop plan.
#[test]
fn the_closed_loop_with_k_equal_n_is_the_open_loop_and_replanning_helps_off_nominal() {
    for name in ["double_integrator", "van_der_pol", "detumbling"] {
        let recs = records(name, 4);
        let sys = by_name(name).unwrap();
        let run = |plant: Option<Plant>, every: Option<usize>| {
            run_on(
                name,
                &recs,
                &[Controller::Expert, Controller::Zero],
                plant,
                every,
            )
        };
        let open = run(None, None);
        let closed = run(None, Some(sys.steps()));
        for (a, b) in open.results.iter().zip(&closed.results) {
            assert_eq!(a.controller, b.controller);
            let (ma, mb) = (a.metrics.as_ref().unwrap(), b.metrics.as_ref().unwrap());
            assert!(
                (ma.cost - mb.cost).abs() <= 1e-9 * ma.cost.max(1.0),
                "{name} {}: {} vs {}",
                a.controller,
                ma.cost,
                mb.cost
            );
        }
        let perturbation = match name {
            "van_der_pol" => "[plant]\nmu = 2.0\n",
            "detumbling" => "[plant]\ninertia_kg_m2 = [16.8, 8.0, 9.6]\n",
            _ => "[actuator]\ngain = 0.7\n",
        };
        let plant = || Some(Plant::from_toml(name, perturbation).unwrap());
        let off_open = run(plant(), None);
        let off_closed = run(plant(), Some(1));
        assert!(
            expert_error(&off_closed) < 0.7 * expert_error(&off_open),
            "{name}: closed {} vs open {}",
            expert_error(&off_closed),
            expert_error(&off_open)
        );
    }
}

/// Behind the shield in the closed loop each replan is judged before it acts. With a rule that
/// rejects any plan costing more than the expert's own, every replan of an untrained model
/// (zero control: its answers do not parse) is replaced, so the shielded loop is the expert's
/// closed loop exactly, off nominal too, and the note names both replans. Judged once as a
/// whole, the sequence would have been the expert's open-loop plan, which a weak actuator
/// leaves far from the target.
#[test]
fn the_shield_judges_every_replan_of_the_closed_loop() {
    use llmctrl_eval::shield::{Acting, ShieldRule};
    let recs = records("double_integrator", 3);
    let corpus: Vec<String> = recs.iter().map(|r| r.prompt.clone()).collect();
    let p = llmctrl_train::policy::load_policy("tiny", None, &corpus, 0, &Device::Cpu).unwrap();
    let policy =
        ModelPolicy::new("tiny", "tiny (untrained)", p.model, p.tok).with_max_new_tokens(6);
    let sys = by_name("double_integrator").unwrap();
    let run = |every: Option<usize>, controllers: &[Controller]| {
        let opts = EvalOptions {
            plant: Some(Plant::from_toml("double_integrator", "[actuator]\ngain = 0.7\n").unwrap()),
            closed_loop: every.map(|k| ClosedLoop {
                every: k,
                sensor_noise: 0.0,
                seed: 0,
            }),
            shield: Some(ShieldRule {
                max_cost_ratio: Some(1.0),
            }),
            batch_size: 2,
            progress: false,
            limit: None,
        };
        evaluate(sys.as_ref(), &recs, controllers, &opts).unwrap()
    };
    let closed = run(Some(5), &[Controller::Expert, Controller::model(policy)]);
    let rows = |e: &Evaluation, name: &str| -> Vec<llmctrl_eval::StateResult> {
        e.results
            .iter()
            .filter(|r| r.controller == name)
            .cloned()
            .collect()
    };
    let (expert, shielded) = (rows(&closed, "expert"), rows(&closed, "tiny+shield"));
    assert_eq!(shielded.len(), 3);
    for (x, s) in expert.iter().zip(&shielded) {
        assert_eq!(x.controls, s.controls, "state {}", x.index);
        let note = s.shield.as_ref().unwrap();
        assert_eq!(note.acting, Acting::Fallback);
        let why = note.reason.as_deref().unwrap();
        assert!(why.starts_with("replaced at steps 0, 5: first "), "{why}");
        assert!(s.metrics.as_ref().unwrap().constraints_satisfied);
    }
    let fe = |rs: &[llmctrl_eval::StateResult]| -> f64 {
        rs.iter()
            .map(|r| r.metrics.as_ref().unwrap().final_error)
            .sum::<f64>()
            / rs.len() as f64
    };
    // The expert's open-loop plan on the weak actuator: what a shield judging the whole
    // sequence would have fallen back to.
    let open = run(None, &[Controller::Expert]);
    assert!(
        fe(&shielded) < 0.5 * fe(&rows(&open, "expert")),
        "shielded loop {} vs the expert's open loop {}",
        fe(&shielded),
        fe(&rows(&open, "expert"))
    );
}

/// Degradation plots: evaluations at three actuator gains (sizes 0, 0.1, 0.3), open loop and
/// replanning every 5 steps, give one figure with a curve per controller and loop; the
/// expert's open-loop error grows with the size; every bad input is an error naming it.
#[test]
fn degradation_plots_follow_the_size_of_the_perturbation() {
    use llmctrl_eval::degradation::read_points;
    use llmctrl_eval::write_degradation_report;
    let recs = records("double_integrator", 4);
    let root = temp_dir("degradation");
    let mut dirs = Vec::new();
    for (size, text) in [
        (0.0, None),
        (0.1, Some("size = 0.1\n[actuator]\ngain = 0.9\n")),
        (0.3, Some("size = 0.3\n[actuator]\ngain = 0.7\n")),
    ] {
        for every in [None, Some(5)] {
            let plant = text.map(|t| Plant::from_toml("double_integrator", t).unwrap());
            let e = run_on(
                "double_integrator",
                &recs,
                &[Controller::Expert, Controller::Zero],
                plant,
                every,
            );
            let c = e.summary.conditions.as_ref().unwrap();
            assert_eq!(
                (c.size, c.closed_loop),
                (text.map_or(Some(0.0), |_| Some(size)), every)
            );
            let dir = root.join(format!("size{size}_k{}", every.unwrap_or(10)));
            write(&e, &dir).unwrap();
            dirs.push(dir);
        }
    }
    let out = root.join("report");
    let files = write_degradation_report(&dirs, &out).unwrap();
    assert_eq!(files.plots.len(), 1);
    let plot = &files.plots[0];
    assert_eq!(plot.name, "double_integrator_degradation");
    assert!(is_png(&plot.png));
    check_svg(&plot.svg).unwrap();
    let html = std::fs::read_to_string(&files.html).unwrap();
    assert!(html.contains("expert, open loop") && html.contains("expert, closed loop K = 5"));
    assert!(html.contains("plots/double_integrator_degradation.png"));
    // Zero control is left out; the expert's open-loop error grows with the gain's error.
    let points = read_points(&dirs).unwrap();
    assert!(points.iter().all(|p| p.controller == "expert"));
    let open: Vec<f64> = points
        .iter()
        .filter(|p| p.closed_loop.is_none())
        .map(|p| p.final_error.unwrap())
        .collect();
    assert!(open[0] < open[1] && open[1] < open[2], "{open:?}");
    // Bad inputs.
    let err = |dirs: &[PathBuf]| {
        write_degradation_report(dirs, &out)
            .unwrap_err()
            .to_string()
    };
    assert!(err(&dirs[..1]).contains("two or more perturbation sizes; got 1"));
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = err(&[dirs[0].clone(), empty.clone()]);
    assert!(
        e.contains("empty") && e.contains("no summary.json there"),
        "{e}"
    );
    let e = err(&[dirs[0].clone(), dirs[0].clone()]);
    assert!(
        e.contains("both evaluate expert, open loop on double_integrator at size 0"),
        "{e}"
    );
    let e = err(&[dirs[0].clone(), dirs[3].clone()]);
    assert!(e.contains("at two sizes"), "{e}");
    // A perturbation without a size, and a summary from before the conditions were recorded.
    let unsized_dir = root.join("unsized");
    let plant = Plant::from_toml("double_integrator", "[actuator]\ngain = 0.8\n").unwrap();
    let e = run_on(
        "double_integrator",
        &recs,
        &[Controller::Expert],
        Some(plant),
        None,
    );
    write(&e, &unsized_dir).unwrap();
    let e = err(&[dirs[0].clone(), unsized_dir.clone()]);
    assert!(
        e.contains("unsized/summary.json") && e.contains("states no size"),
        "{e}"
    );
    let old = root.join("old");
    std::fs::create_dir_all(&old).unwrap();
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dirs[2].join("summary.json")).unwrap())
            .unwrap();
    v.as_object_mut().unwrap().remove("conditions");
    std::fs::write(old.join("summary.json"), v.to_string()).unwrap();
    let e = err(&[dirs[0].clone(), old]);
    assert!(e.contains("records no conditions"), "{e}");
    std::fs::remove_dir_all(&root).unwrap();
}

/// Orbit raising in the loop: each replan is the rest of the transfer, its clock (and so the
/// mass m0 − ṁ t) starting where the transfer stands. With K = N the loop is the open loop;
/// on the nominal plant the expert's re-solve at step 5 continues its own plan (Bellman's
/// principle on the discrete problem), so K = 5 ends where the open loop does.
#[test]
fn orbit_raising_replans_with_the_clock_of_the_transfer() {
    let recs = records("orbit_raising", 3);
    let run = |plant: Option<Plant>, every: Option<usize>| {
        run_on(
            "orbit_raising",
            &recs,
            &[Controller::Expert, Controller::Zero],
            plant,
            every,
        )
    };
    let open = run(None, None);
    let costs = |e: &Evaluation| -> Vec<(f64, f64)> {
        e.results
            .iter()
            .map(|r| {
                let m = r.metrics.as_ref().unwrap();
                (m.final_error, m.cost)
            })
            .collect()
    };
    let whole = run(None, Some(10));
    for (a, b) in open.results.iter().zip(&whole.results) {
        assert_eq!(
            (&a.final_state, &a.metrics),
            (&b.final_state, &b.metrics),
            "{}",
            a.controller
        );
    }
    let closed = run(None, Some(5));
    for ((fa, ja), (fb, jb)) in costs(&open).into_iter().zip(costs(&closed)) {
        assert!(
            (ja - jb).abs() <= 1e-6 * ja && (fa - fb).abs() <= 1e-6,
            "K = 5: open J {ja} final error {fa}, closed J {jb} final error {fb}"
        );
    }
    // 10 % less thrust: the nominal plan comes short of circular; replanning from where the
    // weaker plant really is ends closer (it cannot reach the nominal radius either way).
    let weak = || Some(Plant::from_toml("orbit_raising", "[plant]\nthrust = 0.12645\n").unwrap());
    let off_open = expert_error(&run(weak(), None));
    for (every, gain) in [(5, 0.7), (1, 0.5)] {
        let off_closed = expert_error(&run(weak(), Some(every)));
        assert!(
            off_closed < gain * off_open,
            "K = {every}: closed {off_closed} vs open {off_open}"
        );
    }
}

/// Detumbling on a body with products of inertia: the nominal (diagonal) expert's open-loop
/// plan misses rest, and re-solving every step from the measured rates on the same nominal
/// model gets much closer.
#[test]
fn products_of_inertia_hurt_the_open_loop_and_replanning_recovers() {
    let recs = records("detumbling", 4);
    let plant = Plant::from_toml(
        "detumbling",
        "[plant]\ninertia_matrix_kg_m2 = [[14, 1.5, -1.0], [1.5, 10, 0.8], [-1.0, 0.8, 8]]\n",
    )
    .unwrap();
    let run = |plant: Option<Plant>, every: Option<usize>| {
        expert_error(&run_on(
            "detumbling",
            &recs,
            &[Controller::Expert],
            plant,
            every,
        ))
    };
    let (nominal, open, closed) = (
        run(None, None),
        run(Some(plant.clone()), None),
        run(Some(plant), Some(1)),
    );
    assert!(
        open > 10.0 * nominal.max(1e-4) && closed < 0.5 * open,
        "nominal {nominal}, open {open}, closed {closed}"
    );
}

/// Process noise: zero σ reproduces the noise-free evaluation bit for bit, open and closed
/// loop; the same seed gives the same trajectories, another seed others; the expert replanning
/// every step from the disturbed state ends closer than its open-loop plan, which cannot see
/// the disturbances.
#[test]
fn process_noise_is_seeded_and_zero_noise_changes_nothing() {
    let recs = records("double_integrator", 6);
    let run = |plant: Option<Plant>, every: Option<usize>| {
        run_on(
            "double_integrator",
            &recs,
            &[Controller::Expert, Controller::Zero],
            plant,
            every,
        )
    };
    let plant = |text: &str| Some(Plant::from_toml("double_integrator", text).unwrap());
    for every in [None, Some(1)] {
        let clean = run(None, every);
        for quiet in [
            "[noise]\nprocess_std = [0.0, 0.0]\nseed = 9\n",
            "[noise]\nprocess_std = []\n",
        ] {
            assert_eq!(clean.results, run(plant(quiet), every).results, "{quiet}");
        }
    }
    let noisy = "[noise]\nprocess_std = [0.02, 0.05]\nseed = 1\n";
    let a = run(plant(noisy), None);
    assert_eq!(a.results, run(plant(noisy), None).results);
    let other = run(plant(&noisy.replace("seed = 1", "seed = 2")), None);
    let finals = |e: &Evaluation| -> Vec<Vec<f64>> {
        e.results
            .iter()
            .map(|r| r.final_state.clone().unwrap())
            .collect()
    };
    assert_ne!(finals(&a), finals(&other));
    // The expert's row is its own denominator under the same noise: ratio 1 on every state.
    for r in a.of("expert") {
        assert_eq!(r.cost_ratio, Some(1.0), "{}", r.record_id);
    }
    let clean = run(None, None);
    let closed = run(plant(noisy), Some(1));
    assert!(
        expert_error(&a) > 5.0 * expert_error(&clean)
            && expert_error(&closed) < 0.5 * expert_error(&a),
        "clean {}, noisy open {}, noisy closed {}",
        expert_error(&clean),
        expert_error(&a),
        expert_error(&closed)
    );
}
