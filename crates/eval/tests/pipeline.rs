//! Evaluation → files → plots → report → smoke check on a few real eval records, with the
//! expert, zero control and an untrained `tiny` model (short answers keep it fast).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use llmctrl_control::systems::by_name;
use llmctrl_eval::plots::{final_error_histogram, grpo_reward_curve, sft_loss_curve, trajectories};
use llmctrl_eval::smoke::{check_svg, is_png, PNG_SIGNATURE};
use llmctrl_eval::{
    evaluate, read, smoke_check, write, write_report, Controller, ControllerKind, EvalOptions,
    Evaluation, ModelPolicy,
};
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::dataset::generate_record;
use llmctrl_tasks::{Record, Strategy, Task};

fn records(system: &str, n: usize) -> Vec<Record> {
    let task = Task::new(system).unwrap();
    (0..n)
        .map(|i| generate_record(&task, 7, i, Strategy::Optimal).unwrap())
        .collect()
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("llmctrl-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Double-integrator records and their evaluation (expert, zero, untrained tiny model).
fn fixture() -> &'static (Vec<Record>, Evaluation) {
    static F: OnceLock<(Vec<Record>, Evaluation)> = OnceLock::new();
    F.get_or_init(|| {
        let recs = records("double_integrator", 4);
        let corpus: Vec<String> = recs.iter().map(|r| r.prompt.clone()).collect();
        let p = llmctrl_train::policy::load_policy("tiny", None, &corpus, 0, &Device::Cpu).unwrap();
        let policy =
            ModelPolicy::new("tiny", "tiny (untrained)", p.model, p.tok).with_max_new_tokens(6);
        let sys = by_name("double_integrator").unwrap();
        let controllers = [
            Controller::Expert,
            Controller::Zero,
            Controller::model(policy),
        ];
        let opts = EvalOptions {
            limit: Some(3),
            batch_size: 2,
            progress: false,
            shield: Some(llmctrl_eval::shield::ShieldRule::default()),
            plant: None,
            closed_loop: None,
        };
        let eval = evaluate(sys.as_ref(), &recs, &controllers, &opts).unwrap();
        (recs, eval)
    })
}

#[test]
fn expert_ratio_is_one_and_zero_ratio_matches_the_records() {
    let (recs, eval) = fixture();
    let s = &eval.summary;
    assert_eq!(s.states, 3, "--limit 3 of 4 records");
    assert_eq!(
        eval.controllers(),
        vec!["expert", "zero", "tiny", "tiny+shield"]
    );
    assert_eq!(eval.results.len(), 12);
    // Behind the shield the random model's plans never break a bound (the expert's do not),
    // and every intervention says why.
    let shielded = s.controller("tiny+shield").unwrap();
    assert_eq!(shielded.constraint_satisfaction, Some(1.0));
    assert!(shielded.shield_rate.is_some());
    for r in eval.of("tiny+shield") {
        let note = r.shield.as_ref().unwrap();
        assert_eq!(
            note.reason.is_some(),
            note.acting == llmctrl_eval::shield::Acting::Fallback
        );
    }
    let expert = s.controller("expert").unwrap();
    let r = expert.cost_ratio.as_ref().unwrap();
    assert!((r.mean - 1.0).abs() < 1e-12 && (r.p90 - 1.0).abs() < 1e-12);
    assert_eq!(expert.constraint_satisfaction, Some(1.0));
    // J of the expert and of zero control agree with the annotations the dataset computed.
    let zero = eval.of("zero");
    let mut ratios = Vec::new();
    for (row, rec) in zero.iter().zip(recs) {
        let m = row.metrics.as_ref().unwrap();
        assert!((m.cost - rec.zero_control.cost).abs() < 1e-9 * rec.zero_control.cost.max(1.0));
        let je = row.expert_cost.unwrap();
        assert!((je - rec.expert.cost).abs() < 1e-9 * je.max(1.0));
        ratios.push(rec.zero_control.cost / rec.expert.cost);
    }
    let mean = ratios.iter().sum::<f64>() / 3.0;
    let z = s.controller("zero").unwrap();
    assert!((z.cost_ratio.as_ref().unwrap().mean - mean).abs() < 1e-9 * mean);
    ratios.sort_by(f64::total_cmp);
    assert!((z.cost_ratio.as_ref().unwrap().median - ratios[1]).abs() < 1e-9 * mean);
    // Zero control ends where it starts (ẍ = 0 from rest is not rest unless v = 0): its final
    // error is at least the expert's.
    assert!(z.final_error.as_ref().unwrap().mean > expert.final_error.as_ref().unwrap().mean);
}

#[test]
fn plain_prompts_are_the_record_prompt_and_a_newline() {
    let (recs, eval) = fixture();
    for (rec, r) in recs.iter().zip(eval.of("tiny")) {
        assert_eq!(
            r.answer.as_ref().unwrap().prompt,
            format!("{}\n", rec.prompt)
        );
    }
}

#[test]
fn an_unparseable_answer_falls_back_to_zero_control() {
    let (_, eval) = fixture();
    let m = eval.summary.controller("tiny").unwrap();
    assert_eq!(m.kind, ControllerKind::Model);
    // Six tokens of an untrained model are never a protocol answer.
    assert_eq!(m.format_compliance, Some(0.0));
    assert_eq!(m.parse_success, Some(0.0));
    for (t, z) in eval.of("tiny").iter().zip(eval.of("zero")) {
        let a = t.answer.as_ref().unwrap();
        assert!(a.fallback && !a.format_ok && !a.parsed);
        assert!(a.tokens <= 6);
        // The model saw the record's prompt and the newline training puts before the answer.
        assert!(a.prompt.ends_with('\n') && a.prompt.contains("double integrator"));
        assert_eq!(t.controls, z.controls, "fallback is zero control");
        assert_eq!(t.metrics, z.metrics);
    }
}

#[test]
fn files_round_trip_and_the_report_references_every_plot() {
    let (_, eval) = fixture();
    let run = temp_dir("run");
    let files = write(eval, &run.join("eval")).unwrap();
    assert!(files.summary.is_file() && files.per_state.is_file());
    // No temp files left behind.
    let leftovers: Vec<_> = std::fs::read_dir(run.join("eval"))
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
    let back = read(&run.join("eval")).unwrap();
    assert_eq!(&back, eval);
    let lines = std::fs::read_to_string(&files.per_state).unwrap();
    assert_eq!(lines.lines().count(), 12);
    std::fs::write(run.join("config.toml"), "[sft]\nsteps = 2\n").unwrap();
    let logs = run.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let mut grpo = String::new();
    for k in 0..30 {
        let x = k as f64 / 30.0;
        grpo.push_str(&format!(
            "{{\"step\":{k},\"reward_mean\":{x},\"reward_std\":0.1,\"rewards\":[{},{}],\"components\":{{\"lqr\":{},\"format\":0.2}},\"kl\":0.01}}\n",
            x - 0.1,
            x + 0.1,
            x / 2.0
        ));
    }
    std::fs::write(logs.join("grpo.jsonl"), grpo).unwrap();
    let mut sft = String::new();
    for k in 0..40 {
        sft.push_str(&format!(
            "{{\"kind\":\"train\",\"step\":{k},\"loss\":{},\"lr\":0.0002,\"grad_norm\":1.0}}\n",
            3.0 / (1.0 + k as f64)
        ));
        if k % 10 == 9 {
            sft.push_str(&format!(
                "{{\"kind\":\"eval\",\"step\":{k},\"eval_loss\":{},\"format_compliance\":{},\"parse_success\":{}}}\n",
                3.5 / (1.0 + k as f64),
                k as f64 / 40.0,
                k as f64 / 39.0
            ));
        }
    }
    std::fs::write(logs.join("sft.jsonl"), sft).unwrap();
    let rep = write_report(&run).unwrap();
    let html = std::fs::read_to_string(&rep.html).unwrap();
    let md = std::fs::read_to_string(&rep.markdown).unwrap();
    // GRPO, SFT, states + controls of the model, histogram.
    assert_eq!(rep.plots.len(), 5, "{:?}", rep.plots);
    for p in &rep.plots {
        for f in [&p.png, &p.svg] {
            let rel = format!("plots/{}", f.file_name().unwrap().to_string_lossy());
            assert!(
                html.contains(&rel) && md.contains(&rel),
                "{rel} not referenced"
            );
        }
    }
    assert!(html.contains("<table") && html.contains("steps = 2"));
    // The results first, the configuration last.
    let at = |doc: &str, what: &str| doc.find(what).unwrap_or_else(|| panic!("no {what}"));
    assert!(at(&html, "<table") < at(&html, "class=\"sample\""));
    assert!(at(&html, "class=\"sample\"") < at(&html, "<h2>Configuration"));
    assert!(at(&md, "| controller |") < at(&md, "## Configuration"));
    assert!(at(&md, "## Training") < at(&md, "## Configuration"));
    for name in ["expert", "zero", "tiny"] {
        assert!(html.contains(&format!("<td>{name}</td>")));
    }
    assert_eq!(
        html.matches("class=\"sample\"").count(),
        3,
        "three sample answers"
    );
    let smoke = smoke_check(&run).unwrap();
    assert_eq!(smoke.pngs.len(), 5);
    assert_eq!(smoke.svgs.len(), 5);
    assert_eq!(
        smoke.evals[0].1,
        vec!["expert", "zero", "tiny", "tiny+shield"]
    );
    // A plot the report does not mention fails the check.
    std::fs::copy(&rep.plots[0].png, run.join("report/plots/stray.png")).unwrap();
    assert!(smoke_check(&run).is_err());
    std::fs::remove_dir_all(&run).unwrap();
}

/// Text elements of an SVG whose content equals `text`.
fn count_text(svg: &Path, text: &str) -> usize {
    let s = std::fs::read_to_string(svg).unwrap();
    let doc = roxmltree::Document::parse(&s).unwrap();
    doc.descendants()
        .filter(|n| n.has_tag_name("text") && n.text().map(str::trim) == Some(text))
        .count()
}

#[test]
fn trajectory_plots_have_one_panel_per_channel() {
    let sys = by_name("detumbling").unwrap();
    let recs = records("detumbling", 2);
    let eval = evaluate(
        sys.as_ref(),
        &recs,
        &[Controller::Expert, Controller::Zero],
        &EvalOptions::default(),
    )
    .unwrap();
    let dir = temp_dir("traj");
    let figs = trajectories(sys.as_ref(), &eval, "zero", 3, &dir).unwrap();
    assert_eq!(figs.len(), 2);
    for (f, panels) in figs.iter().zip([3, 3]) {
        assert_eq!(f.panels, panels);
        assert!(is_png(&f.png));
        assert!(check_svg(&f.svg).unwrap() > 10);
        // One time axis per panel, each labelled with its unit.
        assert_eq!(count_text(&f.svg, "t [s]"), panels);
    }
    assert_eq!(count_text(&figs[0].svg, "omega_1 [rad/s]"), 1);
    assert_eq!(count_text(&figs[1].svg, "u_1 [N*m]"), 1);
    let h = final_error_histogram(&eval, &dir).unwrap();
    assert_eq!(h.panels, 2);
    assert_eq!(count_text(&h.svg, "states"), 2);
    let png = std::fs::read(&h.png).unwrap();
    assert_eq!(&png[..8], &PNG_SIGNATURE);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn training_curves_survive_a_single_step() {
    let dir = temp_dir("curves");
    let one = vec![llmctrl_eval::logs::GrpoStep {
        step: 0,
        reward_mean: 0.5,
        reward_std: None,
        rewards: vec![0.4, 0.6],
        ..Default::default()
    }];
    let g = grpo_reward_curve(&one, &dir, "grpo").unwrap();
    assert_eq!(g.panels, 1);
    assert!(is_png(&g.png));
    check_svg(&g.svg).unwrap();
    let s = sft_loss_curve(&Default::default(), &dir, "sft").unwrap();
    assert!(is_png(&s.png));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Off-nominal plants: an empty perturbation file is the nominal plant exactly; a stronger
/// oscillator, a weaker actuator and a delay make the nominal expert's plans miss.
#[test]
fn a_perturbed_plant_changes_the_outcome_and_the_nominal_one_does_not() {
    use llmctrl_eval::plant::Plant;
    let recs = records("van_der_pol", 6);
    let sys = llmctrl_control::systems::by_name("van_der_pol").unwrap();
    let run = |plant: Option<Plant>| {
        let opts = EvalOptions {
            plant,
            ..EvalOptions::default()
        };
        evaluate(sys.as_ref(), &recs, &[Controller::Expert], &opts).unwrap()
    };
    let nominal = run(None);
    let same = run(Some(Plant::from_toml("van_der_pol", "").unwrap()));
    assert_eq!(nominal.results, same.results);
    let fe = |e: &Evaluation| {
        e.summary
            .controller("expert")
            .unwrap()
            .final_error
            .as_ref()
            .unwrap()
            .mean
    };
    for text in [
        "[plant]\nmu = 2.0\n",
        "[actuator]\ngain = 0.7\n",
        "[actuator]\ndelay_steps = 1\n",
        "[actuator]\nnoise = 0.2\nseed = 3\n",
    ] {
        let off = run(Some(Plant::from_toml("van_der_pol", text).unwrap()));
        assert!(
            fe(&off) > 3.0 * fe(&nominal),
            "{text}: {} vs {}",
            fe(&off),
            fe(&nominal)
        );
    }
}

/// Receding horizon: with K = N, a perfect sensor and the nominal plant, the closed loop is the
/// open loop exactly; under a perturbation, the expert replanning every step does better than
/// its open-loop plan.
#[test]
fn the_closed_loop_with_k_equal_n_is_the_open_loop_and_replanning_helps_off_nominal() {
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::plant::Plant;
    for name in ["double_integrator", "van_der_pol", "detumbling"] {
        let recs = records(name, 4);
        let sys = llmctrl_control::systems::by_name(name).unwrap();
        let run = |plant: Option<Plant>, every: Option<usize>| {
            let opts = EvalOptions {
                plant,
                closed_loop: every.map(|k| ClosedLoop {
                    every: k,
                    sensor_noise: 0.0,
                    seed: 0,
                }),
                ..EvalOptions::default()
            };
            evaluate(
                sys.as_ref(),
                &recs,
                &[Controller::Expert, Controller::Zero],
                &opts,
            )
            .unwrap()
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
        let fe = |e: &Evaluation| {
            e.summary
                .controller("expert")
                .unwrap()
                .final_error
                .as_ref()
                .unwrap()
                .mean
        };
        let off_open = run(plant(), None);
        let off_closed = run(plant(), Some(1));
        assert!(
            fe(&off_closed) < 0.7 * fe(&off_open),
            "{name}: closed {} vs open {}",
            fe(&off_closed),
            fe(&off_open)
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
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::plant::Plant;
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
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::degradation::read_points;
    use llmctrl_eval::plant::Plant;
    use llmctrl_eval::write_degradation_report;
    let recs = records("double_integrator", 4);
    let sys = by_name("double_integrator").unwrap();
    let root = temp_dir("degradation");
    let mut dirs = Vec::new();
    for (size, text) in [
        (0.0, None),
        (0.1, Some("size = 0.1\n[actuator]\ngain = 0.9\n")),
        (0.3, Some("size = 0.3\n[actuator]\ngain = 0.7\n")),
    ] {
        for every in [None, Some(5)] {
            let opts = EvalOptions {
                plant: text.map(|t| Plant::from_toml("double_integrator", t).unwrap()),
                closed_loop: every.map(|k| ClosedLoop {
                    every: k,
                    sensor_noise: 0.0,
                    seed: 0,
                }),
                ..EvalOptions::default()
            };
            let e = evaluate(
                sys.as_ref(),
                &recs,
                &[Controller::Expert, Controller::Zero],
                &opts,
            )
            .unwrap();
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
    let opts = EvalOptions {
        plant: Some(Plant::from_toml("double_integrator", "[actuator]\ngain = 0.8\n").unwrap()),
        ..EvalOptions::default()
    };
    let e = evaluate(sys.as_ref(), &recs, &[Controller::Expert], &opts).unwrap();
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
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::plant::Plant;
    let recs = records("orbit_raising", 3);
    let sys = by_name("orbit_raising").unwrap();
    let run = |plant: Option<Plant>, every: Option<usize>| {
        let opts = EvalOptions {
            plant,
            closed_loop: every.map(|k| ClosedLoop {
                every: k,
                sensor_noise: 0.0,
                seed: 0,
            }),
            ..EvalOptions::default()
        };
        evaluate(
            sys.as_ref(),
            &recs,
            &[Controller::Expert, Controller::Zero],
            &opts,
        )
        .unwrap()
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
    let fe = |e: &Evaluation| {
        e.summary
            .controller("expert")
            .unwrap()
            .final_error
            .as_ref()
            .unwrap()
            .mean
    };
    let weak = || Some(Plant::from_toml("orbit_raising", "[plant]\nthrust = 0.12645\n").unwrap());
    let off_open = fe(&run(weak(), None));
    for (every, gain) in [(5, 0.7), (1, 0.5)] {
        let off_closed = fe(&run(weak(), Some(every)));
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
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::plant::Plant;
    let recs = records("detumbling", 4);
    let sys = by_name("detumbling").unwrap();
    let plant = Plant::from_toml(
        "detumbling",
        "[plant]\ninertia_matrix_kg_m2 = [[14, 1.5, -1.0], [1.5, 10, 0.8], [-1.0, 0.8, 8]]\n",
    )
    .unwrap();
    let run = |plant: Option<Plant>, every: Option<usize>| {
        let opts = EvalOptions {
            plant,
            closed_loop: every.map(|k| ClosedLoop {
                every: k,
                sensor_noise: 0.0,
                seed: 0,
            }),
            ..EvalOptions::default()
        };
        let e = evaluate(sys.as_ref(), &recs, &[Controller::Expert], &opts).unwrap();
        e.summary.controllers[0].final_error.as_ref().unwrap().mean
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
    use llmctrl_eval::closed_loop::ClosedLoop;
    use llmctrl_eval::plant::Plant;
    let recs = records("double_integrator", 6);
    let sys = by_name("double_integrator").unwrap();
    let run = |plant: Option<Plant>, every: Option<usize>| {
        let opts = EvalOptions {
            plant,
            closed_loop: every.map(|k| ClosedLoop {
                every: k,
                sensor_noise: 0.0,
                seed: 0,
            }),
            ..EvalOptions::default()
        };
        evaluate(
            sys.as_ref(),
            &recs,
            &[Controller::Expert, Controller::Zero],
            &opts,
        )
        .unwrap()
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
    let fe = |e: &Evaluation| {
        e.summary
            .controller("expert")
            .unwrap()
            .final_error
            .as_ref()
            .unwrap()
            .mean
    };
    let clean = run(None, None);
    let closed = run(plant(noisy), Some(1));
    assert!(
        fe(&a) > 5.0 * fe(&clean) && fe(&closed) < 0.5 * fe(&a),
        "clean {}, noisy open {}, noisy closed {}",
        fe(&clean),
        fe(&a),
        fe(&closed)
    );
}

/// Completions generated elsewhere get the same metrics as a local model: the demonstrations
/// themselves, read back from a JSONL file, simulate to their own controls, follow the format
/// and name the right start; a record the file does not answer is a defect of that state only.
#[test]
fn completions_from_a_file_are_evaluated_like_a_model() {
    use llmctrl_eval::CompletionSet;
    let recs = records("double_integrator", 5);
    let dir = temp_dir("completions");
    let path = dir.join("vllm.jsonl");
    let mut lines = String::new();
    for r in &recs[..4] {
        lines.push_str(
            &serde_json::json!({"record_id": r.id, "completion": r.completion}).to_string(),
        );
        lines.push('\n');
    }
    std::fs::write(&path, &lines).unwrap();
    let set = CompletionSet::read("vllm", &path).unwrap();
    let sys = llmctrl_control::systems::by_name("double_integrator").unwrap();
    let eval = evaluate(
        sys.as_ref(),
        &recs,
        &[Controller::Expert, Controller::Completions(Box::new(set))],
        &EvalOptions::default(),
    )
    .unwrap();
    let rows = eval.of("vllm");
    for (row, rec) in rows.iter().zip(&recs).take(4) {
        let a = row.answer.as_ref().unwrap();
        assert!(a.format_ok && a.error.is_none(), "{:?}", a.defects);
        assert_eq!(row.controls, rec.controls);
        assert!(row.faithfulness.as_ref().unwrap().start_error.unwrap() < 1e-3);
    }
    let missing = rows[4].answer.as_ref().unwrap();
    assert!(missing.fallback && missing.error.as_deref().unwrap().contains(&recs[4].id));
    let s = eval.summary.controller("vllm").unwrap();
    assert_eq!(s.format_compliance, Some(0.8));
    // A bad line is an error that names it.
    std::fs::write(&path, format!("{lines}{{\"record_id\": 3}}\n")).unwrap();
    let err = CompletionSet::read("vllm", &path)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("line 5"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
