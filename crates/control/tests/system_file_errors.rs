//! System files (issue 17) that are wrong: each kind of bad file, and each kind of bad
//! `[expert]` section, gets its own clear error, naming the line and column where it can.

use llmctrl_control::experts::sqp::Terminal;
use llmctrl_control::system::System;
use llmctrl_control::systems::{FileErrorKind, FileSystem, SystemFileError};

// ---- bad files: one clear error each ----------------------------------------------------------

/// A valid two-state file with `dynamics` and `extra` spliced in.
fn pendulum_with(states: &str, dynamics: &str) -> String {
    format!(
        r#"name = "bad_pendulum"
description = "pendulum"
horizon_s = 5.0
steps = 10

[parameters]
g = 9.81
l = 1.0

{states}
[[controls]]
symbol = "u"
name = "torque"
unit = "N*m"
bounds = [-2.0, 2.0]

[dynamics]
{dynamics}
"#
    )
}

const STATES: &str = r#"[[states]]
symbol = "theta"
name = "angle"
unit = "rad"
bounds = [-4.0, 4.0]

[[states]]
symbol = "omega"
name = "angular velocity"
unit = "rad/s"
bounds = [-8.0, 8.0]
"#;

fn load_err(text: &str) -> SystemFileError {
    match FileSystem::from_toml(text, "bad.toml") {
        Ok(_) => panic!("expected an error for\n{text}"),
        Err(e) => e,
    }
}

/// (line, column) of the first occurrence of `needle` in `text`, plus `extra` columns.
fn position_of(text: &str, needle: &str, extra: usize) -> (usize, usize) {
    let at = text.find(needle).unwrap();
    let line = text[..at].matches('\n').count() + 1;
    let col = at - text[..at].rfind('\n').map_or(0, |i| i + 1) + 1 + extra;
    (line, col)
}

#[test]
fn the_good_bad_pendulum_loads() {
    // The template itself is valid, so every failure below is the one change it makes.
    let text = pendulum_with(
        STATES,
        "theta_dot = \"omega\"\nomega_dot = \"-g/l*sin(theta) + u\"",
    );
    let sys = FileSystem::from_toml(&text, "ok.toml").unwrap();
    assert_eq!(sys.state_dim(), 2);
}

#[test]
fn a_syntax_error_names_line_column_and_expectation() {
    let dynamics = "theta_dot = \"omega\"\nomega_dot = \"-g/l*sin(theta) + * u\"";
    let text = pendulum_with(STATES, dynamics);
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "* u", 0)));
    assert!(matches!(
        &*e.kind,
        FileErrorKind::Expression { field, error: llmctrl_control::expr::ExprErrorKind::Syntax { .. } }
            if field == "omega_dot"
    ));
    let msg = e.to_string();
    assert!(msg.starts_with("bad.toml:"), "{msg}");
    assert!(
        msg.contains("syntax error: expected a number, a name or `(`, found `*`"),
        "{msg}"
    );
    // The snippet quotes the line and puts a caret under the column.
    assert!(
        msg.contains("omega_dot = \"-g/l*sin(theta) + * u\""),
        "{msg}"
    );

    // Broken TOML is reported with its position too.
    let e = load_err("name = \"x\"\nhorizon_s = = 5\n");
    assert!(matches!(*e.kind, FileErrorKind::Toml(_)));
    assert_eq!(e.line(), Some(2));
}

#[test]
fn an_unknown_name_is_reported_with_a_suggestion() {
    let dynamics = "theta_dot = \"omega\"\nomega_dot = \"-g/l*sin(theta) - 0.1*omgea + u\"";
    let text = pendulum_with(STATES, dynamics);
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "omgea", 0)));
    let msg = e.to_string();
    assert!(
        msg.contains("in `omega_dot`: unknown name `omgea`"),
        "{msg}"
    );
    assert!(msg.contains("did you mean `omega`?"), "{msg}");
}

#[test]
fn an_arity_mismatch_is_reported_at_the_call() {
    let dynamics = "theta_dot = \"omega\"\nomega_dot = \"-g/l*atan2(theta) + u\"";
    let text = pendulum_with(STATES, dynamics);
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "atan2", 0)));
    assert!(
        e.to_string().contains("`atan2` takes 2 arguments, got 1"),
        "{e}"
    );
}

#[test]
fn a_missing_bound_is_reported_at_its_channel() {
    let states = STATES.replace("bounds = [-8.0, 8.0]\n", "");
    let text = pendulum_with(&states, "theta_dot = \"omega\"\nomega_dot = \"u\"");
    let e = load_err(&text);
    assert_eq!(
        *e.kind,
        FileErrorKind::MissingBound {
            channel: "state",
            symbol: "omega".into()
        }
    );
    // The second [[states]] table.
    let second = text.match_indices("[[states]]").nth(1).unwrap().0;
    assert_eq!(e.line(), Some(text[..second].matches('\n').count() + 1));
    assert!(
        e.to_string().contains("expected `bounds = [lo, hi]`"),
        "{e}"
    );
}

#[test]
fn a_state_count_mismatch_names_the_missing_or_extra_entry() {
    let text = pendulum_with(STATES, "theta_dot = \"omega\"");
    let e = load_err(&text);
    assert!(matches!(
        *e.kind,
        FileErrorKind::DynamicsMismatch {
            states: 2,
            entries: 1,
            ..
        }
    ));
    let msg = e.to_string();
    assert!(
        msg.contains("[dynamics] has 1 entry for 2 states: `omega_dot` missing"),
        "{msg}"
    );
    assert!(msg.contains("theta_dot, omega_dot"), "{msg}");

    let text = pendulum_with(
        STATES,
        "theta_dot = \"omega\"\nomega_dot = \"u\"\nphi_dot = \"1\"",
    );
    let e = load_err(&text);
    assert!(matches!(
        *e.kind,
        FileErrorKind::DynamicsMismatch {
            states: 2,
            entries: 3,
            ..
        }
    ));
    assert_eq!(e.position, Some(position_of(&text, "phi_dot", 0)));
}

#[test]
fn dynamics_that_are_nan_at_the_target_are_rejected() {
    // log(theta) at theta = 0 is -inf and 0 * -inf is NaN; the error names the sub-expression.
    let dynamics = "theta_dot = \"omega\"\nomega_dot = \"-g/l*sin(theta) + 0*log(theta) + u\"";
    let text = pendulum_with(STATES, dynamics);
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "log(theta)", 0)));
    let FileErrorKind::NonFiniteAtTarget {
        field,
        text: sub,
        what,
        at,
    } = &*e.kind
    else {
        panic!("{e}")
    };
    assert_eq!((field.as_str(), sub.as_str()), ("omega_dot", "log(theta)"));
    assert!(what.contains("takes the log of 0"), "{what}");
    assert_eq!(at, "theta = 0, omega = 0, u = 0, t = 0");
}

#[test]
fn a_division_by_zero_at_the_target_is_rejected() {
    let dynamics = "theta_dot = \"omega\"\nomega_dot = \"-g/(l*theta) + u\"";
    let text = pendulum_with(STATES, dynamics);
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "-g/(l*theta)", 0)));
    let msg = e.to_string();
    assert!(
        msg.contains("`omega_dot` is not finite at the target (theta = 0, omega = 0, u = 0, t = 0): `-g/(l*theta)` divides by zero"),
        "{msg}"
    );
    // Away from zero the same expression is fine once the target moves.
    let text = text.replace("steps = 10\n", "steps = 10\ntarget = [1.0, 0.0]\n");
    assert!(FileSystem::from_toml(&text, "ok.toml").is_ok());
}

#[test]
fn other_mistakes_get_their_own_messages() {
    let ok_dyn = "theta_dot = \"omega\"\nomega_dot = \"u\"";
    let cases = [
        (
            pendulum_with(STATES, ok_dyn).replace("\"bad_pendulum\"", "\"van_der_pol\""),
            "is a built-in system's",
        ),
        (
            pendulum_with(
                &STATES.replace("\"omega\"", "\"g\""),
                "theta_dot = \"g\"\ng_dot = \"u\"",
            ),
            "the name is already a state",
        ),
        (
            pendulum_with(
                &STATES.replace("\"theta\"", "\"pi\""),
                "pi_dot = \"omega\"\nomega_dot = \"u\"",
            ),
            "taken by the expression language",
        ),
        (
            pendulum_with(&STATES.replace("[-8.0, 8.0]", "[8.0, -8.0]"), ok_dyn),
            "expected [lo, hi] with finite lo < hi",
        ),
        (
            pendulum_with(STATES, ok_dyn).replace("steps = 10", "steps = 0"),
            "steps = 0",
        ),
        (
            pendulum_with(STATES, &format!("{ok_dyn}\n[cost]\nq = [1.0]")),
            "cost.q: 1 weights for 2 channels",
        ),
        (
            pendulum_with(
                STATES,
                &format!("{ok_dyn}\n[cost]\nqf = [[1.0, 0.5], [0.5, 1.0]]"),
            ),
            "off-diagonal weights are not supported",
        ),
        (
            pendulum_with(STATES, &format!("{ok_dyn}\n[initial]\nphi = [0.0, 1.0]")),
            "initial.phi: not a state",
        ),
        (
            pendulum_with(STATES, ok_dyn).replace("steps = 10\n", "steps = 10\ntarget = [0.0]\n"),
            "expected 2 finite numbers",
        ),
        (
            pendulum_with(STATES, ok_dyn).replace("horizon_s", "horizon"),
            "unknown field `horizon`",
        ),
        (
            pendulum_with(
                STATES,
                "theta_dot = \"omega\"\nomega_dot = \"sqrt(theta) + u\"",
            ),
            "derivative with respect to `theta` that is not finite",
        ),
    ];
    for (text, want) in cases {
        let e = load_err(&text);
        assert!(e.position.is_some(), "{e}");
        assert!(e.to_string().contains(want), "want `{want}` in: {e}");
    }
    let e = FileSystem::from_path("/nonexistent/system.toml").unwrap_err();
    assert!(matches!(*e.kind, FileErrorKind::Read(_)));
    assert!(
        e.to_string()
            .starts_with("/nonexistent/system.toml: cannot read"),
        "{e}"
    );
}

// ---- bad [expert] sections: one clear error each ------------------------------------------

/// The valid bad_pendulum file with an `[expert]` section.
fn pendulum_expert(expert: &str) -> String {
    pendulum_with(
        STATES,
        &format!(
            "theta_dot = \"omega\"\nomega_dot = \"-g/l*sin(theta) + u\"\n\n[expert]\n{expert}"
        ),
    )
}

#[test]
fn a_good_expert_section_loads() {
    let text = pendulum_expert(
        "objective = \"minimize theta^2\"\nterminal = [\"omega\"]\nwarm_start = \"-2*theta - omega\"",
    );
    let sys = FileSystem::from_toml(&text, "ok.toml").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(sys.objective_text(), Some((false, "theta^2")));
    assert_eq!(sys.warm_start_control(0.0, &[0.5, 0.25]), Some(vec![-1.25]));
    let text = pendulum_expert("terminal = \"target\"\nobjective = \"cost\"");
    let sys = FileSystem::from_toml(&text, "ok.toml").unwrap();
    assert_eq!(
        sys.terminal_condition(&[0.0, 0.0]),
        Terminal::State(vec![0.0, 0.0])
    );
    assert!(sys.expert_objective().is_none());
}

#[test]
fn an_unknown_name_in_an_expert_expression_is_reported_at_it() {
    let text = pendulum_expert("terminal = [\"omega\", \"theta - omgea\"]");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "omgea", 0)));
    let msg = e.to_string();
    assert!(
        msg.contains("in `expert.terminal[1]`: unknown name `omgea`")
            && msg.contains("did you mean `omega`?"),
        "{msg}"
    );
}

#[test]
fn a_control_in_a_terminal_condition_or_warm_start_is_reported_as_such() {
    let text = pendulum_expert("terminal = [\"theta + u\"]");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "u\"]", 0)));
    assert!(
        e.to_string().contains("in `expert.terminal[0]`: `u` is a control; a terminal condition is a function of the final state"),
        "{e}"
    );
    let e = load_err(&pendulum_expert("warm_start = \"-u\""));
    assert!(
        e.to_string()
            .contains("`u` is a control; a warm-start law gives the controls"),
        "{e}"
    );
}

#[test]
fn an_arity_mismatch_in_the_objective_is_reported_at_the_call() {
    let text = pendulum_expert("objective = \"maximize atan2(theta)\"");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "atan2", 0)));
    assert!(
        e.to_string()
            .contains("in `expert.objective`: arity mismatch: `atan2` takes 2 arguments, got 1"),
        "{e}"
    );
}

#[test]
fn an_unknown_objective_is_rejected() {
    let text = pendulum_expert("objective = \"maximum theta\"");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "\"maximum", 0)));
    let msg = e.to_string();
    assert!(msg.contains("unknown objective `maximum`"), "{msg}");
    assert!(msg.contains("expected \"cost\""), "{msg}");
    assert!(msg.contains("\"maximize <expression>\""), "{msg}");
}

#[test]
fn more_terminal_conditions_than_states_are_over_determined() {
    let text = pendulum_expert("terminal = [\"theta\", \"omega\", \"theta + omega\"]");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "[\"theta\", ", 0)));
    assert!(
        e.to_string().contains(
            "expert.terminal: 3 conditions on 2 final states: over-determined; expected at most 2"
        ),
        "{e}"
    );
}

#[test]
fn more_terminal_conditions_than_controls_are_over_determined() {
    // One step of one control cannot meet two conditions.
    let text = pendulum_expert("terminal = \"target\"").replace("steps = 10", "steps = 1");
    let e = load_err(&text);
    assert!(
        e.to_string().contains("expert.terminal: 2 conditions but only 1 controls (1 steps x 1) to meet them: over-determined"),
        "{e}"
    );
}

#[test]
fn a_terminal_that_is_neither_target_nor_a_list_is_rejected() {
    let e = load_err(&pendulum_expert("terminal = \"origin\""));
    assert!(
        e.to_string()
            .contains("expert.terminal = \"origin\": expected \"target\""),
        "{e}"
    );
    let e = load_err(&pendulum_expert("terminal = []"));
    assert!(
        e.to_string().contains("expected at least one expression"),
        "{e}"
    );
}

#[test]
fn a_warm_start_needs_one_law_per_control() {
    let text = pendulum_expert("warm_start = [\"-theta\", \"-omega\"]");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "[\"-theta\"", 0)));
    assert!(
        e.to_string().contains("expert.warm_start: 2 laws for 1 controls; expected one expression per control, in order: u"),
        "{e}"
    );
}

#[test]
fn an_expert_expression_not_finite_at_the_target_is_rejected() {
    // The terminal conditions are evaluated at the target and t = T.
    let text = pendulum_expert("terminal = [\"omega + log(theta)\"]");
    let e = load_err(&text);
    assert_eq!(e.position, Some(position_of(&text, "log(theta)", 0)));
    assert!(
        e.to_string().contains("`expert.terminal[0]` is not finite at the target (theta = 0, omega = 0, t = 5): `log(theta)` takes the log of 0"),
        "{e}"
    );
}

#[test]
fn an_unknown_expert_key_is_rejected() {
    let text = pendulum_expert("warmstart = \"-theta\"");
    let e = load_err(&text);
    assert!(matches!(*e.kind, FileErrorKind::Toml(_)));
    assert!(e.to_string().contains("unknown field `warmstart`"), "{e}");
    assert_eq!(e.line(), Some(position_of(&text, "warmstart", 0).0));
}
