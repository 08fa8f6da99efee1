//! `llmctrl report`: the report of a run directory — `report/index.html`, `report/README.md`
//! and the plots in `report/plots/` — from its config, evaluation and training logs; or, with
//! `--eval DIR…`, the degradation report of several evaluations under perturbations of
//! different sizes.

use std::path::PathBuf;

use llmctrl_eval::{write_degradation_report, write_report, EvalError};

use crate::input::input_error;

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["run", "eval"])))]
pub struct Args {
    /// The run directory (runs/<name>, holding config.toml, eval/ and logs/).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Instead of a run: an evaluation directory (`llmctrl eval --out DIR`), once per
    /// perturbation size and loop. The report plots final error and J / J* against each
    /// perturbation file's `size` (0 for the nominal plant), one curve per controller and
    /// loop, and writes OUT/index.html, OUT/README.md and OUT/plots/.
    #[arg(long, requires = "out")]
    pub eval: Vec<PathBuf>,
    /// Where the degradation report of --eval goes.
    #[arg(long, requires = "eval", conflicts_with = "run")]
    pub out: Option<PathBuf>,
    /// Print the written files as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (files, plots_dir) = match (&args.run, &args.out) {
        (Some(run), _) => {
            if !run.is_dir() {
                return Err(input_error(format!(
                    "--run {}: not a directory (expected a run directory such as runs/<name>)",
                    run.display()
                )));
            }
            (write_report(run), llmctrl_eval::RunDir::new(run).plots())
        }
        (None, Some(out)) => {
            if out.exists() && !out.is_dir() {
                return Err(input_error(format!(
                    "--out {}: a file; the degradation report is a directory (index.html, README.md, plots/)",
                    out.display()
                )));
            }
            (write_degradation_report(&args.eval, out), out.join("plots"))
        }
        (None, None) => unreachable!("clap requires --run or --eval with --out"),
    };
    let files = match files {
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
            plots_dir.display()
        );
    }
    Ok(())
}
