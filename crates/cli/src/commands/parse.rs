//! `llmctrl parse`: decode a model's response (stdin) into controls and report its defects.

use llmctrl_tasks::Task;

use crate::args::SystemArgs;
use crate::input::read_text;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Read the response from this file instead of stdin (`-`).
    #[arg(long, default_value = "-")]
    input: String,
    /// Print one JSON object with `controls` (one row per step), `defects`, `fallback`,
    /// `format_ok`.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let task = Task::from_system(args.system.system()?);
    let text = read_text(&args.input)?;
    let d = task.decode(&text);
    let m = task.system().control_dim().max(1);
    let rows: Vec<Vec<f64>> = d.controls.chunks(m).map(|c| c.to_vec()).collect();
    if args.json {
        let out = serde_json::json!({
            "controls": rows,
            "defects": d.defects,
            "fallback": d.fallback,
            "format_ok": d.format_ok(),
            "format_penalty": d.format_penalty(),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let symbols: Vec<&str> = task
        .system()
        .controls()
        .iter()
        .map(|c| c.symbol.as_str())
        .collect();
    println!("step  {}", symbols.join("  "));
    for (k, row) in rows.iter().enumerate() {
        let vals: Vec<String> = row.iter().map(|x| format!("{x:.3}")).collect();
        println!("{k:>4}  {}", vals.join("  "));
    }
    if d.fallback {
        println!("no controls could be read: the safe zero-control fallback is shown");
    }
    if d.defects.is_empty() {
        println!("defects: none");
    } else {
        println!("defects ({}):", d.defects.len());
        for defect in &d.defects {
            println!("  - {defect}");
        }
    }
    Ok(())
}
