//! llmctrl-tasks: each control problem as text, one [`Task`] per system.
//!
//! - [`prompt`]: the state as the paper's system and user prompts.
//! - [`reasoning`]: state-dependent reasoning for demonstrations.
//! - [`strategy`]: the optimal / alternative / suboptimal / recovery mix and its controllers.
//! - [`decoder`]: free text to admissible controls, with every defect typed.
//! - [`reward`]: the reward components, the curriculum and the per-component breakdown.
//! - [`dataset`]: verified JSONL demonstration datasets.
//! - [`corpus`]: the compact pretraining corpus of expert solutions.
//! - [`task_set`]: the tasks one model trains on (one system, or several jointly).
//! - [`input`]: a system name or file, a state, controls and settings as a user gives them,
//!   checked with the messages every front end shares.

pub mod answer;
pub mod atomic;
pub mod claims;
pub mod corpus;
pub mod dataset;
pub mod decoder;
pub mod error;
pub mod input;
pub mod prompt;
pub mod reasoning;
pub mod reward;
pub mod strategy;
pub mod task;
pub mod task_set;

pub use corpus::{CompactExample, CorpusOptions};
pub use dataset::{read_jsonl, Annotations, Dataset, GenerateOptions, Record};
pub use decoder::{Decoded, Defect, Tag};
pub use error::TaskError;
pub use prompt::Prompt;
pub use reward::{Curriculum, Reference, RewardBreakdown, RewardConfig, Weights};
pub use strategy::{Strategy, Variant};
pub use task::Task;
pub use task_set::{JointTasks, Tasks};
