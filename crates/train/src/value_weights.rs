//! Value weights: a factor on each control digit's loss, from what an error in that digit
//! costs at the end of the horizon (the control's sensitivity times the digit's place value).

use std::collections::BTreeMap;

use llmctrl_tasks::{Task, Tasks};

use crate::example::Segments;
use crate::policy::Policy;
use crate::step::TrainError;

/// The mean [`Task::control_sensitivity`] of the expert's controls (row-major N × m) over
/// the first of `starts` (up to 32): one figure per control value, in the answer's order.
/// `None` when no rollout succeeds.
pub fn sensitivity_profile<'a>(
    task: &Task,
    starts: impl IntoIterator<Item = (&'a [f64], Vec<f64>)>,
) -> Option<Vec<f64>> {
    let rows: Vec<Vec<f64>> = starts
        .into_iter()
        .take(32)
        .filter_map(|(s0, u)| task.control_sensitivity(s0, &u))
        .collect();
    let len = rows.first()?.len();
    let mut mean = vec![0.0; len];
    for r in rows.iter().filter(|r| r.len() == len) {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += v / rows.len() as f64;
        }
    }
    mean.iter().all(|m| m.is_finite()).then_some(mean)
}

/// A sensitivity profile per system (its name as in a record's `system`): a joint run's
/// systems have their own horizons and control sizes.
pub type ValueProfiles = BTreeMap<String, Vec<f64>>;

/// [`sensitivity_profile`] of each system in `starts` (system, start, expert controls), from
/// the first 32 starts of each. Names the system whose rollouts all failed.
pub fn sensitivity_profiles<'a>(
    tasks: &dyn Tasks,
    starts: impl IntoIterator<Item = (&'a str, &'a [f64], Vec<f64>)>,
) -> Result<ValueProfiles, TrainError> {
    // A start and the expert's controls from it.
    type Solved<'s> = (&'s [f64], Vec<f64>);
    let mut by_system: BTreeMap<&str, Vec<Solved>> = BTreeMap::new();
    for (system, s0, u) in starts {
        let rows = by_system.entry(system).or_default();
        if rows.len() < 32 {
            rows.push((s0, u));
        }
    }
    by_system
        .into_iter()
        .map(|(system, rows)| {
            let task = tasks
                .task_of(system)
                .map_err(|e| TrainError::Invalid(e.to_string()))?;
            let profile = sensitivity_profile(task, rows).ok_or_else(|| {
                TrainError::Invalid(format!(
                    "value_weights: no rollout of the {system} data succeeded"
                ))
            })?;
            Ok((system.to_string(), profile))
        })
        .collect()
}

/// The profile of `system` in `profiles` (an error when it has none).
pub fn profile_of<'a>(profiles: &'a ValueProfiles, system: &str) -> Result<&'a [f64], TrainError> {
    profiles
        .get(system)
        .map(Vec::as_slice)
        .ok_or_else(|| TrainError::Invalid(format!("value_weights: no profile for {system}")))
}

/// The scales of a tokenised example's completion (one per token, EOS included): the value
/// scales on the last segment (the control values; tags hold no digit), 1 elsewhere.
pub fn segment_scales(
    policy: &Policy,
    segments: &Segments,
    profile: &[f64],
) -> Result<Vec<f32>, TrainError> {
    let mut out = Vec::new();
    for (k, (ids, _)) in segments.iter().enumerate() {
        if k + 1 == segments.len() {
            out.extend(value_scales(policy, ids, profile)?);
        } else {
            out.extend(std::iter::repeat_n(1.0, ids.len()));
        }
    }
    out.push(1.0);
    Ok(out)
}

/// Bounds of a value weight: the digits that barely move the final state still have to be
/// written, and one digit must not outweigh a whole answer.
const VALUE_SCALE: (f64, f64) = (0.25, 4.0);

/// A weight per token of the control values' text (`-0.699, 0.009, …\n</CONTROLS>`): a digit
/// at place 10^p of value i weighs S_i·10^p / (S_max / 10), clamped to [`VALUE_SCALE`], where
/// S is `profile` (so the tenths of the most sensitive value weigh 1); a sign weighs what its
/// value's leading place does; everything else 1. A token weighs as its heaviest digit or
/// sign (1 without one).
///
/// The cross-entropy of a digit does not know what the digit is worth: on the double
/// integrator the first control's tenths move the final position 20 times more than the
/// last control's, and a wrong first control was 0.34 of the 0.84 mean final error of a
/// pretrained model (docs/control-quality.md).
pub fn value_scales(policy: &Policy, ids: &[u32], profile: &[f64]) -> Result<Vec<f32>, TrainError> {
    let pieces: Vec<String> = ids
        .iter()
        .map(|&id| policy.tok.decode(&[id]))
        .collect::<Result<_, _>>()
        .map_err(|e| TrainError::Policy(e.into()))?;
    let text: String = pieces.concat();
    let weights = char_value_scales(&text, profile);
    let mut chars = text.chars().zip(weights);
    Ok(pieces
        .iter()
        .map(|p| {
            let signed: Vec<f64> = chars
                .by_ref()
                .take(p.chars().count())
                .filter(|(c, _)| c.is_ascii_digit() || *c == '-' || *c == '+')
                .map(|(_, w)| w)
                .collect();
            signed.into_iter().reduce(f64::max).unwrap_or(1.0) as f32
        })
        .collect())
}

/// The weight of each character of `text` ([`value_scales`]).
fn char_value_scales(text: &str, profile: &[f64]) -> Vec<f64> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = vec![1.0; chars.len()];
    let s_max = profile.iter().cloned().fold(0.0f64, f64::max);
    if s_max <= 0.0 || !s_max.is_finite() {
        return out;
    }
    let number = |c: char| c.is_ascii_digit() || c == '-' || c == '+' || c == '.';
    let (mut k, mut value) = (0, 0);
    while k < chars.len() {
        if !number(chars[k]) {
            k += 1;
            continue;
        }
        let start = k;
        while k < chars.len() && number(chars[k]) {
            k += 1;
        }
        let run = &chars[start..k];
        let dot = run.iter().position(|&c| c == '.').unwrap_or(run.len());
        let s = profile.get(value).copied().unwrap_or(s_max / 10.0);
        let weight =
            |p: i32| (s * 10f64.powi(p) / (s_max / 10.0)).clamp(VALUE_SCALE.0, VALUE_SCALE.1);
        let mut lead = VALUE_SCALE.0;
        for (j, &c) in run.iter().enumerate() {
            if c.is_ascii_digit() {
                let p = if j < dot {
                    (dot - j - 1) as i32
                } else {
                    -((j - dot) as i32)
                };
                out[start + j] = weight(p);
                lead = lead.max(out[start + j]);
            }
        }
        for (j, &c) in run.iter().enumerate() {
            if c == '-' || c == '+' {
                out[start + j] = lead;
            }
        }
        value += 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A digit weighs its control's sensitivity times its place value, relative to the
    /// tenths of the most sensitive control, within the bounds; a sign weighs its value's
    /// leading place; separators weigh 1.
    #[test]
    fn value_weights_follow_sensitivity_and_place() {
        let profile = [2.0, 0.2];
        let text = "-1.25, 0.03\n</CONTROLS>";
        let w = char_value_scales(text, &profile);
        let at = |c: usize| w[c];
        // "-1.25": ones 2·1/0.2 = 10 → 4, tenths 1, hundredths 0.1 → 0.25; the sign 4.
        assert_eq!(at(0), 4.0);
        assert_eq!(at(1), 4.0);
        assert_eq!(at(2), 1.0, "the point");
        assert!((at(3) - 1.0).abs() < 1e-12);
        assert_eq!(at(4), 0.25);
        assert_eq!(at(5), 1.0, "the comma");
        // "0.03" of the second value (S = 0.2): ones 1, tenths 0.1 → 0.25.
        assert!((at(7) - 1.0).abs() < 1e-12);
        assert_eq!(at(9), 0.25);
        assert!(w[11..].iter().all(|&x| x == 1.0), "the closing tag");
        // A value past the profile weighs as a tenth of the most sensitive one.
        let extra = char_value_scales("0.1, 0.1, 0.1", &profile);
        assert!((extra[12] - 0.25).abs() < 1e-12);
        // No profile to speak of: all 1.
        assert!(char_value_scales("1.0", &[0.0]).iter().all(|&x| x == 1.0));
    }
}
