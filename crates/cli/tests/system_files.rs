//! `--system path/to/file.toml`: the commands on the example pendulum and cart-pole files, the
//! smoke pipeline on the pendulum, and what a bad or changed system file gets.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

use common::{bin, dataset, ok, tmp};

fn example(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../examples/systems")
        .join(name)
}

fn json(cmd: &mut Command) -> serde_json::Value {
    serde_json::from_str(&ok(cmd)).expect("the command prints JSON")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

fn numbers(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .expect("an array")
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

/// The state as the `--state` flag takes it.
fn state_arg(s: &[f64]) -> String {
    s.iter()
        .map(|x| format!("{x:?}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// `prompt`, `expert`, `simulate` and `data` on one system file: the prompt carries the
/// file's dynamics and target, the expert beats zero control and `simulate` reproduces its J,
/// every record's written controls simulate to the error it is annotated with, and the same
/// seed writes the same bytes.
fn commands_on(file: &str, s0: &[f64], dynamics: &str) {
    let path = example(file);
    let dir = tmp(&format!("sysfile-{file}"));
    let sys = path.to_str().unwrap();
    let desc = json(bin().args(["systems", "--json", "--system", sys]));
    let row = &desc["systems"][0];
    let n = row["states"].as_array().unwrap().len();
    assert_eq!(row["file"], sys);
    assert_eq!(n, s0.len());
    let name = row["name"].as_str().unwrap().to_string();

    let p = json(bin().args([
        "prompt",
        "--json",
        "--system",
        sys,
        "--state",
        &state_arg(s0),
    ]));
    let (system_prompt, user) = (p["system"].as_str().unwrap(), p["user"].as_str().unwrap());
    assert!(system_prompt.contains(dynamics), "{system_prompt}");
    assert!(user.contains(&format!("{:.3}", s0[0])), "{user}");
    assert_eq!(numbers(&p["target"]), vec![0.0; n]);

    let e = json(bin().args([
        "expert",
        "--json",
        "--system",
        sys,
        "--state",
        &state_arg(s0),
    ]));
    let controls = &e["controls"];
    let cost = e["cost"].as_f64().unwrap();
    std::fs::write(dir.join("u.json"), controls.to_string()).unwrap();
    let sim = json(
        bin()
            .args([
                "simulate",
                "--json",
                "--system",
                sys,
                "--state",
                &state_arg(s0),
            ])
            .arg("--controls")
            .arg(dir.join("u.json")),
    );
    let sim_cost = sim["cost"].as_f64().unwrap();
    assert!(
        (sim_cost - cost).abs() <= 1e-9 * cost,
        "simulate J {sim_cost} vs expert J {cost}"
    );
    std::fs::write(
        dir.join("zero.json"),
        serde_json::to_string(&vec![vec![0.0]; e["times"].as_array().unwrap().len() - 1]).unwrap(),
    )
    .unwrap();
    let zero = json(
        bin()
            .args([
                "simulate",
                "--json",
                "--system",
                sys,
                "--state",
                &state_arg(s0),
            ])
            .arg("--controls")
            .arg(dir.join("zero.json")),
    );
    assert!(cost < zero["cost"].as_f64().unwrap());
    assert!(e["violations"].as_array().unwrap().is_empty());

    let out = dir.join("data");
    for run in [&out, &dir.join("again")] {
        json(
            bin()
                .args([
                    "data",
                    "--json",
                    "--system",
                    sys,
                    "--samples",
                    "20",
                    "--seed",
                    "5",
                ])
                .arg("--out")
                .arg(run),
        );
    }
    for f in ["train.jsonl", "eval.jsonl"] {
        assert_eq!(
            std::fs::read(out.join(f)).unwrap(),
            std::fs::read(dir.join("again").join(f)).unwrap(),
            "the same seed must write the same {f}"
        );
    }
    let text = std::fs::read_to_string(out.join("train.jsonl")).unwrap();
    let records: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(records.len(), 18);
    let mut strategies: Vec<&str> = records
        .iter()
        .map(|r| r["strategy"].as_str().unwrap())
        .collect();
    strategies.sort();
    strategies.dedup();
    assert_eq!(
        strategies,
        ["alternative", "optimal", "recovery", "suboptimal"]
    );
    // Starts come from the file's `[initial]` box (recovery starts lie near the state bounds).
    let initial: Vec<Vec<f64>> = row["initial"]
        .as_array()
        .unwrap()
        .iter()
        .map(numbers)
        .collect();
    for r in records.iter().filter(|r| r["strategy"] != "recovery") {
        let s = numbers(&r["initial_state"]);
        assert!(
            s.iter()
                .zip(&initial)
                .all(|(x, b)| b[0] <= *x && *x <= b[1]),
            "{s:?} outside {initial:?}"
        );
    }
    for r in records.iter().take(6) {
        assert_eq!(r["system"], name.as_str());
        assert!(r["prompt"].as_str().unwrap().contains(dynamics));
        let completion = r["completion"].as_str().unwrap();
        assert!(
            completion.starts_with("<REASONING>\nPlan: "),
            "{completion}"
        );
        // The written controls, simulated by the CLI, end where the record says.
        let s = numbers(&r["initial_state"]);
        std::fs::write(dir.join("rec.json"), r["controls"].to_string()).unwrap();
        let sim = json(
            bin()
                .args([
                    "simulate",
                    "--json",
                    "--system",
                    sys,
                    "--state",
                    &state_arg(&s),
                ])
                .arg("--controls")
                .arg(dir.join("rec.json")),
        );
        let (got, want) = (
            sim["final_error"].as_f64().unwrap(),
            r["annotations"]["final_error"].as_f64().unwrap(),
        );
        assert!(
            (got - want).abs() <= 1e-9 * want.max(1e-6),
            "record {}: final error {got} simulated, {want} annotated",
            r["id"]
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_commands_take_the_pendulum_file() {
    commands_on(
        "pendulum.toml",
        &[0.3, -0.2],
        "omega_dot = (m*g*l*sin(theta) - b*omega + u)/(m*l^2)",
    );
}

#[test]
fn the_commands_take_the_cart_pole_file() {
    commands_on("cart_pole.toml", &[0.2, 0.0, 0.1, 0.0], "theta_dot = omega");
}

#[test]
fn smoke_run_on_the_pendulum_file_writes_a_report_and_guards_its_system() {
    let dir = tmp("sysfile-run");
    // A copy the test may edit.
    let file = dir.join("pendulum.toml");
    let text = std::fs::read_to_string(example("pendulum.toml")).unwrap();
    std::fs::write(&file, &text).unwrap();
    let run = dir.join("run");
    let cmd = || {
        let mut c = bin();
        c.args(["run", "--preset", "smoke", "--system"])
            .arg(&file)
            .arg("--out")
            .arg(&run);
        c
    };
    ok(&mut cmd());
    let report = llmctrl_eval::smoke_check(&run).expect("every output exists and parses");
    let _ = report;
    assert_eq!(
        std::fs::read_to_string(run.join("system.toml")).unwrap(),
        text
    );
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        config.starts_with("system = \"pendulum\"\nsystem_file = "),
        "{config}"
    );
    // The report rebuilt the system from its copy: the pendulum's trajectories are drawn.
    let plots: Vec<String> = std::fs::read_dir(run.join("report/plots"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert!(
        plots.iter().any(|p| p == "pendulum_states_grpo.png"),
        "{plots:?}"
    );
    // The same file continues (every stage done); an edited one is refused before anything
    // is written.
    ok(&mut cmd());
    std::fs::write(&file, text.replace("b = 0.5 ", "b = 0.6 ")).unwrap();
    let out = cmd().output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("another version"), "{}", stderr(&out));
    assert_eq!(
        std::fs::read_to_string(run.join("system.toml")).unwrap(),
        text
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `eval --closed-loop` replans a system file's expert on the shortened file: with K = N it is
/// the open loop, replanning every 2 steps from the exact state keeps the optimum's final error
/// (Bellman).
#[test]
fn eval_replans_a_system_file_in_closed_loop() {
    let dir = tmp("sysfile-closed-loop");
    let file = example("pendulum.toml");
    let sys = file.to_str().unwrap();
    let data = dataset(&dir, sys, 20);
    let eval = |out: &str, extra: &[&str]| {
        json(
            bin()
                .args(["eval", "--json", "--system", sys, "--data"])
                .arg(&data)
                .arg("--out")
                .arg(dir.join(out))
                .args(extra),
        )
    };
    let row = |v: &serde_json::Value, name: &str, what: &str| {
        v["summary"]["controllers"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == name)
            .map(|c| c[what]["mean"].as_f64().unwrap())
            .unwrap()
    };
    let open = eval("open", &[]);
    let full = eval("k10", &["--closed-loop", "10"]);
    let every2 = eval("k2", &["--closed-loop", "2"]);
    for name in ["expert", "zero"] {
        let (a, b) = (row(&open, name, "cost"), row(&full, name, "cost"));
        assert!(
            (a - b).abs() <= 1e-9 * a,
            "{name}: J {a} open, {b} with K = N"
        );
    }
    let (a, b) = (
        row(&open, "expert", "final_error"),
        row(&every2, "expert", "final_error"),
    );
    assert!(
        b < 1e-3 && (a - b).abs() < 1e-4,
        "final error {a} open, {b} every 2 steps"
    );
    assert!(dir.join("k2").join("system.toml").is_file());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `eval --perturb` on a system file: the plant's parameters differ, the plans do not. With
/// gravity and damping switched off the pendulum is a free rotor, omega' = u / (m l^2), so the
/// same expert torques on a bob twice as heavy change omega and theta - omega_0 T by exactly
/// half as much. An unknown parameter is one error naming it and the file's parameters.
#[test]
fn eval_perturbs_a_system_file_parameter_for_the_plant_only() {
    let dir = tmp("sysfile-perturb");
    let file = example("pendulum.toml");
    let sys = file.to_str().unwrap();
    let data = dataset(&dir, sys, 20);
    let eval = |name: &str, perturbation: &str| {
        let p = dir.join(format!("{name}.toml"));
        std::fs::write(&p, perturbation).unwrap();
        let mut cmd = bin();
        cmd.args(["eval", "--json", "--system", sys, "--data"])
            .arg(&data)
            .arg("--out")
            .arg(dir.join(name))
            .arg("--perturb")
            .arg(&p);
        cmd
    };
    // (start, controls, final state) of each expert row.
    let expert_rows = |name: &str| -> Vec<(Vec<f64>, serde_json::Value, Vec<f64>)> {
        let text = std::fs::read_to_string(dir.join(name).join("per_state.jsonl")).unwrap();
        text.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|r| r["controller"] == "expert")
            .map(|r| {
                (
                    numbers(&r["initial_state"]),
                    r["controls"].clone(),
                    numbers(&r["final_state"]),
                )
            })
            .collect()
    };
    ok(&mut eval("rotor", "[plant]\ng = 0.0\nb = 0\n"));
    ok(&mut eval(
        "heavy_rotor",
        "[plant]\ng = 0.0\nb = 0\nm = { scale = 2.0 }\n",
    ));
    ok(&mut eval("nominal", ""));
    let (light, heavy) = (expert_rows("rotor"), expert_rows("heavy_rotor"));
    // 20 samples leave 2 held-out eval states.
    assert!(light.len() >= 2 && light.len() == heavy.len());
    let horizon_s = 3.0;
    for ((s0, u1, f1), (s0b, u2, f2)) in light.iter().zip(&heavy) {
        assert_eq!((s0, u1), (s0b, u2), "the expert plans on the nominal file");
        let dw = (f1[1] - s0[1], f2[1] - s0[1]);
        let dth = (
            f1[0] - s0[0] - s0[1] * horizon_s,
            f2[0] - s0[0] - s0[1] * horizon_s,
        );
        for (what, (a, b)) in [("omega", dw), ("theta", dth)] {
            assert!(
                (b - a / 2.0).abs() <= 1e-9 * (1.0 + a.abs()),
                "{what}: {a} on the rotor, {b} with twice the mass"
            );
        }
        assert!(dw.0.abs() > 1e-3, "the torques move the rotor: {dw:?}");
    }
    // The nominal plant brings the pendulum upright; the rotor plant (no gravity to fight)
    // does not end there.
    let final_error = |name: &str| {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(name).join("summary.json")).unwrap(),
        )
        .unwrap();
        v["controllers"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["name"] == "expert")
            .map(|c| c["final_error"]["mean"].as_f64().unwrap())
            .unwrap()
    };
    assert!(final_error("nominal") < 1e-3, "{}", final_error("nominal"));
    assert!(final_error("rotor") > 10.0 * final_error("nominal"));

    let out = eval("typo", "[plant]\nmass = 2.0\n").output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let e = stderr(&out);
    assert!(
        e.contains("--perturb")
            && e.contains("[plant] mass: not a parameter of pendulum")
            && e.contains("m, l, g, b"),
        "{e}"
    );
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_system_file_exits_2_naming_file_line_and_column() {
    let dir = tmp("sysfile-bad");
    let text = std::fs::read_to_string(example("pendulum.toml"))
        .unwrap()
        .replace("- b*omega", "- bb*omega");
    let (line, col) = text
        .lines()
        .enumerate()
        .find_map(|(i, l)| l.find("bb*").map(|c| (i + 1, c + 1)))
        .unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, &text).unwrap();
    let prefix = format!("error: {}:{line}:{col}: ", bad.display());
    for args in [
        &["prompt", "--state", "0,0"][..],
        &["data", "--samples", "4", "--out", "unused"][..],
        &["systems"][..],
    ] {
        let out = bin()
            .args(&args[..1])
            .arg("--system")
            .arg(&bad)
            .args(&args[1..])
            .current_dir(&dir)
            .output()
            .unwrap();
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.starts_with(&prefix), "{args:?}: {err}");
        assert!(err.contains("unknown name `bb`"), "{err}");
    }
    assert!(!dir.join("unused").exists());
    // Not a system file at all: a directory, a missing file, bytes that are not text.
    std::fs::write(dir.join("binary.toml"), [0xff, 0xfe, 0x00]).unwrap();
    for (value, says) in [
        (dir.display().to_string(), "a directory"),
        (
            dir.join("missing.toml").display().to_string(),
            "cannot read",
        ),
        (
            dir.join("binary.toml").display().to_string(),
            "not a text file",
        ),
        ("pendulum".to_string(), "unknown system 'pendulum'"),
    ] {
        let out = bin()
            .args(["prompt", "--state", "0,0", "--system", &value])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{value}: {}", stderr(&out));
        assert!(stderr(&out).contains(says), "{value}: {}", stderr(&out));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
