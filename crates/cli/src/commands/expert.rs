//! `llmctrl expert`: solve the optimal-control problem from a state.

use llmctrl_control::cost::CostWeights;
use llmctrl_control::experts::{self, Method};

use super::outcome;
use crate::args::SystemArgs;
use crate::input::{input_error, parse_state};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Initial state, comma-separated, e.g. `0.5,-0.3`.
    #[arg(long, allow_hyphen_values = true)]
    state: String,
    /// Solver: `lqr`, `sqp` or `pmp` (default: the system's expert of DESIGN.md §4).
    #[arg(long)]
    method: Option<String>,
    /// Print one JSON object (`controls`, `states`, `cost`, `final_error`, `violations`, …).
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sys = args.system.system()?;
    let s0 = parse_state(sys.as_ref(), &args.state)?;
    let method = match args.method.as_deref() {
        None => None,
        Some(m) => Some(Method::parse(m).ok_or_else(|| {
            input_error(format!(
                "--method: unknown '{m}' (expected lqr, sqp or pmp)"
            ))
        })?),
    };
    let w = CostWeights::for_system(sys.as_ref());
    let sol = experts::solve(sys.as_ref(), &s0, method, &w).map_err(|e| match e {
        experts::ExpertError::Unsupported { .. } => input_error(e.to_string()),
        e => anyhow::anyhow!("{e}"),
    })?;
    outcome::print_outcome(
        sys.as_ref(),
        &sol.trajectory,
        &sol.target,
        &sol.metrics,
        Some(&sol),
        args.json,
    );
    Ok(())
}
