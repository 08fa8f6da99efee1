//! Evaluation → files → plots → report → smoke check on a few real eval records, with the
//! expert, zero control and an untrained `tiny` model (short answers keep it fast).

use std::path::Path;
use std::sync::OnceLock;

use llmctrl_control::systems::by_name;
use llmctrl_eval::plots::{final_error_histogram, grpo_reward_curve, sft_loss_curve, trajectories};
use llmctrl_eval::smoke::{check_svg, is_png, PNG_SIGNATURE};
use llmctrl_eval::{
    evaluate, read, smoke_check, write, write_report, Controller, ControllerKind, EvalOptions,
    Evaluation, ModelPolicy,
};
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::Record;

mod common;

use common::{records, temp_dir};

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
