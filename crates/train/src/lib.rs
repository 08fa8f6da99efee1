//! llmctrl-train: the two training stages of the paper (DESIGN.md §8) — SFT on expert
//! demonstrations, then GRPO in simulation — with the mathematics both share (the LR
//! schedule, the GRPO objective), typed configs with presets, atomic checkpoints, resume and
//! the JSONL logs.

pub mod checkpoint;
pub mod config;
pub mod corpus;
pub mod example;
pub mod grpo;
pub mod grpo_loss;
pub mod interrupt;
pub mod logs;
pub mod nll;
pub mod packing;
pub mod policy;
pub mod pretrain;
pub mod schedule;
pub mod sft;
pub mod stage_dir;
pub mod step;
pub mod value_weights;

pub use config::{GrpoConfig, Preset, PretrainConfig, SftConfig};
pub use grpo::{run_grpo, GrpoPaths, GrpoReport};
pub use policy::Policy;
pub use pretrain::{run_pretrain, PretrainPaths, PretrainReport};
pub use sft::{run_sft, SftPaths, SftReport};
pub use step::TrainError;
