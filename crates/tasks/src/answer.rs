//! Writing answers in the text protocol of DESIGN.md §5: numbers with 3 decimals, scalar
//! controls comma-separated on one line, vector controls one bracketed vector per line.

use llmctrl_control::system::System;

/// `x` with 3 decimals, without the "-0.000" that rounding a tiny negative gives.
pub fn fmt3(x: f64) -> String {
    fmt_fixed(x, 3)
}

/// `x` with `decimals` decimals, never a negative zero.
pub fn fmt_fixed(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    if s.starts_with('-') && s[1..].chars().all(|c| c == '0' || c == '.') {
        s[1..].to_string()
    } else {
        s
    }
}

/// A bound as people write it: `1` for 1.0, `0.5` for 0.5, `-4` for −4.0.
pub fn fmt_bound(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        format!("{}", x as i64)
    } else {
        let s = format!("{x:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// Rounds to 3 decimals, the precision of every number in an answer.
pub fn round3(x: f64) -> f64 {
    let r = (x * 1000.0).round() / 1000.0;
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

/// The controls (row-major N × m) as the lines between `<CONTROLS>` and `</CONTROLS>`.
/// Periodic channels (angles) are written wrapped into their interval.
pub fn format_controls(sys: &dyn System, controls: &[f64]) -> String {
    let m = sys.control_dim().max(1);
    let admitted = controls
        .iter()
        .enumerate()
        .map(|(i, &a)| admit_written(sys, i % m, a));
    if m == 1 {
        admitted.map(fmt3).collect::<Vec<_>>().join(", ")
    } else {
        let values: Vec<String> = admitted.map(fmt3).collect();
        values
            .chunks(m)
            .map(|row| format!("[{}]", row.join(", ")))
            .collect::<Vec<_>>()
            .join("\n")
    }
}

/// The value as it is written: angles wrapped and rounded so that rounding cannot reach the
/// upper end of the interval (2π would read as 6.283, inside [0, 2π); 6.2835 would not).
fn admit_written(sys: &dyn System, channel: usize, a: f64) -> f64 {
    let ch = &sys.controls()[channel];
    if ch.periodic {
        let w = round3(ch.bounds.wrap(a));
        if w >= ch.bounds.hi {
            round3(ch.bounds.wrap(w))
        } else {
            w
        }
    } else {
        round3(a)
    }
}

/// The controls as they will read back from text: each value rounded to 3 decimals (angles
/// wrapped first). Demonstrations are simulated with these, not with the solver's values.
pub fn written_controls(sys: &dyn System, controls: &[f64]) -> Vec<f64> {
    let m = sys.control_dim().max(1);
    controls
        .iter()
        .enumerate()
        .map(|(i, &a)| admit_written(sys, i % m, a))
        .collect()
}

/// A whole response: reasoning and controls in their tags.
pub fn format_response(sys: &dyn System, reasoning: &str, controls: &[f64]) -> String {
    format!(
        "<REASONING>\n{}\n</REASONING>\n<CONTROLS>\n{}\n</CONTROLS>",
        reasoning.trim(),
        format_controls(sys, controls)
    )
}

/// Whitespace-separated words, the unit of the 150–250 word reasoning length.
pub fn word_count(text: &str) -> usize {
    text.split_whitespace().count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_decimals_never_print_negative_zero() {
        assert_eq!(fmt3(-0.0004), "0.000");
        assert_eq!(fmt3(-0.0005), "-0.001");
        assert_eq!(fmt3(1.23456), "1.235");
        assert_eq!(fmt_bound(-4.0), "-4");
        assert_eq!(fmt_bound(0.5), "0.5");
    }
}
