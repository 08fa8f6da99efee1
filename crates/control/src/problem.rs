//! The optimal-control problem an expert solves, as data: the weights of J, the objective,
//! the hard condition on the final state, the solver. Systems state their problem in these
//! terms ([`crate::system::System`]); the experts solve it.

use serde::{Deserialize, Serialize};

use crate::expr::Program;

/// Diagonal weights of J = ‖e_N‖²_Qf + Σ_{t<N} (‖e_t‖²_Q + ‖a_t‖²_R), e_t = s_t − s*.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostWeights {
    /// diag(Q), one weight per state.
    pub q: Vec<f64>,
    /// diag(R), one weight per control.
    pub r: Vec<f64>,
    /// diag(Qf), one weight per state.
    pub qf: Vec<f64>,
}

impl CostWeights {
    /// The paper's weights: Q = I, R = 0.1·I, Qf = 10·I.
    pub fn paper(state_dim: usize, control_dim: usize) -> Self {
        Self::uniform(state_dim, control_dim, 1.0, 0.1, 10.0)
    }

    pub fn uniform(state_dim: usize, control_dim: usize, q: f64, r: f64, qf: f64) -> Self {
        Self {
            q: vec![q; state_dim],
            r: vec![r; control_dim],
            qf: vec![qf; state_dim],
        }
    }

    /// These weights with R multiplied by `factor` (energy-efficient variants use factor > 1).
    pub fn with_control_scale(mut self, factor: f64) -> Self {
        self.r.iter_mut().for_each(|r| *r *= factor);
        self
    }

    /// These weights with Q and Qf multiplied by `factor` (time-optimal variants use factor > 1).
    pub fn with_state_scale(mut self, factor: f64) -> Self {
        self.q.iter_mut().for_each(|q| *q *= factor);
        self.qf.iter_mut().for_each(|q| *q *= factor);
        self
    }
}

/// What the SQP minimises.
#[derive(Debug, Clone, PartialEq)]
pub enum Objective {
    /// J of DESIGN.md §3 with these weights around `target`.
    Quadratic {
        weights: CostWeights,
        target: Vec<f64>,
    },
    /// −s_N[index]: maximise one final state component (the radius in orbit raising).
    MaximizeFinal { index: usize },
    /// φ(T, s_N), one compiled expression in the time and the final state (no controls),
    /// minimised, or maximised when `maximize` (a system file's `objective`). Its gradient
    /// comes from the program's forward-mode differentiation; it has no curvature model of its
    /// own, so it wants the BFGS Hessian.
    FinalExpression { program: Program, maximize: bool },
}

/// A hard condition on the final state.
#[derive(Debug, Clone, PartialEq)]
pub enum Terminal {
    Free,
    /// s_N = target, every component.
    State(Vec<f64>),
    /// A circular orbit of any radius: u_r = 0 and v = √(μ/r) (state (r, u_r, v)).
    CircularOrbit {
        mu: f64,
    },
    /// c(T, s_N) = 0 for every output of a compiled program in the time and the final state
    /// (no controls): a system file's `terminal` expressions. C comes from the program's
    /// forward-mode differentiation.
    Expressions(Program),
}

impl Terminal {
    /// c(t, s) and its Jacobian C (rows × n, row-major), at the final time `t`.
    pub fn eval(&self, t: f64, s: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = s.len();
        match self {
            Terminal::Free => (Vec::new(), Vec::new()),
            Terminal::Expressions(p) => {
                let rows = p.outputs();
                let (mut c, mut jac) = (vec![0.0; rows], vec![0.0; rows * n]);
                p.eval_jacobian(t, s, &[], &mut c, &mut jac, &mut []);
                (c, jac)
            }
            Terminal::State(t) => {
                let mut jac = vec![0.0; n * n];
                for i in 0..n {
                    jac[i * n + i] = 1.0;
                }
                (s.iter().zip(t).map(|(a, b)| a - b).collect(), jac)
            }
            Terminal::CircularOrbit { mu } => {
                let (r, u, v) = (s[0], s[1], s[2]);
                let c = vec![u, v - (mu / r).sqrt()];
                let jac = vec![0.0, 1.0, 0.0, 0.5 * mu.sqrt() * r.powf(-1.5), 0.0, 1.0];
                (c, jac)
            }
        }
    }
}

/// Which expert solver to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Lqr,
    Sqp,
    Pmp,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Lqr => "lqr",
            Method::Sqp => "sqp",
            Method::Pmp => "pmp",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "lqr" => Some(Method::Lqr),
            "sqp" => Some(Method::Sqp),
            "pmp" => Some(Method::Pmp),
            _ => None,
        }
    }
}
