//! The numbers a reasoning claims, read back: the start its plan line names, and the final
//! state, final error and cost it predicts. The evaluation compares each with the simulation
//! of the answer's own controls (faithfulness): a reasoning that predicts "final error 0.000"
//! above ten rows of zero torque is flagged, and a plan line that names a wrong start shows
//! that the controls were computed for another state.
//!
//! The patterns are the phrasings [`crate::reasoning`] writes (a model trained on the
//! demonstrations writes them too); a claim a reasoning does not make is `None`.

use std::sync::OnceLock;

use llmctrl_control::system::System;
use regex::Regex;
use serde::{Deserialize, Serialize};

/// What a reasoning claims.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Claims {
    /// The start the (last) plan line names, when all its components were read.
    pub start: Option<Vec<f64>>,
    /// The predicted final state s_N.
    pub final_state: Option<Vec<f64>>,
    /// The predicted final error ‖s_N − s*‖.
    pub final_error: Option<f64>,
    /// The predicted cost J.
    pub cost: Option<f64>,
}

const NUM: &str = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?";

fn re(cell: &'static OnceLock<Regex>, pattern: &str) -> &'static Regex {
    cell.get_or_init(|| Regex::new(pattern).expect("a claim pattern is valid"))
}

/// `sym=val, sym = val, …` in the system's state order; None unless every component is there.
fn state_list(sys: &dyn System, text: &str) -> Option<Vec<f64>> {
    static PAIR: OnceLock<Regex> = OnceLock::new();
    let pair = re(&PAIR, &format!(r"([A-Za-z_][A-Za-z_0-9]*)\s*=\s*({NUM})"));
    let found: Vec<(String, f64)> = pair
        .captures_iter(text)
        .filter_map(|c| Some((c[1].to_string(), c[2].parse().ok()?)))
        .collect();
    sys.states()
        .iter()
        .map(|ch| found.iter().find(|(s, _)| *s == ch.symbol).map(|(_, v)| *v))
        .collect()
}

/// Reads the claims of `reasoning` (the text between the reasoning tags).
pub fn read_claims(sys: &dyn System, reasoning: &str) -> Claims {
    static PLAN: OnceLock<Regex> = OnceLock::new();
    static FINAL: OnceLock<Regex> = OnceLock::new();
    static ERROR_COST: OnceLock<Regex> = OnceLock::new();
    // The plan line's start follows its last " from ": `Plan: saturated PD (kp=0.94, kd=1.12)
    // from position x=0.302 m and velocity v=0.162 m/s.`
    let plan = re(&PLAN, r"Plan:[^\n]* from ([^\n]*)");
    let start = plan
        .captures_iter(reasoning)
        .last()
        .and_then(|c| state_list(sys, &c[1]));
    // "the final state is S." / "and at the end S." / "after 5 steps, S at t = 5.00 s.": the
    // state list holds decimals, so it ends at a full stop followed by a space, or at "at t".
    let fin = re(
        &FINAL,
        r"(?:the final state is |and at the end )(.*?)\.(?:\s|$)|after \d+ steps, (.*?) at t = ",
    );
    let final_state = fin.captures_iter(reasoning).last().and_then(|c| {
        let s = c.get(1).or(c.get(2))?.as_str();
        state_list(sys, s)
    });
    // "Final error E with cost J = C." / "This ends E from the target at a cost of C." /
    // "Expected final state error: E; quadratic cost J = C."
    let ec = re(
        &ERROR_COST,
        &format!(
            r"(?:Final error ({NUM}) with cost J = ({NUM}))|(?:ends ({NUM}) from the target at a cost of ({NUM}))|(?:final state error: ({NUM}); quadratic cost J = ({NUM}))"
        ),
    );
    let (final_error, cost) = ec
        .captures_iter(reasoning)
        .last()
        .map(|c| {
            let pick = |a: usize, b: usize, cc: usize| {
                c.get(a)
                    .or(c.get(b))
                    .or(c.get(cc))
                    .and_then(|m| m.as_str().trim_end_matches('.').parse::<f64>().ok())
            };
            (pick(1, 3, 5), pick(2, 4, 6))
        })
        .unwrap_or((None, None));
    Claims {
        start,
        final_state,
        final_error,
        cost,
    }
}

/// How far a reasoning's claims are from what its controls do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Faithfulness {
    /// ‖claimed start − s0‖: the plan line named another state when above ~1e-3 (the
    /// written precision).
    pub start_error: Option<f64>,
    /// ‖claimed s_N − simulated s_N‖.
    pub final_state_error: Option<f64>,
    /// |claimed final error − simulated final error|.
    pub final_error_error: Option<f64>,
    /// |claimed J − simulated J| / max(J, 1e-3).
    pub cost_error: Option<f64>,
    /// The reasoning claims an outcome its controls do not reach: its final state or final
    /// error is off by more than 0.05 + 25 % of the simulated value.
    pub unfaithful: bool,
}

/// Compares `claims` with the simulation of the answer's controls from `s0`.
pub fn faithfulness(
    claims: &Claims,
    s0: &[f64],
    final_state: &[f64],
    final_error: f64,
    cost: f64,
) -> Faithfulness {
    let dist = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f64>()
            .sqrt()
    };
    let norm = final_state.iter().map(|x| x * x).sum::<f64>().sqrt();
    let start_error = claims.start.as_deref().map(|c| dist(c, s0));
    let final_state_error = claims.final_state.as_deref().map(|c| dist(c, final_state));
    let final_error_error = claims.final_error.map(|e| (e - final_error).abs());
    let cost_error = claims.cost.map(|j| (j - cost).abs() / cost.abs().max(1e-3));
    let off = |err: Option<f64>, scale: f64| err.is_some_and(|e| e > 0.05 + 0.25 * scale);
    let unfaithful = off(final_state_error, norm) || off(final_error_error, final_error);
    Faithfulness {
        start_error,
        final_state_error,
        final_error_error,
        cost_error,
        unfaithful,
    }
}

/// The scale of a claim's tolerance: 0.05 + 25 % of the simulated value, the threshold of
/// [`Faithfulness::unfaithful`].
fn claim_scale(simulated: f64) -> f64 {
    0.05 + 0.25 * simulated.abs()
}

/// GRPO's faithfulness penalty, in [0, 1]: how far the claimed final state and final error
/// are from the simulation of the answer's own controls, each distance divided by
/// 0.05 + 0.25·|simulated| (the flag's tolerance), the larger of the two, capped at 1.
///
/// - 0 when the claims match the simulation, and when the reasoning claims neither (a claim
///   not made cannot lie; the format reward judges what the reasoning holds).
/// - 1 exactly from where [`faithfulness`] flags the answer as unfaithful, so the cap bounds
///   the term and one absurd claim (1e308) costs what a plain lie costs.
/// - Linear in between: an answer that claims "final error 0.001" and ends at 0.03 pays 0.58,
///   one that ends at 0.3 pays 1. A relative scale alone would punish every claim near
///   the target (0.001 against 0.002 is off by half); an absolute one alone would forgive
///   large lies about large errors.
pub fn claim_penalty(claims: &Claims, final_state: &[f64], final_error: f64) -> f64 {
    let norm = final_state.iter().map(|x| x * x).sum::<f64>().sqrt();
    let state = claims.final_state.as_deref().map(|c| {
        let d = c
            .iter()
            .zip(final_state)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f64>()
            .sqrt();
        d / claim_scale(norm)
    });
    let error = claims
        .final_error
        .map(|e| (e - final_error).abs() / claim_scale(final_error));
    // A NaN distance (an infinite claim against an infinite simulation) is no agreement.
    state
        .into_iter()
        .chain(error)
        .map(|r| if r.is_nan() { f64::INFINITY } else { r })
        .fold(0.0, f64::max)
        .min(1.0)
}
