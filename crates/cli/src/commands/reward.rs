//! `llmctrl reward`: score a response (stdin) from a state, component by component.

use llmctrl_tasks::Task;

use crate::args::SystemArgs;
use crate::input::{input_error, parse_state, read_text};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Initial state, comma-separated, e.g. `0.5,-0.3`.
    #[arg(long, allow_hyphen_values = true)]
    state: String,
    /// GRPO progress in [0, 1] that picks the curriculum weights (0–0.4 format-heavy,
    /// 0.4–0.8 balanced, 0.8–1 control-heavy).
    #[arg(long, default_value_t = 1.0)]
    progress: f64,
    /// Read the response from this file instead of stdin (`-`).
    #[arg(long, default_value = "-")]
    input: String,
    /// Print the breakdown as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !(0.0..=1.0).contains(&args.progress) {
        return Err(input_error(format!(
            "--progress: {} is outside [0, 1]",
            args.progress
        )));
    }
    let task = Task::from_system(args.system.system()?);
    let s0 = parse_state(task.system(), &args.state)?;
    let text = read_text(&args.input)?;
    let reference = task.reference(&s0)?;
    let decoded = task.decode(&text);
    let r = task.reward_decoded(&s0, &reference, &decoded, args.progress);
    if args.json {
        let out = serde_json::json!({
            "reward": r,
            "reference": reference,
            "defects": decoded.defects,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let w = r.weights;
    println!("component    value     weight");
    for (name, v, wt) in [
        ("lqr", r.lqr, w.lqr),
        ("terminal", r.terminal, w.terminal),
        ("constraint", r.constraint, w.constraint),
        ("format", r.format, w.format),
        ("aux", r.aux, w.aux),
    ] {
        println!("{name:<12} {v:>8.4}  {wt:>6.2}");
    }
    println!("total        {:>8.4}", r.total);
    match (r.cost, r.final_error) {
        (Some(j), Some(e)) => println!(
            "J = {j:.4} (expert {:.4}, zero control {:.4}); final error {e:.4}",
            reference.expert_cost, reference.zero_cost
        ),
        _ => println!("the decoded controls could not be simulated"),
    }
    if !r.parsed {
        println!("no controls could be read: scored as zero control");
    }
    for d in &decoded.defects {
        println!("  - {d}");
    }
    Ok(())
}
