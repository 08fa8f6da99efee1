//! The paper's figures for a run, each as PNG and SVG: the GRPO reward curve, the SFT loss, the
//! state and control trajectories of sample eval states (model against expert in one panel) and
//! the histogram of final errors.
//!
//! Text is drawn with the DejaVu Sans embedded from `assets/` (plotters' `ab_glyph` backend), so
//! plots render the same on a headless machine without fontconfig or system fonts.

mod curves;
mod figure;
mod histogram;
mod trajectories;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use curves::{degradation, grpo_reward_curve, sft_loss_curve, smoothing_window, Curve};
pub use histogram::final_error_histogram;
pub use trajectories::trajectories;

/// One figure written as `<name>.png` and `<name>.svg`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlotFiles {
    /// File stem, e.g. `double_integrator_states_grpo`.
    pub name: String,
    /// What the figure shows, for the report.
    pub title: String,
    pub png: PathBuf,
    pub svg: PathBuf,
    /// Panels drawn.
    pub panels: usize,
}
