//! One policy for several systems (`llmctrl run --system all --joint`): the training stages
//! look each record's task up by its `system`, so a joint record is tokenised, scored and
//! trained on exactly as in its own system's run.

use llmctrl_tasks::{JointTasks, Record, Task, Tasks};
use llmctrl_train::config::{GrpoConfig, SftConfig};
use llmctrl_train::grpo::{eval_reward, run_grpo, GrpoPaths};
use llmctrl_train::sft::{eval_answers, tokenize_weighted};
use llmctrl_train::value_weights::sensitivity_profiles;
use llmctrl_train::{Policy, Preset};

mod common;

const SYSTEMS: [&str; 2] = ["double_integrator", "detumbling"];

fn joint() -> JointTasks {
    JointTasks::new(SYSTEMS.iter().map(|s| Task::new(s).unwrap()).collect()).unwrap()
}

fn data(system: &str) -> (Vec<Record>, Vec<Record>) {
    common::data(&Task::new(system).unwrap(), 12, 5)
}

fn policy(records: &[Record]) -> Policy {
    common::policy(records, 2048)
}

fn profiles_of(
    tasks: &dyn Tasks,
    records: &[Record],
) -> llmctrl_train::value_weights::ValueProfiles {
    sensitivity_profiles(
        tasks,
        records.iter().map(|r| {
            (
                r.system.as_str(),
                r.initial_state.as_slice(),
                r.expert_controls.iter().flatten().copied().collect(),
            )
        }),
    )
    .unwrap()
}

#[test]
fn a_joint_record_is_weighted_as_in_its_own_systems_run() {
    let (di, _) = data("double_integrator");
    let (det, _) = data("detumbling");
    let all: Vec<Record> = di.iter().chain(&det).cloned().collect();
    let p = policy(&all);
    let joint_profiles = profiles_of(&joint(), &all);
    assert_eq!(joint_profiles.len(), 2);
    // Each system's profile has one figure per control value of its own horizon.
    assert_eq!(joint_profiles["double_integrator"].len(), 10);
    assert_eq!(joint_profiles["detumbling"].len(), 30);
    let (joint_examples, _) = tokenize_weighted(&p, &all, 4096, Some(&joint_profiles)).unwrap();
    let mut own_examples = Vec::new();
    for (system, records) in [("double_integrator", &di), ("detumbling", &det)] {
        let task = Task::new(system).unwrap();
        let own = profiles_of(&task, records);
        own_examples.extend(tokenize_weighted(&p, records, 4096, Some(&own)).unwrap().0);
    }
    assert_eq!(joint_examples.len(), own_examples.len());
    for (j, o) in joint_examples.iter().zip(&own_examples) {
        assert_eq!(j.ids, o.ids);
        let scales = |e: &llmctrl_train::example::Example| -> Vec<f64> {
            (0..e.ids.len()).map(|k| e.scale(k)).collect()
        };
        assert_eq!(scales(j), scales(o));
    }
    // The two systems' profiles differ, so a record weighted by the other's would differ.
    assert_ne!(
        joint_profiles["double_integrator"][..10],
        joint_profiles["detumbling"][..10]
    );
}

#[test]
fn one_systems_run_refuses_another_systems_record() {
    let (di, _) = data("double_integrator");
    let (det, _) = data("detumbling");
    let p = policy(&det);
    let task = Task::new("double_integrator").unwrap();
    let cfg = SftConfig::preset(Preset::Smoke, "double_integrator", true);
    let e = eval_answers(&p, &task, &det[..1], 8)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("detumbling") && e.contains("double_integrator"),
        "{e}"
    );
    // The joint task set answers both.
    let all: Vec<Record> = vec![di[0].clone(), det[0].clone()];
    let (format, parse, _, _) =
        eval_answers(&p, &joint(), &all, cfg.eval_max_new_tokens.min(16)).unwrap();
    assert!((0.0..=1.0).contains(&format) && (0.0..=1.0).contains(&parse));
}

#[test]
fn joint_grpo_scores_each_state_against_its_own_system() {
    let (di, di_eval) = data("double_integrator");
    let (det, det_eval) = data("detumbling");
    let train: Vec<Record> = llmctrl_tasks::task_set::interleave(vec![di, det]);
    let eval: Vec<Record> = llmctrl_tasks::task_set::interleave(vec![di_eval, det_eval]);
    let mut p = policy(&train);
    p.prepare_training(None, 0).unwrap();
    let reference = p.model.deep_clone().unwrap();
    let cfg = GrpoConfig {
        eval_states: 2,
        checkpoint_every: 0,
        ..GrpoConfig::preset(Preset::Smoke, "joint", true)
    };
    let dir = std::env::temp_dir().join(format!("llmctrl-joint-grpo-{}", std::process::id()));
    let paths = GrpoPaths {
        out: dir.clone(),
        log: dir.join("grpo.jsonl"),
    };
    let tasks = joint();
    let r = run_grpo(
        &mut p, &reference, &tasks, &train, &eval, &cfg, &paths, false, false,
    )
    .unwrap();
    assert_eq!(r.steps, cfg.steps);
    assert!(r.eval_reward_before.is_finite() && r.eval_reward_after.is_finite());
    // The same states under one system's task: the detumbling state is refused.
    let (both, _, _) = eval_reward(&p, &tasks, &eval[..2], &cfg).unwrap();
    assert!(both.is_finite());
    let di_only = Task::new("double_integrator").unwrap();
    assert!(eval_reward(&p, &di_only, &eval[..2], &cfg).is_err());
    // Training in the closed loop needs one system's horizon.
    let looped = GrpoConfig {
        closed_loop_every: 5,
        ..cfg.clone()
    };
    let e = run_grpo(
        &mut p, &reference, &tasks, &train, &eval, &looped, &paths, false, false,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("closed_loop_every"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
