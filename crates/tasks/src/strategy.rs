//! The strategy mix of DESIGN.md §4 and the controllers that write each kind of demonstration:
//! the expert (optimal), the expert on a re-weighted cost (alternative), a simple practical law
//! (suboptimal), and the expert from a start near the state bounds (recovery).

use llmctrl_control::cost::CostWeights;
use llmctrl_control::experts::{self, Method, Solution};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_control::systems::SystemKind;
use rand::seq::SliceRandom;
use rand::RngExt;
use serde::{Deserialize, Serialize};

use crate::error::TaskError;

/// The four kinds of demonstration and their shares of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    Optimal,
    Alternative,
    Suboptimal,
    Recovery,
}

impl Strategy {
    pub const ALL: [Strategy; 4] = [
        Strategy::Optimal,
        Strategy::Alternative,
        Strategy::Suboptimal,
        Strategy::Recovery,
    ];

    /// DESIGN.md §4: optimal 40 %, alternative 30 %, suboptimal-but-practical 20 %, recovery 10 %.
    pub fn share(self) -> f64 {
        match self {
            Strategy::Optimal => 0.4,
            Strategy::Alternative => 0.3,
            Strategy::Suboptimal => 0.2,
            Strategy::Recovery => 0.1,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Strategy::Optimal => "optimal",
            Strategy::Alternative => "alternative",
            Strategy::Suboptimal => "suboptimal",
            Strategy::Recovery => "recovery",
        }
    }
}

/// The concrete controller behind a demonstration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The system's expert on the paper's cost.
    Expert,
    /// The expert with R scaled up: less control effort, slower convergence.
    EnergyEfficient,
    /// The expert with Q and Qf scaled up: faster convergence, more effort.
    TimeOptimal,
    /// A sampled PD (rate-damping for detumbling; for a system file the LQR gain at the
    /// target, detuned) law, saturated at the bounds.
    SaturatedPd,
    /// Full, reduced or no actuation chosen by thresholds on a switching function.
    BangOffBang,
    /// Orbit raising: tangential thrust tilted against the radial velocity.
    RadialDamping,
    /// Orbit raising: an outward pitch sweep, then a fixed inward pitch to circularise.
    PitchProgram,
    /// The expert from a start near the state bounds.
    BoundaryStart,
    /// A system file whose target is no equilibrium (no linear feedback holds it): the
    /// optimal plan with each input held over two steps.
    MoveBlocking,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Expert => "expert",
            Variant::EnergyEfficient => "energy_efficient",
            Variant::TimeOptimal => "time_optimal",
            Variant::SaturatedPd => "saturated_pd",
            Variant::BangOffBang => "bang_off_bang",
            Variant::RadialDamping => "radial_damping",
            Variant::PitchProgram => "pitch_program",
            Variant::BoundaryStart => "boundary_start",
            Variant::MoveBlocking => "move_blocking",
        }
    }
}

/// R is multiplied by this for energy-efficient demonstrations.
pub const ENERGY_R_SCALE: f64 = 10.0;
/// Q and Qf are multiplied by this for time-optimal demonstrations.
pub const TIME_Q_SCALE: f64 = 5.0;

/// `samples` strategies in the exact proportions of [`Strategy::share`], shuffled.
pub fn plan<R: rand::Rng + ?Sized>(samples: usize, rng: &mut R) -> Vec<Strategy> {
    let mut plan = Vec::with_capacity(samples);
    let mut assigned = 0usize;
    for (i, s) in Strategy::ALL.iter().enumerate() {
        let count = if i + 1 == Strategy::ALL.len() {
            samples - assigned
        } else {
            ((s.share() * samples as f64).round() as usize).min(samples - assigned)
        };
        plan.extend(std::iter::repeat_n(*s, count));
        assigned += count;
    }
    plan.shuffle(rng);
    plan
}

/// A start drawn from the system's initial-state distribution ([`System::initial_state`]).
pub fn sample_initial_state<R: rand::Rng>(sys: &dyn System, rng: &mut R) -> Vec<f64> {
    sys.initial_state(rng)
}

/// A start near the state bounds for recovery demonstrations ([`System::boundary_state`]).
pub fn sample_boundary_state<R: rand::Rng>(sys: &dyn System, rng: &mut R) -> Vec<f64> {
    sys.boundary_state(rng, 1.0)
}

/// [`sample_boundary_state`] moved back by `reach` ∈ (0, 1] of the way from a start of the
/// initial distribution to the boundary start (`reach = 1` is the boundary start itself).
pub fn sample_boundary_state_within<R: rand::Rng>(
    sys: &dyn System,
    rng: &mut R,
    reach: f64,
) -> Vec<f64> {
    sys.boundary_state(rng, reach)
}

/// One demonstration's controls and how they were made.
#[derive(Debug, Clone)]
pub struct Plan {
    pub strategy: Strategy,
    pub variant: Variant,
    /// Row-major N × m, before rounding to the written precision.
    pub controls: Vec<f64>,
    /// The controller's own numbers (gains, weight scales), named, for the record and reasoning.
    pub params: Vec<(String, f64)>,
}

/// The expert solution on the paper's cost; for orbit raising its target is the circular
/// orbit it reaches.
pub fn expert(sys: &dyn System, s0: &[f64]) -> Result<Solution, TaskError> {
    experts::solve(sys, s0, None, &CostWeights::for_system(sys)).map_err(|e| TaskError::Expert {
        state: s0.to_vec(),
        why: e.to_string(),
    })
}

/// The expert's plan from `s0` at a replan of a closed loop (`sys` is the rest of the
/// horizon): a cold solve, else a re-solve from `tail` (the rest of an earlier plan: MPC's warm
/// start), else `tail` itself; zero control when there is no tail. Orbit raising's Pontryagin
/// shooting can stall from a state part-way through the transfer, and with one step left its
/// two circularity conditions cannot be met by one angle, so the warm start can fail too.
pub fn replan(sys: &dyn System, s0: &[f64], tail: Option<&[f64]>) -> Vec<f64> {
    match (expert(sys, s0), tail) {
        (Ok(sol), _) => sol.controls,
        (Err(_), Some(t)) => experts::solve_from(sys, s0, t, &CostWeights::for_system(sys))
            .map(|sol| sol.controls)
            .unwrap_or_else(|_| t.to_vec()),
        (Err(_), None) => crate::decoder::zero_control(sys),
    }
}

/// The expert re-solved on scaled weights, started from the optimal solution.
fn reweighted(
    sys: &dyn System,
    s0: &[f64],
    optimal: &Solution,
    weights: &CostWeights,
) -> Result<Vec<f64>, TaskError> {
    let orbit = matches!(SystemKind::of(sys), SystemKind::OrbitRaising(_));
    let sol = if orbit || sys.expert_objective().is_some() {
        // The orbit expert maximises the radius and reads no weights, as does a file's
        // `[expert] objective`: the variant tracks the expert's target on the re-weighted
        // quadratic cost instead (with the problem's terminal condition).
        experts::polish(
            sys,
            s0,
            &optimal.target,
            weights,
            &optimal.controls,
            Method::Sqp,
            None,
        )
    } else {
        experts::solve(sys, s0, None, weights)
    };
    sol.map(|s| s.controls).map_err(|e| TaskError::Expert {
        state: s0.to_vec(),
        why: e.to_string(),
    })
}

/// Runs a state-feedback law `policy(step, state)` under zero-order hold on the true dynamics.
pub fn closed_loop<P>(sys: &dyn System, s0: &[f64], policy: P) -> Result<Vec<f64>, TaskError>
where
    P: FnMut(usize, &[f64]) -> Vec<f64>,
{
    Simulator::default()
        .closed_loop(sys, s0, policy)
        .map_err(|e| TaskError::Simulation(format!("closed loop: {e}")))
}

fn sign(x: f64) -> f64 {
    if x >= 0.0 {
        1.0
    } else {
        -1.0
    }
}

/// A controller's kind, its controls and its named numbers.
type Controller = (Variant, Vec<f64>, Vec<(String, f64)>);

/// The suboptimal-but-practical controller of the system, with gains drawn from `rng`.
fn practical<R: rand::Rng + ?Sized>(
    sys: &dyn System,
    s0: &[f64],
    optimal: &Solution,
    rng: &mut R,
) -> Result<Controller, TaskError> {
    let bang = rng.random_bool(0.5);
    let round2 = |x: f64| (x * 100.0).round() / 100.0;
    match SystemKind::of(sys) {
        SystemKind::OrbitRaising(o) => {
            if bang {
                // Raise, then circularise: pitch outward from θ0 to θ1 over the first half, then
                // hold the thrust θ2 below the horizontal to null the radial velocity.
                let theta0 = round2(rng.random_range(0.4..0.5));
                let theta1 = round2(rng.random_range(1.2..1.4));
                let theta2 = round2(rng.random_range(1.1..1.3));
                let n = sys.steps();
                let half = (n / 2).max(1);
                let controls = (0..n)
                    .map(|k| {
                        let phi = if k < half {
                            let frac = if half > 1 {
                                k as f64 / (half - 1) as f64
                            } else {
                                0.0
                            };
                            theta0 + (theta1 - theta0) * frac
                        } else {
                            -theta2
                        };
                        o.controls()[0].bounds.wrap(phi)
                    })
                    .collect();
                return Ok((
                    Variant::PitchProgram,
                    controls,
                    vec![
                        ("pitch_start_rad".into(), theta0),
                        ("pitch_end_rad".into(), theta1),
                        ("pitch_down_rad".into(), theta2),
                    ],
                ));
            }
            // Tangential thrust tilted against the radial velocity: φ = atan(−k·u).
            let k = round2(rng.random_range(5.0..7.0));
            let controls = closed_loop(sys, s0, |_, s| vec![(-k * s[1]).atan()])?;
            Ok((
                Variant::RadialDamping,
                controls,
                vec![("k_radial".into(), k)],
            ))
        }
        SystemKind::File(_) => {
            let target = experts::target(sys, s0);
            Ok(match lqr_gain(sys, &target) {
                Some(k) => practical_feedback(sys, s0, &target, k, bang, rng)?,
                None => move_blocking(sys, &optimal.controls),
            })
        }
        // The full-inertia body keeps the diagonal one's law (its moments are its parameters).
        SystemKind::Detumbling(_) | SystemKind::FullInertiaDetumbling(_) => {
            let u_max: Vec<f64> = sys.controls().iter().map(|c| c.bounds.hi).collect();
            let inertia: Vec<f64> = sys.parameters().iter().map(|p| p.1).collect();
            let dt = sys.step_s();
            if bang {
                // Full torque while an axis spins fast, half below `fast`, none inside the dead band.
                let level = round2(rng.random_range(0.4..0.8));
                let band = round2(rng.random_range(0.02..0.06));
                let controls = closed_loop(sys, s0, |_, w| {
                    (0..3)
                        .map(|i| {
                            let torque = level * u_max[i];
                            let fast = torque * dt / inertia[i];
                            let mag = if w[i].abs() > fast {
                                torque
                            } else if w[i].abs() > band {
                                0.5 * torque
                            } else {
                                0.0
                            };
                            -sign(w[i]) * mag
                        })
                        .collect()
                })?;
                return Ok((
                    Variant::BangOffBang,
                    controls,
                    vec![
                        ("torque_fraction".into(), level),
                        ("dead_band".into(), band),
                    ],
                ));
            }
            let k = round2(rng.random_range(0.6..1.2));
            let controls = closed_loop(sys, s0, |_, w| {
                (0..3).map(|i| -k * inertia[i] * w[i]).collect()
            })?;
            Ok((Variant::SaturatedPd, controls, vec![("kd".into(), k)]))
        }
        SystemKind::DoubleIntegrator(_) | SystemKind::VanDerPol(_) => {
            let u_max: Vec<f64> = sys.controls().iter().map(|c| c.bounds.hi).collect();
            // Double integrator and Van der Pol: x'' = u (+ the oscillator's own terms).
            if bang {
                let level = round2(rng.random_range(0.3..0.6));
                let tau = round2(rng.random_range(1.2..2.0));
                let band = round2(rng.random_range(0.05..0.15));
                let controls = closed_loop(sys, s0, |_, s| {
                    let switching = s[0] + tau * s[1];
                    let mag = if switching.abs() > band {
                        level * u_max[0]
                    } else {
                        0.0
                    };
                    vec![-sign(switching) * mag]
                })?;
                return Ok((
                    Variant::BangOffBang,
                    controls,
                    vec![
                        ("level".into(), level * u_max[0]),
                        ("tau".into(), tau),
                        ("dead_band".into(), band),
                    ],
                ));
            }
            let kp = round2(rng.random_range(0.6..1.2));
            let kd = round2(rng.random_range(1.0..1.8));
            let controls = closed_loop(sys, s0, |_, s| vec![-kp * s[0] - kd * s[1]])?;
            Ok((
                Variant::SaturatedPd,
                controls,
                vec![("kp".into(), kp), ("kd".into(), kd)],
            ))
        }
    }
}

/// The first-step gain K (m × n, row-major) of the finite-horizon LQR on the linearisation at
/// the target: the one linear law every system file has, whatever its states mean.
/// `None` when the target is no equilibrium under zero control (no linear law holds it there)
/// or the Riccati recursion breaks down.
pub fn lqr_gain(sys: &dyn System, target: &[f64]) -> Option<Vec<f64>> {
    let zero = vec![0.0; sys.control_dim()];
    let mut f = vec![0.0; sys.state_dim()];
    sys.dynamics(0.0, target, &zero, &mut f);
    if f.iter().any(|v| v.abs() > 1e-9) {
        return None;
    }
    let (a, b) = experts::lqr::zoh_discretization(sys, target, &zero, 0.0);
    let ric = experts::lqr::dlqr(&a, &b, &CostWeights::for_system(sys), sys.steps())?;
    let k = &ric.gains[0];
    Some(
        (0..k.nrows())
            .flat_map(|i| (0..k.ncols()).map(move |j| k[(i, j)]))
            .collect(),
    )
}

/// The optimal plan with each input held over two steps: what a controller that can only
/// change its command half as often would fly (the mean of each pair of optimal inputs).
fn move_blocking(sys: &dyn System, optimal: &[f64]) -> Controller {
    let m = sys.control_dim().max(1);
    let u = optimal;
    let mut controls = u.to_vec();
    for pair in (0..sys.steps()).step_by(2) {
        for j in 0..m {
            let a = u[pair * m + j];
            let b = u.get((pair + 1) * m + j).copied().unwrap_or(a);
            let ch = &sys.controls()[j];
            // Angles average on the circle: 6.2 and 0.1 rad hold 0.01 rad, not 3.15.
            let mean = if ch.periodic {
                (a.sin() + b.sin()).atan2(a.cos() + b.cos())
            } else {
                0.5 * (a + b)
            };
            let mean = ch.admit(mean);
            controls[pair * m + j] = mean;
            if let Some(next) = controls.get_mut((pair + 1) * m + j) {
                *next = mean;
            }
        }
    }
    (Variant::MoveBlocking, controls, vec![("block".into(), 2.0)])
}

/// The practical controllers of a system file, both built on the LQR gain K at the target
/// (error e = s − s*): a detuned saturated state feedback u = −g·K·e (a PD law on every
/// angle-rate pair), or bang-off-bang on each channel of −K·e (a fraction of the full input
/// where −K·e asks for that much, half of it below, none inside a dead band).
fn practical_feedback<R: rand::Rng + ?Sized>(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    k: Vec<f64>,
    bang: bool,
    rng: &mut R,
) -> Result<Controller, TaskError> {
    let round2 = |x: f64| (x * 100.0).round() / 100.0;
    let target = target.to_vec();
    let (n, m) = (sys.state_dim(), sys.control_dim());
    let command = move |s: &[f64]| -> Vec<f64> {
        (0..m)
            .map(|i| {
                -(0..n)
                    .map(|j| k[i * n + j] * (s[j] - target[j]))
                    .sum::<f64>()
            })
            .collect()
    };
    let bounds: Vec<_> = sys.controls().iter().map(|c| c.bounds).collect();
    if bang {
        let level = round2(rng.random_range(0.3..0.6));
        let band = round2(rng.random_range(0.05..0.15));
        let controls = closed_loop(sys, s0, |_, s| {
            command(s)
                .iter()
                .zip(&bounds)
                .map(|(&c, b)| {
                    // Full level where the LQR asks for at least that much, half of it below,
                    // none inside the dead band.
                    let reach = if c >= 0.0 { b.hi } else { b.lo };
                    let full = level * reach;
                    if c.abs() >= full.abs() {
                        full
                    } else if c.abs() > band * reach.abs() {
                        0.5 * full
                    } else {
                        0.0
                    }
                })
                .collect()
        })?;
        return Ok((
            Variant::BangOffBang,
            controls,
            vec![("level".into(), level), ("dead_band".into(), band)],
        ));
    }
    let g = round2(rng.random_range(0.5..0.9));
    let controls = closed_loop(sys, s0, |_, s| command(s).iter().map(|c| g * c).collect())?;
    Ok((
        Variant::SaturatedPd,
        controls,
        vec![("gain_scale".into(), g)],
    ))
}

/// The controls of a demonstration of `strategy` from `s0`, given the optimal expert solution
/// from the same start (recovery starts are drawn by the caller).
pub fn demonstrate<R: rand::Rng + ?Sized>(
    sys: &dyn System,
    s0: &[f64],
    strategy: Strategy,
    optimal: &Solution,
    rng: &mut R,
) -> Result<Plan, TaskError> {
    let (variant, controls, params) = match strategy {
        Strategy::Optimal => (Variant::Expert, optimal.controls.clone(), Vec::new()),
        Strategy::Recovery => (Variant::BoundaryStart, optimal.controls.clone(), Vec::new()),
        Strategy::Alternative => {
            // The variant drawn first; if its solver fails from this start, the other one.
            let energy_first = rng.random_bool(0.5);
            let mut last_err = None;
            let mut found = None;
            for energy in [energy_first, !energy_first] {
                let base = CostWeights::for_system(sys);
                // A file's weights need not be multiples of I: its record names the scale only.
                let file = matches!(SystemKind::of(sys), SystemKind::File(_));
                let (variant, w, params) = if energy {
                    let w = base.with_control_scale(ENERGY_R_SCALE);
                    let mut p = vec![("r_scale".into(), ENERGY_R_SCALE)];
                    if !file {
                        p.push(("r".into(), w.r[0]));
                    }
                    (Variant::EnergyEfficient, w, p)
                } else {
                    let w = base.with_state_scale(TIME_Q_SCALE);
                    let mut p = vec![("q_scale".into(), TIME_Q_SCALE)];
                    if !file {
                        p.push(("q".into(), w.q[0]));
                        p.push(("qf".into(), w.qf[0]));
                    }
                    (Variant::TimeOptimal, w, p)
                };
                match reweighted(sys, s0, optimal, &w) {
                    Ok(c) => {
                        found = Some((variant, c, params));
                        break;
                    }
                    Err(e) => last_err = Some(e),
                }
            }
            match (found, last_err) {
                (Some(f), _) => f,
                (None, Some(e)) => return Err(e),
                (None, None) => unreachable!("the loop runs at least once"),
            }
        }
        Strategy::Suboptimal => practical(sys, s0, optimal, rng)?,
    };
    Ok(Plan {
        strategy,
        variant,
        controls,
        params,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_control::systems::FileSystem;

    fn example(name: &str) -> FileSystem {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/systems");
        FileSystem::from_path(dir.join(name)).unwrap()
    }

    /// The gain stabilises the upright pendulum's ZOH linearisation, which is unstable open
    /// loop: Jury's test for a 2 × 2 matrix M (both eigenvalues inside the unit circle iff
    /// |det M| < 1 and |tr M| < 1 + det M).
    #[test]
    fn the_lqr_gain_of_a_file_stabilises_its_linearisation() {
        let sys = example("pendulum.toml");
        let target = experts::target(&sys, &[0.0, 0.0]);
        let k = lqr_gain(&sys, &target).unwrap();
        let (a, b) = experts::lqr::zoh_discretization(&sys, &target, &[0.0], 0.0);
        let jury = |m: [[f64; 2]; 2]| {
            let (tr, det) = (m[0][0] + m[1][1], m[0][0] * m[1][1] - m[0][1] * m[1][0]);
            det.abs() < 1.0 && tr.abs() < 1.0 + det
        };
        let open = [[a[(0, 0)], a[(0, 1)]], [a[(1, 0)], a[(1, 1)]]];
        assert!(!jury(open), "the upright pendulum is unstable open loop");
        let closed = [0, 1].map(|i| [0, 1].map(|j| a[(i, j)] - b[(i, 0)] * k[j]));
        assert!(jury(closed), "A - BK = {closed:?} with K = {k:?}");
        // A target that is no equilibrium has no such gain.
        let orbit = example("orbit_raising.toml");
        assert!(lqr_gain(&orbit, &experts::target(&orbit, &[1.0, 0.0, 1.0])).is_none());
    }

    #[test]
    fn move_blocking_holds_each_pair_at_its_mean_and_angles_on_the_circle() {
        let pendulum = example("pendulum.toml");
        let u: Vec<f64> = (0..10).map(|k| k as f64).collect();
        let (_, held, _) = move_blocking(&pendulum, &u);
        assert_eq!(held, [0.5, 0.5, 2.5, 2.5, 4.5, 4.5, 6.5, 6.5, 8.5, 8.5]);
        let orbit = example("orbit_raising.toml");
        let mut phi = vec![1.0; 10];
        phi[0] = 6.2;
        phi[1] = 0.1;
        let (_, held, _) = move_blocking(&orbit, &phi);
        let mean = 0.5 * (6.2 - std::f64::consts::TAU + 0.1);
        assert!(
            (held[0] - mean).abs() < 1e-12 && held[1] == held[0],
            "{held:?}"
        );
        assert!(held[2..].iter().all(|&x| (x - 1.0).abs() < 1e-12));
    }
}
