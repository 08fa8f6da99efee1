//! Off-nominal plants (issue 16): the controls are planned on the nominal model (the prompt,
//! the expert) and applied to a plant whose parameters and actuator differ. A perturbation file
//! names what differs:
//!
//! ```toml
//! [plant]            # the true plant's parameters, keys as in the system's config
//! mu = 1.6           # van_der_pol; detumbling: inertia_kg_m2 = [120.0, 80.0, 60.0]; …
//!
//! [actuator]
//! gain = 0.9         # every control is scaled by this
//! delay_steps = 1    # each control acts this many steps late (zero before)
//! noise = 0.05       # Gaussian noise, as a fraction of each channel's half-range
//! seed = 0
//! ```
//!
//! On a system file (`--system path.toml`) the `[plant]` keys are the file's `[parameters]`:
//! a number sets the parameter, `{ scale = 1.2 }` multiplies the file's value; the dynamics
//! are recompiled with them. The actuator is the same for every system.
//!
//! Every key is checked: an unknown one is an error that names it.

use std::path::Path;

use llmctrl_control::system::System;
use llmctrl_control::systems::{FileSystem, SystemSpec};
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

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PerturbFile {
    #[serde(default)]
    plant: toml::Table,
    #[serde(default)]
    actuator: Actuator,
}

/// The plant the controls act on.
#[derive(Debug, Clone, PartialEq)]
pub struct Plant {
    pub model: PlantModel,
    pub actuator: Actuator,
}

/// The plant's dynamics: a built-in system's config, or a system file with its parameters.
#[derive(Debug, Clone)]
pub enum PlantModel {
    Builtin(SystemSpec),
    /// The file's system with the perturbed parameter values compiled in.
    File(Box<FileSystem>),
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
        })
    }

    /// The plant a perturbation file (TOML text) describes for the built-in `system`.
    pub fn from_toml(system: &str, text: &str) -> Result<Self, String> {
        let file: PerturbFile = toml::from_str(text).map_err(|e| e.to_string())?;
        let nominal = Self::nominal(system)?;
        let PlantModel::Builtin(nominal_spec) = &nominal.model else {
            unreachable!("Plant::nominal builds a built-in")
        };
        let mut spec = serde_json::to_value(nominal_spec).map_err(|e| e.to_string())?;
        for (k, v) in file.plant {
            nominal_only(&k)?;
            spec[k] = serde_json::to_value(v).map_err(|e| e.to_string())?;
        }
        let spec: SystemSpec = serde_json::from_value(spec).map_err(|e| format!("[plant]: {e}"))?;
        check_actuator(&file.actuator, nominal.system().steps())?;
        Ok(Self {
            model: PlantModel::Builtin(spec),
            actuator: file.actuator,
        })
    }

    /// The plant a perturbation file (TOML text) describes for `sys`: a built-in, or a system
    /// file whose `[parameters]` the `[plant]` keys set (`m = 2.0`) or scale
    /// (`m = { scale = 1.2 }`).
    pub fn from_toml_for(sys: &dyn System, text: &str) -> Result<Self, String> {
        let Some(nominal) = sys.as_any().downcast_ref::<FileSystem>() else {
            return Self::from_toml(sys.name(), text);
        };
        let file: PerturbFile = toml::from_str(text).map_err(|e| e.to_string())?;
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
        Ok(Self {
            model: PlantModel::File(Box::new(perturbed)),
            actuator: file.actuator,
        })
    }

    /// The plant's dynamics.
    pub fn system(&self) -> Box<dyn System> {
        match &self.model {
            PlantModel::Builtin(spec) => spec.build(),
            PlantModel::File(f) => Box::new(f.as_ref().clone()),
        }
    }

    /// The built-in config of this plant (`None` for a system file).
    pub fn spec(&self) -> Option<&SystemSpec> {
        match &self.model {
            PlantModel::Builtin(spec) => Some(spec),
            PlantModel::File(_) => None,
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

/// A `[plant]` key that names the problem rather than the physics.
fn nominal_only(key: &str) -> Result<(), String> {
    if key == "name" || key == "horizon_s" || key == "steps" {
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

/// One draw of N(0, 1) (Box–Muller), for the actuator's and the sensor's noise.
pub(crate) fn standard_normal<R: rand::Rng + ?Sized>(rng: &mut R) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturbation_keys_are_checked() {
        let p =
            Plant::from_toml("van_der_pol", "[plant]\nmu = 1.6\n[actuator]\ngain = 0.9\n").unwrap();
        assert!(matches!(p.spec(), Some(SystemSpec::VanDerPol(v)) if v.mu == 1.6));
        assert_eq!(p.actuator.gain, 0.9);
        for (bad, needle) in [
            ("[plant]\nmuu = 1.6\n", "muu"),
            ("[actuator]\ngian = 0.9\n", "gian"),
            ("[plants]\nmu = 1.0\n", "plants"),
            ("[plant]\nsteps = 5\n", "steps"),
            ("[actuator]\ndelay_steps = 10\n", "delay_steps"),
            ("[actuator]\ngain = -1.0\n", "gain"),
        ] {
            let e = Plant::from_toml("van_der_pol", bad).unwrap_err();
            assert!(e.contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn a_system_file_plant_sets_or_scales_its_parameters() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../examples/systems/pendulum.toml"
        );
        let sys = FileSystem::from_path(path).unwrap();
        let p = Plant::from_toml_for(
            &sys,
            "[plant]\nm = 2\nl = { scale = 1.5 }\n[actuator]\ngain = 0.9\n",
        )
        .unwrap();
        let params = p.system().parameters();
        assert_eq!(&params[..2], &[("m", 2.0), ("l", 1.5)]);
        assert_eq!(p.actuator.gain, 0.9);
        assert!(p.spec().is_none());
        // An empty file is the nominal file.
        let same = Plant::from_toml_for(&sys, "").unwrap();
        assert_eq!(same.system().parameters(), sys.parameters());
        for (bad, needle) in [
            (
                "[plant]\nmass = 2.0\n",
                "[plant] mass: not a parameter of pendulum",
            ),
            ("[plant]\nm = \"2\"\n", "expected a number"),
            ("[plant]\nm = { scal = 2.0 }\n", "{ scale = factor }"),
            ("[plant]\nm = { scale = \"x\" }\n", "m.scale"),
            ("[plant]\nsteps = 5\n", "steps"),
            ("[plant]\nm = 0.0\n", "not finite at the target"),
            ("[actuator]\ndelay_steps = 10\n", "delay_steps"),
        ] {
            let e = Plant::from_toml_for(&sys, bad).unwrap_err();
            assert!(e.contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn the_actuator_scales_delays_and_bounds() {
        let p = Plant::from_toml(
            "double_integrator",
            "[actuator]\ngain = 2.0\ndelay_steps = 2\n",
        )
        .unwrap();
        let plan: Vec<f64> = (0..10).map(|k| 0.1 * k as f64 + 1.0).collect();
        let got = p.actuate(p.system().as_ref(), &plan, 0);
        assert_eq!(&got[..2], &[0.0, 0.0]);
        assert!((got[2] - 2.0).abs() < 1e-12);
        // 2 × 1.5 = 3.0 is the bound; 2 × 1.7 is clipped to it.
        assert!((got[9] - 3.0).abs() < 1e-12);
        // The nominal plant changes nothing.
        let n = Plant::nominal("double_integrator").unwrap();
        assert_eq!(n.actuate(n.system().as_ref(), &[0.5; 10], 3), vec![0.5; 10]);
    }
}
