//! The built-in systems' names: what [`super::by_name`] accepts, and what no system file may
//! call itself.

/// Names accepted by [`super::by_name`], in the paper's order of difficulty.
pub const NAMES: [&str; 4] = [
    "double_integrator",
    "van_der_pol",
    "orbit_raising",
    "detumbling",
];
