//! `llmctrl simulate`: roll a control sequence out from a state and report what happened.

use llmctrl_control::cost::{evaluate, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;

use super::outcome;
use crate::args::SystemArgs;
use crate::input::{input_error, parse_state, read_text};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Initial state, comma-separated, e.g. `0.5,-0.3`.
    #[arg(long, allow_hyphen_values = true)]
    state: String,
    /// JSON file with the N controls (a list of numbers, or a list of vectors), or `-` for stdin.
    #[arg(long)]
    controls: String,
    /// Print one JSON object (`controls`, `states`, `cost`, `final_error`, `violations`, …).
    #[arg(long)]
    json: bool,
}

/// Parses a JSON list of numbers or of vectors into row-major N × m controls.
pub fn parse_controls(sys: &dyn System, text: &str, source: &str) -> anyhow::Result<Vec<f64>> {
    let value: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| input_error(format!("{source}: not valid JSON ({e})")))?;
    let list = value
        .as_array()
        .ok_or_else(|| input_error(format!("{source}: expected a JSON list of controls")))?;
    let (m, steps) = (sys.control_dim(), sys.steps());
    if list.len() != steps {
        return Err(input_error(format!(
            "{source}: {} needs {steps} controls, got {}",
            sys.name(),
            list.len()
        )));
    }
    let mut out = Vec::with_capacity(steps * m);
    for (k, item) in list.iter().enumerate() {
        let row: Vec<Option<f64>> = match item {
            serde_json::Value::Array(v) => v.iter().map(|x| x.as_f64()).collect(),
            x => vec![x.as_f64()],
        };
        if row.len() != m {
            return Err(input_error(format!(
                "{source}: control {k} has {} values, {} needs {m}",
                row.len(),
                sys.name()
            )));
        }
        for (i, v) in row.into_iter().enumerate() {
            match v {
                Some(v) if v.is_finite() => out.push(v),
                _ => {
                    return Err(input_error(format!(
                        "{source}: control {k}, component {i} is not a finite number"
                    )))
                }
            }
        }
    }
    Ok(out)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sys = args.system.system()?;
    let s0 = parse_state(sys.as_ref(), &args.state)?;
    let text = read_text(&args.controls)?;
    let source = if args.controls == "-" {
        "stdin"
    } else {
        args.controls.as_str()
    };
    let controls = parse_controls(sys.as_ref(), &text, source)?;
    let traj = Simulator::default()
        .rollout(sys.as_ref(), &s0, &controls)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let target = llmctrl_control::experts::target(sys.as_ref(), &s0);
    let metrics = evaluate(
        sys.as_ref(),
        &traj,
        &target,
        &CostWeights::for_system(sys.as_ref()),
    );
    outcome::print_outcome(sys.as_ref(), &traj, &target, &metrics, None, args.json);
    Ok(())
}
