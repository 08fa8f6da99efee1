//! The CLI as a careless or hostile user tries it (issue 12): one test per defect that the
//! issue lists, each reproducing it first. Every fault gets one clear line and the right exit
//! status (2: the input; 1: the machine; 130: interrupted), and nothing finished is lost.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;

use common::{bin, smoke_sft, tmp};

fn run(cmd: &mut Command) -> Output {
    cmd.stdin(Stdio::null()).output().expect("llmctrl runs")
}

/// Runs `cmd`, expects exit status `code` and a one-line error containing `needle`.
fn fails(cmd: &mut Command, code: i32, needle: &str) -> String {
    let out = run(cmd);
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(code), "{cmd:?}: {err}");
    assert!(err.contains(needle), "{cmd:?}: {err:?} lacks {needle:?}");
    assert!(!err.contains("panicked"), "{cmd:?} panicked: {err}");
    err
}

/// `llmctrl data` on the double integrator with `samples` (the caller adds `--out`).
fn data_cmd(samples: &str) -> Command {
    let mut c = bin();
    c.args([
        "data",
        "--system",
        "double_integrator",
        "--samples",
        samples,
    ]);
    c
}

fn data_dir(root: &Path) -> PathBuf {
    common::dataset(root, "double_integrator", 20)
}

/// A small HF directory of the built-in model, with its tokenizer.
fn model_dir(root: &Path, name: &str) -> PathBuf {
    let text = "Control a double integrator. <CONTROLS> 0.1, 0.2 </CONTROLS>";
    common::tiny_model_dir(root, name, text, 64)
}

/// Defect 1: a model whose weights are not finite made sampling panic and `score` print NaN.
#[test]
fn a_model_with_nan_weights_is_refused_by_name() {
    let root = tmp("nan");
    let dir = model_dir(&root, "nan");
    let path = dir.join("model.safetensors");
    let device = llmctrl_lm::candle_core::Device::Cpu;
    let mut t = llmctrl_lm::candle_core::safetensors::load(&path, &device).unwrap();
    let name = "model.layers.0.mlp.down_proj.weight";
    let w = t[name].clone();
    let mut v: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    v[0] = f32::NAN;
    t.insert(
        name.into(),
        llmctrl_lm::candle_core::Tensor::from_vec(v, w.dims(), &device).unwrap(),
    );
    llmctrl_lm::candle_core::safetensors::save(&t, &path).unwrap();
    let m = dir.display().to_string();
    fails(
        bin().args(["generate", "--model", &m, "--prompt", "Control"]),
        2,
        name,
    );
    fails(
        bin().args(["score", "--model", &m, "--text", "Control a"]),
        2,
        "not finite",
    );
    std::fs::remove_dir_all(&root).unwrap();
}

/// Defect 2: `sft` without `--resume` rewrote a finished run's files before it validated
/// anything, and a successful run overwrote an earlier one without a word.
#[test]
fn sft_never_writes_over_a_finished_run_unasked() {
    let root = tmp("sft");
    let data = data_dir(&root);
    let sft = root.join("sft");
    let out = run(&mut smoke_sft(&data, &sft));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let snapshot = |d: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        let mut files = Vec::new();
        let mut stack = vec![d.to_path_buf()];
        while let Some(p) = stack.pop() {
            for e in std::fs::read_dir(&p).unwrap() {
                let e = e.unwrap().path();
                if e.is_dir() {
                    stack.push(e);
                } else {
                    files.push((e.clone(), std::fs::read(&e).unwrap()));
                }
            }
        }
        files.sort();
        files
    };
    let before = snapshot(&sft);
    // An empty dataset into the finished run: refused, and not one byte changes.
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("train.jsonl"), "").unwrap();
    std::fs::write(empty.join("eval.jsonl"), "").unwrap();
    fails(&mut smoke_sft(&empty, &sft), 2, "no records");
    // Good data into the finished run: refused without --force.
    fails(&mut smoke_sft(&data, &sft), 2, "finished SFT run");
    // --resume of a finished run has no checkpoint to continue... unless one is there; a
    // resume with another config names what differs.
    let cfg = root.join("other.toml");
    std::fs::write(&cfg, "steps = 5\n").unwrap();
    fails(
        smoke_sft(&data, &sft)
            .arg("--resume")
            .arg("--config")
            .arg(&cfg),
        2,
        "steps was",
    );
    assert_eq!(before, snapshot(&sft), "a refused command changed the run");
    // --resume where nothing was started is an error, not a silent fresh start.
    fails(
        smoke_sft(&data, &root.join("fresh")).arg("--resume"),
        2,
        "no checkpoint",
    );
    std::fs::remove_dir_all(&root).unwrap();
}

/// Defect 4 (arguments) and 5: `data` with an absurd sample count panicked, `--out FILE`
/// said "File exists", and a second `data` rewrote a dataset in place.
#[test]
fn data_refuses_absurd_counts_files_and_existing_datasets() {
    let root = tmp("data");
    fails(
        data_cmd("18446744073709551615")
            .arg("--out")
            .arg(root.join("d")),
        2,
        "--samples",
    );
    let file = root.join("file");
    std::fs::write(&file, "x").unwrap();
    fails(data_cmd("4").arg("--out").arg(&file), 2, "is a file");
    let data = data_dir(&root);
    let train = std::fs::read(data.join("train.jsonl")).unwrap();
    fails(
        data_cmd("4").arg("--out").arg(&data),
        2,
        "already holds a dataset",
    );
    assert_eq!(std::fs::read(data.join("train.jsonl")).unwrap(), train);
    // With --force it is replaced whole, and no temporary file is left.
    let out = run(data_cmd("4")
        .arg("--force")
        .arg("--json")
        .arg("--out")
        .arg(&data));
    assert!(out.status.success());
    let names: Vec<String> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    std::fs::remove_dir_all(&root).unwrap();
}

/// Defect 6: the GRPO config accepted nonsense, and `temperature = inf` was refused only after
/// the model loaded. Each is now refused first (the adapter here does not even exist).
#[test]
fn grpo_config_nonsense_is_refused_before_anything_loads() {
    let root = tmp("grpo");
    let data = data_dir(&root);
    for (bad, needle) in [
        ("lr = -1.0", "lr"),
        ("lr = nan", "lr"),
        ("top_p = 1.5", "top_p"),
        ("min_p = -0.1", "min_p"),
        ("grad_clip = -1.0", "grad_clip"),
        ("temperature = inf", "temperature"),
        ("beta = -0.5", "beta"),
    ] {
        let cfg = root.join("bad.toml");
        std::fs::write(&cfg, format!("{bad}\n")).unwrap();
        fails(
            bin()
                .args(["grpo", "--system", "double_integrator", "--adapter"])
                .arg(root.join("no-such-sft"))
                .arg("--data")
                .arg(&data)
                .arg("--out")
                .arg(root.join("g"))
                .arg("--config")
                .arg(&cfg),
            2,
            needle,
        );
    }
    std::fs::remove_dir_all(&root).unwrap();
}

/// Defect 8: `llmctrl systems | head -3` panicked with "failed printing to stdout".
#[test]
fn a_closed_pipe_ends_quietly() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = bin()
        .arg("systems")
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.is_empty(), "a closed pipe printed: {err}");
    use std::os::unix::process::ExitStatusExt;
    assert!(
        out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
        "{:?}",
        out.status
    );
}

/// Defect 9: physically invalid states, an empty dataset, a missing tokenizer, and the
/// interrupt's status.
#[test]
fn exit_codes_and_messages_name_the_fault() {
    let root = tmp("codes");
    // Orbit radius ≤ 0 and a state of 1e308: input faults, in words, not solver jargon.
    fails(
        bin().args(["prompt", "--system", "orbit_raising", "--state", "-1,0,1"]),
        2,
        "radius must be positive",
    );
    let controls = root.join("controls.json");
    std::fs::write(&controls, "[0,0,0,0,0,0,0,0,0,0]").unwrap();
    fails(
        bin()
            .args([
                "simulate",
                "--system",
                "orbit_raising",
                "--state",
                "0,0,1",
                "--controls",
            ])
            .arg(&controls),
        2,
        "radius must be positive",
    );
    let e = fails(
        bin().args([
            "expert",
            "--system",
            "double_integrator",
            "--state",
            "1e308,0",
        ]),
        2,
        "outside the modelled range",
    );
    assert!(!e.contains("Newton") && !e.contains("NaN"), "{e}");
    // A model directory without its tokenizer: an input fault like a missing config.json.
    let dir = model_dir(&root, "notok");
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    fails(
        bin()
            .args(["generate", "--model"])
            .arg(&dir)
            .args(["--prompt", "hi"]),
        2,
        "tokenizer.json",
    );
    // A read error names the path once.
    let data = root.join("bad");
    std::fs::create_dir_all(&data).unwrap();
    std::fs::write(data.join("train.jsonl"), "{\"not\": \"a record\"}\n").unwrap();
    std::fs::write(data.join("eval.jsonl"), "{}\n").unwrap();
    let e = fails(
        bin()
            .args(["sft", "--system", "double_integrator", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(root.join("s")),
        2,
        "line 1",
    );
    let path = data.join("train.jsonl").display().to_string();
    assert_eq!(e.matches(&path).count(), 1, "{e}");
    std::fs::remove_dir_all(&root).unwrap();
}

/// Ctrl-C saves a checkpoint and exits 130; `--resume` then continues.
#[test]
fn an_interrupt_exits_130_with_a_checkpoint() {
    let root = tmp("sigint");
    let data = data_dir(&root);
    let out = root.join("sft");
    let cfg = root.join("long.toml");
    std::fs::write(&cfg, "steps = 100000\neval_every = 0\n").unwrap();
    let mut child = smoke_sft(&data, &out)
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = out.join("logs").join("sft.jsonl");
    let start = Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |t| t.lines().count()) < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no training step logged"
        );
        assert!(child.try_wait().unwrap().is_none(), "sft ended early");
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: signalling our own child process by its pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = child.wait_with_output().unwrap();
    assert_eq!(
        status.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    assert!(out.join("checkpoint").join("manifest.json").exists());
    std::fs::remove_dir_all(&root).unwrap();
}
