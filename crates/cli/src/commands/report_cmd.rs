//! `llmctrl report`: the report of a run directory — `report/index.html`, `report/README.md`
//! and the plots in `report/plots/` — from its config, evaluation and training logs.

use std::path::PathBuf;

use llmctrl_eval::{write_report, EvalError};

use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    /// The run directory (runs/<name>, holding config.toml, eval/ and logs/).
    #[arg(long)]
    pub run: PathBuf,
    /// Print the written files as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !args.run.is_dir() {
        return Err(input_error(format!(
            "--run {}: not a directory (expected a run directory such as runs/<name>)",
            args.run.display()
        )));
    }
    let files = match write_report(&args.run) {
        Err(e @ (EvalError::Missing(_) | EvalError::Parse { .. })) => {
            return Err(input_error(e.to_string()))
        }
        r => r?,
    };
    if args.json {
        let v = serde_json::json!({
            "html": files.html,
            "markdown": files.markdown,
            "plots": files.plots.iter().map(|p| serde_json::json!({
                "name": p.name, "title": p.title, "png": p.png, "svg": p.svg, "panels": p.panels,
            })).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("wrote {}", files.html.display());
        println!("wrote {}", files.markdown.display());
        println!(
            "{} plots (PNG and SVG) in {}",
            files.plots.len(),
            args.run.join("report/plots").display()
        );
    }
    Ok(())
}
