//! The decoder against the formatter, and against anything at all (proptest).

use llmctrl_control::systems::NAMES;
use llmctrl_tasks::answer::format_response;
use llmctrl_tasks::dataset::record_rng;
use llmctrl_tasks::strategy::{expert, sample_initial_state};
use llmctrl_tasks::{Defect, Task};
use proptest::prelude::*;

/// A reasoning of the protocol's length (150–250 words), for answers that must have no defect.
fn reasoning() -> String {
    "The state is read and the plan is made step by step. ".repeat(16)
}

fn assert_admissible(task: &Task, controls: &[f64]) {
    let sys = task.system();
    let m = sys.control_dim();
    assert_eq!(controls.len(), sys.steps() * m);
    for (i, a) in controls.iter().enumerate() {
        let ch = &sys.controls()[i % m];
        assert!(
            a.is_finite() && ch.bounds.contains(*a),
            "{a} outside {:?}",
            ch.bounds
        );
        if ch.periodic {
            assert!(*a < ch.bounds.hi);
        }
    }
}

#[test]
fn expert_answers_round_trip_to_three_decimals() {
    for name in NAMES {
        let task = Task::new(name).unwrap();
        let sys = task.system();
        let mut rng = record_rng(7, 0);
        let states = if name == "orbit_raising" { 2 } else { 5 };
        for _ in 0..states {
            let s0 = sample_initial_state(sys, &mut rng);
            let Ok(sol) = expert(sys, &s0) else { continue };
            let text = format_response(sys, &reasoning(), &sol.controls);
            let d = task.decode(&text);
            assert!(d.defects.is_empty(), "{name}: {:?}\n{text}", d.defects);
            assert!(!d.fallback);
            let m = sys.control_dim();
            for (i, (a, b)) in d.controls.iter().zip(&sol.controls).enumerate() {
                let ch = &sys.controls()[i % m];
                let b = if ch.periodic { ch.bounds.wrap(*b) } else { *b };
                // Angles may round across 2π to 0; compare them on the circle.
                let diff = if ch.periodic {
                    llmctrl_control::cost::signed_angle(a - b)
                } else {
                    a - b
                };
                assert!(diff.abs() <= 5e-4 + 1e-12, "{name}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn tolerant_parsing_reads_odd_but_readable_answers() {
    let task = Task::new("double_integrator").unwrap();
    let text = format!("<reasoning>{}</reasoning>\n<CONTROLS>\n1e-3,\n -0.5 ,+.25, 2,\n3.0, 0, 0, 0, 0, 0,\n</CONTROLS>", reasoning());
    let d = task.decode(&text);
    assert!(d.defects.is_empty(), "{:?}", d.defects);
    assert_eq!(&d.controls[..4], &[0.001, -0.5, 0.25, 2.0]);

    let d = task.decode("<REASONING>x</REASONING><CONTROLS>9, -7, nan, 1</CONTROLS>");
    assert!(d.defects.contains(&Defect::WrongCount {
        expected: 10,
        got: 4
    }));
    assert!(d.defects.contains(&Defect::NonFinite { step: 2, index: 0 }));
    assert!(d
        .defects
        .iter()
        .any(|x| matches!(x, Defect::Clipped { step: 0, clipped, .. } if *clipped == 3.0)));
    assert_eq!(&d.controls[..4], &[3.0, -3.0, 0.0, 1.0]);
    assert_eq!(&d.controls[4..], &[0.0; 6]);

    let d = task.decode("I would push left.");
    assert!(d.fallback && d.defects.contains(&Defect::NoControls));
    assert_eq!(d.controls, vec![0.0; 10]);
}

#[test]
fn angles_wrap_instead_of_clipping() {
    let task = Task::new("orbit_raising").unwrap();
    let tau = std::f64::consts::TAU;
    let d = task.decode(&format!(
        "<REASONING>{}</REASONING><CONTROLS>-0.5, 7.0, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>",
        reasoning()
    ));
    assert!((d.controls[0] - (tau - 0.5)).abs() < 1e-12);
    assert!((d.controls[1] - (7.0 - tau)).abs() < 1e-12);
    assert!(d
        .defects
        .iter()
        .all(|x| matches!(x, Defect::Wrapped { .. })));
    assert!(d.format_ok());
}

/// A one-line reasoning used to pass as format-compliant; the protocol asks for 150–250 words.
#[test]
fn a_reasoning_outside_150_to_250_words_is_a_format_defect() {
    let task = Task::new("double_integrator").unwrap();
    let controls = [0.0; 10];
    let words = |n: usize| vec!["word"; n].join(" ");
    let penalty = |n: usize| {
        let d = task.decode(&task.format_answer(&words(n), &controls));
        assert!(!d.fallback);
        (d.format_ok(), d.format_penalty())
    };
    assert_eq!(penalty(150), (true, 0.0));
    assert_eq!(penalty(250), (true, 0.0));
    let (ok, short) = penalty(5);
    assert!(!ok && short > 0.2 && short <= 0.25, "{short}");
    let (ok, shorter) = penalty(100);
    assert!(!ok && shorter < short && shorter > 0.0);
    let (ok, long) = penalty(400);
    assert!(!ok && long > 0.0 && long <= 0.1);
}

#[test]
fn vectors_are_read_by_brackets_and_bad_rows_are_reported() {
    let task = Task::new("detumbling").unwrap();
    let mut rows: Vec<String> = (0..10).map(|k| format!("[{k}.5, -1, 0.25]")).collect();
    rows[3] = "[1, 2]".into();
    let text = format!(
        "<REASONING>r</REASONING>\n<CONTROLS>\n{}\n</CONTROLS>",
        rows.join("\n")
    );
    let d = task.decode(&text);
    assert!(d.defects.contains(&Defect::WrongDimension {
        step: 3,
        expected: 3,
        got: 2
    }));
    assert_eq!(&d.controls[9..12], &[1.0, 2.0, 0.0]);
    assert_eq!(&d.controls[0..3], &[0.5, -1.0, 0.25]);
    // Values above 4 N*m are clipped.
    assert_eq!(d.controls[27], 4.0);
}

fn mutate(text: &str, ops: &[(u8, usize, char)]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for &(op, pos, c) in ops {
        if chars.is_empty() {
            chars.push(c);
            continue;
        }
        let p = pos % chars.len();
        match op % 4 {
            0 => {
                chars.remove(p);
            }
            1 => chars.insert(p, c),
            2 => chars[p] = c,
            _ => {
                let end = (p + 1 + pos % 17).min(chars.len());
                chars.drain(p..end);
            }
        }
    }
    chars.into_iter().collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn arbitrary_text_never_panics_and_gives_admissible_controls(text in ".{0,400}", sys in 0usize..4) {
        let task = Task::new(NAMES[sys]).unwrap();
        let d = task.decode(&text);
        assert_admissible(&task, &d.controls);
        prop_assert!(d.fallback == d.defects.contains(&Defect::NoControls));
        if d.fallback { prop_assert!(!d.defects.is_empty()); }
    }

    #[test]
    fn mutated_answers_report_defects_and_stay_admissible(
        sys in 0usize..4,
        values in proptest::collection::vec(-10.0f64..10.0, 30),
        ops in proptest::collection::vec((0u8..4, 0usize..2000, prop_oneof![
            Just('<'), Just('>'), Just('/'), Just('['), Just(']'), Just(','), Just('-'),
            Just('e'), Just('.'), Just('9'), Just('x'), Just('\n'), Just(' '), Just('\u{2212}'),
        ]), 0..12),
    ) {
        let task = Task::new(NAMES[sys]).unwrap();
        let n = task.system().steps() * task.system().control_dim();
        let valid = task.format_answer(&reasoning(), &values[..n]);
        let text = mutate(&valid, &ops);
        let d = task.decode(&text);
        assert_admissible(&task, &d.controls);
        // Any damage to the tags or the value count is reported. Tags are read without
        // regard to case or blanks inside the brackets (`</ ReASONING>` is the tag), so only
        // other damage must be reported.
        let upper: String = text
            .to_ascii_uppercase()
            .chars()
            .filter(|c| !c.is_whitespace())
            .collect();
        let tags_intact = ["<REASONING>", "</REASONING>", "<CONTROLS>", "</CONTROLS>"]
            .iter().all(|t| upper.contains(t));
        if !tags_intact {
            prop_assert!(!d.defects.is_empty());
        }
        if ops.is_empty() {
            prop_assert!(d.format_ok(), "{:?}", d.defects);
        }
    }
}
