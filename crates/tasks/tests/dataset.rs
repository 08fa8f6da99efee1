//! Datasets: verified records, exact strategy shares, reproducible bytes, and reasoning whose
//! every number is a number of the problem.

use std::collections::{HashMap, HashSet};

use llmctrl_control::cost::{evaluate, CostWeights, Metrics};
use llmctrl_control::rollout::{Simulator, Trajectory};
use llmctrl_control::systems::{FileSystem, SystemKind};
use llmctrl_tasks::answer::{fmt_bound, fmt_fixed};
use llmctrl_tasks::decoder::zero_control;
use llmctrl_tasks::{read_jsonl, GenerateOptions, Record, Strategy, Task};
use regex::Regex;

fn generate(name: &str, samples: usize, seed: u64) -> Vec<Record> {
    generate_task(&Task::new(name).unwrap(), samples, seed)
}

fn generate_task(task: &Task, samples: usize, seed: u64) -> Vec<Record> {
    let opts = GenerateOptions {
        samples,
        seed,
        ..GenerateOptions::default()
    };
    let d = task.generate(&opts).unwrap();
    assert_eq!(
        d.eval.len(),
        samples - (samples as f64 * 0.9).round() as usize
    );
    d.train.into_iter().chain(d.eval).collect()
}

fn simulate(task: &Task, r: &Record, controls: &[f64]) -> (Trajectory, Metrics) {
    let sys = task.system();
    let traj = Simulator::default()
        .rollout(sys, &r.initial_state, controls)
        .unwrap();
    let m = evaluate(sys, &traj, &r.target, &CostWeights::for_system(sys));
    (traj, m)
}

/// Every number the reasoning may contain, computed here from the record by simulation.
fn allowed_numbers(task: &Task, r: &Record) -> (HashSet<String>, HashSet<String>) {
    let sys = task.system();
    let (traj, m) = simulate(task, r, &r.controls_flat());
    let (_, zero) = simulate(task, r, &zero_control(sys));
    let (_, expert) = simulate(task, r, &r.expert_controls_flat());
    let s = &r.initial_state;
    let mut q: Vec<f64> = Vec::new();
    q.extend(s);
    q.extend(&r.target);
    q.extend(&traj.states);
    q.extend(&traj.controls);
    for k in 0..traj.steps() {
        let a = traj.control(k);
        q.push(a.iter().map(|x| x * x).sum::<f64>().sqrt());
    }
    for k in 0..=traj.steps() {
        q.push(k as f64 * sys.step_s());
    }
    q.extend([
        m.cost,
        m.final_error,
        m.effort,
        zero.cost,
        zero.final_error,
        expert.cost,
    ]);
    q.extend([sys.horizon_s(), sys.step_s(), 0.1, 10.0, 1.0]);
    q.extend(r.strategy_params.values());
    q.extend(sys.parameters().iter().map(|p| p.1));
    let err0: f64 = s
        .iter()
        .zip(&r.target)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    q.push(err0);
    let kind = SystemKind::of(sys);
    if let SystemKind::OrbitRaising(o) = kind {
        let e0 = o.specific_energy(s);
        let et = -o.params.mu / (2.0 * r.target[0]);
        q.extend([
            e0,
            0.5 * (s[1] * s[1] + s[2] * s[2]),
            -o.params.mu / s[0],
            et,
            et - e0,
            o.params.mu / (s[0] * s[0]),
            s[2] * s[2] / s[0],
            s[1].atan2(s[2]),
            traj.final_state()[0] - s[0],
            o.mass(sys.horizon_s()),
        ]);
    } else if let SystemKind::Detumbling(d) = kind {
        let j = d.params.inertia_kg_m2;
        q.extend(d.coupling());
        q.push((0..3).map(|i| (j[i] * s[i]).powi(2)).sum::<f64>().sqrt());
        q.push((0..3).map(|i| 0.5 * j[i] * s[i] * s[i]).sum());
    } else if let SystemKind::File(f) = kind {
        // The file analysis: deviations, the drift and the input's reach at the target, the
        // file's weights and their scaled variants.
        let (n, m) = (sys.state_dim(), sys.control_dim());
        q.extend(s.iter().zip(&r.target).map(|(a, b)| a - b));
        let mut drift = vec![0.0; n];
        sys.dynamics(0.0, s, &vec![0.0; m], &mut drift);
        q.extend(&drift);
        let (mut dfds, mut dfda) = (vec![0.0; n * n], vec![0.0; n * m]);
        sys.jacobians(0.0, &r.target, &vec![0.0; m], &mut dfds, &mut dfda);
        for (j, c) in sys.controls().iter().enumerate() {
            let u_max = c.bounds.hi.abs().max(c.bounds.lo.abs());
            q.extend((0..n).map(|i| dfda[i * m + j] * u_max));
        }
        let w = f.cost_weights();
        for scaled in [
            w.clone(),
            w.clone()
                .with_control_scale(llmctrl_tasks::strategy::ENERGY_R_SCALE),
            w.clone()
                .with_state_scale(llmctrl_tasks::strategy::TIME_Q_SCALE),
        ] {
            q.extend(scaled.q.iter().chain(&scaled.r).chain(&scaled.qf));
        }
    } else if let SystemKind::VanDerPol(v) = kind {
        q.push(v.params.mu * (1.0 - s[0] * s[0]));
        q.push(0.5 * (s[0] * s[0] + s[1] * s[1]));
    } else {
        let u_max = sys.controls()[0].bounds.hi;
        q.push(s[1] * s[1] / (2.0 * u_max));
        q.push(0.5 * s[1] * s[1]);
    }
    let mut decimals = HashSet::new();
    for x in q {
        for d in 1..=4 {
            decimals.insert(fmt_fixed(x.abs(), d));
        }
    }
    let mut ints: HashSet<String> = (0..=sys.steps()).map(|k| k.to_string()).collect();
    ints.insert("2".into());
    for c in sys.states().iter().chain(sys.controls()) {
        ints.insert(fmt_bound(c.bounds.hi.abs()));
        ints.insert(fmt_bound(c.bounds.lo.abs()));
    }
    for v in r.strategy_params.values() {
        ints.insert(fmt_bound(*v));
    }
    if let SystemKind::File(f) = SystemKind::of(sys) {
        // Weights as written (`diag(10, 1)`), and each deviation as a percentage of its
        // state's half-range.
        let w = f.cost_weights();
        for scale in [1.0, llmctrl_tasks::strategy::ENERGY_R_SCALE] {
            ints.extend(w.r.iter().map(|x| fmt_bound(x * scale)));
        }
        for scale in [1.0, llmctrl_tasks::strategy::TIME_Q_SCALE] {
            ints.extend(w.q.iter().chain(&w.qf).map(|x| fmt_bound(x * scale)));
        }
        for ((c, x), t) in sys.states().iter().zip(s).zip(&r.target) {
            let half = 0.5 * (c.bounds.hi - c.bounds.lo);
            ints.insert(fmt_fixed(100.0 * (x - t).abs() / half, 0));
        }
    }
    (decimals, ints)
}

fn reasoning(r: &Record) -> &str {
    let s = r.completion.find("<REASONING>").unwrap() + "<REASONING>".len();
    let e = r.completion.find("</REASONING>").unwrap();
    &r.completion[s..e]
}

fn check_records(name: &str, records: &[Record]) {
    check_task_records(&Task::new(name).unwrap(), records);
}

fn check_task_records(task: &Task, records: &[Record]) {
    let name = task.name();
    let sys = task.system();
    let number = Regex::new(r"[A-Za-z_]*[-+]?\d+(?:\.\d+)?").unwrap();
    let digits = Regex::new(r"[-+]?\d+(?:\.\d+)?").unwrap();
    let mut texts = HashSet::new();
    let mut skeletons: HashMap<String, usize> = HashMap::new();
    for r in records {
        let text = reasoning(r);
        assert!(
            texts.insert(text.to_string()),
            "{name}: reasoning repeats:\n{text}"
        );
        *skeletons
            .entry(digits.replace_all(text, "#").into_owned())
            .or_default() += 1;
        let words = text.split_whitespace().count();
        assert!((150..=250).contains(&words), "{name}: {words} words");
        assert_eq!(words, r.reasoning_words);
        assert!(
            text.contains(r.strategy.name()),
            "{name}: strategy not named:\n{text}"
        );
        // The state is stated in the reasoning.
        for (c, x) in sys.states().iter().zip(&r.initial_state) {
            let s = format!("{}={}", c.symbol, llmctrl_tasks::answer::fmt3(*x));
            assert!(text.contains(&s), "{name}: {s} missing:\n{text}");
        }
        let (decimals, ints) = allowed_numbers(task, r);
        for m in number.find_iter(text) {
            let tok = m.as_str();
            if tok.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_') {
                continue; // an identifier such as omega_1 or K_3
            }
            let t = tok.trim_start_matches(['-', '+']);
            let ok = if t.contains('.') {
                decimals.contains(t)
            } else {
                ints.contains(t)
            };
            assert!(ok, "{name}: {tok} is not a number of the problem:\n{text}");
        }
        // The demonstration is verified: the written controls decode back and simulate
        // to the recorded annotations, within bounds.
        let d = task.decode(&r.completion);
        assert!(d.defects.is_empty());
        assert_eq!(d.controls, r.controls_flat());
        let (_, m) = simulate(task, r, &r.controls_flat());
        assert!(m.violations.is_empty());
        assert!((m.cost - r.annotations.cost).abs() <= 1e-9 * (1.0 + m.cost));
        assert_eq!(
            r.prompt,
            format!("{}\n\n{}", r.system_prompt, r.user_prompt)
        );
    }
    // Variety: the phrasing itself (numbers blanked) varies, and no wording dominates.
    let most = skeletons.values().max().copied().unwrap_or(0);
    assert!(
        skeletons.len() * 2 >= records.len() && most * 50 <= records.len().max(50),
        "{name}: {} distinct phrasings over {} records, the commonest {most} times",
        skeletons.len(),
        records.len()
    );
}

fn check_shares(records: &[Record]) {
    for s in Strategy::ALL {
        let n = records.iter().filter(|r| r.strategy == s).count();
        assert_eq!(
            n,
            (s.share() * records.len() as f64).round() as usize,
            "{s:?}"
        );
    }
}

#[test]
fn double_integrator_full_dataset_is_verified_varied_and_honest() {
    let records = generate("double_integrator", 2000, 0);
    assert_eq!(records.len(), 2000);
    check_shares(&records);
    check_records("double_integrator", &records);
}

#[test]
fn nonlinear_system_datasets_are_verified_varied_and_honest() {
    for (name, n) in [
        ("van_der_pol", 200),
        ("detumbling", 200),
        ("orbit_raising", 20),
    ] {
        let records = generate(name, n, 1);
        check_shares(&records);
        check_records(name, &records);
    }
}

/// Every example system file gets the same checks as the built-ins: verified records in the
/// exact shares, reasoning of the right length whose every number is one of the problem, and
/// none of a built-in system's wording.
#[test]
fn system_file_datasets_are_verified_varied_and_honest() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/systems");
    for (file, n) in [
        ("pendulum.toml", 100),
        ("cart_pole.toml", 40),
        ("reaction_wheel_satellite.toml", 60),
        ("double_integrator.toml", 60),
        ("van_der_pol.toml", 40),
        ("detumbling.toml", 40),
        ("orbit_raising.toml", 20),
    ] {
        let sys = FileSystem::from_path(dir.join(file)).unwrap();
        let task = Task::from_system(Box::new(sys.clone()));
        let records = generate_task(&task, n, 3);
        check_shares(&records);
        check_task_records(&task, &records);
        for r in &records {
            let text = reasoning(r);
            assert!(text.contains(&sys.prompt_words().goal), "{file}:\n{text}");
            for builtin in [
                "spacecraft detumbling",
                "double integrator",
                "Van der Pol",
                "Q = I, R = 0.1*I",
            ] {
                // A file may describe itself in a built-in's words; nothing else may.
                let own = sys.prompt_words().description.contains(builtin);
                assert!(own || !text.contains(builtin), "{file}: {builtin}:\n{text}");
            }
            if r.strategy != Strategy::Recovery {
                let inside = r
                    .initial_state
                    .iter()
                    .zip(sys.initial_box())
                    .all(|(x, b)| b.contains(*x));
                assert!(
                    inside,
                    "{file}: {:?} outside the [initial] box",
                    r.initial_state
                );
            }
        }
    }
}

#[test]
fn same_seed_gives_the_same_bytes_on_any_thread_count() {
    let bytes = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let recs = generate("van_der_pol", 40, seed);
            recs.iter()
                .map(|r| serde_json::to_string(r).unwrap())
                .collect::<Vec<_>>()
                .join("\n")
        })
    };
    let a = bytes(1, 5);
    assert_eq!(a, bytes(3, 5));
    assert_ne!(a, bytes(2, 6));
}

#[test]
fn records_survive_a_write_and_read() {
    let task = Task::new("detumbling").unwrap();
    let opts = GenerateOptions {
        samples: 20,
        seed: 2,
        ..GenerateOptions::default()
    };
    let d = task.generate(&opts).unwrap();
    let dir = std::env::temp_dir().join(format!("llmctrl-tasks-test-{}", std::process::id()));
    llmctrl_tasks::dataset::write_dataset(&dir, &d).unwrap();
    assert_eq!(read_jsonl(&dir.join("train.jsonl")).unwrap(), d.train);
    assert_eq!(read_jsonl(&dir.join("eval.jsonl")).unwrap(), d.eval);
    std::fs::write(dir.join("bad.jsonl"), "{\"id\": 3}\n").unwrap();
    let err = read_jsonl(&dir.join("bad.jsonl")).unwrap_err().to_string();
    assert!(err.contains("bad.jsonl") && err.contains("line 1"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
