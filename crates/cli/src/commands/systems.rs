//! `llmctrl systems`: the built-in systems and their parameters.

use llmctrl_control::systems::{by_name, NAMES};
use serde_json::json;

#[derive(clap::Args)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let systems: Vec<_> = NAMES.iter().filter_map(|n| by_name(n)).collect();
    if args.json {
        let rows: Vec<_> = systems
            .iter()
            .map(|s| {
                json!({
                    "name": s.name(),
                    "description": s.description(),
                    "states": s.states(),
                    "controls": s.controls(),
                    "parameters": s.parameters().into_iter().collect::<std::collections::BTreeMap<_, _>>(),
                    "horizon_s": s.horizon_s(),
                    "steps": s.steps(),
                })
            })
            .collect();
        println!("{}", json!({ "systems": rows }));
        return Ok(());
    }
    println!(
        "{:<18} {:<28} {:<40} {:<22} {:>9} {:>5}",
        "system", "state", "bounds", "control", "horizon", "N"
    );
    for s in &systems {
        let state: Vec<_> = s
            .states()
            .iter()
            .map(|c| format!("{} [{}]", c.symbol, c.unit))
            .collect();
        let bounds: Vec<_> = s
            .states()
            .iter()
            .map(|c| format!("{}∈[{}, {}]", c.symbol, c.bounds.lo, c.bounds.hi))
            .collect();
        let control: Vec<_> = s
            .controls()
            .iter()
            .map(|c| {
                if c.periodic {
                    format!("{} [0, 2π)", c.symbol)
                } else {
                    format!("{}∈[{}, {}]", c.symbol, c.bounds.lo, c.bounds.hi)
                }
            })
            .collect();
        println!(
            "{:<18} {:<28} {:<40} {:<22} {:>7} s {:>5}",
            s.name(),
            state.join(", "),
            bounds.join(" "),
            control.join(" "),
            s.horizon_s(),
            s.steps()
        );
        let params: Vec<_> = s
            .parameters()
            .iter()
            .map(|(k, v)| format!("{k} = {v}"))
            .collect();
        if !params.is_empty() {
            println!("{:<18} parameters: {}", "", params.join(", "));
        }
    }
    Ok(())
}
