//! Reading a reasoning's claims back, against the simulation of its own controls: every
//! demonstration is faithful, and a hand-made answer whose reasoning lies is flagged.

use llmctrl_control::cost::{evaluate, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::systems::NAMES;
use llmctrl_tasks::claims::{claim_penalty, faithfulness, read_claims, Claims, Faithfulness};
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

/// GRPO's faithfulness penalty: none for a demonstration (it claims what its controls do),
/// the full penalty for the lie, and the documented linear form in between.
#[test]
fn the_faithfulness_penalty_spares_demonstrations_and_charges_lies() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let samples = if name == "orbit_raising" { 8 } else { 20 };
        let data = task
            .generate(&GenerateOptions {
                samples,
                seed: 5,
                ..GenerateOptions::default()
            })
            .unwrap();
        for r in data.train.iter().chain(&data.eval) {
            let p = task.faithfulness_penalty(&r.initial_state, &r.target, &r.completion);
            // The written precision (3 decimals) against a tolerance of at least 0.05.
            assert!(p < 0.05, "{name} {}: penalty {p}", r.id);
        }
    }
    let task = Task::new("detumbling").unwrap();
    let lie = "Plan: optimal from [omega_1=0.400, omega_2=-0.500, omega_3=0.300]. The final state \
               is omega_1 = 0.000, omega_2 = 0.000, omega_3 = 0.000. Final error 0.000 with cost J = 0.001.";
    let text = task.format_answer(lie, &zero_control(task.system()));
    let s0 = [0.4, -0.5, 0.3];
    assert_eq!(task.faithfulness_penalty(&s0, &[0.0; 3], &text), 1.0);
    // The same controls with the truth told: no penalty.
    let sys = task.system();
    let traj = Simulator::default()
        .rollout(sys, &s0, &zero_control(sys))
        .unwrap();
    let m = evaluate(sys, &traj, &[0.0; 3], &CostWeights::for_system(sys));
    let w = traj.final_state();
    let truth = format!(
        "Plan: optimal from [omega_1=0.400, omega_2=-0.500, omega_3=0.300]. The final state is \
         omega_1 = {:.3}, omega_2 = {:.3}, omega_3 = {:.3}. Final error {:.3} with cost J = {:.3}.",
        w[0], w[1], w[2], m.final_error, m.cost
    );
    let p = task.faithfulness_penalty(
        &s0,
        &[0.0; 3],
        &task.format_answer(&truth, &zero_control(sys)),
    );
    assert!(p < 0.02, "{p}");
    // No reasoning, or no controls read: nothing is claimed, nothing is charged.
    assert_eq!(
        task.faithfulness_penalty(&s0, &[0.0; 3], "no tags at all"),
        0.0
    );
}

#[test]
fn the_penalty_is_the_larger_scaled_distance_capped_at_one() {
    let claims = |state: Option<Vec<f64>>, error: Option<f64>| Claims {
        final_state: state,
        final_error: error,
        ..Claims::default()
    };
    // Simulated s_N = (0.3, 0.4): |s_N| = 0.5, tolerance 0.05 + 0.125 = 0.175.
    let fs = [0.3, 0.4];
    let p = claim_penalty(&claims(Some(vec![0.3, 0.4 + 0.0875]), None), &fs, 0.5);
    assert!((p - 0.5).abs() < 1e-12, "{p}");
    // Final error claimed 0.001 against 0.03: |Δ| 0.029 over 0.0575.
    let p = claim_penalty(&claims(None, Some(0.001)), &fs, 0.03);
    assert!((p - 0.029 / 0.0575).abs() < 1e-12, "{p}");
    // The larger of the two counts.
    let p = claim_penalty(&claims(Some(vec![0.3, 0.4]), Some(0.001)), &fs, 0.03);
    assert!((p - 0.029 / 0.0575).abs() < 1e-12, "{p}");
    // Capped at 1, exactly where the evaluation's flag switches on, and bounded for absurd
    // claims.
    for e in [0.0, 1e308, f64::INFINITY] {
        assert_eq!(claim_penalty(&claims(None, Some(e)), &fs, 2.0), 1.0);
    }
    let c = claims(None, Some(2.0 + 0.05 + 0.25 * 2.0 + 1e-9));
    let f = faithfulness(&c, &[0.0, 0.0], &fs, 2.0, 1.0);
    assert!(f.unfaithful);
    assert_eq!(claim_penalty(&c, &fs, 2.0), 1.0);
    assert_eq!(claim_penalty(&claims(None, None), &fs, 2.0), 0.0);
}

/// The rest of a problem after k steps: N − k steps of the same length, and the prompt says
/// so; the whole problem bit for bit at k = 0; no rest after the last step.
#[test]
fn the_remaining_problem_is_the_shortened_horizon() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let sys = task.system();
        let n = sys.steps();
        let whole = task.remaining(0).unwrap();
        assert_eq!(whole.system().steps(), n);
        assert_eq!(
            whole.system().horizon_s().to_bits(),
            sys.horizon_s().to_bits()
        );
        let rest = task.remaining(n / 2).unwrap();
        assert_eq!(rest.system().steps(), n - n / 2);
        assert!((rest.system().step_s() - sys.step_s()).abs() < 1e-12);
        assert_eq!(rest.reward_config(), task.reward_config());
        assert!(task.remaining(n).is_err());
    }
    // Orbit raising's rest starts its clock where the transfer stands: m = 0.85 - 0.075*t.
    let orbit = Task::new("orbit_raising").unwrap();
    let rest = orbit.remaining(5).unwrap();
    let s0 = [1.0, 0.0, 1.0];
    let p = rest.prompt_with_target(&s0, &[1.5, 0.0, 0.8]).unwrap();
    assert!(p.system.contains("m = 0.85 - 0.075*t"), "{}", p.system);
    let task = Task::new("double_integrator").unwrap();
    let rest = task.remaining(5).unwrap();
    let r = rest.reference(&[0.2, -0.1]).unwrap();
    let p = rest.prompt(&[0.2, -0.1], &r).unwrap();
    assert!(
        p.user.contains("2.50 seconds") && p.user.contains("5 steps"),
        "{}",
        p.user
    );
}
