//! `Task`: one system seen as a text problem — the calls the training and evaluation stages
//! make (prompt, decode, reference, reward; `Task::generate`, the datasets, is in
//! `dataset.rs`, which builds on this file).

use llmctrl_control::cost::{evaluate, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, SystemKind, SystemSpec};

use crate::answer::format_response;
use crate::decoder::{self, Decoded};
use crate::error::TaskError;
use crate::prompt::{self, Prompt};
use crate::reward::{self, Reference, RewardBreakdown, RewardConfig};

/// One control problem as text.
pub struct Task {
    sys: Box<dyn System>,
    reward: RewardConfig,
}

impl Task {
    /// The task of the built-in system `name` with default parameters.
    pub fn new(name: &str) -> Result<Self, TaskError> {
        by_name(name)
            .map(Self::from_system)
            .ok_or_else(|| TaskError::UnknownSystem(name.to_string()))
    }

    /// The task of a system described in a config file.
    pub fn from_spec(spec: &SystemSpec) -> Self {
        Self::from_system(spec.build())
    }

    pub fn from_system(sys: Box<dyn System>) -> Self {
        let reward = RewardConfig::for_system(sys.as_ref());
        Self { sys, reward }
    }

    /// This task with other reward settings.
    pub fn with_reward_config(mut self, cfg: RewardConfig) -> Self {
        self.reward = cfg;
        self
    }

    pub fn system(&self) -> &dyn System {
        self.sys.as_ref()
    }

    pub fn name(&self) -> &'static str {
        self.sys.name()
    }

    pub fn reward_config(&self) -> &RewardConfig {
        &self.reward
    }

    /// Checks that `s0` is a finite state of the right size.
    pub fn check_state(&self, s0: &[f64]) -> Result<(), TaskError> {
        if s0.len() != self.sys.state_dim() {
            return Err(TaskError::StateDimension {
                system: self.sys.name(),
                expected: self.sys.state_dim(),
                got: s0.len(),
            });
        }
        match s0.iter().position(|x| !x.is_finite()) {
            Some(index) => Err(TaskError::NonFiniteState { index }),
            None => Ok(()),
        }
    }

    /// The expert's J, zero control's J and the target from `s0` (one expert solve, 1–50 ms).
    /// Compute it once per state and score every completion of the group against it.
    pub fn reference(&self, s0: &[f64]) -> Result<Reference, TaskError> {
        self.check_state(s0)?;
        Reference::compute(self.system(), s0)
    }

    /// The reference of a closed loop's replan from `s0`, measured against a given `target`
    /// (a replan keeps the target its start's problem had; orbit raising's expert from a
    /// mid-transfer state would pick another). The expert's plan is the one the evaluation's
    /// loop re-solves ([`crate::strategy::replan`]: a cold solve, else one warm-started from
    /// `tail`, the rest of an earlier plan, else that rest itself); with it, its J and final
    /// error and zero control's, all against `target`.
    pub fn replan_reference(
        &self,
        s0: &[f64],
        target: &[f64],
        tail: &[f64],
    ) -> Result<Reference, TaskError> {
        self.check_state(s0)?;
        let plan = crate::strategy::replan(self.system(), s0, Some(tail));
        self.reference_of_plan(s0, target, &plan)
    }

    fn reference_of_plan(
        &self,
        s0: &[f64],
        target: &[f64],
        plan: &[f64],
    ) -> Result<Reference, TaskError> {
        let sys = self.system();
        let traj = Simulator::default()
            .rollout(sys, s0, plan)
            .map_err(|e| TaskError::Simulation(e.to_string()))?;
        let m = evaluate(sys, &traj, target, &CostWeights::for_system(sys));
        Reference::from_expert(sys, s0, target, &m)
    }

    /// The state after the first `steps` of `controls` (row-major N × m) from `s0`.
    pub fn state_after(
        &self,
        s0: &[f64],
        controls: &[f64],
        steps: usize,
    ) -> Result<Vec<f64>, TaskError> {
        self.check_state(s0)?;
        let traj = Simulator::default()
            .rollout(self.system(), s0, controls)
            .map_err(|e| TaskError::Simulation(e.to_string()))?;
        if steps > traj.steps() {
            return Err(TaskError::NoStepsLeft {
                system: self.name(),
                start: steps,
                steps: traj.steps(),
            });
        }
        Ok(traj.state(steps).to_vec())
    }

    /// The prompt for `s0`; the target comes from the reference (orbit raising's depends on
    /// the start).
    pub fn prompt(&self, s0: &[f64], reference: &Reference) -> Result<Prompt, TaskError> {
        self.prompt_with_target(s0, &reference.target)
    }

    /// The prompt for `s0` with a known target.
    pub fn prompt_with_target(&self, s0: &[f64], target: &[f64]) -> Result<Prompt, TaskError> {
        self.check_state(s0)?;
        prompt::encode(self.system(), s0, target)
    }

    /// Decodes a model's answer (never fails; see [`Decoded::defects`]).
    pub fn decode(&self, text: &str) -> Decoded {
        decoder::decode(self.system(), text)
    }

    /// Scores an answer at GRPO progress `progress` ∈ [0, 1].
    pub fn reward(
        &self,
        s0: &[f64],
        reference: &Reference,
        text: &str,
        progress: f64,
    ) -> RewardBreakdown {
        reward::reward(self.system(), s0, reference, text, progress, &self.reward)
    }

    /// Scores an answer already decoded.
    pub fn reward_decoded(
        &self,
        s0: &[f64],
        reference: &Reference,
        decoded: &Decoded,
        progress: f64,
    ) -> RewardBreakdown {
        reward::reward_decoded(
            self.system(),
            s0,
            reference,
            decoded,
            progress,
            &self.reward,
        )
    }

    /// GRPO's faithfulness penalty of `text` from `s0`, in [0, 1]
    /// ([`crate::claims::claim_penalty`]): how far the final state and final error its
    /// reasoning claims are from the simulation of its own controls. 0 for an answer with no
    /// reasoning, no controls read (the zero-control fallback claims nothing of its own) or
    /// controls that fail to simulate (the reward already scores those).
    pub fn faithfulness_penalty(&self, s0: &[f64], target: &[f64], text: &str) -> f64 {
        let decoded = self.decode(text);
        let Some(reasoning) = decoded.reasoning.as_deref().filter(|_| !decoded.fallback) else {
            return 0.0;
        };
        let sys = self.system();
        let Ok(traj) = Simulator::default().rollout(sys, s0, &decoded.controls) else {
            return 0.0;
        };
        let m = evaluate(sys, &traj, target, &CostWeights::for_system(sys));
        let claims = crate::claims::read_claims(sys, reasoning);
        crate::claims::claim_penalty(&claims, traj.final_state(), m.final_error)
    }

    /// The rest of this task's problem after `start` of its N steps: the same system with
    /// N − `start` steps of the same length, the problem a closed loop replans at step
    /// `start` (its prompt states the remaining time and steps). Orbit raising's clock starts
    /// at `start` × Δt (its mass m0 − ṁ t is the transfer's); the other systems are
    /// time-invariant. The reward settings are kept.
    pub fn remaining(&self, start: usize) -> Result<Task, TaskError> {
        let sys = self.system();
        let n = sys.steps();
        if start >= n {
            return Err(TaskError::NoStepsLeft {
                system: sys.name(),
                start,
                steps: n,
            });
        }
        let short = shortened(sys, start, n - start)?;
        Ok(Task::from_system(short).with_reward_config(self.reward.clone()))
    }

    /// ‖s_N − target‖ of `controls` (row-major N × m) simulated from `s0`; `None` when the
    /// rollout fails.
    pub fn final_error(&self, s0: &[f64], controls: &[f64], target: &[f64]) -> Option<f64> {
        let sys = self.system();
        let traj = Simulator::default().rollout(sys, s0, controls).ok()?;
        Some(evaluate(sys, &traj, target, &CostWeights::for_system(sys)).final_error)
    }

    /// How far the final state moves per unit of each control value (row-major N × m):
    /// ‖s_N(u + ε·e_i) − s_N(u − ε·e_i)‖ / 2ε, central differences of the rollout from `s0`
    /// (ε = 1e-4). `None` when a rollout fails. It ranks the values of an answer by how much
    /// an error in each one costs at the end of the horizon.
    pub fn control_sensitivity(&self, s0: &[f64], controls: &[f64]) -> Option<Vec<f64>> {
        const EPS: f64 = 1e-4;
        let sys = self.system();
        let sim = Simulator::default();
        let n = sys.state_dim();
        let last = |u: &[f64]| -> Option<Vec<f64>> {
            let t = sim.rollout(sys, s0, u).ok()?;
            Some(t.states[t.states.len() - n..].to_vec())
        };
        (0..controls.len())
            .map(|i| {
                let mut u = controls.to_vec();
                u[i] = controls[i] + EPS;
                let plus = last(&u)?;
                u[i] = controls[i] - EPS;
                let minus = last(&u)?;
                let d2: f64 = plus.iter().zip(&minus).map(|(a, b)| (a - b).powi(2)).sum();
                Some(d2.sqrt() / (2.0 * EPS))
            })
            .collect()
    }

    /// An answer in the protocol: reasoning and controls (row-major N × m) in their tags.
    pub fn format_answer(&self, reasoning: &str, controls: &[f64]) -> String {
        format_response(self.system(), reasoning, controls)
    }
}

/// `sys` over `steps` of its steps from step `start` on, each of the same length: the rest of
/// the problem a closed loop replans at step `start` (`steps` = N − `start`), or the first
/// steps a plant has taken (`start` = 0). Orbit raising's clock starts at `start` × Δt (its
/// mass m0 − ṁ t is the transfer's); the other systems are time-invariant. A system file is
/// shortened as itself; an off-nominal plant that is neither a built-in nor a file (a full
/// inertia tensor) has no spec to shorten.
pub fn shortened(
    sys: &dyn System,
    start: usize,
    steps: usize,
) -> Result<Box<dyn System>, TaskError> {
    let dt = sys.step_s();
    let kind = SystemKind::of(sys);
    if let SystemKind::File(f) = kind {
        return Ok(Box::new(f.with_horizon(steps, steps as f64 * dt)));
    }
    let spec = match kind {
        SystemKind::DoubleIntegrator(s) => SystemSpec::DoubleIntegrator(s.params.clone()),
        SystemKind::VanDerPol(s) => SystemSpec::VanDerPol(s.params.clone()),
        SystemKind::OrbitRaising(s) => SystemSpec::OrbitRaising(s.params.clone()),
        SystemKind::Detumbling(s) => SystemSpec::Detumbling(s.params.clone()),
        SystemKind::FullInertiaDetumbling(_) | SystemKind::File(_) => {
            return Err(TaskError::UnknownSystem(sys.name().to_string()));
        }
    };
    let mut v = serde_json::to_value(&spec)
        .map_err(|e| TaskError::Simulation(format!("{}: {e}", sys.name())))?;
    v["steps"] = steps.into();
    v["horizon_s"] = (steps as f64 * dt).into();
    if let SystemSpec::OrbitRaising(p) = &spec {
        if start > 0 {
            v["start_s"] = (p.start_s + start as f64 * dt).into();
        }
    }
    let spec: SystemSpec = serde_json::from_value(v)
        .map_err(|e| TaskError::Simulation(format!("{}: {e}", sys.name())))?;
    Ok(spec.build())
}
