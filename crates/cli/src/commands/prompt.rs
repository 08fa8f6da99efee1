//! `llmctrl prompt`: the system and user prompts the model sees for a state.

use llmctrl_tasks::Task;

use crate::args::SystemArgs;
use crate::input::parse_state;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Initial state, comma-separated, e.g. `0.5,-0.3`.
    #[arg(long, allow_hyphen_values = true)]
    state: String,
    /// Print one JSON object with `system`, `user` and `target`.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let task = Task::from_system(args.system.system()?);
    let s0 = parse_state(task.system(), &args.state)?;
    // Orbit raising's target is the circular orbit the expert reaches: it needs one solve.
    let target = llmctrl_control::experts::target(task.system(), &s0);
    let prompt = task.prompt_with_target(&s0, &target)?;
    if args.json {
        let out = serde_json::json!({
            "system": prompt.system,
            "user": prompt.user,
            "target": target,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{}", prompt.text());
    }
    Ok(())
}
