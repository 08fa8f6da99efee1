//! `llmctrl systems`: the built-in systems and their parameters, or the systems `--system`
//! names (built-in names or system files, checked as they load).

use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, SystemKind, NAMES};
use serde_json::json;

use crate::input::load_system;

#[derive(clap::Args)]
pub struct Args {
    /// Show only this system (repeatable): a built-in name or a system file such as
    /// examples/systems/pendulum.toml, which is loaded and checked (docs/systems.md).
    #[arg(long, value_parser = crate::args::SystemValue::default())]
    system: Vec<String>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

/// A system file's own fields: where it came from, its dynamics and its start box.
fn file_fields(s: &dyn System) -> Option<serde_json::Value> {
    let f = SystemKind::of(s).file()?;
    let dynamics: serde_json::Map<String, serde_json::Value> = f
        .dynamics_text()
        .iter()
        .map(|(k, v)| (k.clone(), json!(v)))
        .collect();
    Some(json!({
        "file": f.path(),
        "dynamics": dynamics,
        "target": llmctrl_control::experts::target(s, &vec![0.0; s.state_dim()]),
        "initial": f.initial_box().iter().map(|b| [b.lo, b.hi]).collect::<Vec<_>>(),
    }))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let systems: Vec<Box<dyn System>> = if args.system.is_empty() {
        NAMES.iter().filter_map(|n| by_name(n)).collect()
    } else {
        args.system
            .iter()
            .map(|v| load_system(v).map(|l| l.sys))
            .collect::<anyhow::Result<_>>()?
    };
    if args.json {
        let rows: Vec<_> = systems
            .iter()
            .map(|s| {
                let mut row = json!({
                    "name": s.name(),
                    "description": s.description(),
                    "states": s.states(),
                    "controls": s.controls(),
                    "parameters": s.parameters().into_iter().collect::<std::collections::BTreeMap<_, _>>(),
                    "horizon_s": s.horizon_s(),
                    "steps": s.steps(),
                });
                if let (Some(extra), Some(obj)) = (file_fields(s.as_ref()), row.as_object_mut()) {
                    if let Some(extra) = extra.as_object() {
                        obj.extend(extra.clone());
                    }
                }
                row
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
        if let Some(f) = SystemKind::of(s.as_ref()).file() {
            println!("{:<18} file: {}", "", f.path());
            for (lhs, rhs) in f.dynamics_text() {
                println!("{:<18} {lhs} = {rhs}", "");
            }
        }
    }
    Ok(())
}
