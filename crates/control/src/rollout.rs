//! Zero-order-hold rollouts: hold each control for one step, integrate, record the states.

use thiserror::Error;

use crate::integrators::{self, IntegrationError, Method, Stats, Tolerances, Workspace};
use crate::system::System;

/// Why a rollout could not be completed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RolloutError {
    #[error("expected a state of {expected} values, got {got}")]
    StateDimension { expected: usize, got: usize },
    #[error("expected {expected} control values ({steps} steps x {dim}), got {got}")]
    ControlCount {
        expected: usize,
        steps: usize,
        dim: usize,
        got: usize,
    },
    #[error("initial state component {index} is not finite")]
    NonFiniteState { index: usize },
    #[error("control {index} of step {step} is not finite")]
    NonFiniteControl { step: usize, index: usize },
    #[error("simulation failed in step {step}: {source}")]
    Integration {
        step: usize,
        #[source]
        source: IntegrationError,
    },
}

/// How rollouts are integrated (the same settings everywhere: experts, rewards, evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Simulator {
    pub method: Method,
    pub tol: Tolerances,
}

/// The states at the N + 1 step boundaries of a zero-order-hold rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub state_dim: usize,
    pub control_dim: usize,
    /// Step boundary times t_0 … t_N, s.
    pub times: Vec<f64>,
    /// Row-major (N + 1) × n: s_0 … s_N.
    pub states: Vec<f64>,
    /// Row-major N × m: the held controls a_0 … a_{N−1}.
    pub controls: Vec<f64>,
    pub stats: Stats,
}

impl Trajectory {
    pub fn steps(&self) -> usize {
        self.times.len() - 1
    }
    pub fn state(&self, k: usize) -> &[f64] {
        &self.states[k * self.state_dim..(k + 1) * self.state_dim]
    }
    pub fn control(&self, k: usize) -> &[f64] {
        &self.controls[k * self.control_dim..(k + 1) * self.control_dim]
    }
    pub fn final_state(&self) -> &[f64] {
        self.state(self.steps())
    }
}

/// A densely sampled trajectory for plots: times and row-major states.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FineTrajectory {
    pub state_dim: usize,
    pub times: Vec<f64>,
    pub states: Vec<f64>,
}

impl FineTrajectory {
    pub fn state(&self, k: usize) -> &[f64] {
        &self.states[k * self.state_dim..(k + 1) * self.state_dim]
    }
}

fn validate(sys: &dyn System, s0: &[f64], controls: &[f64]) -> Result<(), RolloutError> {
    let (n, m, steps) = (sys.state_dim(), sys.control_dim(), sys.steps());
    if s0.len() != n {
        return Err(RolloutError::StateDimension {
            expected: n,
            got: s0.len(),
        });
    }
    if controls.len() != steps * m {
        return Err(RolloutError::ControlCount {
            expected: steps * m,
            steps,
            dim: m,
            got: controls.len(),
        });
    }
    if let Some(index) = s0.iter().position(|v| !v.is_finite()) {
        return Err(RolloutError::NonFiniteState { index });
    }
    if let Some(i) = controls.iter().position(|v| !v.is_finite()) {
        return Err(RolloutError::NonFiniteControl {
            step: i / m,
            index: i % m,
        });
    }
    Ok(())
}

impl Simulator {
    /// Simulates `controls` (row-major N × m) from `s0`.
    pub fn rollout(
        &self,
        sys: &dyn System,
        s0: &[f64],
        controls: &[f64],
    ) -> Result<Trajectory, RolloutError> {
        let mut ws = Workspace::new(sys.state_dim());
        self.rollout_observed(sys, s0, controls, &mut ws, |_, _, _| {})
    }

    /// Simulates `controls` and also samples the trajectory `samples_per_step` times per step
    /// (cubic Hermite interpolation between accepted integrator steps) for plotting.
    pub fn rollout_fine(
        &self,
        sys: &dyn System,
        s0: &[f64],
        controls: &[f64],
        samples_per_step: usize,
    ) -> Result<(Trajectory, FineTrajectory), RolloutError> {
        let n = sys.state_dim();
        let dt = sys.step_s();
        let samples = samples_per_step.max(1);
        let mut fine = FineTrajectory {
            state_dim: n,
            ..Default::default()
        };
        let mut prev: Option<(f64, Vec<f64>, Vec<f64>)> = None;
        let mut next_sample = 0usize;
        let total = sys.steps() * samples;
        let mut ws = Workspace::new(n);
        let traj = self.rollout_observed(sys, s0, controls, &mut ws, |t, y, dy| {
            // Emit every sample time in (t_prev, t] by Hermite interpolation on [t_prev, t].
            while next_sample <= total {
                let ts = next_sample as f64 * dt / samples as f64;
                if ts > t + 1e-12 {
                    break;
                }
                match &prev {
                    Some((t0, y0, f0)) if ts > *t0 && t > *t0 => {
                        let h = t - t0;
                        let th = (ts - t0) / h;
                        let (h00, h10) = (
                            2.0 * th.powi(3) - 3.0 * th * th + 1.0,
                            th.powi(3) - 2.0 * th * th + th,
                        );
                        let (h01, h11) = (-2.0 * th.powi(3) + 3.0 * th * th, th.powi(3) - th * th);
                        for i in 0..n {
                            fine.states
                                .push(h00 * y0[i] + h10 * h * f0[i] + h01 * y[i] + h11 * h * dy[i]);
                        }
                    }
                    _ => fine.states.extend_from_slice(y),
                }
                fine.times.push(ts);
                next_sample += 1;
            }
            prev = Some((t, y.to_vec(), dy.to_vec()));
        })?;
        Ok((traj, fine))
    }

    /// Runs a state-feedback law `policy(step, state)` under zero-order hold on the true
    /// dynamics: each step's control comes from the state at the step start, is brought into
    /// the admissible set (clipped, or wrapped for angles) and held. Returns the controls
    /// (row-major N × m).
    pub fn closed_loop<P>(
        &self,
        sys: &dyn System,
        s0: &[f64],
        mut policy: P,
    ) -> Result<Vec<f64>, RolloutError>
    where
        P: FnMut(usize, &[f64]) -> Vec<f64>,
    {
        validate(sys, s0, &vec![0.0; sys.steps() * sys.control_dim()])?;
        let mut ws = Workspace::new(sys.state_dim());
        let mut s = s0.to_vec();
        let dt = sys.step_s();
        let mut controls = Vec::with_capacity(sys.steps() * sys.control_dim());
        for k in 0..sys.steps() {
            let a: Vec<f64> = policy(k, &s)
                .into_iter()
                .zip(sys.controls())
                .map(|(a, c)| c.admit(a))
                .collect();
            if let Some(index) = a.iter().position(|v| !v.is_finite()) {
                return Err(RolloutError::NonFiniteControl { step: k, index });
            }
            integrators::integrate(
                self.method,
                |t, y, dy| sys.dynamics(t, y, &a, dy),
                k as f64 * dt,
                (k + 1) as f64 * dt,
                &mut s,
                &mut ws,
                &self.tol,
                |_, _, _| {},
            )
            .map_err(|source| RolloutError::Integration { step: k, source })?;
            controls.extend(a);
        }
        Ok(controls)
    }

    /// The rollout loop; `observe(t, y, dydt)` sees every accepted integrator step.
    pub fn rollout_observed<O>(
        &self,
        sys: &dyn System,
        s0: &[f64],
        controls: &[f64],
        ws: &mut Workspace,
        observe: O,
    ) -> Result<Trajectory, RolloutError>
    where
        O: FnMut(f64, &[f64], &[f64]),
    {
        self.rollout_with(sys, s0, controls, ws, observe, |_, _| {})
    }

    /// Simulates `controls` with a process disturbance: `disturb(k, y)` adds w_k to the state
    /// at the end of step k, before it is recorded and step k + 1 starts from it, the
    /// discrete-time model s_{k+1} = φ(s_k, a_k) + w_k. A `disturb` that adds nothing gives
    /// [`Simulator::rollout`]'s trajectory bit for bit.
    pub fn rollout_disturbed<D>(
        &self,
        sys: &dyn System,
        s0: &[f64],
        controls: &[f64],
        disturb: D,
    ) -> Result<Trajectory, RolloutError>
    where
        D: FnMut(usize, &mut [f64]),
    {
        let mut ws = Workspace::new(sys.state_dim());
        self.rollout_with(sys, s0, controls, &mut ws, |_, _, _| {}, disturb)
    }

    fn rollout_with<O, D>(
        &self,
        sys: &dyn System,
        s0: &[f64],
        controls: &[f64],
        ws: &mut Workspace,
        mut observe: O,
        mut disturb: D,
    ) -> Result<Trajectory, RolloutError>
    where
        O: FnMut(f64, &[f64], &[f64]),
        D: FnMut(usize, &mut [f64]),
    {
        validate(sys, s0, controls)?;
        let (n, m, steps) = (sys.state_dim(), sys.control_dim(), sys.steps());
        let dt = sys.step_s();
        let mut states = Vec::with_capacity((steps + 1) * n);
        states.extend_from_slice(s0);
        let mut y = s0.to_vec();
        let mut stats = Stats::default();
        ws.h_next = None;
        for k in 0..steps {
            let a = &controls[k * m..(k + 1) * m];
            let (t0, t1) = (k as f64 * dt, (k + 1) as f64 * dt);
            let part = integrators::integrate(
                self.method,
                |t, s, ds| sys.dynamics(t, s, a, ds),
                t0,
                t1,
                &mut y,
                ws,
                &self.tol,
                &mut observe,
            )
            .map_err(|source| RolloutError::Integration { step: k, source })?;
            integrators::accumulate(&mut stats, part);
            disturb(k, &mut y);
            if y.iter().any(|v| !v.is_finite()) {
                return Err(RolloutError::Integration {
                    step: k,
                    source: IntegrationError::NonFinite { t: t1 },
                });
            }
            states.extend_from_slice(&y);
        }
        Ok(Trajectory {
            state_dim: n,
            control_dim: m,
            times: (0..=steps).map(|k| k as f64 * dt).collect(),
            states,
            controls: controls.to_vec(),
            stats,
        })
    }
}
