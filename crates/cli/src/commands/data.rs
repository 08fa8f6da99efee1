//! `llmctrl data`: generate the demonstration dataset of a system (train.jsonl, eval.jsonl).

use std::path::PathBuf;
use std::time::Instant;

use llmctrl_tasks::{GenerateOptions, Task};

use crate::args::SystemArgs;
use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// Number of records; 90 % go to train.jsonl, 10 % to eval.jsonl.
    #[arg(long, default_value_t = 2000)]
    samples: usize,
    /// Seed of every random draw: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Replace a dataset already in OUT.
    #[arg(long)]
    force: bool,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    json: bool,
}

/// More records than this are a typo, not a dataset (10 M demonstrations are tens of GB).
const MAX_SAMPLES: usize = 10_000_000;

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.samples < 2 {
        return Err(input_error(format!(
            "--samples: {} is too few (at least 2: one train, one eval record)",
            args.samples
        )));
    }
    if args.samples > MAX_SAMPLES {
        return Err(input_error(format!(
            "--samples: {} is more than the {MAX_SAMPLES} records a dataset may hold",
            args.samples
        )));
    }
    let task = Task::from_system(args.system.system()?);
    if args.out.exists() && !args.out.is_dir() {
        return Err(input_error(format!(
            "--out {} is a file; `data` writes a directory (train.jsonl and eval.jsonl)",
            args.out.display()
        )));
    }
    let train = args.out.join(llmctrl_tasks::dataset::TRAIN_FILE);
    let eval = args.out.join(llmctrl_tasks::dataset::EVAL_FILE);
    if !args.force && (train.exists() || eval.exists()) {
        return Err(input_error(format!(
            "--out {} already holds a dataset: pass --force to replace it, or choose another --out",
            args.out.display()
        )));
    }
    let opts = GenerateOptions {
        samples: args.samples,
        seed: args.seed,
        progress: !args.json,
        ..GenerateOptions::default()
    };
    let start = Instant::now();
    let data = task.generate(&opts)?;
    let secs = start.elapsed().as_secs_f64();
    llmctrl_tasks::dataset::write_dataset(&args.out, &data)?;
    if args.json {
        let out = serde_json::json!({
            "system": task.name(),
            "train": train,
            "eval": eval,
            "train_records": data.train.len(),
            "eval_records": data.eval.len(),
            "seconds": secs,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}: wrote {} records to {} and {} to {} in {secs:.1} s",
            task.name(),
            data.train.len(),
            train.display(),
            data.eval.len(),
            eval.display()
        );
    }
    Ok(())
}
