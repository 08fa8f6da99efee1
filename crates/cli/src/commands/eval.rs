//! `llmctrl eval`: the expert, zero control and any number of models on a system's eval split;
//! writes `summary.json` and `per_state.jsonl` into `--out` and prints the summary table.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_eval::{evaluate, write, Controller, ControllerSummary, EvalOptions, ModelPolicy};
use llmctrl_tasks::read_jsonl;

use crate::args::{DecodingArgs, SystemArgs};
use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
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
    /// An OpenAI-compatible server to evaluate (vLLM, a llama.cpp server, a commercial API,
    /// `llmctrl serve`): its API base, e.g. http://127.0.0.1:8000/v1. Each eval record is one
    /// request (through /v1/chat/completions with --chat, else /v1/completions with the plain
    /// prompt); the answers get the same metrics, summary row and report as a local model.
    #[arg(long, requires = "served_model")]
    pub endpoint: Option<String>,
    /// The model id the endpoint serves (its GET /v1/models lists them).
    #[arg(long, requires = "endpoint")]
    pub served_model: Option<String>,
    /// The summary row name of the endpoint (default: the served model id).
    #[arg(long, requires = "endpoint")]
    pub endpoint_name: Option<String>,
    /// Requests to the endpoint in flight at once.
    #[arg(long, default_value_t = 8)]
    pub concurrency: usize,
    /// Seconds one request to the endpoint may take (connecting, waiting, reading).
    #[arg(long, default_value_t = 300.0)]
    pub request_timeout: f64,
    /// Retries of a request that got 429, 408, 5xx or a connection fault, with back-off
    /// (1 s, doubling; a Retry-After header wins). A request still failing is that state's
    /// defect: zero control is simulated and its answer says why.
    #[arg(long, default_value_t = 4)]
    pub retries: usize,
    /// The environment variable holding the endpoint's API key (sent as a Bearer token; never
    /// printed or written). Unset or empty: no key is sent.
    #[arg(long, default_value = "OPENAI_API_KEY")]
    pub api_key_env: String,
    /// Endpoint only: top_p sent with each request (left to the server when not given).
    #[arg(long)]
    pub top_p: Option<f64>,
    /// Endpoint only: top_k sent with each request (a vLLM/llama.cpp extension).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Endpoint only: min_p sent with each request (a vLLM/llama.cpp extension).
    #[arg(long)]
    pub min_p: Option<f64>,
    /// Endpoint only: a JSON object whose fields are added to every request body (server
    /// extensions, e.g. '{"repeat_penalty": 1.0}').
    #[arg(long)]
    pub request_json: Option<String>,
    /// Endpoint only: keep the answers an earlier, interrupted run logged in OUT/endpoint/ and
    /// ask only for the rest (the settings must be the same).
    #[arg(long)]
    pub resume: bool,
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
    #[command(flatten)]
    pub decoding: DecodingArgs,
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
    /// still plan with the nominal model. On a system file the `[plant]` keys are its
    /// `[parameters]`: `m = 2.0` sets one, `m = { scale = 1.2 }` scales it.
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
    /// Process noise on the plant, open or closed loop: a Gaussian disturbance added to the
    /// state at the end of every step, its standard deviation this fraction of each state's
    /// half-range (seeded by --seed). For σ per state in its own units, write
    /// `[noise] process_std = [...]` in the --perturb file instead.
    #[arg(long, default_value_t = 0.0)]
    pub process_noise: f64,
    /// Replace an evaluation already in OUT (its summary.json).
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn eval_file(data: &Path) -> PathBuf {
    if data.is_dir() {
        data.join(llmctrl_tasks::dataset::EVAL_FILE)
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

/// The endpoint's answers to the records the evaluation uses (the first --limit).
fn ask_endpoint(
    args: &Args,
    url: &str,
    row: &str,
    records: &[llmctrl_tasks::Record],
) -> anyhow::Result<llmctrl_eval::CompletionSet> {
    use crate::endpoint::{answer_records, base_url, Api, Settings, Transport};
    if args.concurrency == 0 {
        return Err(input_error(
            "--concurrency 0: expected at least 1 request at a time",
        ));
    }
    if !(args.request_timeout.is_finite() && args.request_timeout > 0.0) {
        return Err(input_error(format!(
            "--request-timeout {}: expected a number of seconds > 0",
            args.request_timeout
        )));
    }
    if let Some(p) = args.top_p.filter(|p| !(*p > 0.0 && *p <= 1.0)) {
        return Err(input_error(format!("--top-p {p}: expected 0 < top-p <= 1")));
    }
    if let Some(p) = args.min_p.filter(|p| !(0.0..=1.0).contains(p)) {
        return Err(input_error(format!(
            "--min-p {p}: expected 0 <= min-p <= 1"
        )));
    }
    let extra = match &args.request_json {
        None => serde_json::Map::new(),
        Some(text) => match serde_json::from_str::<serde_json::Value>(text) {
            Ok(serde_json::Value::Object(m)) => m,
            Ok(_) => return Err(input_error("--request-json: expected a JSON object")),
            Err(e) => return Err(input_error(format!("--request-json: not valid JSON: {e}"))),
        },
    };
    let settings = Settings {
        base_url: base_url(url)?,
        model: args.served_model.clone().unwrap_or_default(),
        api: if args.decoding.chat {
            Api::Chat
        } else {
            Api::Completions
        },
        max_tokens: args.decoding.max_tokens,
        temperature: if args.decoding.sample {
            args.decoding.temperature
        } else {
            0.0
        },
        top_p: args.top_p,
        top_k: args.top_k,
        min_p: args.min_p,
        seed: args.decoding.sample.then_some(args.decoding.seed),
        extra,
    };
    let transport = Transport {
        concurrency: args.concurrency,
        timeout: std::time::Duration::from_secs_f64(args.request_timeout),
        retries: args.retries,
        backoff: std::time::Duration::from_secs(1),
        api_key_env: args.api_key_env.clone(),
        progress: !args.json,
    };
    let n = args.limit.unwrap_or(records.len()).min(records.len());
    crate::server::http::shutdown::install();
    let done = answer_records(
        row,
        &records[..n],
        settings,
        transport,
        &args.out,
        args.resume,
    )?;
    if done.interrupted {
        // "interrupted; a checkpoint is in LOG: rerun with --resume to continue" (exit 130).
        let (log, _) = crate::endpoint::log_paths(&args.out, row);
        eprintln!("{} answers are kept", done.set.answers.len());
        return Err(anyhow::Error::new(llmctrl_train::TrainError::Interrupted(
            log,
        )));
    }
    if !args.json {
        eprintln!(
            "endpoint {row}: {} answers ({} from an earlier run, {} asked now, {} failed)",
            n, done.reused, done.asked, done.failed
        );
    }
    Ok(done.set)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let loaded = args.system.load()?;
    let sys = loaded.sys;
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
    args.decoding.check()?;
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
    if !(args.process_noise.is_finite() && args.process_noise >= 0.0) {
        return Err(input_error(format!(
            "--process-noise {}: expected a number >= 0 (a fraction of each state's half-range)",
            args.process_noise
        )));
    }
    let mut plant = args
        .perturb
        .as_deref()
        .map(|p| llmctrl_eval::plant::Plant::from_file(sys.as_ref(), p))
        .transpose()
        .map_err(|e| input_error(format!("--perturb {e}")))?;
    if args.process_noise > 0.0 {
        if let (Some(p), Some(path)) = (&plant, &args.perturb) {
            if !p.noise.process_std.is_empty() {
                return Err(input_error(format!(
                    "--process-noise {}: {} already sets [noise] process_std; give one",
                    args.process_noise,
                    path.display()
                )));
            }
        }
        // Without --perturb, the noise acts on the nominal plant.
        let mut p = match plant {
            Some(p) => p,
            None => llmctrl_eval::plant::Plant::from_toml_for(sys.as_ref(), "")
                .map_err(|e| input_error(format!("--process-noise: {e}")))?,
        };
        p.noise = llmctrl_eval::plant::Noise::fraction_of_range(
            sys.as_ref(),
            args.process_noise,
            args.decoding.seed,
        );
        if args.perturb.is_none() {
            // A sweep over process noise alone plots against σ.
            p.size = Some(args.process_noise);
        }
        plant = Some(p);
    }
    if args.limit == Some(0) {
        return Err(input_error("--limit 0: expected at least one state"));
    }
    if args.out.exists() && !args.out.is_dir() {
        return Err(input_error(format!(
            "--out {} is a file; `eval` writes a directory (summary.json, per_state.jsonl)",
            args.out.display()
        )));
    }
    if args.resume && args.endpoint.is_none() {
        return Err(input_error(
            "--resume continues an --endpoint evaluation; local models are answered afresh",
        ));
    }
    if args.resume && args.force {
        return Err(input_error(
            "--resume keeps the logged answers and --force discards them: give one",
        ));
    }
    let endpoint_row = args.endpoint.as_ref().map(|_| {
        args.endpoint_name
            .clone()
            .or_else(|| args.served_model.clone())
            .unwrap_or_default()
            .replace(['/', '\\', ':'], "_")
    });
    if let Some(row) = &endpoint_row {
        let (log, _) = crate::endpoint::log_paths(&args.out, row);
        if log.exists() && !args.resume && !args.force {
            return Err(input_error(format!(
                "--out {} holds answers of an earlier --endpoint run ({}): pass --resume to ask only for the rest, or --force to start over",
                args.out.display(),
                log.display()
            )));
        }
    }
    if args.out.join(llmctrl_eval::output::SUMMARY_FILE).exists() && !args.force && !args.resume {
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
            args.system.system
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
    if let (Some(url), Some(row)) = (&args.endpoint, &endpoint_row) {
        let set = ask_endpoint(&args, url, row, &records)?;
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
        let name = args
            .name
            .get(i)
            .cloned()
            .unwrap_or_else(|| crate::args::default_name(spec, adapter.as_deref()));
        let p = crate::model::load(spec, adapter.as_deref(), &corpus, args.decoding.seed)?;
        let source = match &adapter {
            Some(a) => format!("{spec} + adapter {}", a.display()),
            None => spec.clone(),
        };
        let policy = args
            .decoding
            .apply(ModelPolicy::new(&name, &source, p.model, p.tok));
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
                seed: args.decoding.seed,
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
