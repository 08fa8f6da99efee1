//! Reward ordering and spread on real expert answers, for every system.

use llmctrl_control::systems::NAMES;
use llmctrl_tasks::dataset::record_rng;
use llmctrl_tasks::decoder::zero_control;
use llmctrl_tasks::strategy::{expert, sample_initial_state};
use llmctrl_tasks::{Reference, Task};
use rand::RngExt;

/// Gaussian noise by Box–Muller, scaled to a fraction of each channel's half-width.
fn perturb<R: rand::Rng>(task: &Task, controls: &[f64], frac: f64, rng: &mut R) -> Vec<f64> {
    let sys = task.system();
    let m = sys.control_dim();
    controls
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let b = sys.controls()[i % m].bounds;
            let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
            let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            a + frac * 0.5 * (b.hi - b.lo) * z
        })
        .collect()
}

#[test]
fn expert_beats_noisy_beats_zero_beats_malformed_on_every_system() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let sys = task.system();
        let mut rng = record_rng(11, 0);
        let mut checked = 0;
        while checked < if name == "orbit_raising" { 3 } else { 6 } {
            let s0 = sample_initial_state(sys, &mut rng);
            let Ok(sol) = expert(sys, &s0) else { continue };
            if !sol.metrics.violations.is_empty() {
                continue;
            }
            let reference = Reference::from_expert(sys, &s0, &sol.target, &sol.metrics).unwrap();
            // Starts where zero control is already nearly optimal cannot order the two.
            if reference.zero_cost < 1.5 * reference.expert_cost {
                continue;
            }
            checked += 1;
            for progress in [0.1, 0.5, 0.9] {
                let score = |c: &[f64]| {
                    let text = task.format_answer("Reasoning.", c);
                    task.reward(&s0, &reference, &text, progress).total
                };
                if std::env::var("DEBUG_REWARD").is_ok() {
                    let b = |c: &[f64]| {
                        task.reward(&s0, &reference, &task.format_answer("R.", c), progress)
                    };
                    eprintln!(
                        "{name} {s0:?} {reference:?}\n expert {:?}\n noisy {:?}\n zero {:?}",
                        b(&sol.controls),
                        b(&perturb(&task, &sol.controls, 0.1, &mut rng)),
                        b(&zero_control(sys))
                    );
                }
                let r_expert = score(&sol.controls);
                // Mean over a few noisy copies, so the ordering is not one lucky draw.
                let r_noisy = (0..4)
                    .map(|_| score(&perturb(&task, &sol.controls, 0.1, &mut rng)))
                    .sum::<f64>()
                    / 4.0;
                let r_zero = score(&zero_control(sys));
                let r_bad = task
                    .reward(
                        &s0,
                        &reference,
                        "I think we should apply some torque.",
                        progress,
                    )
                    .total;
                assert!(
                    r_expert > r_noisy && r_noisy > r_zero && r_zero > r_bad,
                    "{name} from {s0:?} at {progress}: expert {r_expert}, noisy {r_noisy}, zero {r_zero}, malformed {r_bad}"
                );
            }
        }
    }
}

#[test]
fn groups_of_perturbed_answers_have_spread_in_every_component_that_varies() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let sys = task.system();
        let mut rng = record_rng(12, 0);
        let s0 = loop {
            let s0 = sample_initial_state(sys, &mut rng);
            if expert(sys, &s0).is_ok() {
                break s0;
            }
        };
        let sol = expert(sys, &s0).unwrap();
        let reference = Reference::from_expert(sys, &s0, &sol.target, &sol.metrics).unwrap();
        for frac in [0.02, 0.2] {
            let group: Vec<_> = (0..8)
                .map(|_| {
                    let c = perturb(&task, &sol.controls, frac, &mut rng);
                    task.reward(&s0, &reference, &task.format_answer("R.", &c), 0.5)
                })
                .collect();
            let totals: Vec<f64> = group.iter().map(|r| r.total).collect();
            let mean = totals.iter().sum::<f64>() / 8.0;
            let std = (totals.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / 8.0).sqrt();
            assert!(std > 1e-4, "{name}, noise {frac}: rewards {totals:?}");
            // The control components carry the spread, not a format constant.
            let lqr: Vec<f64> = group.iter().map(|r| r.lqr).collect();
            assert!(
                lqr.iter().any(|x| (x - lqr[0]).abs() > 1e-6),
                "{name}: {lqr:?}"
            );
            for r in &group {
                let w = r.weights;
                let sum = w.lqr * r.lqr
                    + w.terminal * r.terminal
                    + w.constraint * r.constraint
                    + w.format * r.format
                    + w.aux * r.aux;
                assert!((sum - r.total).abs() < 1e-12);
            }
        }
    }
}

/// Issue 12, defect 3: ten controls of 1.7e308 gave a total of −inf, and one such completion
/// turned a GRPO group's advantages into NaN. Every component of every answer is finite and
/// bounded, and an absurd answer still scores below zero control.
#[test]
fn absurd_numbers_get_a_finite_bounded_reward_below_zero_control() {
    use llmctrl_tasks::reward::FLOOR_DEPTH;
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let sys = task.system();
        let mut rng = record_rng(3, 0);
        let s0 = sample_initial_state(sys, &mut rng);
        let sol = expert(sys, &s0).unwrap();
        let reference = Reference::from_expert(sys, &s0, &sol.target, &sol.metrics).unwrap();
        let n = sys.steps() * sys.control_dim();
        let values = |v: &str| vec![v; n].join(", ");
        let answers = [
            values("1.7e308"),
            values("-1.7e308"),
            values("1e999"),
            values("inf"),
            values("NaN"),
            values("-1e307"),
            "1e308".to_string(),
        ];
        let zero_text = task.format_answer("Reasoning.", &zero_control(sys));
        for progress in [0.0, 0.5, 1.0] {
            let zero = task.reward(&s0, &reference, &zero_text, progress).total;
            for a in &answers {
                let text = format!("<REASONING>\nR.\n</REASONING>\n<CONTROLS>\n{a}\n</CONTROLS>");
                let r = task.reward(&s0, &reference, &text, progress);
                for (what, v) in [
                    ("total", r.total),
                    ("lqr", r.lqr),
                    ("terminal", r.terminal),
                    ("constraint", r.constraint),
                    ("format", r.format),
                    ("aux", r.aux),
                    ("violation", r.violation),
                ] {
                    assert!(v.is_finite(), "{name} {a:.20}: {what} = {v}");
                }
                for v in [r.lqr, r.terminal, r.constraint, r.format, r.aux] {
                    assert!(
                        (-1.0 - FLOOR_DEPTH - 1e-9..=1e3).contains(&v),
                        "{name}: {v}"
                    );
                }
                // A huge angle wraps to a valid one (orbit raising steers by an angle), so
                // only clipped channels must score below zero control.
                if !sys.controls().iter().any(|c| c.periodic) {
                    assert!(r.total < zero, "{name} {a:.20}: {} vs zero {zero}", r.total);
                }
                let json = serde_json::to_value(&r).unwrap();
                for key in ["total", "lqr", "terminal", "constraint", "violation"] {
                    assert!(json[key].is_number(), "{name}: {key} is {}", json[key]);
                }
            }
        }
    }
}
