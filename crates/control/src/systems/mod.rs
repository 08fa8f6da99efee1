//! The built-in systems, one file each, and the registry that builds them by name.

mod detumbling;
mod double_integrator;
mod file;
mod names;
mod orbit_raising;
mod van_der_pol;

pub use detumbling::{Detumbling, DetumblingParams, FullInertiaDetumbling};
pub use double_integrator::{DoubleIntegrator, DoubleIntegratorParams};
pub use file::{FileErrorKind, FileSystem, PromptWords, SystemFileError};
pub use names::NAMES;
pub use orbit_raising::{OrbitRaising, OrbitRaisingParams};
pub use van_der_pol::{VanDerPol, VanDerPolParams};

use serde::{Deserialize, Serialize};

use crate::system::System;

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

/// Which system a `dyn System` is, with its concrete type: the one dispatch for code that
/// keeps knowledge of one system outside its file (the Pontryagin solvers in `experts`, the
/// prompt and reasoning texts in `tasks`). The set is closed, so a match on it names every
/// system and a new system makes each such match say what it does for it.
#[derive(Debug, Clone, Copy)]
pub enum SystemKind<'a> {
    DoubleIntegrator(&'a DoubleIntegrator),
    VanDerPol(&'a VanDerPol),
    OrbitRaising(&'a OrbitRaising),
    Detumbling(&'a Detumbling),
    /// Detumbling on a body with a full inertia tensor (an off-nominal plant).
    FullInertiaDetumbling(&'a FullInertiaDetumbling),
    /// A system file.
    File(&'a FileSystem),
}

impl<'a> SystemKind<'a> {
    /// The kind of `sys`. Every `System` of llmctrl is one of these types (the trait's
    /// implementations are these six), so the fallback is never reached.
    pub fn of(sys: &'a dyn System) -> Self {
        let any = sys.as_any();
        if let Some(s) = any.downcast_ref() {
            Self::DoubleIntegrator(s)
        } else if let Some(s) = any.downcast_ref() {
            Self::VanDerPol(s)
        } else if let Some(s) = any.downcast_ref() {
            Self::OrbitRaising(s)
        } else if let Some(s) = any.downcast_ref() {
            Self::Detumbling(s)
        } else if let Some(s) = any.downcast_ref() {
            Self::FullInertiaDetumbling(s)
        } else if let Some(s) = any.downcast_ref() {
            Self::File(s)
        } else {
            unreachable!("{} is a System outside llmctrl-control", sys.name())
        }
    }

    /// The system file, when `sys` is one (its path, dynamics text, start box).
    pub fn file(self) -> Option<&'a FileSystem> {
        match self {
            Self::File(f) => Some(f),
            _ => None,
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
