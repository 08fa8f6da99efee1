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
//! Every key is checked: an unknown one is an error that names it.

use std::path::Path;

use llmctrl_control::system::System;
use llmctrl_control::systems::SystemSpec;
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plant {
    pub spec: SystemSpec,
    pub actuator: Actuator,
}

impl Plant {
    /// The nominal plant of `system` with an ideal actuator.
    pub fn nominal(system: &str) -> Result<Self, String> {
        let spec =
            SystemSpec::default_for(system).ok_or_else(|| format!("unknown system {system}"))?;
        Ok(Self {
            spec,
            actuator: Actuator::default(),
        })
    }

    /// The plant a perturbation file (TOML text) describes for `system`.
    pub fn from_toml(system: &str, text: &str) -> Result<Self, String> {
        let file: PerturbFile = toml::from_str(text).map_err(|e| e.to_string())?;
        let nominal = Self::nominal(system)?;
        let mut spec = serde_json::to_value(&nominal.spec).map_err(|e| e.to_string())?;
        for (k, v) in file.plant {
            if k == "name" || k == "horizon_s" || k == "steps" {
                return Err(format!(
                    "[plant] {k}: the horizon and the system are the nominal model's; only physical parameters may differ"
                ));
            }
            spec[k] = serde_json::to_value(v).map_err(|e| e.to_string())?;
        }
        let spec: SystemSpec = serde_json::from_value(spec).map_err(|e| format!("[plant]: {e}"))?;
        let a = file.actuator;
        let number = |x: f64| x.is_finite() && x >= 0.0;
        if !(number(a.gain) && number(a.noise)) {
            return Err("[actuator] gain and noise must be finite numbers >= 0".into());
        }
        let steps = nominal.system().steps();
        if a.delay_steps >= steps {
            return Err(format!(
                "[actuator] delay_steps = {} leaves no control acting in {steps} steps",
                a.delay_steps
            ));
        }
        Ok(Self { spec, actuator: a })
    }

    /// The plant's dynamics.
    pub fn system(&self) -> Box<dyn System> {
        self.spec.build()
    }

    /// Reads a perturbation file.
    pub fn from_file(system: &str, path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::from_toml(system, &text).map_err(|e| format!("{}: {e}", path.display()))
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
        assert!(matches!(p.spec, SystemSpec::VanDerPol(ref v) if v.mu == 1.6));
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
