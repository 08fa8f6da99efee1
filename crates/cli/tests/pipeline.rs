//! End-to-end checks of the `llmctrl` binary: the smoke pipeline, resume after SIGKILL, and
//! the exit code of bad input.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{bin, dataset, ok, smoke_sft, tmp};

#[test]
fn smoke_run_writes_every_output() {
    let dir = tmp("run");
    let run = dir.join("run");
    ok(bin()
        .args([
            "run",
            "--system",
            "double_integrator",
            "--preset",
            "smoke",
            "--out",
        ])
        .arg(&run));
    let report = llmctrl_eval::smoke_check(&run).expect("every output exists and parses");
    let summary =
        llmctrl_eval::output::read_summary(&run.join("eval").join("summary.json")).unwrap();
    let names: Vec<&str> = summary
        .controllers
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    for want in ["expert", "zero", "sft", "grpo"] {
        assert!(names.contains(&want), "summary rows {names:?} lack {want}");
    }
    let _ = report;
    // A second run finds every stage done and only rewrites the report.
    let t = Instant::now();
    ok(bin()
        .args([
            "run",
            "--system",
            "double_integrator",
            "--preset",
            "smoke",
            "--out",
        ])
        .arg(&run));
    assert!(t.elapsed() < Duration::from_secs(60), "stages were redone");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `run --system all --joint`: the four runs, then one model on their data together,
/// evaluated on each system's own eval states and compared with each system's own model.
#[test]
fn joint_run_trains_one_model_and_compares_it_with_each_systems_own() {
    let dir = tmp("joint");
    let out = dir.join("all");
    let args = |c: &mut Command| {
        c.args([
            "run",
            "--system",
            "all",
            "--joint",
            "--preset",
            "smoke",
            "--eval-states",
            "2",
            "--out",
        ])
        .arg(&out);
    };
    let mut c = bin();
    args(&mut c);
    let printed = ok(&mut c);
    let joint = out.join("joint");
    let systems = [
        "double_integrator",
        "van_der_pol",
        "orbit_raising",
        "detumbling",
    ];
    let table = std::fs::read_to_string(joint.join("comparison.md")).unwrap();
    for s in systems {
        let summary =
            llmctrl_eval::output::read_summary(&joint.join("eval").join(s).join("summary.json"))
                .unwrap();
        assert_eq!(summary.system, s);
        assert_eq!(summary.states, 2);
        for want in ["expert", "zero", "joint_sft", "joint_grpo"] {
            assert!(summary.controller(want).is_some(), "{s} lacks {want}");
        }
        for model in ["own sft", "own grpo", "joint sft", "joint grpo"] {
            assert!(
                table.contains(&format!("| {s} | {model} |")),
                "{s} {model} missing from\n{table}"
            );
        }
    }
    assert!(printed.contains("| system | model |"), "{printed}");
    // One tokenizer: trained on every system's demonstrations, it holds each system's words
    // as tokens, which the double integrator's own does not.
    let vocab = |run: &Path| {
        std::fs::read_to_string(run.join("sft").join("model").join("tokenizer.json")).unwrap()
    };
    let (joint_vocab, di_vocab) = (vocab(&joint), vocab(&out.join("double_integrator")));
    for word in ["\"Ġspacecraft\"", "\"Ġorbit\"", "\"Ġoscillator\""] {
        assert!(joint_vocab.contains(word), "joint tokenizer lacks {word}");
        assert!(
            !di_vocab.contains(word),
            "the double integrator's has {word}"
        );
    }
    // A second run finds every stage done.
    let t = Instant::now();
    let mut c = bin();
    args(&mut c);
    ok(&mut c);
    assert!(t.elapsed() < Duration::from_secs(60), "stages were redone");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn manifest_step(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join("checkpoint").join("manifest.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["position"]["step"].as_u64()
}

#[test]
fn grpo_resumed_after_sigkill_matches_an_uninterrupted_run() {
    let dir = tmp("resume");
    let data = dataset(&dir, "double_integrator", 24);
    let sft = dir.join("sft");
    ok(&mut smoke_sft(&data, &sft));
    let cfg = dir.join("grpo.toml");
    std::fs::write(&cfg, "steps = 8\ncheckpoint_every = 1\n").unwrap();
    let grpo = |out: &Path| {
        let mut c = bin();
        c.args([
            "grpo",
            "--system",
            "double_integrator",
            "--preset",
            "smoke",
            "--ignore-gate",
            "--json",
            "--adapter",
        ])
        .arg(&sft)
        .arg("--data")
        .arg(&data)
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(out);
        c
    };
    let straight = dir.join("straight");
    ok(&mut grpo(&straight));

    let killed = dir.join("killed");
    let mut child = grpo(&killed)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    loop {
        if manifest_step(&killed).is_some_and(|s| s >= 2) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(600),
            "no checkpoint appeared"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    let at = manifest_step(&killed).unwrap();
    assert!(at < 8, "killed too late to test resume (step {at})");
    assert!(!killed.join("report.json").exists());
    ok(grpo(&killed).arg("--resume"));
    let a = std::fs::read(straight.join("model").join("model.safetensors")).unwrap();
    let b = std::fs::read(killed.join("model").join("model.safetensors")).unwrap();
    assert!(
        a == b,
        "the resumed run's weights differ from the uninterrupted run's"
    );
    // The resumed log has one line per step, like the uninterrupted one.
    let lines = |p: &Path| {
        std::fs::read_to_string(p.join("logs").join("grpo.jsonl"))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(lines(&straight), 8);
    assert_eq!(lines(&killed), 8);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_corrupt_checkpoint_is_refused_with_a_clear_message() {
    let dir = tmp("corrupt");
    let data = dataset(&dir, "double_integrator", 12);
    let sft = dir.join("sft");
    ok(&mut smoke_sft(&data, &sft));
    let ckpt = sft.join("checkpoint").join("trainable.safetensors");
    let bytes = std::fs::read(&ckpt).unwrap();
    std::fs::write(&ckpt, &bytes[..bytes.len() / 3]).unwrap();
    let out = bin()
        .args([
            "sft",
            "--system",
            "double_integrator",
            "--preset",
            "smoke",
            "--resume",
            "--data",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&sft)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("truncated or corrupt"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_exits_2_with_one_line_naming_the_fault() {
    let cases: [(&[&str], &str); 6] = [
        (
            &["expert", "--system", "pendulum", "--state", "1,2"],
            "unknown system 'pendulum'",
        ),
        (
            &["expert", "--system", "detumbling", "--state", "0.1,0.2"],
            "has 3 state values",
        ),
        (
            &["expert", "--system", "van_der_pol", "--state", "0.1,nan"],
            "not finite",
        ),
        (
            &[
                "simulate",
                "--system",
                "double_integrator",
                "--state",
                "0,0",
                "--controls",
                "/nonexistent.json",
            ],
            "/nonexistent.json",
        ),
        (
            &[
                "run",
                "--system",
                "double_integrator",
                "--preset",
                "huge",
                "--out",
                "/tmp/x",
            ],
            "unknown preset",
        ),
        (
            &[
                "run",
                "--system",
                "van_der_pol",
                "--joint",
                "--out",
                "/tmp/x",
            ],
            "--joint trains one model for all four systems: it needs --system all",
        ),
    ];
    for (args, needle) in cases {
        let out = bin().args(args).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
    let mut child = bin()
        .args([
            "simulate",
            "--system",
            "double_integrator",
            "--state",
            "0,0",
            "--controls",
            "-",
        ])
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child.stdin.take().unwrap().write_all(b"[1, 2, 3]").unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs 10 controls, got 3"));
}

#[test]
fn a_map_phase_trains_bare_examples_before_the_mix() {
    let dir = tmp("map-phase");
    let data = dataset(&dir, "double_integrator", 40);
    let cfg = dir.join("pre.toml");
    // Every mix example carries the user prompt, so it is longer than any bare one.
    std::fs::write(
        &cfg,
        "map_steps = 3\nmap_batch_size = 4\nsteps = 2\nbatch_size = 4\nbare_share = 0.0\n",
    )
    .unwrap();
    let out = dir.join("pre");
    ok(bin()
        .args([
            "pretrain",
            "--system",
            "double_integrator",
            "--preset",
            "smoke",
            "--data",
        ])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(&cfg));
    let log = std::fs::read_to_string(out.join("logs").join("pretrain.jsonl")).unwrap();
    let steps: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect();
    let numbers: Vec<u64> = steps.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(numbers, [1, 2, 3, 4, 5], "both phases, numbered on");
    let tokens: Vec<u64> = steps
        .iter()
        .map(|v| v["tokens"].as_u64().unwrap())
        .collect();
    let longest_bare = tokens[..3].iter().max().unwrap();
    let shortest_mix = tokens[3..].iter().min().unwrap();
    assert!(
        longest_bare < shortest_mix,
        "map steps {:?} should be shorter than mix steps {:?}",
        &tokens[..3],
        &tokens[3..]
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["steps"], 5);
    std::fs::remove_dir_all(&dir).unwrap();
}
