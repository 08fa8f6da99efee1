//! `llmctrl eval`: the expert, zero control and any number of models on a system's eval split;
//! writes `summary.json` and `per_state.jsonl` into `--out` and prints the summary table.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_eval::{
    evaluate, load_model, write, Controller, ControllerSummary, Decoding, EvalOptions, ModelPolicy,
    PromptStyle,
};
use llmctrl_tasks::read_jsonl;

use crate::input::{input_error, load_system};

#[derive(clap::Args)]
pub struct Args {
    /// The system: double_integrator, van_der_pol, orbit_raising, detumbling, or a system file
    /// such as examples/systems/pendulum.toml (docs/systems.md).
    #[arg(long)]
    pub system: String,
    /// The dataset directory written by `llmctrl data` (its eval.jsonl is used), or an
    /// eval.jsonl file.
    #[arg(long)]
    pub data: PathBuf,
    /// A model to evaluate (repeatable): `tiny` (random weights: a baseline of noise), a HF
    /// model directory (e.g. runs/x/sft) or a .gguf file.
    #[arg(long)]
    pub model: Vec<String>,
    /// A JSONL file of completions another engine generated (vLLM, TRL's logged completions),
    /// one object per line with `record_id` and `completion` (repeatable; the row is named by
    /// the file stem). They get the same metrics, summary and report as a local model.
    #[arg(long)]
    pub completions: Vec<PathBuf>,
    /// A PEFT LoRA adapter directory for the model at the same position (repeatable; give one
    /// per --model, `-` for none).
    #[arg(long)]
    pub adapter: Vec<String>,
    /// The summary row name of the model at the same position (repeatable; default: the
    /// adapter's or model's directory name).
    #[arg(long)]
    pub name: Vec<String>,
    /// Output directory for summary.json and per_state.jsonl.
    #[arg(long)]
    pub out: PathBuf,
    /// Use only the first N eval states (all 200 by default).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Sample the models' answers (temperature --temperature, min-p 0.1, seeded by --seed)
    /// instead of decoding greedily.
    #[arg(long)]
    pub sample: bool,
    /// Sampling temperature with --sample (> 0).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f64,
    /// Seed of the sampler with --sample.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Most new tokens per answer.
    #[arg(long, default_value_t = 768)]
    pub max_tokens: usize,
    /// Wrap prompts in the model's ChatML template (system and user turns) instead of plain
    /// text; use it for chat models the run did not train.
    #[arg(long)]
    pub chat: bool,
    /// Prompts generated together.
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Also draw the trajectory and final-error plots into OUT/plots.
    #[arg(long)]
    pub plots: bool,
    /// Also evaluate each model behind the safety shield (a row `<name>+shield`): plans that
    /// break a bound or cost more than --shield-cost-ratio × the expert's J are replaced by
    /// the expert's.
    #[arg(long)]
    pub shield: bool,
    /// The shield's cost threshold, a multiple of the expert's J (`inf`: bounds only).
    #[arg(long, default_value_t = 10.0)]
    pub shield_cost_ratio: f64,
    /// Apply every plan to an off-nominal plant described by this TOML file (`[plant]`
    /// parameters, `[actuator]` gain, delay_steps, noise, seed); the prompts and the expert
    /// still plan with the nominal model.
    #[arg(long)]
    pub perturb: Option<PathBuf>,
    /// Replan from the measured state every K steps (1: MPC-like; N: open loop). Each replan
    /// prompts with the remaining time and steps; the expert is re-solved the same way.
    #[arg(long)]
    pub closed_loop: Option<usize>,
    /// Closed loop only: measurement noise, a fraction of each state's half-range (seeded by
    /// --seed).
    #[arg(long, default_value_t = 0.0)]
    pub sensor_noise: f64,
    /// Replace an evaluation already in OUT (its summary.json).
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The default row name of a model: its adapter's or its own directory name.
fn default_name(spec: &str, adapter: Option<&Path>) -> String {
    let from = adapter.unwrap_or_else(|| Path::new(spec));
    from.file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .filter(|s| !s.is_empty() && s != "." && s != "..")
        .unwrap_or_else(|| "model".into())
}

fn eval_file(data: &Path) -> PathBuf {
    if data.is_dir() {
        data.join("eval.jsonl")
    } else {
        data.to_path_buf()
    }
}

fn print_table(rows: &[ControllerSummary]) {
    let f = |s: &Option<llmctrl_eval::Stats>, g: fn(&llmctrl_eval::Stats) -> f64| {
        s.as_ref().map_or("–".into(), |s| format!("{:.4}", g(s)))
    };
    let p = |x: Option<f64>| x.map_or("–".into(), |v| format!("{:.1}%", 100.0 * v));
    println!(
        "{:<14} {:>11} {:>11} {:>11} {:>10} {:>10} {:>8} {:>8} {:>8} {:>9}",
        "controller",
        "err mean",
        "err median",
        "err p90",
        "J mean",
        "J/J* med",
        "constr",
        "format",
        "parse",
        "reasoning"
    );
    for c in rows {
        println!(
            "{:<14} {:>11} {:>11} {:>11} {:>10} {:>10} {:>8} {:>8} {:>8} {:>9}",
            c.name,
            f(&c.final_error, |s| s.mean),
            f(&c.final_error, |s| s.median),
            f(&c.final_error, |s| s.p90),
            f(&c.cost, |s| s.mean),
            f(&c.cost_ratio, |s| s.median),
            p(c.constraint_satisfaction),
            p(c.format_compliance),
            p(c.parse_success),
            c.reasoning_chars
                .as_ref()
                .map_or("–".into(), |s| format!("{:.0}", s.mean)),
        );
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let loaded = load_system(&args.system)?;
    let sys = loaded.sys;
    if loaded.file.is_some() && args.perturb.is_some() {
        return Err(input_error(format!(
            "--perturb: not available for a system file ({}) yet: an off-nominal plant is rebuilt from a built-in's parameters",
            args.system
        )));
    }
    if !args.adapter.is_empty() && args.adapter.len() != args.model.len() {
        return Err(input_error(format!(
            "--adapter: give one per --model (`-` for none): {} models, {} adapters",
            args.model.len(),
            args.adapter.len()
        )));
    }
    if args.name.len() > args.model.len() {
        return Err(input_error(format!(
            "--name: {} names for {} models",
            args.name.len(),
            args.model.len()
        )));
    }
    if args.sample && !(args.temperature > 0.0 && args.temperature.is_finite()) {
        return Err(input_error(format!(
            "--temperature {}: expected a number > 0",
            args.temperature
        )));
    }
    let rule = super::control::shield_rule(args.shield_cost_ratio)?;
    if args.closed_loop == Some(0) {
        return Err(input_error("--closed-loop 0: replan every K >= 1 steps"));
    }
    if !(args.sensor_noise.is_finite() && args.sensor_noise >= 0.0) {
        return Err(input_error(format!(
            "--sensor-noise {}: expected a number >= 0",
            args.sensor_noise
        )));
    }
    if args.closed_loop.is_none() && args.sensor_noise > 0.0 {
        return Err(input_error(
            "--sensor-noise needs --closed-loop: an open-loop plan never measures the state",
        ));
    }
    let plant = args
        .perturb
        .as_deref()
        .map(|p| llmctrl_eval::plant::Plant::from_file(sys.name(), p))
        .transpose()
        .map_err(|e| input_error(format!("--perturb {e}")))?;
    if args.limit == Some(0) {
        return Err(input_error("--limit 0: expected at least one state"));
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(input_error(format!(
            "--out {} is a file; `eval` writes a directory (summary.json, per_state.jsonl)",
            args.out.display()
        )));
    }
    if args.out.join(llmctrl_eval::output::SUMMARY_FILE).exists() && !args.force {
        return Err(input_error(format!(
            "--out {} already holds an evaluation (summary.json): pass --force to replace it, or choose another --out",
            args.out.display()
        )));
    }
    let path = eval_file(&args.data);
    if !path.is_file() {
        return Err(input_error(format!(
            "--data {}: no eval.jsonl there (write one with `llmctrl data --system {} --out DIR`)",
            args.data.display(),
            args.system
        )));
    }
    let records = read_jsonl(&path).map_err(|e| input_error(e.to_string()))?;
    if records.is_empty() {
        return Err(input_error(format!("{}: no records", path.display())));
    }
    let mut controllers = vec![Controller::Expert, Controller::Zero];
    for path in &args.completions {
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "completions".into());
        let set = llmctrl_eval::CompletionSet::read(&name, path)
            .map_err(|e| input_error(format!("--completions {e}")))?;
        controllers.push(Controller::Completions(Box::new(set)));
    }
    let corpus: Vec<String> = records
        .iter()
        .map(|r| format!("{}\n{}", r.prompt, r.completion))
        .collect();
    for (i, spec) in args.model.iter().enumerate() {
        let adapter = args
            .adapter
            .get(i)
            .filter(|a| a.as_str() != "-")
            .map(PathBuf::from);
        if spec != "tiny" && !Path::new(spec).exists() {
            return Err(input_error(format!(
                "--model {spec}: no such file or directory (expected `tiny`, a HF model directory or a .gguf file)"
            )));
        }
        if let Some(a) = &adapter {
            if !a.join("adapter_config.json").is_file() {
                return Err(input_error(format!(
                    "--adapter {}: no adapter_config.json there (expected a PEFT LoRA directory)",
                    a.display()
                )));
            }
        }
        let name = args
            .name
            .get(i)
            .cloned()
            .unwrap_or_else(|| default_name(spec, adapter.as_deref()));
        let (model, tok) = load_model(spec, adapter.as_deref(), &corpus, args.seed)
            .with_context(|| format!("loading --model {spec}"))?;
        let source = match &adapter {
            Some(a) => format!("{spec} + adapter {}", a.display()),
            None => spec.clone(),
        };
        let mut policy = ModelPolicy::new(&name, &source, model, tok)
            .with_max_new_tokens(args.max_tokens)
            .with_prompt_style(if args.chat {
                PromptStyle::Chat
            } else {
                PromptStyle::Plain
            });
        if args.sample {
            policy = policy.with_decoding(Decoding::Sampled {
                temperature: args.temperature,
                min_p: 0.1,
                top_p: 1.0,
                seed: args.seed,
            });
        }
        controllers.push(Controller::model(policy));
    }
    let opts = EvalOptions {
        limit: args.limit,
        batch_size: args.batch_size.max(1),
        progress: !args.json,
        shield: args.shield.then_some(rule),
        plant,
        closed_loop: args
            .closed_loop
            .map(|every| llmctrl_eval::closed_loop::ClosedLoop {
                every,
                sensor_noise: args.sensor_noise,
                seed: args.seed,
            }),
    };
    let eval = match evaluate(sys.as_ref(), &records, &controllers, &opts) {
        Err(e @ llmctrl_eval::EvalError::DuplicateController(_)) => {
            return Err(input_error(format!("--name: {e}")))
        }
        Err(e @ llmctrl_eval::EvalError::SystemMismatch { .. }) => {
            return Err(input_error(format!("--data: {e}")))
        }
        r => r?,
    };
    let files = write(&eval, &args.out)?;
    if let Some(file) = &loaded.file {
        // The report rebuilds the system from this copy.
        let copy = args.out.join(llmctrl_eval::output::SYSTEM_FILE);
        llmctrl_tasks::atomic::write_atomic(&copy, file.text.as_bytes())
            .with_context(|| format!("writing {}", copy.display()))?;
    }
    let mut plots = Vec::new();
    if args.plots {
        let dir = args.out.join("plots");
        for c in &eval.summary.controllers {
            if c.kind == llmctrl_eval::ControllerKind::Model || c.name == "zero" {
                plots.extend(llmctrl_eval::plots::trajectories(
                    sys.as_ref(),
                    &eval,
                    &c.name,
                    3,
                    &dir,
                )?);
            }
        }
        plots.push(llmctrl_eval::plots::final_error_histogram(&eval, &dir)?);
    }
    if args.json {
        let v = serde_json::json!({
            "summary": eval.summary,
            "files": {
                "summary": files.summary,
                "per_state": files.per_state,
                "plots": plots.iter().flat_map(|p| [p.png.clone(), p.svg.clone()]).collect::<Vec<_>>(),
            },
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "{}: {} eval states",
            eval.summary.system, eval.summary.states
        );
        print_table(&eval.summary.controllers);
        println!("J/J* med: median over states of J / J_expert of the same state");
        println!(
            "wrote {} and {}",
            files.summary.display(),
            files.per_state.display()
        );
        for p in &plots {
            println!("wrote {} and {}", p.png.display(), p.svg.display());
        }
    }
    Ok(())
}
