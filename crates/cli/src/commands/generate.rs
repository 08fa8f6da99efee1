//! `llmctrl generate`: sample a completion from a model (built-in `tiny`, a HF directory or a
//! GGUF file), optionally with a PEFT LoRA adapter.

use crate::args::ModelArgs;
use crate::input::InputError;
use llmctrl_lm::generation::{generate, SamplingConfig};
use llmctrl_lm::tokenizer::TAG_TOKENS;
use llmctrl_lm::{Model, Tokenizer};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["prompt", "prompt_file"])))]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The prompt text.
    #[arg(long)]
    pub prompt: Option<String>,
    /// Read the prompt from this file.
    #[arg(long)]
    pub prompt_file: Option<PathBuf>,
    /// Wrap the prompt as one user turn in the model's chat format (ChatML models only).
    #[arg(long)]
    pub chat: bool,
    /// Always pick the most likely token (temperature and filters are ignored).
    #[arg(long)]
    pub greedy: bool,
    /// Sampling temperature (> 0).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f64,
    /// Drop tokens less likely than min-p × the most likely one (0 = off, ≤ 1).
    #[arg(long, default_value_t = 0.1)]
    pub min_p: f64,
    /// Keep only the k most likely tokens (0 = off).
    #[arg(long, default_value_t = 0)]
    pub top_k: usize,
    /// Nucleus sampling: keep the most likely tokens up to this total probability (1 = off).
    #[arg(long, default_value_t = 1.0)]
    pub top_p: f64,
    /// Most new tokens to generate.
    #[arg(long, default_value_t = 256)]
    pub max_tokens: usize,
    /// Stop once the completion contains this text (repeatable).
    #[arg(long, default_values_t = vec!["</CONTROLS>".to_string()])]
    pub stop: Vec<String>,
    /// Seed of the sampler (and of the random `tiny` weights).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object (text, token ids, log-probabilities, timing).
    #[arg(long)]
    pub json: bool,
}

/// A fixed corpus for the tokenizer of an untrained `tiny`: the protocol's shape (tags, digits,
/// signs, units) so the random model at least speaks in the right alphabet (the loader adds
/// every printable character).
fn tiny_corpus() -> Vec<String> {
    (0..64)
        .map(|i| {
            let x = (i as f64 * 0.37).sin();
            let v = (i as f64 * 0.61).cos();
            format!(
                "{}\nThe state is x = {x:.3} m, v = {v:.3} m/s. The target is the origin.\n{}\n{}\n{:.3}, {:.3}, {:.3}\n{}",
                TAG_TOKENS[0], TAG_TOKENS[1], TAG_TOKENS[2], -x, -v, x * v, TAG_TOKENS[3]
            )
        })
        .collect()
}

/// `--model` (and `--adapter`), the untrained `tiny`'s tokenizer trained on [`tiny_corpus`].
pub fn load_model(model: &ModelArgs, seed: u64) -> anyhow::Result<(Model, Tokenizer)> {
    if model.model == "tiny" {
        crate::model::note_random_tiny(seed);
    }
    let p = model.load(&tiny_corpus(), seed)?;
    Ok((p.model, p.tok))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let temperature_ok = args.temperature > 0.0 && args.temperature.is_finite();
    if !args.greedy && !temperature_ok {
        return Err(anyhow::Error::new(InputError(format!(
            "--temperature {}: expected a number > 0",
            args.temperature
        ))));
    }
    let top_p_ok = args.top_p > 0.0 && args.top_p <= 1.0;
    if !(0.0..=1.0).contains(&args.min_p) || !top_p_ok {
        return Err(anyhow::Error::new(InputError(format!(
            "--min-p {} / --top-p {}: expected 0 ≤ min-p ≤ 1 and 0 < top-p ≤ 1",
            args.min_p, args.top_p
        ))));
    }
    let mut prompt = match (&args.prompt, &args.prompt_file) {
        (Some(p), _) => p.clone(),
        (None, Some(f)) => std::fs::read_to_string(f).map_err(|e| {
            anyhow::Error::new(InputError(format!("--prompt-file {}: {e}", f.display())))
        })?,
        (None, None) => {
            return Err(anyhow::Error::new(InputError(
                "give --prompt TEXT or --prompt-file FILE".into(),
            )))
        }
    };
    let (model, tok) = load_model(&args.model, args.seed)?;
    if args.chat {
        prompt = tok.chat_prompt(None, &prompt).ok_or_else(|| {
            anyhow::Error::new(InputError(
                "--chat: this model has no ChatML chat template".into(),
            ))
        })?;
    }
    let mut ids = tok.encode(&prompt)?;
    if let Some(b) = tok.bos_id {
        if ids.first() != Some(&b) && !args.chat {
            ids.insert(0, b);
        }
    }
    if ids.is_empty() {
        return Err(anyhow::Error::new(InputError("the prompt is empty".into())));
    }
    let max = model.cfg.max_position_embeddings;
    if ids.len() >= max {
        return Err(anyhow::Error::new(InputError(format!(
            "the prompt has {} tokens and leaves no room in the model's {max} positions",
            ids.len()
        ))));
    }
    let cfg = SamplingConfig {
        greedy: args.greedy,
        temperature: args.temperature,
        top_k: args.top_k,
        top_p: args.top_p,
        min_p: args.min_p,
        max_new_tokens: args.max_tokens,
        stop_strings: args.stop.clone(),
        eos_ids: Vec::new(),
        seed: args.seed,
    };
    let t0 = Instant::now();
    let out = generate(&model, &[ids.clone()], &cfg, Some(&tok))?;
    let secs = t0.elapsed().as_secs_f64();
    let c = &out[0];
    let text = tok.decode(&c.tokens)?;
    if args.json {
        let v = serde_json::json!({
            "model": args.model.model,
            "prompt_tokens": ids.len(),
            "text": text,
            "tokens": c.tokens,
            "logprobs": c.logprobs,
            "finish_reason": c.finish,
            "new_tokens": c.tokens.len(),
            "seconds": secs,
            "tokens_per_s": c.tokens.len() as f64 / secs.max(1e-9),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("{text}");
        if c.finish == llmctrl_lm::FinishReason::ContextLimit {
            eprintln!("(stopped at the model's {max}-position context)");
        }
    }
    Ok(())
}
