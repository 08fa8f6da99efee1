//! Off-nominal plants (issue 16): the controls are planned on the nominal model (the prompt,
//! the expert) and applied to a plant whose parameters and actuator differ. A perturbation file
//! names what differs:
//!
//! ```toml
//! [plant]            # the true plant's parameters, keys as in the system's config
//! mu = 1.6           # van_der_pol; detumbling: inertia_kg_m2 = [16.8, 8.0, 9.6], or the
//!                    # whole tensor inertia_matrix_kg_m2 = [[14, 0.7, 0], [0.7, 10, 0], [0, 0, 8]]
//!
//! [actuator]
//! gain = 0.9         # every control is scaled by this
//! delay_steps = 1    # each control acts this many steps late (zero before)
//! noise = 0.05       # Gaussian noise, as a fraction of each channel's half-range
//! seed = 0
//!
//! [noise]
//! process_std = [0.01, 0.02]  # w_k ~ N(0, diag(σ²)) added to the state at each step end,
//! seed = 0                    # σ in each state's own units, one per state
//! ```
//!
//! On a system file (`--system path.toml`) the `[plant]` keys are the file's `[parameters]`:
//! a number sets the parameter, `{ scale = 1.2 }` multiplies the file's value; the dynamics
//! are recompiled with them. The actuator is the same for every system.
//!
//! A top-level `size = 0.1` (before any table) says how large the perturbation is, for the
//! degradation plots of `llmctrl report --eval`; the evaluation records it.
//!
//! Every key is checked: an unknown one is an error that names it.

use std::path::Path;

use llmctrl_control::rollout::{RolloutError, Simulator, Trajectory};
use llmctrl_control::system::System;
use llmctrl_control::systems::{
    Detumbling, FileSystem, FullInertiaDetumbling, SystemKind, SystemSpec,
};
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

/// The actuator between the plan and the plant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Actuator {
    pub gain: f64,
    pub delay_steps: usize,
    pub noise: f64,
    pub seed: u64,
}

impl Default for Actuator {
    fn default() -> Self {
        Self {
            gain: 1.0,
            delay_steps: 0,
            noise: 0.0,
            seed: 0,
        }
    }
}

/// Process noise: a seeded Gaussian disturbance w_k ~ N(0, diag(σ²)) added to the plant's
/// state at the end of every control step, s_{k+1} = φ(s_k, a_k) + w_k (φ: the plant's flow
/// over one held step). This is the discrete-time disturbance of a Kalman filter's model: σ
/// is per state, in that state's own units, per step (not per √s), so that it reads like the
/// diagonal of the covariance Q_w a control engineer writes down.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Noise {
    /// Standard deviation of w_k for each state, in the state's units (empty: no noise).
    pub process_std: Vec<f64>,
    pub seed: u64,
}

impl Noise {
    /// σ_i = `fraction` × the half-range of state i's bounds: `--process-noise`, on the same
    /// scale as `--sensor-noise` and the actuator's noise.
    pub fn fraction_of_range(sys: &dyn System, fraction: f64, seed: u64) -> Self {
        Self {
            process_std: sys
                .states()
                .iter()
                .map(|c| fraction * 0.5 * (c.bounds.hi - c.bounds.lo))
                .collect(),
            seed,
        }
    }

    /// Whether any state is disturbed.
    pub fn is_active(&self) -> bool {
        self.process_std.iter().any(|&s| s > 0.0)
    }

    /// w_k of eval state `index`, added to `y`. Each (seed, state, step) has its own stream,
    /// so the first k steps draw the same disturbances whether they are simulated alone (a
    /// closed loop's measurement at step k) or as part of the whole horizon.
    fn disturb(&self, index: usize, k: usize, y: &mut [f64]) {
        // Distinct (index, k) give distinct seeds for index < 2^40 and k < 2^24; the constant
        // keeps this stream apart from the actuator's and the sensor's for the same seed.
        const PROCESS_STREAM: u64 = 0x7072_6f63_0000_0000;
        let mut rng = rand::rngs::StdRng::seed_from_u64(
            self.seed ^ PROCESS_STREAM ^ ((index as u64) << 24) ^ k as u64,
        );
        for (x, &sd) in y.iter_mut().zip(&self.process_std) {
            // Every state draws, zero σ or not, so a state's stream does not depend on which
            // others are disturbed.
            let z = standard_normal(&mut rng);
            if sd > 0.0 {
                *x += sd * z;
            }
        }
    }
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PerturbFile {
    /// How large the perturbation is, on the axis of `llmctrl report --eval`'s degradation
    /// plots (a top-level key, before any table).
    #[serde(default)]
    size: Option<f64>,
    #[serde(default)]
    plant: toml::Table,
    #[serde(default)]
    actuator: Actuator,
    #[serde(default)]
    noise: Noise,
}

impl PerturbFile {
    fn parse(text: &str) -> Result<Self, String> {
        toml::from_str(text).map_err(|e| size_hint(e.to_string()))
    }
}

/// `why`, with a hint when it is a `size` that TOML put into a table: every key after a
/// `[table]` header belongs to that table.
fn size_hint(why: String) -> String {
    if why.contains("unknown field `size`") {
        let sep = if why.ends_with('\n') { "" } else { "; " };
        format!("{why}{sep}`size` is a top-level key: write it before the first [table]")
    } else {
        why
    }
}

/// The plant the controls act on.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    pub model: PlantModel,
    pub actuator: Actuator,
    /// Process noise on the plant's state.
    pub noise: Noise,
    /// The perturbation's size as its file states it (`size = 0.1` for a 10 % change, in
    /// whatever unit a sweep varies), for the degradation plots; `None` when it states none.
    pub size: Option<f64>,
}

/// The plant's dynamics: a built-in system's config, or a system file with its parameters.
#[derive(Debug, Clone)]
pub enum PlantModel {
    Builtin(SystemSpec),
    /// The file's system with the perturbed parameter values compiled in.
    File(Box<FileSystem>),
    /// Detumbling on a body whose inertia tensor has products of inertia (`[plant]
    /// inertia_matrix_kg_m2`); a diagonal tensor is a [`PlantModel::Builtin`].
    FullInertia(Box<FullInertiaDetumbling>),
}

impl PartialEq for PlantModel {
    /// Two file plants are the same when they come from the same file with the same
    /// parameter values (the rest of a file system is fixed by its text).
    fn eq(&self, other: &Self) -> bool {
        match (self, other) {
            (Self::Builtin(a), Self::Builtin(b)) => a == b,
            (Self::File(a), Self::File(b)) => {
                a.path() == b.path() && a.parameters() == b.parameters()
            }
            (Self::FullInertia(a), Self::FullInertia(b)) => {
                a.inertia_kg_m2() == b.inertia_kg_m2()
                    && a.horizon_s() == b.horizon_s()
                    && a.steps() == b.steps()
                    && a.states() == b.states()
                    && a.controls() == b.controls()
            }
            _ => false,
        }
    }
}

impl Plant {
    /// The nominal plant of `system` with an ideal actuator.
    pub fn nominal(system: &str) -> Result<Self, String> {
        let spec =
            SystemSpec::default_for(system).ok_or_else(|| format!("unknown system {system}"))?;
        Ok(Self {
            model: PlantModel::Builtin(spec),
            actuator: Actuator::default(),
            noise: Noise::default(),
            size: None,
        })
    }

    /// The plant a perturbation file (TOML text) describes for the built-in `system`.
    pub fn from_toml(system: &str, text: &str) -> Result<Self, String> {
        let mut file = PerturbFile::parse(text)?;
        let nominal = Self::nominal(system)?;
        let PlantModel::Builtin(nominal_spec) = &nominal.model else {
            unreachable!("Plant::nominal builds a built-in")
        };
        let tensor = match file.plant.remove(INERTIA_MATRIX) {
            Some(v) => Some(inertia_matrix(system, &file.plant, &v)?),
            None => None,
        };
        let mut spec = serde_json::to_value(nominal_spec).map_err(|e| e.to_string())?;
        for (k, v) in file.plant {
            nominal_only(&k)?;
            spec[k] = serde_json::to_value(v).map_err(|e| e.to_string())?;
        }
        let mut spec: SystemSpec =
            serde_json::from_value(spec).map_err(|e| size_hint(format!("[plant]: {e}")))?;
        let sys = nominal.system();
        check_actuator(&file.actuator, sys.steps())?;
        check_noise(&file.noise, sys.as_ref())?;
        let model = match (tensor, &mut spec) {
            (Some(j), SystemSpec::Detumbling(p)) => {
                let off_diagonal = [j[0][1], j[0][2], j[1][2], j[1][0], j[2][0], j[2][1]];
                let body = FullInertiaDetumbling::new(Detumbling::new(p.clone()), j)
                    .map_err(|e| format!("[plant] {INERTIA_MATRIX}: {e}"))?;
                if off_diagonal.iter().all(|&x| x == 0.0) {
                    // The principal-axis body: the built-in's own equations, so that a
                    // diagonal tensor gives exactly the results of inertia_kg_m2.
                    p.inertia_kg_m2 = [j[0][0], j[1][1], j[2][2]];
                    PlantModel::Builtin(spec)
                } else {
                    PlantModel::FullInertia(Box::new(body))
                }
            }
            (Some(_), _) => unreachable!("inertia_matrix checks the system"),
            (None, _) => PlantModel::Builtin(spec),
        };
        check_size(file.size)?;
        Ok(Self {
            model,
            actuator: file.actuator,
            noise: file.noise,
            size: file.size,
        })
    }

    /// The plant a perturbation file (TOML text) describes for `sys`: a built-in, or a system
    /// file whose `[parameters]` the `[plant]` keys set (`m = 2.0`) or scale
    /// (`m = { scale = 1.2 }`).
    pub fn from_toml_for(sys: &dyn System, text: &str) -> Result<Self, String> {
        let Some(nominal) = SystemKind::of(sys).file() else {
            return Self::from_toml(sys.name(), text);
        };
        let file = PerturbFile::parse(text)?;
        let known = nominal.parameters();
        let mut values: Vec<(&str, f64)> = Vec::new();
        for (k, v) in &file.plant {
            nominal_only(k)?;
            let Some(&(name, was)) = known.iter().find(|(p, _)| p == k) else {
                let names: Vec<&str> = known.iter().map(|(p, _)| *p).collect();
                return Err(format!(
                    "[plant] {k}: not a parameter of {} ({}); expected one of its [parameters]: {}",
                    nominal.name(),
                    nominal.path(),
                    if names.is_empty() {
                        "none".to_string()
                    } else {
                        names.join(", ")
                    }
                ));
            };
            let value = match v {
                toml::Value::Float(x) => *x,
                toml::Value::Integer(i) => *i as f64,
                toml::Value::Table(t) if t.len() == 1 && t.contains_key("scale") => {
                    match &t["scale"] {
                        toml::Value::Float(x) => was * x,
                        toml::Value::Integer(i) => was * *i as f64,
                        other => return Err(format!("[plant] {k}.scale = {other}: expected a number")),
                    }
                }
                other => {
                    return Err(format!(
                        "[plant] {k} = {other}: expected a number (the plant's value) or {{ scale = factor }} (times the file's {k} = {was})"
                    ))
                }
            };
            values.push((name, value));
        }
        let perturbed = nominal
            .with_parameters(&values)
            .map_err(|e| format!("[plant]: {}", e.kind))?;
        check_actuator(&file.actuator, nominal.steps())?;
        check_noise(&file.noise, nominal)?;
        check_size(file.size)?;
        Ok(Self {
            model: PlantModel::File(Box::new(perturbed)),
            actuator: file.actuator,
            noise: file.noise,
            size: file.size,
        })
    }

    /// The plant's dynamics.
    pub fn system(&self) -> Box<dyn System> {
        match &self.model {
            PlantModel::Builtin(spec) => spec.build(),
            PlantModel::File(f) => Box::new(f.as_ref().clone()),
            PlantModel::FullInertia(b) => Box::new(b.as_ref().clone()),
        }
    }

    /// The plant over its first `steps` control steps only (the same step length, the clock
    /// starting at 0): where a closed loop finds the state at a replan.
    pub fn first_steps(&self, steps: usize) -> Result<Box<dyn System>, String> {
        let step_s = self.system().step_s();
        let horizon_s = steps as f64 * step_s;
        Ok(match &self.model {
            PlantModel::Builtin(spec) => {
                llmctrl_tasks::task::shortened(spec.build().as_ref(), 0, steps)
                    .map_err(|e| e.to_string())?
            }
            PlantModel::File(f) => Box::new(f.with_horizon(steps, horizon_s)),
            PlantModel::FullInertia(b) => Box::new(b.with_horizon(steps, horizon_s)),
        })
    }

    /// The built-in config of this plant (`None` for a system file or a full inertia tensor).
    pub fn spec(&self) -> Option<&SystemSpec> {
        match &self.model {
            PlantModel::Builtin(spec) => Some(spec),
            PlantModel::File(_) | PlantModel::FullInertia(_) => None,
        }
    }

    /// Reads a perturbation file for `sys`.
    pub fn from_file(sys: &dyn System, path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::from_toml_for(sys, &text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// What the actuator makes of a planned sequence (row-major N × m) on eval state `index`
    /// (its noise stream): scaled, delayed, noisy, and brought into the bounds.
    pub fn actuate(&self, sys: &dyn System, plan: &[f64], index: usize) -> Vec<f64> {
        self.actuator.apply(sys, plan, index)
    }

    /// The plant's trajectory under the actuated controls `applied` from `s0` on `plant_sys`
    /// (this plant's [`Plant::system`], or the first steps of it), with eval state `index`'s
    /// process noise. Without process noise it is [`Simulator::rollout`] itself.
    pub fn rollout(
        &self,
        plant_sys: &dyn System,
        s0: &[f64],
        applied: &[f64],
        index: usize,
    ) -> Result<Trajectory, RolloutError> {
        let sim = Simulator::default();
        if !self.noise.is_active() {
            return sim.rollout(plant_sys, s0, applied);
        }
        sim.rollout_disturbed(plant_sys, s0, applied, |k, y| {
            self.noise.disturb(index, k, y)
        })
    }
}

impl Actuator {
    /// What this actuator makes of a planned sequence (row-major N × m) on eval state `index`
    /// (its noise stream): scaled, delayed, noisy, and brought into the bounds.
    pub fn apply(&self, sys: &dyn System, plan: &[f64], index: usize) -> Vec<f64> {
        let m = sys.control_dim();
        let a = self;
        let mut rng = rand::rngs::StdRng::seed_from_u64(
            a.seed ^ (index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let n = plan.len() / m.max(1);
        (0..n * m)
            .map(|i| {
                let (k, j) = (i / m, i % m);
                let ch = &sys.controls()[j];
                let planned = if k >= a.delay_steps {
                    plan[(k - a.delay_steps) * m + j]
                } else {
                    ch.admit(0.0)
                };
                let noise = if a.noise > 0.0 {
                    a.noise * 0.5 * (ch.bounds.hi - ch.bounds.lo) * standard_normal(&mut rng)
                } else {
                    0.0
                };
                ch.admit(a.gain * planned + noise)
            })
            .collect()
    }
}

/// The `[plant]` key of detumbling's full inertia tensor, kg·m².
const INERTIA_MATRIX: &str = "inertia_matrix_kg_m2";

/// `[plant] inertia_matrix_kg_m2 = [[J11, J12, J13], [J21, J22, J23], [J31, J32, J33]]`:
/// three rows of three numbers, detumbling only, not together with `inertia_kg_m2`.
fn inertia_matrix(
    system: &str,
    rest: &toml::Table,
    v: &toml::Value,
) -> Result<[[f64; 3]; 3], String> {
    if system != "detumbling" {
        return Err(format!(
            "[plant] {INERTIA_MATRIX}: only detumbling has an inertia tensor, not {system}"
        ));
    }
    if rest.contains_key("inertia_kg_m2") {
        return Err(format!(
            "[plant] inertia_kg_m2 and {INERTIA_MATRIX} both set the inertia: give one (the diagonal or the whole tensor)"
        ));
    }
    let shape = || {
        format!(
            "[plant] {INERTIA_MATRIX} = {v}: expected three rows of three numbers in kg*m^2, e.g. [[14.0, 0.5, 0.0], [0.5, 10.0, 0.0], [0.0, 0.0, 8.0]]"
        )
    };
    let rows = v.as_array().filter(|r| r.len() == 3).ok_or_else(shape)?;
    let mut j = [[0.0; 3]; 3];
    for (r, row) in rows.iter().enumerate() {
        let row = row.as_array().filter(|c| c.len() == 3).ok_or_else(shape)?;
        for (c, x) in row.iter().enumerate() {
            j[r][c] = match x {
                toml::Value::Float(x) => *x,
                toml::Value::Integer(i) => *i as f64,
                _ => return Err(shape()),
            };
        }
    }
    Ok(j)
}

/// A `[plant]` key that names the problem rather than the physics.
fn nominal_only(key: &str) -> Result<(), String> {
    if key == "name" || key == "horizon_s" || key == "steps" || key == "start_s" {
        return Err(format!(
            "[plant] {key}: the horizon and the system are the nominal model's; only physical parameters may differ"
        ));
    }
    Ok(())
}

fn check_actuator(a: &Actuator, steps: usize) -> Result<(), String> {
    let number = |x: f64| x.is_finite() && x >= 0.0;
    if !(number(a.gain) && number(a.noise)) {
        return Err("[actuator] gain and noise must be finite numbers >= 0".into());
    }
    if a.delay_steps >= steps {
        return Err(format!(
            "[actuator] delay_steps = {} leaves no control acting in {steps} steps",
            a.delay_steps
        ));
    }
    Ok(())
}

fn check_size(size: Option<f64>) -> Result<(), String> {
    match size {
        Some(x) if !x.is_finite() => Err(format!(
            "size = {x}: expected a finite number (the perturbation's size on a degradation plot)"
        )),
        _ => Ok(()),
    }
}

fn check_noise(n: &Noise, sys: &dyn System) -> Result<(), String> {
    if n.process_std.is_empty() {
        return Ok(());
    }
    if n.process_std.len() != sys.state_dim() {
        let names: Vec<String> = sys
            .states()
            .iter()
            .map(|c| format!("{} ({})", c.symbol, c.unit))
            .collect();
        return Err(format!(
            "[noise] process_std has {} values; {} has {} states: {}",
            n.process_std.len(),
            sys.name(),
            sys.state_dim(),
            names.join(", ")
        ));
    }
    if let Some((i, x)) = n
        .process_std
        .iter()
        .enumerate()
        .find(|(_, x)| !(x.is_finite() && **x >= 0.0))
    {
        return Err(format!(
            "[noise] process_std[{i}] = {x} ({}): expected a standard deviation >= 0 in {}",
            sys.states()[i].symbol,
            sys.states()[i].unit
        ));
    }
    Ok(())
}

/// One draw of N(0, 1) (Box–Muller), for the actuator's and the sensor's noise.
pub(crate) fn standard_normal<R: rand::Rng + ?Sized>(rng: &mut R) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests;
