//! Expressions for dynamics written in a system file: `-g/l*sin(theta) - b*omega + u`.
//!
//! A set of expressions (one per state derivative) is parsed once against a [`Scope`] that
//! names the time `t`, the states, the controls and the parameters, and compiled into one
//! flat register [`Program`] over f64. The same program runs in two modes:
//!
//! - [`Program::eval`]: plain f64, for the integrator (RK45 calls it six times per step);
//! - [`Program::eval_jacobian`]: forward-mode automatic differentiation, each register a dual
//!   number v + Σ_k d_k ε_k with one infinitesimal ε_k per state and control (Griewank &
//!   Walther, Evaluating Derivatives, 2nd ed., §3.1), so ∂f/∂s and ∂f/∂a are exact to rounding.
//!
//! Grammar (precedence from loosest to tightest; `^` is right-associative and binds tighter
//! than unary minus, so `-x^2` is −(x²) and `2^-x` is 2^(−x)):
//!
//! ```text
//! expr    = product { ("+" | "-") product }
//! product = unary { ("*" | "/") unary }
//! unary   = ("-" | "+") unary | power
//! power   = atom [ "^" unary ]
//! atom    = number | name | name "(" expr { "," expr } ")" | "(" expr ")"
//! ```

mod eval;
mod parse;

pub use eval::{NonFinite, Program};

use std::collections::HashMap;
use std::fmt;

/// What a name in an expression stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Binding {
    /// The time t, s.
    Time,
    /// State component i.
    State(usize),
    /// Control component i.
    Control(usize),
    /// A fixed number: a parameter or a constant. Folded into the program at compile time.
    Value(f64),
}

/// The functions an expression may call, with their arity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Func {
    Sin,
    Cos,
    Tan,
    Exp,
    Log,
    Sqrt,
    Abs,
    Tanh,
    Atan2,
    Min,
    Max,
}

impl Func {
    pub const ALL: [Func; 11] = [
        Func::Sin,
        Func::Cos,
        Func::Tan,
        Func::Exp,
        Func::Log,
        Func::Sqrt,
        Func::Abs,
        Func::Tanh,
        Func::Atan2,
        Func::Min,
        Func::Max,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Func::Sin => "sin",
            Func::Cos => "cos",
            Func::Tan => "tan",
            Func::Exp => "exp",
            Func::Log => "log",
            Func::Sqrt => "sqrt",
            Func::Abs => "abs",
            Func::Tanh => "tanh",
            Func::Atan2 => "atan2",
            Func::Min => "min",
            Func::Max => "max",
        }
    }

    pub fn arity(self) -> usize {
        match self {
            Func::Atan2 | Func::Min | Func::Max => 2,
            _ => 1,
        }
    }

    pub fn by_name(name: &str) -> Option<Func> {
        Func::ALL.into_iter().find(|f| f.name() == name)
    }
}

/// Names every scope starts with; a system file may not redefine them.
pub const RESERVED: [&str; 3] = ["t", "pi", "e"];

/// The names an expression may use and what each stands for.
#[derive(Debug, Clone)]
pub struct Scope {
    names: HashMap<String, Binding>,
    state_dim: usize,
    control_dim: usize,
}

impl Scope {
    /// A scope with `t`, `pi` and `e` and room for `state_dim` states and `control_dim` controls.
    pub fn new(state_dim: usize, control_dim: usize) -> Self {
        let names = HashMap::from([
            ("t".to_string(), Binding::Time),
            ("pi".to_string(), Binding::Value(std::f64::consts::PI)),
            ("e".to_string(), Binding::Value(std::f64::consts::E)),
        ]);
        Self {
            names,
            state_dim,
            control_dim,
        }
    }

    /// Binds `name`; returns what it was bound to before, if anything (the caller decides
    /// whether a redefinition is an error).
    ///
    /// Panics if a state or control index is outside the dimensions given to [`Scope::new`]:
    /// that is a bug in the caller, not something an expression can cause.
    pub fn bind(&mut self, name: &str, binding: Binding) -> Option<Binding> {
        match binding {
            Binding::State(i) => assert!(i < self.state_dim, "state {i} out of range"),
            Binding::Control(i) => assert!(i < self.control_dim, "control {i} out of range"),
            _ => {}
        }
        self.names.insert(name.to_string(), binding)
    }

    pub fn get(&self, name: &str) -> Option<Binding> {
        self.names.get(name).copied()
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    pub fn control_dim(&self) -> usize {
        self.control_dim
    }

    /// The bound name closest to `name` by edit distance, if it is close enough to be a typo.
    fn suggestion(&self, name: &str) -> Option<String> {
        let mut best: Option<(usize, &String)> = None;
        for k in self.names.keys() {
            let d = edit_distance(name, k);
            if d <= 2 && d < name.len().max(2) && best.is_none_or(|(bd, bk)| (d, k) < (bd, bk)) {
                best = Some((d, k));
            }
        }
        best.map(|(_, k)| k.clone())
    }
}

/// Levenshtein distance (Wagner & Fischer 1974), for "did you mean" hints.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let next = (diag + usize::from(ca != cb))
                .min(row[j] + 1)
                .min(row[j + 1] + 1);
            diag = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

/// What is wrong with an expression.
#[derive(Debug, Clone, PartialEq)]
pub enum ExprErrorKind {
    /// The text does not fit the grammar: what was expected and what was found instead.
    Syntax {
        expected: &'static str,
        found: String,
    },
    UnknownName {
        name: String,
        suggestion: Option<String>,
    },
    UnknownFunction {
        name: String,
    },
    /// A function called with the wrong number of arguments.
    Arity {
        func: &'static str,
        expected: usize,
        got: usize,
    },
    /// A variable written as a call, `omega(2)`.
    NotAFunction {
        name: String,
    },
    /// Nested deeper than the parser's recursion limit.
    TooDeep,
    /// More registers than the compact program addresses.
    TooLarge,
}

impl fmt::Display for ExprErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExprErrorKind::Syntax { expected, found } => {
                write!(f, "syntax error: expected {expected}, found {found}")
            }
            ExprErrorKind::UnknownName { name, suggestion } => {
                write!(
                    f,
                    "unknown name `{name}`: expected a state, a control, a parameter, `t`, `pi` or `e`"
                )?;
                if let Some(s) = suggestion {
                    write!(f, " (did you mean `{s}`?)")?;
                }
                Ok(())
            }
            ExprErrorKind::UnknownFunction { name } => {
                let names: Vec<&str> = Func::ALL.iter().map(|f| f.name()).collect();
                write!(
                    f,
                    "unknown function `{name}`: expected one of {}",
                    names.join(", ")
                )
            }
            ExprErrorKind::Arity {
                func,
                expected,
                got,
            } => {
                let s = if *expected == 1 { "" } else { "s" };
                write!(
                    f,
                    "arity mismatch: `{func}` takes {expected} argument{s}, got {got}"
                )
            }
            ExprErrorKind::NotAFunction { name } => write!(
                f,
                "`{name}` is not a function: expected an operator after it (write `{name}*(...)` to multiply)"
            ),
            ExprErrorKind::TooDeep => write!(f, "expression nested too deeply (over 200 levels)"),
            ExprErrorKind::TooLarge => write!(f, "expressions too large for one program"),
        }
    }
}

/// An error in expression `expr` (its index in the compiled set) at byte `offset` of its text.
#[derive(Debug, Clone, PartialEq)]
pub struct ExprError {
    pub expr: usize,
    /// Byte offset into the expression text.
    pub offset: usize,
    pub kind: ExprErrorKind,
}

impl fmt::Display for ExprError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "at byte {}: {}", self.offset, self.kind)
    }
}

impl std::error::Error for ExprError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distance_counts_single_edits() {
        assert_eq!(edit_distance("omega", "omega"), 0);
        assert_eq!(edit_distance("omgea", "omega"), 2);
        assert_eq!(edit_distance("thta", "theta"), 1);
        assert_eq!(edit_distance("", "abc"), 3);
    }

    #[test]
    fn suggestions_find_typos_only() {
        let mut scope = Scope::new(2, 1);
        scope.bind("theta", Binding::State(0));
        scope.bind("omega", Binding::State(1));
        assert_eq!(scope.suggestion("thta").as_deref(), Some("theta"));
        assert_eq!(scope.suggestion("velocity"), None);
    }
}
