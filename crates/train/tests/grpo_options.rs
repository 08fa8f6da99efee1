//! Issue 16's GRPO options: the faithfulness term and training in the closed loop. Off, each
//! is today's GRPO bit for bit; on, each does what its doc comment says.

use std::path::Path;

use llmctrl_lm::SamplingConfig;
use llmctrl_tasks::{Record, Task};
use llmctrl_train::config::GrpoConfig;
use llmctrl_train::grpo::{closed_loop_problem, run_grpo, sample_group, GroupProblem, GrpoPaths};
use llmctrl_train::{Policy, Preset};

mod common;

fn data(task: &Task) -> (Vec<Record>, Vec<Record>) {
    common::data(task, 20, 3)
}

fn policy(records: &[Record]) -> Policy {
    common::policy(records, 1024)
}

fn small(cfg: GrpoConfig) -> GrpoConfig {
    GrpoConfig {
        eval_states: 1,
        checkpoint_every: 0,
        ..cfg
    }
    .clone()
}

/// Runs `cfg` from a fresh copy of the same policy and returns the log's lines and the saved
/// weights.
fn run(cfg: &GrpoConfig, train: &[Record], eval: &[Record], task: &Task, out: &Path) -> String {
    let mut p = policy(train);
    p.prepare_training(None, cfg.seed).unwrap();
    let reference = p.model.deep_clone().unwrap();
    let paths = GrpoPaths {
        out: out.to_path_buf(),
        log: out.join("grpo.jsonl"),
    };
    run_grpo(
        &mut p, &reference, task, train, eval, cfg, &paths, false, false,
    )
    .unwrap();
    std::fs::read_to_string(&paths.log).unwrap()
}

fn weights(dir: &Path) -> Vec<u8> {
    let mut files: Vec<_> = std::fs::read_dir(dir.join("model"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    files
        .iter()
        .flat_map(|f| std::fs::read(f).unwrap())
        .collect()
}

/// The new keys stay out of a default config's TOML, so a run directory or checkpoint
/// written before they existed compares equal to today's settings and continues.
#[test]
fn the_options_off_leave_the_config_file_as_it_was() {
    for preset in [Preset::Quick, Preset::Paper] {
        let cfg = GrpoConfig::preset(preset, "double_integrator", true);
        let text = toml::to_string(&cfg).unwrap();
        assert!(
            !text.contains("faithfulness") && !text.contains("closed_loop"),
            "{text}"
        );
        let back: GrpoConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }
    let on = GrpoConfig {
        faithfulness_weight: 0.3,
        closed_loop_every: 5,
        ..GrpoConfig::default()
    };
    let text = toml::to_string(&on).unwrap();
    assert!(text.contains("faithfulness_weight = 0.3") && text.contains("closed_loop_every = 5"));
    let bad = GrpoConfig {
        faithfulness_weight: -0.1,
        ..GrpoConfig::default()
    };
    let err = llmctrl_train::config::validate_grpo(&bad).unwrap_err();
    assert!(err.to_string().contains("faithfulness_weight"), "{err}");
}

/// With w = 0 every total is the task's reward bit for bit; with w > 0 it is that reward minus
/// w × the penalty, and the penalty is the task's.
#[test]
fn the_faithfulness_term_subtracts_its_weighted_penalty() {
    let task = Task::new("double_integrator").unwrap();
    let (train, _) = data(&task);
    let p = policy(&train);
    let rec = &train[0];
    let problem = GroupProblem::of_record(&task, rec);
    let sampling = SamplingConfig {
        max_new_tokens: 40,
        seed: 7,
        ..SamplingConfig::default()
    };
    let (g0, pen0, _, _) = sample_group(&p, &problem, &sampling, 4, 0.5, 0.0).unwrap();
    assert!(pen0.is_empty());
    for (t, r) in g0.texts.iter().zip(&g0.rewards) {
        let today = task.reward(&rec.initial_state, &rec.reference(), t, 0.5);
        assert_eq!(r.total.to_bits(), today.total.to_bits());
        assert_eq!(r, &today);
    }
    let (g1, pen1, _, _) = sample_group(&p, &problem, &sampling, 4, 0.5, 0.25).unwrap();
    assert_eq!(g1.texts, g0.texts);
    for ((t, r), (r0, pen)) in g1
        .texts
        .iter()
        .zip(&g1.rewards)
        .zip(g0.rewards.iter().zip(&pen1))
    {
        assert_eq!(
            *pen,
            task.faithfulness_penalty(&rec.initial_state, &rec.target, t)
        );
        assert!((0.0..=1.0).contains(pen));
        assert_eq!(r.total, r0.total - 0.25 * pen);
    }
}

/// Closed-loop training's problem at replan j = 5 of 10: the rest of the horizon from where
/// the policy's own greedy plan has taken the start, scored against the expert re-solved
/// there; K = N draws only j = 0, the record's own problem.
#[test]
fn a_closed_loop_replan_is_the_rest_of_the_horizon_from_the_policys_state() {
    let task = Task::new("double_integrator").unwrap();
    let (train, _) = data(&task);
    let p = policy(&train);
    let rests: Vec<Option<Task>> = (0..10)
        .map(|j| (j == 5).then(|| task.remaining(5).unwrap()))
        .collect();
    let cfg = GrpoConfig {
        closed_loop_every: 5,
        max_new_tokens: 40,
        ..GrpoConfig::default()
    };
    let mut seen = [false; 2];
    for step in 0..16 {
        let rec = &train[step % train.len()];
        let (problem, j) = closed_loop_problem(&p, &task, &rests, rec, &cfg, step, 0).unwrap();
        assert!(j == 0 || j == 5, "{j}");
        seen[j / 5] = true;
        if j == 0 {
            assert_eq!(problem.prompt, rec.prompt);
            assert_eq!(problem.initial_state, rec.initial_state);
            assert_eq!(problem.reference, rec.reference());
            continue;
        }
        assert_eq!(problem.task.system().steps(), 5);
        assert!(problem.prompt.contains("2.50 seconds") && problem.prompt.contains("5 steps"));
        // The state is the one the policy's greedy plan reaches after 5 steps.
        let greedy = SamplingConfig {
            greedy: true,
            max_new_tokens: 40,
            ..SamplingConfig::default()
        };
        let ids = p.prompt_ids(&rec.prompt).unwrap();
        let plan = llmctrl_lm::generate_group(&p.model, &ids, 1, &greedy, Some(&p.tok)).unwrap();
        let text = p.tok.decode(&plan[0].tokens).unwrap();
        let u = task.decode(&text).controls;
        let s5 = task.state_after(&rec.initial_state, &u, 5).unwrap();
        assert_eq!(problem.initial_state, s5);
        // Scored against the rest's expert: the LQR of 5 steps from there.
        let r = rests[5].as_ref().unwrap().reference(&s5).unwrap();
        assert!((problem.reference.expert_cost - r.expert_cost).abs() < 1e-9);
        assert!(problem.reference.expert_cost <= problem.reference.zero_cost);
    }
    assert!(
        seen[0] && seen[1],
        "16 steps drew only one replan: {seen:?}"
    );
    let whole = GrpoConfig {
        closed_loop_every: 10,
        ..cfg
    };
    for step in 0..8 {
        let (_, j) = closed_loop_problem(&p, &task, &[], &train[0], &whole, step, 0).unwrap();
        assert_eq!(j, 0);
    }
}

/// Orbit raising's replans keep their place in the loop. The cold Pontryagin shooting stalls
/// from most mid-transfer states a policy reaches, so the rest's expert is warm-started from
/// the record's own plan, as the evaluation's loop does: the steps draw the same replans as
/// on the double integrator (whose LQR always solves), and each j = 5 problem is the 5-step
/// rest of the transfer (its clock at 5 Δt) with an expert closer to the record's target than
/// zero control.
#[test]
fn orbit_raising_replans_keep_their_place_with_a_warm_started_expert() {
    let cfg = GrpoConfig {
        closed_loop_every: 5,
        max_new_tokens: 40,
        ..GrpoConfig::default()
    };
    let drawn = |name: &str| -> Vec<(usize, Option<f64>)> {
        let task = Task::new(name).unwrap();
        let (train, _) = common::data(&task, 8, 3);
        let p = policy(&train);
        let rests: Vec<Option<Task>> = (0..10)
            .map(|j| (j == 5).then(|| task.remaining(5).unwrap()))
            .collect();
        (0..12)
            .map(|step| {
                let rec = &train[step % train.len()];
                let (problem, j) =
                    closed_loop_problem(&p, &task, &rests, rec, &cfg, step, 0).unwrap();
                if j == 0 {
                    return (0, None);
                }
                assert_eq!(problem.task.system().steps(), 5);
                assert!(problem.prompt.contains("5 steps"), "{}", problem.prompt);
                let r = &problem.reference;
                assert_eq!(r.target, rec.target);
                assert!(
                    r.expert_final_error.is_finite() && r.expert_final_error < r.zero_final_error,
                    "{name}, step {step}: expert {} vs zero control {}",
                    r.expert_final_error,
                    r.zero_final_error
                );
                (j, Some(r.expert_final_error))
            })
            .collect()
    };
    let orbit = drawn("orbit_raising");
    let di = drawn("double_integrator");
    let replans = |v: &[(usize, Option<f64>)]| v.iter().map(|(j, _)| *j).collect::<Vec<_>>();
    assert_eq!(replans(&orbit), replans(&di));
    assert!(replans(&orbit).contains(&5), "{orbit:?}");
}

/// End to end: a run with weight 0 and the loop at K = N (only full-horizon replans) trains
/// exactly as the default run, log and weights; the options on change the run.
#[test]
fn grpo_with_the_options_off_is_todays_run_bit_for_bit() {
    let task = Task::new("double_integrator").unwrap();
    let (train, eval) = data(&task);
    let base = small(GrpoConfig {
        steps: 2,
        group_size: 2,
        max_new_tokens: 40,
        warmup_steps: 0,
        lr: 1e-3,
        ..GrpoConfig::default()
    });
    let root = std::env::temp_dir().join(format!("llmctrl-grpo-options-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let dirs: Vec<_> = ["a", "b", "c"].iter().map(|d| root.join(d)).collect();
    let a = run(&base, &train, &eval, &task, &dirs[0]);
    let whole_loop = GrpoConfig {
        faithfulness_weight: 0.0,
        closed_loop_every: 10,
        ..base.clone()
    };
    let b = run(&whole_loop, &train, &eval, &task, &dirs[1]);
    // The same rewards, losses and steps; the loop's log names its replans (all 0).
    let strip = |s: &str| s.replace(",\"replan_steps\":[0]", "");
    assert!(b.contains("\"replan_steps\":[0]"));
    let timeless = |s: &str| {
        s.lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                for k in ["time_backward_s", "time_generation_s", "time_simulation_s"] {
                    v.as_object_mut().unwrap().remove(k);
                }
                v.to_string()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(timeless(&a), timeless(&strip(&b)));
    assert_eq!(weights(&dirs[0]), weights(&dirs[1]));
    let on = GrpoConfig {
        faithfulness_weight: 0.5,
        ..base.clone()
    };
    let c = run(&on, &train, &eval, &task, &dirs[2]);
    assert!(c.contains("\"faithfulness\""), "{c}");
    assert!(!a.contains("\"faithfulness\""));
    std::fs::remove_dir_all(&root).unwrap();
}
