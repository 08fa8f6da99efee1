//! Batched rewards for the RL engines: many completions, each scored from its own start as
//! `llmctrl reward --json` scores one. The Python package (`llmctrl.reward` and its engine
//! adapters) and `llmctrl serve-reward` both call [`score_batch`], so they give the same
//! numbers for the same inputs.

use std::collections::HashMap;

use llmctrl_control::system::System;
use llmctrl_tasks::input::{self, InputError};
use llmctrl_tasks::{Defect, Reference, RewardBreakdown, Task};
use rayon::prelude::*;
use serde_json::{json, Value};

/// A start as a client gave it: the CLI's text (`"0.5,-0.3"`) or the numbers.
#[derive(Debug, Clone, PartialEq)]
pub enum StateSpec {
    Text(String),
    Values(Vec<f64>),
}

impl StateSpec {
    /// The state, checked against `sys` as the CLI's `--state` is (dimension, finiteness,
    /// bounds), with the CLI's message.
    pub fn resolve(&self, sys: &dyn System) -> Result<Vec<f64>, InputError> {
        match self {
            StateSpec::Text(t) => input::parse_state(sys, t),
            StateSpec::Values(v) => input::check_state(sys, v).map(|()| v.clone()),
        }
    }
}

/// One completion's score: what `llmctrl reward --json` prints for it.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    pub reward: RewardBreakdown,
    /// The expert's and zero control's costs from the same start (shared by a group).
    pub reference: Reference,
    pub defects: Vec<Defect>,
}

impl Scored {
    /// `{"reward": {total, lqr, terminal, constraint, format, aux, weights, cost, final_error,
    /// violation, parsed}, "reference": {…}, "defects": […]}`, as `llmctrl reward --json`.
    pub fn to_json(&self) -> Value {
        json!({
            "reward": self.reward,
            "reference": self.reference,
            "defects": self.defects,
        })
    }
}

/// A fault of one row of a batch: its index and the message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowError {
    pub row: usize,
    pub message: String,
}

/// Scores `texts[i]` from `states[i]` (already checked, e.g. by [`StateSpec::resolve`]) at
/// GRPO `progress` ∈ [0, 1], on rayon's pool.
///
/// The expert is solved once per distinct state: a GRPO group of G completions shares one.
pub fn score_batch(
    task: &Task,
    states: &[Vec<f64>],
    texts: &[String],
    progress: f64,
) -> Result<Vec<Scored>, RowError> {
    assert_eq!(states.len(), texts.len(), "one state per completion");
    let mut first_row: HashMap<Vec<u64>, usize> = HashMap::new();
    let mut unique: Vec<usize> = Vec::new();
    let slot: Vec<usize> = states
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let key: Vec<u64> = s.iter().map(|x| x.to_bits()).collect();
            *first_row.entry(key).or_insert_with(|| {
                unique.push(i);
                unique.len() - 1
            })
        })
        .collect();
    let references = unique
        .par_iter()
        .map(|&i| {
            task.reference(&states[i]).map_err(|e| RowError {
                row: i,
                message: e.to_string(),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(texts
        .par_iter()
        .zip(states.par_iter())
        .zip(slot.par_iter())
        .map(|((text, s0), &k)| {
            let reference = &references[k];
            let decoded = task.decode(text);
            Scored {
                reward: task.reward_decoded(s0, reference, &decoded, progress),
                reference: reference.clone(),
                defects: decoded.defects,
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_control::systems::by_name;

    fn task() -> Task {
        Task::from_system(by_name("double_integrator").unwrap())
    }

    #[test]
    fn each_row_gets_the_reward_of_its_own_state() {
        let task = task();
        let states = vec![vec![0.5, -0.3], vec![0.5, -0.3], vec![-0.2, 0.4]];
        let texts: Vec<String> = [
            "<REASONING>x</REASONING><CONTROLS>-1, -0.5, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>",
            "no controls",
            "<REASONING>x</REASONING><CONTROLS>0.5, 0.2, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>",
        ]
        .map(String::from)
        .to_vec();
        let got = score_batch(&task, &states, &texts, 0.3).unwrap();
        for ((s0, text), g) in states.iter().zip(&texts).zip(&got) {
            let reference = task.reference(s0).unwrap();
            let want = task.reward(s0, &reference, text, 0.3);
            assert_eq!(g.reward, want);
            assert_eq!(g.reference, reference);
        }
        assert!(!got[1].reward.parsed);
    }

    #[test]
    fn a_state_spec_is_checked_as_the_cli_checks_it() {
        let sys = by_name("double_integrator").unwrap();
        let text = StateSpec::Text("0.5, -0.3".into());
        assert_eq!(text.resolve(sys.as_ref()).unwrap(), vec![0.5, -0.3]);
        let nan = StateSpec::Text("nan,0".into())
            .resolve(sys.as_ref())
            .unwrap_err();
        assert!(nan.0.contains("not finite"), "{nan}");
        let short = StateSpec::Values(vec![0.1])
            .resolve(sys.as_ref())
            .unwrap_err();
        assert!(short.0.contains("2 state values"), "{short}");
    }
}
