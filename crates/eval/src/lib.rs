//! llmctrl-eval: how good is a trained controller, why, and how far from the optimum
//! (DESIGN.md §9).
//!
//! Inside the crate data flows one way: [`controller`], [`plant`] and [`shield`] → the
//! [`per_state`] rows → [`answers`] (a model's text becomes controls) → [`closed_loop`] →
//! [`summary`] → [`evaluate`] → [`output`], [`plots`], [`report`].
//!
//! - [`evaluate`]: the expert, zero control and language-model policies on the eval split,
//!   simulated with the one integrator, with per-state metrics.
//! - [`summary`] and [`stats`]: mean, median, 90th percentile and the J ratio per controller.
//! - [`output`]: `eval/summary.json` and `eval/per_state.jsonl`, written atomically.
//! - [`logs`]: readers of the SFT and GRPO training logs.
//! - [`plots`]: the paper's figures as PNG and SVG.
//! - [`run_dir`]: the layout of a run directory ([`RunDir`]).
//! - [`report`]: `report/index.html` and `report/README.md` of a run directory.
//! - [`degradation`]: final error and J ratio against the size of a perturbation, from
//!   several evaluations (`llmctrl report --eval`).
//! - [`decision`]: one state, one answer, simulated next to the expert's.
//! - [`smoke`]: a check that a run directory holds every output and that each parses.
//! - [`starts`]: eval records for starts the caller gives (another engine's states).
//! - [`rewards`]: batched rewards, each completion from its own start (the Python package,
//!   `llmctrl serve-reward`); [`openrlhf`]: OpenRLHF's remote-reward rows and answer.

pub mod answers;
pub mod closed_loop;
pub mod controller;
pub mod decision;
pub mod degradation;
pub mod error;
pub mod evaluate;
pub mod logs;
pub mod openrlhf;
pub mod outcome;
pub mod output;
pub mod per_state;
pub mod plant;
pub mod plots;
pub mod report;
pub mod rewards;
pub mod run_dir;
pub mod shield;
pub mod smoke;
pub mod starts;
pub mod stats;
pub mod summary;

pub use controller::{
    render_prompt, CompletionSet, Controller, ControllerKind, Decoding, ModelPolicy, PromptStyle,
};
pub use decision::{decide, Decision, Outcome};
pub use degradation::write_degradation_report;
pub use error::EvalError;
pub use evaluate::{evaluate, EvalOptions, Evaluation};
pub use output::{read, write, EvalFiles};
pub use per_state::{Answer, StateMetrics, StateResult};
pub use report::{write_report, ReportFiles};
pub use run_dir::{RunDir, Stage};
pub use smoke::{smoke_check, SmokeReport};
pub use stats::Stats;
pub use summary::{ControllerSummary, Summary};
