//! Packing a micro-batch of [`Example`]s into one row sequence without padding, the shared
//! system prompt once, with the (row, target) pair and loss weight of every scored token.

use llmctrl_lm::PackedBatch;

use crate::example::{Example, Role};

/// A micro-batch as the training pass takes it: the examples packed without padding, and
/// the (row, target) pairs of the loss, one per completion token (EOS included), each scored
/// from the row of the token before it.
pub fn pack(examples: &[&Example]) -> (PackedBatch, Vec<(usize, u32)>) {
    let (batch, scored, _) = pack_weighted(examples, 1.0);
    (batch, scored)
}

/// The fewest shared tokens worth packing once.
const MIN_SHARED: usize = 16;

/// The prompt tokens that the examples of a micro-batch starting like its longest prompt
/// share (the system prompt and the fixed start of the user prompt), at most each one's
/// prompt less a token, and which examples share them. Examples that start otherwise (a
/// pretraining example with the user prompt alone) are packed on their own. (0, none) when
/// fewer than two examples share at least 16 tokens.
fn shared_prefix(examples: &[&Example]) -> (usize, Vec<bool>) {
    let none = (0, vec![false; examples.len()]);
    let Some(reference) = examples.iter().max_by_key(|e| e.prompt_len) else {
        return none;
    };
    // Keep at least one prompt token of each example outside the prefix, so that the first
    // scored token is predicted from a row of the example's own.
    let common: Vec<usize> = examples
        .iter()
        .map(|e| {
            let same = reference
                .ids
                .iter()
                .zip(&e.ids)
                .take_while(|(a, b)| a == b)
                .count();
            same.min(e.prompt_len.saturating_sub(1))
        })
        .collect();
    let member: Vec<bool> = common.iter().map(|&c| c >= MIN_SHARED).collect();
    if member.iter().filter(|&&m| m).count() < 2 {
        return none;
    }
    let n = common
        .iter()
        .zip(&member)
        .filter(|(_, &m)| m)
        .map(|(&c, _)| c)
        .min()
        .unwrap_or(0);
    (n, member)
}

/// [`pack`] with each scored token's loss weight: `control_weight` for the plan line and
/// the controls, 1 for the rest of the completion. The prompt tokens that all examples share
/// (the system prompt) are packed once and the examples continue them: causal attention
/// makes this the same computation as one copy per example, at a fraction of the cost.
pub fn pack_weighted(
    examples: &[&Example],
    control_weight: f64,
) -> (PackedBatch, Vec<(usize, u32)>, Vec<f64>) {
    let mut batch = PackedBatch::new();
    let mut scored = Vec::new();
    let mut weights = Vec::new();
    let (shared, member) = shared_prefix(examples);
    let first = member.iter().position(|&m| m);
    let prefix = first.map(|i| batch.push(&examples[i].ids[..shared]));
    for (e, &m) in examples.iter().zip(&member) {
        let (start, skip) = match prefix {
            Some(p) if m => (
                batch
                    .push_continuation(p, &e.ids[shared..])
                    .expect("the prefix row was pushed above"),
                shared,
            ),
            _ => (batch.push(&e.ids), 0),
        };
        for j in e.prompt_len.max(1)..e.ids.len() {
            let w = match e.role(j) {
                Role::Context => continue,
                Role::Text => 1.0,
                Role::Answer => control_weight,
            } * e.scale(j);
            // Row of token j − 1, the one that predicts token j (never in the prefix).
            scored.push((start + j - 1 - skip, e.ids[j]));
            weights.push(w);
        }
    }
    (batch, scored, weights)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use llmctrl_lm::Model;

    fn fixture_model() -> Model {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../lm/tests/fixtures/qwen3");
        llmctrl_lm::weights::load_hf_model(&dir, &Device::Cpu).unwrap()
    }

    /// The log-probabilities of a packed batch equal those of one row per example.
    fn assert_scores_as_separate_copies(
        model: &Model,
        refs: &[&Example],
        packed: &PackedBatch,
        scored: &[(usize, u32)],
    ) {
        let mut separate = PackedBatch::new();
        let mut scored_sep = Vec::new();
        for e in refs {
            let start = separate.push(&e.ids);
            for j in e.prompt_len..e.ids.len() {
                scored_sep.push((start + j - 1, e.ids[j]));
            }
        }
        let (a, _) = model
            .token_logprobs(packed, scored, 1.0, None, false)
            .unwrap();
        let (b, _) = model
            .token_logprobs(&separate, &scored_sep, 1.0, None, false)
            .unwrap();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }

    /// A token's loss weight is its role's weight times its scale; an example without scales
    /// weighs as before, and context tokens stay out whatever their scale.
    #[test]
    fn scales_multiply_the_role_weights() {
        let plain = Example::from_segments(
            vec![5, 6],
            vec![(vec![7, 8], Role::Text), (vec![9, 10], Role::Answer)],
            0,
        );
        let (_, _, w) = pack_weighted(&[&plain], 3.0);
        assert_eq!(w, [1.0, 1.0, 3.0, 3.0, 3.0]);
        let scaled = Example::from_segments(
            vec![5, 6],
            vec![
                (vec![7], Role::Context),
                (vec![8], Role::Text),
                (vec![9, 10], Role::Answer),
            ],
            0,
        )
        .with_scales(vec![4.0, 2.0, 0.25, 4.0, 1.0]);
        let (_, scored, w) = pack_weighted(&[&scaled], 3.0);
        assert_eq!(scored.len(), 4, "the context token is not scored");
        assert_eq!(w, [2.0, 0.75, 12.0, 3.0]);
    }

    /// Three examples whose prompts start with the same 20 tokens (a system prompt), each
    /// with a prompt and a completion of its own after it.
    fn prefixed_examples(v: u32) -> Vec<Example> {
        let prefix: Vec<u32> = (0..20u32).map(|t| (t * 7 + 1) % v).collect();
        (0..3u32)
            .map(|r| {
                let mut prompt = prefix.clone();
                prompt.extend((0..3 + r).map(|t| (t * 5 + r * 11 + 2) % v));
                let completion: Vec<u32> = (0..6 + r).map(|t| (t * 3 + r + 4) % v).collect();
                Example::new(prompt, completion, Some(2), 0)
            })
            .collect()
    }

    /// Packing the shared prompt once gives every scored token the log-probability it has
    /// when each example carries its own copy of the prompt.
    #[test]
    fn a_shared_prompt_packed_once_scores_as_separate_copies() {
        let model = fixture_model();
        let v = model.cfg.vocab_size as u32;
        let examples = prefixed_examples(v);
        let refs: Vec<&Example> = examples.iter().collect();
        assert_eq!(shared_prefix(&refs), (20, vec![true; 3]));
        let (shared, scored, weights) = pack_weighted(&refs, 3.0);
        assert_scores_as_separate_copies(&model, &refs, &shared, &scored);
        // The weights: 1 for text, 3 for the answer's tokens (EOS included).
        let expect: Vec<f64> = refs
            .iter()
            .flat_map(|e| {
                (e.prompt_len..e.ids.len()).map(|j| match e.role(j) {
                    Role::Answer => 3.0,
                    _ => 1.0,
                })
            })
            .collect();
        assert_eq!(weights, expect);
    }

    /// An example that starts otherwise (a user prompt alone) is packed on its own, and the
    /// others still share their prefix: the scores equal one copy per example.
    #[test]
    fn examples_outside_the_shared_prompt_are_packed_alone() {
        let model = fixture_model();
        let v = model.cfg.vocab_size as u32;
        let mut examples = prefixed_examples(v);
        let alone: Vec<u32> = (0..5u32).map(|t| (t * 13 + 3) % v).collect();
        examples.insert(1, Example::new(alone, vec![5, 6, 7], None, 0));
        let refs: Vec<&Example> = examples.iter().collect();
        assert_eq!(shared_prefix(&refs), (20, vec![true, false, true, true]));
        let (packed, scored, _) = pack_weighted(&refs, 1.0);
        assert_scores_as_separate_copies(&model, &refs, &packed, &scored);
    }
}
