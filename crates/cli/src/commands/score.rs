//! `llmctrl score`: the mean negative log-likelihood per token of a text under a model.

use super::generate::load_model;
use crate::args::ModelArgs;
use crate::input::InputError;
use llmctrl_lm::candle_core::Tensor;
use llmctrl_lm::next_token_logprobs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The text to score.
    #[arg(long)]
    pub text: String,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (model, tok) = load_model(&args.model, 0)?;
    let mut ids = tok.encode(&args.text)?;
    // With a BOS token every text token is predicted; without one the first token is context.
    if let Some(b) = tok.bos_id {
        ids.insert(0, b);
    }
    if ids.len() < 2 {
        return Err(anyhow::Error::new(InputError(format!(
            "--text: {} token(s) after tokenisation; need at least 2 to score",
            ids.len()
        ))));
    }
    let max = model.cfg.max_position_embeddings;
    if ids.len() > max {
        return Err(anyhow::Error::new(InputError(format!(
            "--text: {} tokens exceed the model's {max} positions",
            ids.len()
        ))));
    }
    let x = Tensor::from_slice(&ids, (1, ids.len()), model.device())?;
    let logits = model.forward(&x, None)?;
    let lp: Vec<f32> = next_token_logprobs(&logits, &x)?.flatten_all()?.to_vec1()?;
    let n = lp.len();
    let nll = -lp.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
    if !nll.is_finite() {
        // A NaN here is the model's, not the text's: its logits are not finite.
        return Err(anyhow::Error::new(llmctrl_lm::LmError::NonFinite(format!(
            "the mean NLL under {} is {nll}: the model's logits are not finite",
            args.model.model
        ))));
    }
    if args.json {
        let v = serde_json::json!({
            "model": args.model.model,
            "mean_nll": nll,
            "perplexity": nll.exp(),
            "tokens": n,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "mean NLL {nll:.4} nats/token over {n} tokens (perplexity {:.2})",
            nll.exp()
        );
    }
    Ok(())
}
