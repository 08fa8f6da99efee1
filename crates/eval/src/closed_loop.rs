//! Receding horizon (issue 16): the controller replans from the measured state every K steps.
//! Each replan sees the prompt of what is left (the remaining time and steps: the horizon
//! shrinks to the end), plans the remaining steps on the nominal model, and the first K of its
//! controls act on the plant. The expert is re-solved at each replan the same way, so the
//! comparison with the model is fair.
//!
//! A replan's problem is the rest of the horizon with the clock where the plant stands:
//! orbit raising's starts at t0 = k Δt, so its mass m0 − ṁ (t0 + t) is the transfer's.
//!
//! With K = N, a noise-free sensor and the nominal plant, the loop is the open loop exactly
//! (tested).
//!
//! Behind the safety shield, every replan is judged before it acts: the model's plan for the
//! rest of the horizon, simulated on the nominal model from the measured state, against the
//! expert re-solved there. Judging the executed sequence once would fall back to the expert's
//! *open-loop* plan, which off-nominal is the plan the loop exists to correct.

use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::SystemSpec;
use llmctrl_tasks::decoder::zero_control;
use llmctrl_tasks::strategy::replan;
use llmctrl_tasks::Record;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::answers::answer_prompts;
use crate::controller::Controller;
use crate::error::EvalError;
use crate::per_state::{Answer, ShieldNote};
use crate::plant::Plant;
use crate::shield::{Acting, ShieldRule};

/// How the loop runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoop {
    /// Replan every this many steps (1: MPC-like; N: open loop).
    pub every: usize,
    /// Measurement noise: Gaussian, as a fraction of each state's half-range.
    pub sensor_noise: f64,
    pub seed: u64,
}

/// `sys` over `steps` of its steps from step `start` on (`llmctrl_tasks::task::shortened`,
/// which `Task::remaining` uses too).
fn shortened(sys: &dyn System, start: usize, steps: usize) -> Result<Box<dyn System>, EvalError> {
    llmctrl_tasks::task::shortened(sys, start, steps)
        .map_err(|e| EvalError::Missing(format!("closed loop: {e}")))
}

/// Where one loop starts and what it steers to.
#[derive(Debug, Clone, Copy)]
pub struct Start<'a> {
    pub state: &'a [f64],
    pub target: &'a [f64],
}

impl<'a> From<&'a Record> for Start<'a> {
    fn from(r: &'a Record) -> Self {
        Self {
            state: &r.initial_state,
            target: &r.target,
        }
    }
}

/// One replan of one loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Replan {
    /// The step it replans at.
    pub step: usize,
    /// The state as the sensor reported it.
    pub measured: Vec<f64>,
    /// The controller's plan for the rest of the horizon (before the shield).
    pub proposed: Vec<f64>,
    /// The model's answer (model rows).
    pub answer: Option<Answer>,
    /// Behind the shield: whose plan acted, and why the model's was replaced.
    pub shield: Option<ShieldNote>,
}

/// One state's executed controls in the loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Row-major N × m: the first K controls of each replan.
    pub controls: Vec<f64>,
    /// The answer of the first (full-horizon) plan, for model rows.
    pub answer: Option<Answer>,
    /// Behind the shield: whether it replaced any replan, and at which steps and why.
    pub shield: Option<ShieldNote>,
    /// Every replan, in order.
    pub replans: Vec<Replan>,
}

/// The executed controls of `controller` in the loop, from every start (see [`Plan`]). With `shield`, each replan of a model is judged before it acts and replaced by
/// the expert's from the same measured state when the rule rejects it. `plant: None` is the
/// nominal model with an ideal actuator.
#[allow(clippy::too_many_arguments)]
pub fn plans(
    nominal: &dyn System,
    plant: Option<&Plant>,
    starts: &[Start],
    controller: &Controller,
    lp: &ClosedLoop,
    shield: Option<&ShieldRule>,
    batch_size: usize,
    progress: bool,
) -> Result<Vec<Plan>, EvalError> {
    let n = nominal.steps();
    let m = nominal.control_dim();
    let every = lp.every.clamp(1, n);
    let nominal_spec = SystemSpec::default_for(nominal.name());
    // The nominal plant of a built-in is rebuilt from its spec, as an off-nominal one is; a
    // system file is its own nominal plant.
    let builtin_plant = match (plant, &nominal_spec) {
        (None, Some(_)) => Some(Plant::nominal(nominal.name()).map_err(EvalError::Missing)?),
        _ => None,
    };
    let plant = plant.or(builtin_plant.as_ref());
    let plant_sys: Box<dyn System> = match plant {
        Some(p) => p.system(),
        None => shortened(nominal, 0, n)?,
    };
    let mut planned: Vec<Vec<f64>> = vec![Vec::with_capacity(n * m); starts.len()];
    let mut log: Vec<Vec<Replan>> = vec![Vec::new(); starts.len()];
    // What is left of each state's last plan after the steps that acted (None at the start).
    let mut tails: Vec<Option<Vec<f64>>> = vec![None; starts.len()];
    let shielded = shield.is_some() && matches!(controller, Controller::Model(_));
    let mut k = 0;
    while k < n {
        let short = shortened(nominal, k, n - k)?;
        // Where each start stands after the controls so far, measured through the sensor.
        let measured: Vec<Vec<f64>> = starts
            .iter()
            .zip(&planned)
            .enumerate()
            .map(|(i, (st, u))| {
                let s = state_after(plant_sys.as_ref(), plant, st.state, u, i, k)?;
                Ok(measure(nominal, &s, lp, i, k))
            })
            .collect::<Result<_, EvalError>>()?;
        let proposed: Vec<(Vec<f64>, Option<Answer>)> = match controller {
            Controller::Zero => (0..starts.len())
                .map(|_| (zero_control(short.as_ref()), None))
                .collect(),
            Controller::Expert => measured
                .iter()
                .zip(&tails)
                .map(|(s, tail)| (replan(short.as_ref(), s, tail.as_deref()), None))
                .collect(),
            Controller::Completions(c) => {
                return Err(EvalError::Missing(format!(
                    "{}: completions generated elsewhere cannot replan in a closed loop",
                    c.name
                )))
            }
            Controller::Model(p) => {
                let prompts: Vec<llmctrl_tasks::prompt::Prompt> = measured
                    .iter()
                    .zip(starts)
                    .map(|(s, st)| llmctrl_tasks::prompt::encode(short.as_ref(), s, st.target))
                    .collect::<Result<_, _>>()
                    .map_err(|e| EvalError::Missing(e.to_string()))?;
                let pairs: Vec<(&str, &str)> = prompts
                    .iter()
                    .map(|p| (p.system.as_str(), p.user.as_str()))
                    .collect();
                answer_prompts(short.as_ref(), p, &pairs, batch_size, progress)
                    .into_iter()
                    .map(|(d, a)| (d.controls, Some(a)))
                    .collect()
            }
        };
        let take = every.min(n - k);
        for (i, (u, answer)) in proposed.into_iter().enumerate() {
            // Behind the shield, the plan is judged from the measured state on the nominal
            // model, against the expert re-solved there.
            let (acting, note) = match shield.filter(|_| shielded) {
                Some(rule) => {
                    let fallback = replan(short.as_ref(), &measured[i], tails[i].as_deref());
                    let d = crate::shield::shield(
                        short.as_ref(),
                        &measured[i],
                        starts[i].target,
                        &u,
                        &fallback,
                        rule,
                    );
                    let note = ShieldNote {
                        acting: d.acting,
                        reason: d.reason,
                    };
                    (d.controls, Some(note))
                }
                None => (u.clone(), None),
            };
            planned[i].extend_from_slice(&acting[..take * m]);
            tails[i] = (take < n - k).then(|| acting[take * m..].to_vec());
            log[i].push(Replan {
                step: k,
                measured: measured[i].clone(),
                proposed: u,
                answer,
                shield: note,
            });
        }
        k += take;
    }
    Ok(planned
        .into_iter()
        .zip(log)
        .map(|(controls, replans)| Plan {
            controls,
            answer: replans.first().and_then(|r| r.answer.clone()),
            shield: shielded.then(|| summary_note(&replans)),
            replans,
        })
        .collect())
}

/// The shield's note for a whole loop: the fallback acted if it replaced any replan.
fn summary_note(replans: &[Replan]) -> ShieldNote {
    let replaced: Vec<&Replan> = replans
        .iter()
        .filter(|r| {
            r.shield
                .as_ref()
                .is_some_and(|s| s.acting == Acting::Fallback)
        })
        .collect();
    match replaced.first() {
        None => ShieldNote {
            acting: Acting::Model,
            reason: None,
        },
        Some(first) => ShieldNote {
            acting: Acting::Fallback,
            reason: Some(format!(
                "replaced at step{} {}: first {}",
                if replaced.len() > 1 { "s" } else { "" },
                replaced
                    .iter()
                    .map(|r| r.step.to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                first
                    .shield
                    .as_ref()
                    .and_then(|s| s.reason.as_deref())
                    .unwrap_or("rejected")
            )),
        },
    }
}

/// The plant's state after the first `k` planned steps `u` (actuated) from `s0`; `plant:
/// None` is `plant_sys` itself (a system file) with an ideal actuator.
fn state_after(
    plant_sys: &dyn System,
    plant: Option<&Plant>,
    s0: &[f64],
    u: &[f64],
    index: usize,
    k: usize,
) -> Result<Vec<f64>, EvalError> {
    if k == 0 {
        return Ok(s0.to_vec());
    }
    let prefix = match plant {
        Some(p) => p
            .first_steps(k)
            .map_err(|e| EvalError::Missing(format!("closed loop: {e}")))?,
        None => shortened(plant_sys, 0, k)?,
    };
    // The actuator acts on the whole sequence so far (its delay and noise are causal), and
    // the process noise of the first k steps is the one the whole horizon's simulation draws.
    let prefix_controls = k * plant_sys.control_dim();
    let traj = match plant {
        Some(p) => {
            let applied = p.actuate(plant_sys, u, index);
            p.rollout(prefix.as_ref(), s0, &applied[..prefix_controls], index)
        }
        None => {
            let applied = crate::plant::Actuator::default().apply(plant_sys, u, index);
            Simulator::default().rollout(prefix.as_ref(), s0, &applied[..prefix_controls])
        }
    }
    .map_err(|e| EvalError::Missing(format!("closed loop: {e}")))?;
    Ok(traj.final_state().to_vec())
}

/// The state as the sensor reports it at replan `k` of eval state `index`.
fn measure(sys: &dyn System, s: &[f64], lp: &ClosedLoop, index: usize, k: usize) -> Vec<f64> {
    if lp.sensor_noise <= 0.0 {
        return s.to_vec();
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(
        lp.seed ^ ((index as u64) << 20) ^ (k as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
    );
    s.iter()
        .zip(sys.states())
        .map(|(x, c)| {
            x + lp.sensor_noise
                * 0.5
                * (c.bounds.hi - c.bounds.lo)
                * crate::plant::standard_normal(&mut rng)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_control::systems::SystemKind;

    /// The rest of an orbit transfer after step 5 of 10 starts its clock at t0 = 2 TU: its
    /// mass there is m0 − ṁ t0 = 0.85, and its prompt says so; the time-invariant systems are
    /// only shorter.
    #[test]
    fn a_shortened_orbit_transfer_starts_at_the_replan_time() {
        let spec = SystemSpec::default_for("orbit_raising").unwrap();
        let rest = shortened(spec.build().as_ref(), 5, 5).unwrap();
        let SystemKind::OrbitRaising(o) = SystemKind::of(rest.as_ref()) else {
            panic!("not an orbit")
        };
        assert_eq!((o.steps(), o.params.start_s), (5, 2.0));
        assert!((o.horizon_s() - 2.0).abs() < 1e-15);
        assert!((o.mass(0.0) - 0.85).abs() < 1e-15 && (o.mass(2.0) - 0.7).abs() < 1e-15);
        let s0 = [1.0, 0.0, 1.0];
        let prompt = |sys: &dyn System| {
            llmctrl_tasks::prompt::encode(sys, &s0, &[1.5, 0.0, 0.8])
                .unwrap()
                .system
        };
        assert!(prompt(rest.as_ref()).contains("m = 0.85 - 0.075*t"));
        assert!(prompt(spec.build().as_ref()).contains("m = 1 - 0.075*t"));
        // From step 0 the transfer is the whole one, bit for bit.
        let whole = shortened(spec.build().as_ref(), 0, 10).unwrap();
        let SystemKind::OrbitRaising(o) = SystemKind::of(whole.as_ref()) else {
            panic!("not an orbit")
        };
        assert_eq!(o.params.start_s, 0.0);
        let vdp = SystemSpec::default_for("van_der_pol").unwrap().build();
        let vdp = shortened(vdp.as_ref(), 4, 6).unwrap();
        assert_eq!(vdp.steps(), 6);
    }
}
