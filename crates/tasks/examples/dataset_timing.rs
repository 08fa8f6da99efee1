//! Times the generation of each system's demonstration dataset:
//! `cargo run --release -p llmctrl-tasks --example dataset_timing -- [samples] [system…]`.

use std::time::Instant;

use llmctrl_control::systems::NAMES;
use llmctrl_tasks::{GenerateOptions, Strategy, Task};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let samples = args.first().and_then(|s| s.parse().ok()).unwrap_or(2000);
    let names: Vec<&str> = if args.len() > 1 {
        args[1..].iter().map(|s| s.as_str()).collect()
    } else {
        NAMES.to_vec()
    };
    for name in names {
        let task = Task::new(name)?;
        let opts = GenerateOptions {
            samples,
            ..GenerateOptions::default()
        };
        let start = Instant::now();
        let data = task.generate(&opts)?;
        let secs = start.elapsed().as_secs_f64();
        let all: Vec<_> = data.train.iter().chain(&data.eval).collect();
        let count = |s: Strategy| all.iter().filter(|r| r.strategy == s).count();
        let words: Vec<usize> = all.iter().map(|r| r.reasoning_words).collect();
        println!(
            "{name}: {} records ({} train, {} eval) in {secs:.1} s on {} threads; optimal {}, alternative {}, suboptimal {}, recovery {}; reasoning {}-{} words",
            all.len(),
            data.train.len(),
            data.eval.len(),
            rayon::current_num_threads(),
            count(Strategy::Optimal),
            count(Strategy::Alternative),
            count(Strategy::Suboptimal),
            count(Strategy::Recovery),
            words.iter().min().unwrap_or(&0),
            words.iter().max().unwrap_or(&0),
        );
    }
    Ok(())
}
