//! The built-in systems, one file each, and the registry that builds them by name.

mod detumbling;
mod double_integrator;
mod file;
mod orbit_raising;
mod van_der_pol;

pub use detumbling::{Detumbling, DetumblingParams, FullInertiaDetumbling};
pub use double_integrator::{DoubleIntegrator, DoubleIntegratorParams};
pub use file::{FileErrorKind, FileSystem, PromptWords, SystemFileError};
pub use orbit_raising::{OrbitRaising, OrbitRaisingParams};
pub use van_der_pol::{VanDerPol, VanDerPolParams};

use serde::{Deserialize, Serialize};

use crate::system::System;

/// Names accepted by [`by_name`], in the paper's order of difficulty.
pub const NAMES: [&str; 4] = [
    "double_integrator",
    "van_der_pol",
    "orbit_raising",
    "detumbling",
];

/// A system and its parameters, as written in a config file (`[system] name = "..."`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum SystemSpec {
    DoubleIntegrator(DoubleIntegratorParams),
    VanDerPol(VanDerPolParams),
    OrbitRaising(OrbitRaisingParams),
    Detumbling(DetumblingParams),
}

impl SystemSpec {
    /// The default parameters of the system called `name`, or `None` for an unknown name.
    pub fn default_for(name: &str) -> Option<Self> {
        Some(match name {
            "double_integrator" => Self::DoubleIntegrator(Default::default()),
            "van_der_pol" => Self::VanDerPol(Default::default()),
            "orbit_raising" => Self::OrbitRaising(Default::default()),
            "detumbling" => Self::Detumbling(Default::default()),
            _ => return None,
        })
    }

    pub fn build(&self) -> Box<dyn System> {
        match self.clone() {
            Self::DoubleIntegrator(p) => Box::new(DoubleIntegrator::new(p)),
            Self::VanDerPol(p) => Box::new(VanDerPol::new(p)),
            Self::OrbitRaising(p) => Box::new(OrbitRaising::new(p)),
            Self::Detumbling(p) => Box::new(Detumbling::new(p)),
        }
    }
}

/// Builds the system called `name` with its default parameters.
pub fn by_name(name: &str) -> Option<Box<dyn System>> {
    SystemSpec::default_for(name).map(|s| s.build())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_overrides_parameters_and_rejects_unknown_keys() {
        let spec: SystemSpec = serde_json::from_str(
            r#"{"name": "detumbling", "horizon_s": 8.0, "torque_limit_n_m": 2.0}"#,
        )
        .unwrap();
        let sys = spec.build();
        assert_eq!(sys.horizon_s(), 8.0);
        assert_eq!(sys.steps(), 10);
        assert_eq!(sys.controls()[2].bounds.hi, 2.0);
        assert!((sys.step_s() - 0.8).abs() < 1e-15);
        let bad = serde_json::from_str::<SystemSpec>(r#"{"name": "van_der_pol", "muu": 2.0}"#);
        assert!(bad.unwrap_err().to_string().contains("muu"));
        assert!(by_name("pendulum").is_none());
        for name in NAMES {
            assert_eq!(by_name(name).unwrap().name(), name);
        }
    }
}
