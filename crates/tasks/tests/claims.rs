//! Reading a reasoning's claims back, against the simulation of its own controls: every
//! demonstration is faithful, and a hand-made answer whose reasoning lies is flagged.

use llmctrl_control::cost::{evaluate, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::systems::NAMES;
use llmctrl_tasks::claims::{faithfulness, read_claims, Faithfulness};
use llmctrl_tasks::decoder::zero_control;
use llmctrl_tasks::{GenerateOptions, Task};

fn judge(task: &Task, s0: &[f64], target: &[f64], text: &str) -> Faithfulness {
    let sys = task.system();
    let d = task.decode(text);
    let traj = Simulator::default().rollout(sys, s0, &d.controls).unwrap();
    let m = evaluate(sys, &traj, target, &CostWeights::for_system(sys));
    let claims = read_claims(sys, d.reasoning.as_deref().unwrap_or(""));
    faithfulness(&claims, s0, traj.final_state(), m.final_error, m.cost)
}

#[test]
fn every_demonstration_claims_what_its_controls_do() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let samples = if name == "orbit_raising" { 12 } else { 40 };
        let data = task
            .generate(&GenerateOptions {
                samples,
                seed: 4,
                ..GenerateOptions::default()
            })
            .unwrap();
        for r in data.train.iter().chain(&data.eval) {
            let reasoning = task.decode(&r.completion).reasoning.unwrap();
            let c = read_claims(task.system(), &reasoning);
            // Every demonstration makes all four claims ...
            assert!(
                c.start.is_some() && c.final_state.is_some(),
                "{name} {}: {c:?}\n{reasoning}",
                r.id
            );
            assert!(c.final_error.is_some() && c.cost.is_some(), "{name}: {c:?}");
            // ... and each is the simulation's, to the written precision.
            let f = judge(&task, &r.initial_state, &r.target, &r.completion);
            let n = r.initial_state.len() as f64;
            assert!(
                f.start_error.unwrap() <= 5e-4 * n.sqrt() + 1e-9,
                "{name}: {f:?}"
            );
            assert!(
                f.final_state_error.unwrap() <= 5e-4 * n.sqrt() + 1e-9,
                "{name}: {f:?}"
            );
            assert!(f.final_error_error.unwrap() <= 5e-4 + 1e-9, "{name}: {f:?}");
            assert!(!f.unfaithful, "{name} {}: {f:?}", r.id);
        }
    }
}

/// The example: "the final state is [0, 0, 0], final error 0.000" above ten rows of
/// zero torque, which leave the spacecraft tumbling.
#[test]
fn a_reasoning_that_lies_about_its_controls_is_flagged() {
    let task = Task::new("detumbling").unwrap();
    let sys = task.system();
    let s0 = [0.4, -0.5, 0.3];
    let lie = "Plan: optimal from [omega_1=0.400, omega_2=-0.500, omega_3=0.300]. Halfway the \
               simulation gives omega_1 = 0.000, omega_2 = 0.000, omega_3 = 0.000; the final state \
               is omega_1 = 0.000, omega_2 = 0.000, omega_3 = 0.000. Final error 0.000 with cost J = 0.001.";
    let text = task.format_answer(lie, &zero_control(sys));
    let f = judge(&task, &s0, &[0.0; 3], &text);
    assert!(f.unfaithful, "{f:?}");
    assert!(f.final_error_error.unwrap() > 0.5);
    // The plan line named the right start: the lie is in the prediction, not the copy.
    assert!(f.start_error.unwrap() < 1e-9);
    // A plan line that names another start is measured too.
    let wrong = lie.replace("omega_1=0.400", "omega_1=0.900");
    let f = judge(
        &task,
        &s0,
        &[0.0; 3],
        &task.format_answer(&wrong, &zero_control(sys)),
    );
    assert!((f.start_error.unwrap() - 0.5).abs() < 1e-9);
}
