//! A model's text becomes controls here: the answers of a local model generated in batches,
//! and completions generated elsewhere, each decoded into the controls to simulate and
//! described as an [`Answer`] (the format metrics).

use std::time::Instant;

use llmctrl_control::system::System;
use llmctrl_lm::generation::{generate, FinishReason};
use llmctrl_tasks::decoder::{decode, Decoded, Defect};
use llmctrl_tasks::Record;

use crate::controller::{render_prompt, CompletionSet, ModelPolicy};
use crate::per_state::Answer;

/// Whether the decoder read every number of the answer (no fallback, count, dimension or
/// finiteness defect).
pub fn parse_succeeded(d: &Decoded) -> bool {
    !d.fallback
        && !d.defects.iter().any(|x| {
            matches!(
                x,
                Defect::NoControls
                    | Defect::WrongCount { .. }
                    | Defect::WrongDimension { .. }
                    | Defect::NonFinite { .. }
            )
        })
}

/// The model's answers to (system prompt, user prompt) pairs, generated in batches of
/// `batch_size`; never fails: a failed generation is an empty answer that says why.
pub fn answer_prompts(
    sys: &dyn System,
    policy: &ModelPolicy,
    prompts: &[(&str, &str)],
    batch_size: usize,
    progress: bool,
) -> Vec<(Decoded, Answer)> {
    let tok = &policy.tokenizer;
    let max_pos = policy.model.cfg.max_position_embeddings;
    let mut out = Vec::with_capacity(prompts.len());
    let batch = batch_size.max(1);
    for (b, chunk) in prompts.chunks(batch).enumerate() {
        let t0 = Instant::now();
        let texts: Vec<String> = chunk
            .iter()
            .map(|(system, user)| render_prompt(tok, system, user, policy.prompt_style))
            .collect();
        let encoded: Vec<Result<Vec<u32>, String>> = texts
            .iter()
            .map(|t| {
                // No BOS is added: the training stage encodes `render_prompt(prompt)` as it is
                // (llmctrl_train::policy::Policy::prompt_ids), and answers must see the same ids.
                let ids = tok.encode(t).map_err(|e| e.to_string())?;
                if ids.is_empty() {
                    return Err("the prompt encodes to no tokens".into());
                }
                if ids.len() + 1 >= max_pos {
                    return Err(format!(
                        "the prompt has {} tokens, the model's context is {max_pos}",
                        ids.len()
                    ));
                }
                Ok(ids)
            })
            .collect();
        let ok: Vec<Vec<u32>> = encoded.iter().filter_map(|e| e.clone().ok()).collect();
        let longest = ok.iter().map(Vec::len).max().unwrap_or(0);
        // Generation stops with an error at the context length: budget within it.
        let budget = policy
            .max_new_tokens
            .min(max_pos.saturating_sub(longest + 1));
        let generated = if ok.is_empty() || budget == 0 {
            Ok(Vec::new())
        } else {
            generate(&policy.model, &ok, &policy.sampling(budget), Some(tok))
        };
        let secs = t0.elapsed().as_secs_f64() / chunk.len() as f64;
        let mut completions = match &generated {
            Ok(c) => c.clone().into_iter(),
            Err(_) => Vec::new().into_iter(),
        };
        for (text, enc) in texts.into_iter().zip(encoded) {
            let (response, tokens, finish, error) = match (&enc, &generated) {
                (Err(why), _) => (String::new(), 0, None, Some(why.clone())),
                (Ok(_), Err(e)) => (String::new(), 0, None, Some(e.to_string())),
                (Ok(_), Ok(_)) => match completions.next() {
                    Some(c) => match tok.decode(&c.tokens) {
                        Ok(s) => (s, c.tokens.len(), Some(c.finish), None),
                        Err(e) => (
                            String::new(),
                            c.tokens.len(),
                            Some(c.finish),
                            Some(e.to_string()),
                        ),
                    },
                    None => (String::new(), 0, None, Some("no token budget left".into())),
                },
            };
            out.push(read_answer(
                sys, text, response, tokens, finish, secs, error,
            ));
        }
        if progress {
            eprintln!(
                "eval {}: {} batch {}/{} ({:.1} s per answer)",
                sys.name(),
                policy.name,
                b + 1,
                prompts.len().div_ceil(batch),
                secs
            );
        }
    }
    out
}

/// A completion from a [`CompletionSet`] for `rec`, decoded; a record it
/// does not answer, or failed to, is an empty answer that says why (zero control is simulated).
pub(crate) fn read_completion(
    sys: &dyn System,
    rec: &Record,
    set: &CompletionSet,
) -> (Decoded, Answer) {
    let (response, error) = match (set.answers.get(&rec.id), set.failures.get(&rec.id)) {
        (Some(t), _) => (t.clone(), None),
        (None, Some(why)) => (String::new(), Some(why.clone())),
        (None, None) => (
            String::new(),
            Some(format!("no completion for record {}", rec.id)),
        ),
    };
    let d = set.details.get(&rec.id).copied().unwrap_or_default();
    read_answer(
        sys,
        rec.prompt.clone(),
        response,
        d.tokens,
        d.finish,
        d.seconds,
        error,
    )
}

/// Decodes `response` and describes it as an [`Answer`]: the one place where a model's
/// text (generated here or elsewhere) becomes the controls and the format metrics.
fn read_answer(
    sys: &dyn System,
    prompt: String,
    response: String,
    tokens: usize,
    finish: Option<FinishReason>,
    seconds: f64,
    error: Option<String>,
) -> (Decoded, Answer) {
    let decoded = decode(sys, &response);
    let reasoning_chars = decoded
        .reasoning
        .as_deref()
        .map(|r| r.trim().chars().count())
        .unwrap_or(0);
    let answer = Answer {
        prompt,
        reasoning: decoded.reasoning.clone(),
        reasoning_chars,
        format_ok: decoded.format_ok(),
        parsed: parse_succeeded(&decoded),
        fallback: decoded.fallback,
        defects: decoded.defects.clone(),
        tokens,
        finish,
        seconds,
        error,
        response,
    };
    (decoded, answer)
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_tasks::dataset::generate_record;
    use llmctrl_tasks::{Strategy, Task};

    #[test]
    fn a_demonstration_parses_and_a_truncated_one_does_not() {
        let task = Task::new("double_integrator").unwrap();
        let rec = generate_record(&task, 1, 0, Strategy::Optimal).unwrap();
        let d = decode(task.system(), &rec.completion);
        assert!(parse_succeeded(&d) && d.format_ok());
        // Cut inside the controls: fewer than N values, no closing tag.
        let cut = &rec.completion[..rec.completion.len() - 30];
        let d = decode(task.system(), cut);
        assert!(!parse_succeeded(&d) && !d.format_ok());
        // Reasoning alone: nothing to read, zero control.
        let d = decode(task.system(), "<REASONING>push left</REASONING>");
        assert!(d.fallback && !parse_succeeded(&d));
    }
}
