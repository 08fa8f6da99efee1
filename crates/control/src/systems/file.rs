//! A system declared in a TOML file: channels, parameters, dynamics as expressions, horizon,
//! cost weights, target, initial-state box, prompt wording and, optionally, the expert's own
//! problem (`[expert]`: objective, terminal condition, warm-start law) (format in
//! `docs/systems.md`).
//!
//! The dynamics are compiled once into an [`expr::Program`](crate::expr::Program); the
//! Jacobians come from its forward-mode automatic differentiation, not from differences.
//!
//! Long because it is one loader: the file's schema, every check on it (each naming its line
//! and column) and the [`System`] it builds read as one path from the TOML text to a system.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::ops::Range;
use std::path::Path;
use std::sync::Mutex;

use rand::RngExt;
use serde::de::{self, Deserializer, SeqAccess, Visitor};
use serde::Deserialize;
use toml::Spanned;

use super::names::NAMES;
use crate::expr::{Binding, ExprError, ExprErrorKind, Func, Program, Scope, RESERVED};
use crate::problem::{CostWeights, Objective, Terminal};
use crate::system::{near_a_bound, Channel, Interval, System};

/// Everything wrong with a system file that llmctrl can name.
#[derive(Debug, Clone, PartialEq)]
pub enum FileErrorKind {
    /// The file cannot be read.
    Read(String),
    /// Not valid TOML, or a field of the wrong type, missing or unknown.
    Toml(String),
    /// A dynamics expression that does not parse: a syntax error, an unknown name, an arity
    /// mismatch.
    Expression { field: String, error: ExprErrorKind },
    /// A state or control without `bounds`.
    MissingBound {
        channel: &'static str,
        symbol: String,
    },
    /// The `[dynamics]` entries do not match the states one to one.
    DynamicsMismatch {
        states: usize,
        entries: usize,
        detail: String,
    },
    /// A dynamics expression (or its Jacobian) that is not finite at the target.
    NonFiniteAtTarget {
        field: String,
        /// The offending sub-expression as written.
        text: String,
        what: String,
        at: String,
    },
    /// Any other value out of its allowed range: the message says which and what is allowed.
    Invalid(String),
}

impl fmt::Display for FileErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FileErrorKind::Read(e) => write!(f, "cannot read the system file: {e}"),
            FileErrorKind::Toml(e) => write!(f, "{e}"),
            FileErrorKind::Expression { field, error } => write!(f, "in `{field}`: {error}"),
            FileErrorKind::MissingBound { channel, symbol } => write!(
                f,
                "missing bound: {channel} `{symbol}` has no `bounds`; expected `bounds = [lo, hi]` with lo < hi"
            ),
            FileErrorKind::DynamicsMismatch {
                states,
                entries,
                detail,
            } => {
                let s = if *entries == 1 { "y" } else { "ies" };
                write!(
                    f,
                    "state count mismatch: [dynamics] has {entries} entr{s} for {states} states: {detail}"
                )
            }
            FileErrorKind::NonFiniteAtTarget {
                field,
                text,
                what,
                at,
            } => write!(f, "`{field}` is not finite at the target ({at}): `{text}` {what}"),
            FileErrorKind::Invalid(e) => write!(f, "{e}"),
        }
    }
}

/// A system file error: where (file, line, column) and what.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemFileError {
    pub path: String,
    /// 1-based line and column (in characters); `None` when the error has no place in the
    /// text (an unreadable file).
    pub position: Option<(usize, usize)>,
    /// Boxed: errors travel in `Result`s that are otherwise small.
    pub kind: Box<FileErrorKind>,
    /// The line at fault and a caret under the column, for the terminal.
    snippet: String,
}

impl fmt::Display for SystemFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.position {
            Some((line, column)) => write!(f, "{}:{line}:{column}: {}", self.path, self.kind)?,
            None => write!(f, "{}: {}", self.path, self.kind)?,
        }
        write!(f, "{}", self.snippet)
    }
}

impl std::error::Error for SystemFileError {}

impl SystemFileError {
    pub fn line(&self) -> Option<usize> {
        self.position.map(|p| p.0)
    }
    pub fn column(&self) -> Option<usize> {
        self.position.map(|p| p.1)
    }
}

/// The words the prompt and reasoning code use for a file system (they cannot be derived from
/// the expressions).
#[derive(Debug, Clone, PartialEq)]
pub struct PromptWords {
    /// One line saying what the system is, e.g. `a damped pendulum driven by a pivot torque`.
    pub description: String,
    /// What the controller must achieve, e.g. `bring the pendulum to rest upright`.
    pub goal: String,
    /// Each state's unit in words, e.g. `radians per second` (the unit symbol when not given).
    pub state_units: Vec<String>,
    /// Each control's unit in words.
    pub control_units: Vec<String>,
}

/// A system loaded from a TOML file.
#[derive(Debug, Clone)]
pub struct FileSystem {
    path: String,
    name: &'static str,
    description: &'static str,
    states: Vec<Channel>,
    controls: Vec<Channel>,
    parameters: Vec<(&'static str, f64)>,
    horizon_s: f64,
    steps: usize,
    /// `(state_dot, expression)` per state, as written.
    dynamics_text: Vec<(String, String)>,
    program: Program,
    weights: CostWeights,
    target: Vec<f64>,
    initial: Vec<Interval>,
    prompt: PromptWords,
    expert: Expert,
}

/// The `[expert]` section, compiled: what the generic expert solves where the file says more
/// than "J on a free final state, from the LQR at the target".
#[derive(Debug, Clone, Default, PartialEq)]
struct Expert {
    /// `maximize <expr>` or `minimize <expr>`; `None`: J of `[cost]`.
    objective: Option<FinalObjective>,
    terminal: FinalCondition,
    /// One law per control, as written, compiled into one program (one output per control).
    warm_start: Option<(Vec<String>, Program)>,
}

/// An objective in the final state: φ(T, s_N), as written.
#[derive(Debug, Clone, PartialEq)]
struct FinalObjective {
    maximize: bool,
    text: String,
    program: Program,
}

/// The hard condition on the final state.
#[derive(Debug, Clone, Default, PartialEq)]
enum FinalCondition {
    #[default]
    Free,
    /// `terminal = "target"`: s_N = the file's target.
    Target,
    /// `terminal = [...]`: each expression, as written, is zero at (T, s_N).
    Zero(Vec<String>, Program),
}

// ---- the file as written -------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    name: Spanned<String>,
    description: String,
    horizon_s: Spanned<f64>,
    steps: Spanned<i64>,
    #[serde(default)]
    parameters: BTreeMap<Spanned<String>, Spanned<f64>>,
    states: Vec<Spanned<RawChannel>>,
    controls: Vec<Spanned<RawChannel>>,
    dynamics: Spanned<BTreeMap<Spanned<String>, Spanned<String>>>,
    #[serde(default)]
    cost: RawCost,
    target: Option<Spanned<Vec<f64>>>,
    initial: Option<BTreeMap<Spanned<String>, Spanned<Vec<f64>>>>,
    #[serde(default)]
    prompt: RawPrompt,
    #[serde(default)]
    expert: RawExpert,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawExpert {
    objective: Option<Spanned<String>>,
    terminal: Option<Spanned<Texts>>,
    warm_start: Option<Spanned<Texts>>,
}

/// One string, or a list of strings each with its own place in the file. (A derived untagged
/// enum would buffer the value and lose the inner spans, so this visits the value itself.)
#[derive(Debug)]
enum Texts {
    One(String),
    Many(Vec<Spanned<String>>),
}

impl<'de> Deserialize<'de> for Texts {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Texts;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a string or a list of strings")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Texts, E> {
                Ok(Texts::One(v.to_string()))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Texts, A::Error> {
                let mut out = Vec::new();
                while let Some(x) = seq.next_element::<Spanned<String>>()? {
                    out.push(x);
                }
                Ok(Texts::Many(out))
            }
        }
        d.deserialize_any(V)
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawChannel {
    symbol: Spanned<String>,
    name: String,
    unit: String,
    unit_words: Option<String>,
    bounds: Option<Spanned<Vec<f64>>>,
    #[serde(default)]
    periodic: bool,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCost {
    q: Option<Spanned<Weight>>,
    r: Option<Spanned<Weight>>,
    qf: Option<Spanned<Weight>>,
}

/// A weight matrix as a scalar (times the identity), its diagonal, or in full.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum Weight {
    Scalar(f64),
    Diagonal(Vec<f64>),
    Matrix(Vec<Vec<f64>>),
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPrompt {
    description: Option<String>,
    goal: Option<String>,
}

// ---- positions -----------------------------------------------------------------------------

/// 1-based line and character column of byte `offset`.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    (line, text[line_start..offset].chars().count() + 1)
}

/// Builds errors that point into one file's text.
struct Source<'a> {
    path: &'a str,
    text: &'a str,
}

impl Source<'_> {
    fn error(&self, offset: usize, kind: FileErrorKind) -> SystemFileError {
        let (line, column) = line_col(self.text, offset);
        let line_text = self.text.lines().nth(line - 1).unwrap_or("");
        let gutter = " ".repeat(line.to_string().len());
        let snippet = format!(
            "\n{gutter} |\n{line} | {line_text}\n{gutter} | {}^",
            " ".repeat(column - 1)
        );
        SystemFileError {
            path: self.path.to_string(),
            position: Some((line, column)),
            kind: Box::new(kind),
            snippet,
        }
    }

    fn invalid(&self, offset: usize, msg: String) -> SystemFileError {
        self.error(offset, FileErrorKind::Invalid(msg))
    }

    /// Byte offset in the file of the first character of the string value spanning `span`,
    /// when the text between the quotes is the value itself (no escapes); otherwise the
    /// opening quote, the best place we can name.
    fn string_start(&self, span: &Range<usize>, value: &str) -> (usize, bool) {
        let raw = &self.text[span.clone()];
        let delim = if raw.starts_with("\"\"\"") || raw.starts_with("'''") {
            3
        } else {
            1
        };
        if raw.len() >= 2 * delim {
            let inner = &raw[delim..raw.len() - delim];
            if inner == value {
                return (span.start + delim, true);
            }
            // A multi-line string drops the newline right after its opening delimiter.
            for nl in ["\n", "\r\n"] {
                if delim == 3 && inner.strip_prefix(nl) == Some(value) {
                    return (span.start + delim + nl.len(), true);
                }
            }
        }
        (span.start, false)
    }
}

// ---- names ---------------------------------------------------------------------------------

/// `&'static str` for a loaded name. `System::name`, `description` and `parameters` return
/// `&'static str` (the built-ins return literals, and changing the trait would ripple through
/// every crate), so a file's strings are leaked once; interning keeps a file loaded many times
/// (one per worker, per test) from leaking again.
fn intern(s: &str) -> &'static str {
    static POOL: Mutex<BTreeSet<&'static str>> = Mutex::new(BTreeSet::new());
    let mut pool = POOL.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(&k) = pool.get(s) {
        return k;
    }
    let k: &'static str = Box::leak(s.to_string().into_boxed_str());
    pool.insert(k);
    k
}

fn is_identifier(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

// ---- loading -------------------------------------------------------------------------------

impl FileSystem {
    /// Reads and checks the system file at `path`.
    pub fn from_path(path: impl AsRef<Path>) -> Result<Self, SystemFileError> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| SystemFileError {
            path: shown.clone(),
            position: None,
            kind: Box::new(FileErrorKind::Read(e.to_string())),
            snippet: String::new(),
        })?;
        Self::from_toml(&text, &shown)
    }

    /// Parses and checks a system file's `text`; `path` names it in errors.
    pub fn from_toml(text: &str, path: &str) -> Result<Self, SystemFileError> {
        let src = Source { path, text };
        let raw: RawFile = toml::from_str(text).map_err(|e| {
            let at = e.span().map_or(0, |s| s.start);
            src.error(at, FileErrorKind::Toml(e.message().trim().to_string()))
        })?;
        build(&src, raw)
    }

    /// The file this system was read from.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// `(state_dot, expression)` per state, in state order, as written in the file.
    pub fn dynamics_text(&self) -> &[(String, String)] {
        &self.dynamics_text
    }

    /// The compiled dynamics.
    pub fn program(&self) -> &Program {
        &self.program
    }

    /// Q, R and Qf from the file's `[cost]` (the paper's where it gives none).
    pub fn cost_weights(&self) -> &CostWeights {
        &self.weights
    }

    /// The box initial states are drawn from, one interval per state.
    pub fn initial_box(&self) -> &[Interval] {
        &self.initial
    }

    /// Maps `unit` (one draw in [0, 1) per state, from the caller's seeded RNG) to an initial
    /// state uniform in the initial box.
    pub fn initial_state_at(&self, unit: &[f64]) -> Vec<f64> {
        self.initial
            .iter()
            .zip(unit)
            .map(|(b, u)| b.lo + u * (b.hi - b.lo))
            .collect()
    }

    pub fn prompt_words(&self) -> &PromptWords {
        &self.prompt
    }

    /// `[expert] objective` as written: `Some((true, "r"))` for `maximize r`; `None` for J.
    pub fn objective_text(&self) -> Option<(bool, &str)> {
        self.expert
            .objective
            .as_ref()
            .map(|o| (o.maximize, o.text.as_str()))
    }

    /// `[expert] terminal` as written: `None` for a free final state, `Some([])` for
    /// `"target"`, else the expressions.
    pub fn terminal_text(&self) -> Option<&[String]> {
        match &self.expert.terminal {
            FinalCondition::Free => None,
            FinalCondition::Target => Some(&[]),
            FinalCondition::Zero(texts, _) => Some(texts),
        }
    }

    /// `[expert] warm_start` as written, one law per control; `None`: the LQR warm start.
    pub fn warm_start_text(&self) -> Option<&[String]> {
        self.expert.warm_start.as_ref().map(|(t, _)| t.as_slice())
    }

    /// This system over `steps` held controls and `horizon_s` seconds: what is left of the
    /// problem when a closed loop replans part-way (the built-ins do this through their
    /// config's `steps` and `horizon_s`).
    pub fn with_horizon(&self, steps: usize, horizon_s: f64) -> Self {
        Self {
            steps,
            horizon_s,
            ..self.clone()
        }
    }
}

impl FileSystem {
    /// This system with the parameters in `values` set to other numbers: an off-nominal plant
    /// (eval's `--perturb`). The dynamics are recompiled with the new values (parameters are
    /// folded into the program as constants); everything else is the file's. An unknown name,
    /// a non-finite value, or dynamics that are no longer finite at the target are errors.
    pub fn with_parameters(&self, values: &[(&str, f64)]) -> Result<Self, SystemFileError> {
        let fault = |kind: FileErrorKind| SystemFileError {
            path: self.path.clone(),
            position: None,
            kind: Box::new(kind),
            snippet: String::new(),
        };
        let mut parameters = self.parameters.clone();
        for &(name, value) in values {
            let Some(slot) = parameters.iter_mut().find(|(k, _)| *k == name) else {
                let known: Vec<&str> = self.parameters.iter().map(|(k, _)| *k).collect();
                return Err(fault(FileErrorKind::Invalid(format!(
                    "`{name}` is not a parameter of {}; expected one of: {}",
                    self.name,
                    if known.is_empty() {
                        "(none: the file has no [parameters])".to_string()
                    } else {
                        known.join(", ")
                    }
                ))));
            };
            if !value.is_finite() {
                return Err(fault(FileErrorKind::Invalid(format!(
                    "parameter `{name}` = {value}: expected a finite number"
                ))));
            }
            slot.1 = value;
        }
        let (n, m) = (self.states.len(), self.controls.len());
        let mut scope = Scope::new(n, m);
        for (i, c) in self.states.iter().enumerate() {
            scope.bind(&c.symbol, Binding::State(i));
        }
        for (i, c) in self.controls.iter().enumerate() {
            scope.bind(&c.symbol, Binding::Control(i));
        }
        for (k, v) in &parameters {
            scope.bind(k, Binding::Value(*v));
        }
        let texts: Vec<&str> = self.dynamics_text.iter().map(|(_, t)| t.as_str()).collect();
        let program = Program::compile(&texts, &scope).map_err(|e| {
            fault(FileErrorKind::Expression {
                field: self.dynamics_text[e.expr].0.clone(),
                error: e.kind,
            })
        })?;
        let a0: Vec<f64> = self.controls.iter().map(|c| c.admit(0.0)).collect();
        if let Some(nf) = program.find_non_finite(0.0, &self.target, &a0) {
            let (field, text) = &self.dynamics_text[nf.expr];
            let set: Vec<String> = values.iter().map(|(k, v)| format!("{k} = {v}")).collect();
            return Err(fault(FileErrorKind::NonFiniteAtTarget {
                field: field.clone(),
                text: text[nf.span.clone()].to_string(),
                what: nf.what,
                at: format!("with {}", set.join(", ")),
            }));
        }
        let expert = self
            .expert
            .recompile(&self.states, &parameters)
            .map_err(|(field, e)| {
                fault(FileErrorKind::Expression {
                    field,
                    error: e.kind,
                })
            })?;
        Ok(Self {
            parameters,
            program,
            expert,
            ..self.clone()
        })
    }
}

impl Expert {
    /// The same section compiled with other parameter values (they are folded into the
    /// programs as constants). The texts compiled once already, so an error here is one the
    /// new values cause; it names the field.
    fn recompile(
        &self,
        states: &[Channel],
        parameters: &[(&str, f64)],
    ) -> Result<Expert, (String, ExprError)> {
        let mut scope = Scope::new(states.len(), 0);
        for (i, c) in states.iter().enumerate() {
            scope.bind(&c.symbol, Binding::State(i));
        }
        for (k, v) in parameters {
            scope.bind(k, Binding::Value(*v));
        }
        let compile = |texts: &[&str], field: &dyn Fn(usize) -> String| {
            Program::compile(texts, &scope).map_err(|e| (field(e.expr), e))
        };
        let objective = match &self.objective {
            None => None,
            Some(o) => Some(FinalObjective {
                program: compile(&[o.text.as_str()], &|_| "expert.objective".into())?,
                ..o.clone()
            }),
        };
        let terminal = match &self.terminal {
            FinalCondition::Zero(texts, _) => {
                let t: Vec<&str> = texts.iter().map(String::as_str).collect();
                let program = compile(&t, &|i| format!("expert.terminal[{i}]"))?;
                FinalCondition::Zero(texts.clone(), program)
            }
            other => other.clone(),
        };
        let warm_start = match &self.warm_start {
            None => None,
            Some((texts, _)) => {
                let t: Vec<&str> = texts.iter().map(String::as_str).collect();
                let program = compile(&t, &|i| format!("expert.warm_start[{i}]"))?;
                Some((texts.clone(), program))
            }
        };
        Ok(Expert {
            objective,
            terminal,
            warm_start,
        })
    }
}

fn build(src: &Source, raw: RawFile) -> Result<FileSystem, SystemFileError> {
    // 1. The name: an identifier of its own. The built-ins' names are taken: tables, presets
    //    and run directories are keyed by a system's name.
    let name = raw.name.get_ref();
    let name_at = raw.name.span().start;
    if !is_identifier(name) {
        return Err(src.invalid(
            name_at,
            format!("name `{name}`: expected letters, digits and `_`, starting with a letter"),
        ));
    }
    if NAMES.contains(&name.as_str()) {
        return Err(src.invalid(
            name_at,
            format!(
                "name `{name}` is a built-in system's; a file system needs a name of its own, e.g. `{name}_file`"
            ),
        ));
    }

    // 2. Horizon and steps.
    let horizon_s = *raw.horizon_s.get_ref();
    if !(horizon_s.is_finite() && horizon_s > 0.0) {
        return Err(src.invalid(
            raw.horizon_s.span().start,
            format!("horizon_s = {horizon_s}: expected a positive number of seconds"),
        ));
    }
    let steps = *raw.steps.get_ref();
    if !(1..=10_000).contains(&steps) {
        return Err(src.invalid(
            raw.steps.span().start,
            format!("steps = {steps}: expected a whole number from 1 to 10000"),
        ));
    }

    // 3. Names: states, controls and parameters share one namespace with t, pi, e and the
    //    function names.
    let mut names = Names::default();
    if raw.states.is_empty() || raw.controls.is_empty() {
        return Err(src.invalid(
            0,
            "expected at least one [[states]] and one [[controls]] table".into(),
        ));
    }
    let mut states = Vec::new();
    for c in &raw.states {
        states.push(channel(src, &mut names, c, "state")?);
    }
    let mut controls = Vec::new();
    for c in &raw.controls {
        controls.push(channel(src, &mut names, c, "control")?);
    }
    // Parameters in file order (the map is sorted by name; the spans know the order).
    let mut params: Vec<(&Spanned<String>, &Spanned<f64>)> = raw.parameters.iter().collect();
    params.sort_by_key(|(k, _)| k.span().start);
    for (k, v) in &params {
        names.claim(src, k, "parameter")?;
        if !v.get_ref().is_finite() {
            return Err(src.invalid(
                v.span().start,
                format!(
                    "parameter `{}` = {}: expected a finite number",
                    k.get_ref(),
                    v.get_ref()
                ),
            ));
        }
    }
    let (n, m) = (states.len(), controls.len());

    // 4. Dynamics: exactly one `<state>_dot` per state.
    let dyn_map = raw.dynamics.get_ref();
    let expected: Vec<String> = states.iter().map(|c| format!("{}_dot", c.symbol)).collect();
    for key in dyn_map.keys() {
        if !expected.contains(key.get_ref()) {
            return Err(src.error(
                key.span().start,
                FileErrorKind::DynamicsMismatch {
                    states: n,
                    entries: dyn_map.len(),
                    detail: format!(
                        "`{}` is not the derivative of a state; expected one entry per state: {}",
                        key.get_ref(),
                        expected.join(", ")
                    ),
                },
            ));
        }
    }
    let missing: Vec<&String> = expected
        .iter()
        .filter(|e| !dyn_map.contains_key(e.as_str()))
        .collect();
    if !missing.is_empty() {
        let missing: Vec<String> = missing.iter().map(|s| format!("`{s}`")).collect();
        return Err(src.error(
            raw.dynamics.span().start,
            FileErrorKind::DynamicsMismatch {
                states: n,
                entries: dyn_map.len(),
                detail: format!(
                    "{} missing; expected one entry per state: {}",
                    missing.join(", "),
                    expected.join(", ")
                ),
            },
        ));
    }
    let entries: Vec<&Spanned<String>> = expected.iter().map(|e| &dyn_map[e.as_str()]).collect();

    let mut scope = Scope::new(n, m);
    for (i, c) in states.iter().enumerate() {
        scope.bind(&c.symbol, Binding::State(i));
    }
    for (i, c) in controls.iter().enumerate() {
        scope.bind(&c.symbol, Binding::Control(i));
    }
    for (k, v) in &params {
        scope.bind(k.get_ref(), Binding::Value(*v.get_ref()));
    }
    let texts: Vec<&str> = entries.iter().map(|e| e.get_ref().as_str()).collect();
    // Position in the file of byte `offset` of expression `i`.
    let expr_at = |i: usize, offset: usize| -> usize {
        let (start, exact) = src.string_start(&entries[i].span(), texts[i]);
        if exact {
            start + offset
        } else {
            start
        }
    };
    let program = Program::compile(&texts, &scope).map_err(|e| {
        src.error(
            expr_at(e.expr, e.offset),
            FileErrorKind::Expression {
                field: expected[e.expr].clone(),
                error: e.kind,
            },
        )
    })?;

    // 5. Cost weights, target, initial box.
    let paper = CostWeights::paper(n, m);
    let weight = |w: &Option<Spanned<Weight>>,
                  field: &str,
                  dim: usize,
                  default: Vec<f64>,
                  positive: bool| {
        let Some(w) = w else { return Ok(default) };
        let at = w.span().start;
        let diag = match w.get_ref() {
            Weight::Scalar(x) => vec![*x; dim],
            Weight::Diagonal(d) => d.clone(),
            Weight::Matrix(rows) => {
                if rows.len() != dim || rows.iter().any(|r| r.len() != dim) {
                    return Err(
                        src.invalid(at, format!("cost.{field}: expected a {dim}x{dim} matrix"))
                    );
                }
                let off = (0..dim).any(|i| (0..dim).any(|j| i != j && rows[i][j] != 0.0));
                if off {
                    return Err(src.invalid(
                        at,
                        format!("cost.{field}: off-diagonal weights are not supported (J is a sum of squares per channel); give a diagonal matrix or the diagonal as a list"),
                    ));
                }
                (0..dim).map(|i| rows[i][i]).collect()
            }
        };
        if diag.len() != dim {
            return Err(src.invalid(at, format!("cost.{field}: {} weights for {dim} channels; expected {dim} (or one number for all)", diag.len())));
        }
        if diag
            .iter()
            .any(|x| !x.is_finite() || *x < 0.0 || (positive && *x == 0.0))
        {
            let need = if positive { "> 0" } else { ">= 0" };
            return Err(src.invalid(
                at,
                format!("cost.{field} = {diag:?}: expected finite weights {need}"),
            ));
        }
        Ok(diag)
    };
    let weights = CostWeights {
        q: weight(&raw.cost.q, "q", n, paper.q, false)?,
        r: weight(&raw.cost.r, "r", m, paper.r, true)?,
        qf: weight(&raw.cost.qf, "qf", n, paper.qf, false)?,
    };
    let target = match &raw.target {
        None => vec![0.0; n],
        Some(t) => {
            let v = t.get_ref();
            if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                return Err(src.invalid(
                    t.span().start,
                    format!("target = {v:?}: expected {n} finite numbers, one per state"),
                ));
            }
            v.clone()
        }
    };
    let mut initial: Vec<Interval> = states.iter().map(|c| c.bounds).collect();
    for (k, v) in raw.initial.iter().flatten() {
        let Some(i) = states.iter().position(|c| &c.symbol == k.get_ref()) else {
            return Err(src.invalid(
                k.span().start,
                format!(
                    "initial.{}: not a state; expected one of {}",
                    k.get_ref(),
                    symbols(&states)
                ),
            ));
        };
        let b = v.get_ref();
        if b.len() != 2 || !b.iter().all(|x| x.is_finite()) || b[0] > b[1] {
            return Err(src.invalid(
                v.span().start,
                format!(
                    "initial.{} = {b:?}: expected [lo, hi] with finite lo <= hi",
                    k.get_ref()
                ),
            ));
        }
        initial[i] = Interval::new(b[0], b[1]);
    }

    // 6. The dynamics must be finite at the target (with each control at zero, brought into
    //    its bounds, and t = 0): the LQR warm start linearises there, and a division by zero
    //    there is almost always a mistake in the file.
    let a0: Vec<f64> = controls.iter().map(|c| c.admit(0.0)).collect();
    let at_words = || {
        let pairs: Vec<String> = states
            .iter()
            .zip(&target)
            .chain(controls.iter().zip(&a0))
            .map(|(c, x)| format!("{} = {x}", c.symbol))
            .collect();
        format!("{}, t = 0", pairs.join(", "))
    };
    if let Some(nf) = program.find_non_finite(0.0, &target, &a0) {
        return Err(src.error(
            expr_at(nf.expr, nf.span.start),
            FileErrorKind::NonFiniteAtTarget {
                field: expected[nf.expr].clone(),
                text: texts[nf.expr][nf.span.clone()].to_string(),
                what: nf.what,
                at: at_words(),
            },
        ));
    }
    let (mut f, mut fs, mut fa) = (vec![0.0; n], vec![0.0; n * n], vec![0.0; n * m]);
    program.eval_jacobian(0.0, &target, &a0, &mut f, &mut fs, &mut fa);
    for i in 0..n {
        let bad_s = (0..n)
            .find(|&j| !fs[i * n + j].is_finite())
            .map(|j| &states[j]);
        let bad_a = (0..m)
            .find(|&j| !fa[i * m + j].is_finite())
            .map(|j| &controls[j]);
        if let Some(c) = bad_s.or(bad_a) {
            return Err(src.error(
                expr_at(i, 0),
                FileErrorKind::NonFiniteAtTarget {
                    field: expected[i].clone(),
                    text: texts[i].to_string(),
                    what: format!("has a derivative with respect to `{}` that is not finite (sqrt or a power below 1 at zero?)", c.symbol),
                    at: at_words(),
                },
            ));
        }
    }

    // 7. The expert's problem, where `[expert]` states one.
    let param_values: Vec<(&str, f64)> = params
        .iter()
        .map(|(k, v)| (k.get_ref().as_str(), *v.get_ref()))
        .collect();
    let expert = expert_section(
        src,
        &raw.expert,
        &ProblemShape {
            states: &states,
            controls: &controls,
            parameters: &param_values,
            target: &target,
            steps: steps as usize,
            horizon_s,
        },
    )?;

    let unit_words = |raw: &[Spanned<RawChannel>]| -> Vec<String> {
        raw.iter()
            .map(|c| {
                let c = c.get_ref();
                c.unit_words.clone().unwrap_or_else(|| c.unit.clone())
            })
            .collect()
    };
    let prompt = PromptWords {
        description: raw
            .prompt
            .description
            .clone()
            .unwrap_or_else(|| raw.description.clone()),
        goal: raw
            .prompt
            .goal
            .clone()
            .unwrap_or_else(|| "bring the state to the target".to_string()),
        state_units: unit_words(&raw.states),
        control_units: unit_words(&raw.controls),
    };
    Ok(FileSystem {
        path: src.path.to_string(),
        name: intern(name),
        description: intern(&raw.description),
        parameters: params
            .iter()
            .map(|(k, v)| (intern(k.get_ref()), *v.get_ref()))
            .collect(),
        states,
        controls,
        horizon_s,
        steps: steps as usize,
        dynamics_text: expected
            .iter()
            .zip(&texts)
            .map(|(k, t)| (k.clone(), t.to_string()))
            .collect(),
        program,
        weights,
        target,
        initial,
        prompt,
        expert,
    })
}

// ---- the [expert] section -----------------------------------------------------------------

/// What the `[expert]` checks need to know of the rest of the file.
struct ProblemShape<'a> {
    states: &'a [Channel],
    controls: &'a [Channel],
    parameters: &'a [(&'a str, f64)],
    target: &'a [f64],
    steps: usize,
    horizon_s: f64,
}

impl ProblemShape<'_> {
    /// The names `[expert]` expressions may use: t, the states and the parameters. Controls
    /// are left out: the objective and terminal conditions see the final state only, and a
    /// warm-start law computes the controls.
    fn scope(&self) -> Scope {
        let mut scope = Scope::new(self.states.len(), 0);
        for (i, c) in self.states.iter().enumerate() {
            scope.bind(&c.symbol, Binding::State(i));
        }
        for (k, v) in self.parameters {
            scope.bind(k, Binding::Value(*v));
        }
        scope
    }

    /// "r = 1.8, u = 0, v = 0.745, t = 4" for messages.
    fn at_words(&self, t: f64) -> String {
        let pairs: Vec<String> = self
            .states
            .iter()
            .zip(self.target)
            .map(|(c, x)| format!("{} = {x}", c.symbol))
            .collect();
        format!("{}, t = {t}", pairs.join(", "))
    }
}

/// One `[expert]` expression: its name in messages, its text, and where that text starts in
/// the file (`None`: the text is not verbatim in the file, e.g. it has escapes; errors then
/// point at `fallback`).
struct Piece<'a> {
    field: String,
    text: &'a str,
    start: Option<usize>,
    fallback: usize,
}

impl Piece<'_> {
    /// The position in the file of byte `offset` of the text.
    fn at(&self, offset: usize) -> usize {
        self.start.map_or(self.fallback, |s| s + offset)
    }
}

/// The pieces of a string value at `span` holding `value`, from byte `skip` on (after a
/// keyword such as `maximize`).
fn piece<'a>(
    src: &Source,
    field: String,
    span: &Range<usize>,
    value: &'a str,
    skip: usize,
) -> Piece<'a> {
    let (start, exact) = src.string_start(span, value);
    Piece {
        field,
        text: &value[skip..],
        start: exact.then_some(start + skip),
        fallback: start,
    }
}

/// What a control's name means in each kind of `[expert]` expression, for the error.
const NO_CONTROLS_OBJECTIVE: &str =
    "the objective is a function of the final state: the states, the parameters and t (= T)";
const NO_CONTROLS_TERMINAL: &str =
    "a terminal condition is a function of the final state: the states, the parameters and t (= T)";
const NO_CONTROLS_WARM_START: &str =
    "a warm-start law gives the controls from t, the states and the parameters";

/// Compiles `pieces` (one output each) in the `[expert]` scope.
fn compile_pieces(
    src: &Source,
    pieces: &[Piece],
    shape: &ProblemShape,
    no_controls: &str,
) -> Result<Program, SystemFileError> {
    let texts: Vec<&str> = pieces.iter().map(|p| p.text).collect();
    Program::compile(&texts, &shape.scope()).map_err(|ExprError { expr, offset, kind }| {
        let p = &pieces[expr];
        if let ExprErrorKind::UnknownName { name, .. } = &kind {
            if shape.controls.iter().any(|c| &c.symbol == name) {
                return src.invalid(
                    p.at(offset),
                    format!("in `{}`: `{name}` is a control; {no_controls}", p.field),
                );
            }
        }
        src.error(
            p.at(offset),
            FileErrorKind::Expression {
                field: p.field.clone(),
                error: kind,
            },
        )
    })
}

/// The program's values must be finite at the target (at time `t`), and with `jacobian` its
/// derivatives too (the SQP linearises the objective and the terminal conditions): a NaN
/// there is almost always a mistake in the file, as for the dynamics.
fn check_finite_at_target(
    src: &Source,
    pieces: &[Piece],
    program: &Program,
    shape: &ProblemShape,
    t: f64,
    jacobian: bool,
) -> Result<(), SystemFileError> {
    let n = shape.states.len();
    if let Some(nf) = program.find_non_finite(t, shape.target, &[]) {
        let p = &pieces[nf.expr];
        return Err(src.error(
            p.at(nf.span.start),
            FileErrorKind::NonFiniteAtTarget {
                field: p.field.clone(),
                text: p.text[nf.span.clone()].to_string(),
                what: nf.what,
                at: shape.at_words(t),
            },
        ));
    }
    if !jacobian {
        return Ok(());
    }
    let rows = program.outputs();
    let (mut f, mut ds) = (vec![0.0; rows], vec![0.0; rows * n]);
    program.eval_jacobian(t, shape.target, &[], &mut f, &mut ds, &mut []);
    for (i, p) in pieces.iter().enumerate() {
        if let Some(j) = (0..n).find(|&j| !ds[i * n + j].is_finite()) {
            return Err(src.error(
                p.at(0),
                FileErrorKind::NonFiniteAtTarget {
                    field: p.field.clone(),
                    text: p.text.to_string(),
                    what: format!(
                        "has a derivative with respect to `{}` that is not finite (sqrt or a power below 1 at zero?)",
                        shape.states[j].symbol
                    ),
                    at: shape.at_words(t),
                },
            ));
        }
    }
    Ok(())
}

/// Reads and checks `[expert]`: `objective`, `terminal` and `warm_start` (docs/systems.md).
fn expert_section(
    src: &Source,
    raw: &RawExpert,
    shape: &ProblemShape,
) -> Result<Expert, SystemFileError> {
    let (n, m) = (shape.states.len(), shape.controls.len());
    let mut expert = Expert::default();

    if let Some(obj) = &raw.objective {
        let value = obj.get_ref();
        let rest = value.trim_start();
        let word_end =
            value.len() - rest.len() + rest.find(char::is_whitespace).unwrap_or(rest.len());
        let word = value[..word_end].trim_start();
        let expected = "expected \"cost\" (J of [cost], the default), \"maximize <expression>\" or \"minimize <expression>\" in the final state";
        let maximize = match word {
            "cost" if value[word_end..].trim().is_empty() => None,
            "cost" => {
                return Err(src.invalid(
                    obj.span().start,
                    format!("expert.objective = {value:?}: `cost` takes no expression (it is J of [cost]); {expected}"),
                ))
            }
            "maximize" | "maximise" => Some(true),
            "minimize" | "minimise" => Some(false),
            _ => {
                return Err(src.invalid(
                    obj.span().start,
                    format!("expert.objective = {value:?}: unknown objective `{word}`; {expected}"),
                ))
            }
        };
        if let Some(maximize) = maximize {
            let p = piece(src, "expert.objective".into(), &obj.span(), value, word_end);
            let pieces = [p];
            let program = compile_pieces(src, &pieces, shape, NO_CONTROLS_OBJECTIVE)?;
            check_finite_at_target(src, &pieces, &program, shape, shape.horizon_s, true)?;
            expert.objective = Some(FinalObjective {
                maximize,
                text: pieces[0].text.trim().to_string(),
                program,
            });
        }
    }

    if let Some(term) = &raw.terminal {
        let at = term.span().start;
        let count = match term.get_ref() {
            Texts::One(word) if word == "target" => {
                expert.terminal = FinalCondition::Target;
                n
            }
            Texts::One(word) => {
                return Err(src.invalid(
                    at,
                    format!("expert.terminal = {word:?}: expected \"target\" (the final state equals the target) or a list of expressions in the final state that must be zero, e.g. [\"{}\"]", shape.states[0].symbol),
                ))
            }
            Texts::Many(list) if list.is_empty() => {
                return Err(src.invalid(
                    at,
                    "expert.terminal = []: expected at least one expression (leave `terminal` out for a free final state)".into(),
                ))
            }
            Texts::Many(list) => {
                let pieces: Vec<Piece> = list
                    .iter()
                    .enumerate()
                    .map(|(i, e)| piece(src, format!("expert.terminal[{i}]"), &e.span(), e.get_ref(), 0))
                    .collect();
                let program = compile_pieces(src, &pieces, shape, NO_CONTROLS_TERMINAL)?;
                check_finite_at_target(src, &pieces, &program, shape, shape.horizon_s, true)?;
                expert.terminal = FinalCondition::Zero(
                    list.iter().map(|e| e.get_ref().clone()).collect(),
                    program,
                );
                list.len()
            }
        };
        // The conditions are equalities on the n final states, met by N·m controls: more
        // than either and the linearised conditions cannot all be met (their Jacobian has
        // rank below the count), so the SQP's subproblem has no solution.
        if count > n {
            return Err(src.invalid(
                at,
                format!("expert.terminal: {count} conditions on {n} final states: over-determined; expected at most {n} (one per state)"),
            ));
        }
        if count > shape.steps * m {
            return Err(src.invalid(
                at,
                format!(
                    "expert.terminal: {count} conditions but only {} controls ({} steps x {m}) to meet them: over-determined; expected at most {}",
                    shape.steps * m,
                    shape.steps,
                    shape.steps * m
                ),
            ));
        }
    }

    if let Some(ws) = &raw.warm_start {
        let at = ws.span().start;
        let pieces: Vec<Piece> = match ws.get_ref() {
            Texts::One(text) if m == 1 => {
                vec![piece(src, "expert.warm_start".into(), &ws.span(), text, 0)]
            }
            Texts::Many(list) if list.len() == m => list
                .iter()
                .enumerate()
                .map(|(i, e)| {
                    piece(
                        src,
                        format!("expert.warm_start[{i}]"),
                        &e.span(),
                        e.get_ref(),
                        0,
                    )
                })
                .collect(),
            other => {
                let got = match other {
                    Texts::One(_) => 1,
                    Texts::Many(list) => list.len(),
                };
                let s = if got == 1 { "" } else { "s" };
                return Err(src.invalid(
                    at,
                    format!(
                        "expert.warm_start: {got} law{s} for {m} controls; expected one expression per control, in order: {}",
                        symbols(shape.controls)
                    ),
                ));
            }
        };
        let program = compile_pieces(src, &pieces, shape, NO_CONTROLS_WARM_START)?;
        check_finite_at_target(src, &pieces, &program, shape, 0.0, false)?;
        expert.warm_start = Some((pieces.iter().map(|p| p.text.to_string()).collect(), program));
    }
    Ok(expert)
}

/// The one namespace of states, controls and parameters, which also excludes `t`, `pi`, `e`
/// and the function names.
#[derive(Default)]
struct Names {
    taken: BTreeMap<String, &'static str>,
}

impl Names {
    fn claim(
        &mut self,
        src: &Source,
        sym: &Spanned<String>,
        what: &'static str,
    ) -> Result<(), SystemFileError> {
        let s = sym.get_ref();
        let at = sym.span().start;
        if !is_identifier(s) {
            return Err(src.invalid(
                at,
                format!("{what} `{s}`: expected a name of letters, digits and `_`, starting with a letter"),
            ));
        }
        if RESERVED.contains(&s.as_str()) || Func::by_name(s).is_some() {
            return Err(src.invalid(
                at,
                format!("{what} `{s}`: the name is taken by the expression language (t, pi, e and the functions); choose another"),
            ));
        }
        if let Some(prev) = self.taken.insert(s.clone(), what) {
            return Err(src.invalid(at, format!("{what} `{s}`: the name is already a {prev}")));
        }
        Ok(())
    }
}

/// A state or control channel from its table, with its name claimed and its bounds checked.
fn channel(
    src: &Source,
    names: &mut Names,
    c: &Spanned<RawChannel>,
    kind: &'static str,
) -> Result<Channel, SystemFileError> {
    let rc = c.get_ref();
    names.claim(src, &rc.symbol, kind)?;
    let symbol = rc.symbol.get_ref().clone();
    let Some(bounds) = &rc.bounds else {
        return Err(src.error(
            c.span().start,
            FileErrorKind::MissingBound {
                channel: kind,
                symbol,
            },
        ));
    };
    let b = bounds.get_ref();
    if b.len() != 2 || !b.iter().all(|x| x.is_finite()) || b[0] >= b[1] {
        return Err(src.invalid(
            bounds.span().start,
            format!("{kind} `{symbol}`: bounds = {b:?}; expected [lo, hi] with finite lo < hi"),
        ));
    }
    Ok(Channel {
        symbol,
        name: rc.name.clone(),
        unit: rc.unit.clone(),
        bounds: Interval::new(b[0], b[1]),
        periodic: rc.periodic,
    })
}

fn symbols(chs: &[Channel]) -> String {
    chs.iter()
        .map(|c| c.symbol.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

impl System for FileSystem {
    fn as_any(&self) -> &dyn std::any::Any {
        self
    }
    fn name(&self) -> &'static str {
        self.name
    }
    fn description(&self) -> &'static str {
        self.description
    }
    fn states(&self) -> &[Channel] {
        &self.states
    }
    fn controls(&self) -> &[Channel] {
        &self.controls
    }
    fn parameters(&self) -> Vec<(&'static str, f64)> {
        self.parameters.clone()
    }
    fn horizon_s(&self) -> f64 {
        self.horizon_s
    }
    fn steps(&self) -> usize {
        self.steps
    }
    fn dynamics(&self, t: f64, s: &[f64], a: &[f64], ds: &mut [f64]) {
        self.program.eval(t, s, a, ds);
    }
    /// Exact Jacobians by forward-mode automatic differentiation of the dynamics program.
    fn jacobians(&self, t: f64, s: &[f64], a: &[f64], dfds: &mut [f64], dfda: &mut [f64]) {
        let mut f = vec![0.0; s.len()];
        self.program.eval_jacobian(t, s, a, &mut f, dfds, dfda);
    }
    /// The file's fixed target, whatever the start.
    fn fixed_target(&self, _s0: &[f64]) -> Option<Vec<f64>> {
        Some(self.target.clone())
    }
    /// The file's `[initial]` box; a unit draw per state keeps a box of zero width (a fixed
    /// start) legal.
    fn initial_state(&self, rng: &mut dyn rand::Rng) -> Vec<f64> {
        let unit: Vec<f64> = (0..self.state_dim())
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        self.initial_state_at(&unit)
    }
    /// One state at 85–97 % of its bound.
    fn boundary_state(&self, rng: &mut dyn rand::Rng, reach: f64) -> Vec<f64> {
        near_a_bound(self, rng, reach)
    }
    /// The file's `[cost]`.
    fn cost_weights(&self) -> CostWeights {
        FileSystem::cost_weights(self).clone()
    }
    /// `[expert] terminal`: `"target"` is s_N = target; a list is c(T, s_N) = 0.
    fn terminal_condition(&self, target: &[f64]) -> Terminal {
        match &self.expert.terminal {
            FinalCondition::Free => Terminal::Free,
            FinalCondition::Target => Terminal::State(target.to_vec()),
            FinalCondition::Zero(_, program) => Terminal::Expressions(program.clone()),
        }
    }
    /// `[expert] objective`, when it is not `cost`.
    fn expert_objective(&self) -> Option<Objective> {
        self.expert
            .objective
            .as_ref()
            .map(|o| Objective::FinalExpression {
                program: o.program.clone(),
                maximize: o.maximize,
            })
    }
    /// `[expert] warm_start` at (t, s), before the controls are brought into their bounds.
    fn warm_start_control(&self, t: f64, s: &[f64]) -> Option<Vec<f64>> {
        let (_, program) = self.expert.warm_start.as_ref()?;
        let mut a = vec![0.0; program.outputs()];
        program.eval(t, s, &[], &mut a);
        Some(a)
    }
}
