//! Issue 16 from the command line: `eval --process-noise` and `report --eval`'s degradation
//! plots, with the errors a careless user gets.

use std::path::Path;
use std::process::{Command, Output};

mod common;

use common::{bin, tmp};

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("llmctrl runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn ok(cmd: &mut Command) -> serde_json::Value {
    serde_json::from_str(&common::ok(cmd)).unwrap_or(serde_json::Value::Null)
}

fn eval(data: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = bin();
    c.args(["eval", "--json", "--system", "double_integrator", "--data"])
        .arg(data)
        .arg("--out")
        .arg(out)
        .args(extra);
    c
}

fn expert_final_error(v: &serde_json::Value) -> f64 {
    v["summary"]["controllers"][0]["final_error"]["mean"]
        .as_f64()
        .unwrap()
}

/// `--process-noise σ`: the same seed gives the same evaluation, σ = 0 the noise-free one; the
/// summary records σ as the size; a negative σ, or one next to a file's own process noise,
/// exits 2 with one line naming it.
#[test]
fn process_noise_from_the_command_line_is_seeded_and_recorded() {
    let dir = tmp("process-noise");
    let data = dir.join("data");
    ok(bin()
        .args(["data", "--json", "--system", "double_integrator"])
        .args(["--samples", "40", "--out"])
        .arg(&data));
    let clean = ok(&mut eval(&data, &dir.join("clean"), &[]));
    let zero = ok(&mut eval(
        &data,
        &dir.join("zero"),
        &["--process-noise", "0"],
    ));
    assert_eq!(clean["summary"], zero["summary"]);
    let a = ok(&mut eval(
        &data,
        &dir.join("a"),
        &["--process-noise", "0.05"],
    ));
    let b = ok(&mut eval(
        &data,
        &dir.join("b"),
        &["--process-noise", "0.05"],
    ));
    assert_eq!(a["summary"], b["summary"]);
    assert!(expert_final_error(&a) > 10.0 * expert_final_error(&clean));
    let c = &a["summary"]["conditions"];
    assert_eq!(c["size"], 0.05);
    // 0.05 of the half-range of x, v ∈ [−1, 1].
    assert_eq!(c["process_std"], serde_json::json!([0.05, 0.05]));

    let p = dir.join("noisy.toml");
    std::fs::write(&p, "[noise]\nprocess_std = [0.01, 0.01]\n").unwrap();
    for (args, needle) in [
        (
            vec!["--process-noise=-0.1"],
            "--process-noise -0.1: expected a number >= 0",
        ),
        (
            vec!["--process-noise", "0.1", "--perturb", p.to_str().unwrap()],
            "already sets [noise] process_std; give one",
        ),
    ] {
        let out = run(&mut eval(&data, &dir.join("bad"), &args));
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let e = stderr(&out);
        assert!(e.contains(needle) && e.trim().lines().count() == 1, "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `report --eval A --eval B --out DIR`: the nominal plant (an empty perturbation file is size
/// 0) and a 10 % weaker actuator give the degradation figure; one evaluation, or one whose
/// perturbation states no size, exits 2 naming what to do.
#[test]
fn report_eval_draws_the_degradation_plots() {
    let dir = tmp("degradation");
    let data = dir.join("data");
    ok(bin()
        .args(["data", "--json", "--system", "double_integrator"])
        .args(["--samples", "40", "--out"])
        .arg(&data));
    let perturb = |name: &str, text: &str| {
        let p = dir.join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let nominal = perturb("nominal", "");
    let weak = perturb("weak", "size = 0.1\n[actuator]\ngain = 0.9\n");
    let unsized_file = perturb("unsized", "[actuator]\ngain = 0.8\n");
    for (name, file) in [("e0", &nominal), ("e1", &weak), ("e2", &unsized_file)] {
        ok(&mut eval(&data, &dir.join(name), &["--perturb", file]));
    }
    let report = |evals: &[&str]| {
        let mut c = bin();
        c.arg("report");
        for e in evals {
            c.arg("--eval").arg(dir.join(e));
        }
        c.arg("--out").arg(dir.join("report"));
        run(&mut c)
    };
    let out = report(&["e0", "e1"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let plots = dir.join("report/plots");
    for ext in ["png", "svg"] {
        let f = plots.join(format!("double_integrator_degradation.{ext}"));
        assert!(
            std::fs::metadata(&f).unwrap().len() > 1000,
            "{}",
            f.display()
        );
    }
    assert!(dir.join("report/index.html").is_file());
    for (evals, needle) in [
        (&["e0"][..], "two or more perturbation sizes; got 1"),
        (
            &["e0", "e2"][..],
            "states no size: add a top-level `size = …`",
        ),
        (&["e0", "nowhere"][..], "no summary.json there"),
    ] {
        let out = report(evals);
        assert_eq!(out.status.code(), Some(2), "{evals:?}");
        assert!(stderr(&out).contains(needle), "{}", stderr(&out));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `control --closed-loop K`: at K = N the loop is the one decision of `control` (the same
/// prompt, answer and controls), at K = 5 it replans at steps 0 and 5 and the expert's loop
/// on the nominal model is its open-loop plan's cost; behind the shield every replan has a
/// decision; a K outside 1..=N exits 2 naming the range.
#[test]
fn control_replans_in_a_closed_loop_from_the_command_line() {
    let control = |extra: &[&str]| {
        let mut c = bin();
        c.args([
            "control",
            "--json",
            "--system",
            "double_integrator",
            "--state",
            "0.5,-0.2",
            "--model",
            "tiny",
            "--max-tokens",
            "24",
        ])
        .args(extra);
        c
    };
    let one = ok(&mut control(&[]));
    let whole = ok(&mut control(&["--closed-loop", "10"]));
    let controls: Vec<f64> = one["model"]["controls"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
        .collect();
    let looped: Vec<f64> = whole["model"]["controls"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(controls, looped);
    assert_eq!(whole["model"]["replans"].as_array().unwrap().len(), 1);
    let five = ok(&mut control(&["--closed-loop", "5", "--shield"]));
    let replans = five["model"]["replans"].as_array().unwrap();
    let steps: Vec<u64> = replans
        .iter()
        .map(|r| r["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, [0, 5]);
    assert!(replans.iter().all(|r| r["shield"]["acting"].is_string()));
    let j = |v: &serde_json::Value| v["expert"]["metrics"]["cost"].as_f64().unwrap();
    // The principle of optimality: the re-solved expert on the nominal model keeps its plan.
    assert!(
        (j(&five) - j(&whole)).abs() <= 1e-6 * j(&whole),
        "{} vs {}",
        j(&five),
        j(&whole)
    );
    for k in ["0", "11"] {
        let out = run(&mut control(&["--closed-loop", k]));
        assert_eq!(out.status.code(), Some(2));
        assert!(
            stderr(&out).contains("expected a number of steps from 1 to 10"),
            "{}",
            stderr(&out)
        );
    }
}
