//! A tokenised training example: prompt ids, completion ids and the role of each completion
//! token in the loss (text, answer, read-only context), and the tokenisation of a
//! completion into those roles. SFT's demonstrations and pretraining's corpus both become
//! [`Example`]s.

use crate::policy::Policy;
use crate::step::TrainError;

/// How a completion token counts in the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Reasoning text: weight 1.
    Text,
    /// The plan line and the controls (the part that carries the answer): `control_weight`.
    Answer,
    /// Read, not predicted: no loss (a pretraining example's reasoning, kept only so that the
    /// controls learn to find the plan line across it).
    Context,
}

/// One tokenised demonstration.
#[derive(Debug, Clone)]
pub struct Example {
    pub ids: Vec<u32>,
    /// Tokens of the prompt (not in the loss).
    pub prompt_len: usize,
    /// The role of each token after the prompt, EOS included (`ids.len() - prompt_len`).
    pub roles: Vec<Role>,
    /// A factor on each scored token's role weight, one per token after the prompt (empty:
    /// all 1). Pretraining's value weights put it on the digits whose errors move the
    /// final state most.
    pub scales: Vec<f32>,
}

impl Example {
    /// A prompt and a completion, tokenised apart and joined, then EOS. With `control_at`,
    /// the completion's tokens from there on (and EOS) are [`Role::Answer`], the rest text.
    pub fn new(
        prompt: Vec<u32>,
        completion: Vec<u32>,
        control_at: Option<usize>,
        eos: u32,
    ) -> Self {
        let n = completion.len();
        let at = control_at.map_or(n + 1, |c| c.min(n));
        let roles = (0..=n)
            .map(|j| if j >= at { Role::Answer } else { Role::Text })
            .collect();
        Self::from_parts(prompt, vec![(completion, Role::Text)], roles, eos)
    }

    /// A prompt and completion segments, each with one role; EOS takes the last one's.
    pub fn from_segments(prompt: Vec<u32>, segments: Segments, eos: u32) -> Self {
        let mut roles: Vec<Role> = segments
            .iter()
            .flat_map(|(ids, r)| std::iter::repeat_n(*r, ids.len()))
            .collect();
        roles.push(segments.last().map_or(Role::Text, |(_, r)| *r));
        Self::from_parts(prompt, segments, roles, eos)
    }

    fn from_parts(prompt: Vec<u32>, segments: Segments, roles: Vec<Role>, eos: u32) -> Self {
        let prompt_len = prompt.len();
        let mut ids = prompt;
        for (seg, _) in segments {
            ids.extend(seg);
        }
        ids.push(eos);
        debug_assert_eq!(roles.len(), ids.len() - prompt_len);
        Self {
            ids,
            prompt_len,
            roles,
            scales: Vec::new(),
        }
    }

    /// The example with `scales` (one per token after the prompt) on its role weights.
    pub fn with_scales(mut self, scales: Vec<f32>) -> Self {
        debug_assert_eq!(scales.len(), self.roles.len());
        self.scales = scales;
        self
    }

    /// The factor on token `j`'s role weight.
    pub fn scale(&self, j: usize) -> f64 {
        j.checked_sub(self.prompt_len)
            .and_then(|i| self.scales.get(i))
            .map_or(1.0, |&s| s as f64)
    }

    /// The role of token `j` of `ids` (prompt tokens are [`Role::Context`]).
    pub fn role(&self, j: usize) -> Role {
        if j < self.prompt_len {
            Role::Context
        } else {
            self.roles[j - self.prompt_len]
        }
    }
}

/// The line that opens the weighted part of a completion: the plan line.
const PLAN_LINE: &str = "\nPlan: ";
/// The line after the reasoning, from which the rest of a completion is weighted again.
const REASONING_END: &str = "\n</REASONING>";

/// A completion's tokens, piece by piece, each piece with its role.
pub type Segments = Vec<(Vec<u32>, Role)>;

/// Tokenises `text` cut into `pieces` (byte ranges ending just after a newline), each with its
/// role. The pieces' tokens must join to the whole text's (they do for the byte-level BPE,
/// which never merges across a newline); where they do not, `None`.
pub fn segment_ids(
    policy: &Policy,
    text: &str,
    pieces: &[(std::ops::Range<usize>, Role)],
) -> Result<Option<Segments>, TrainError> {
    let enc = |t: &str| {
        policy
            .tok
            .encode(t)
            .map_err(|e| TrainError::Policy(e.into()))
    };
    let whole = enc(text)?;
    let mut out = Vec::with_capacity(pieces.len());
    let mut joined = Vec::with_capacity(whole.len());
    for (range, role) in pieces {
        let ids = enc(&text[range.clone()])?;
        joined.extend_from_slice(&ids);
        out.push((ids, *role));
    }
    Ok((joined == whole).then_some(out))
}

/// Tokenises a completion into its roles: the plan line (wherever it stands) and everything
/// from the end of the reasoning on are [`Role::Answer`], the rest reasoning text. A
/// completion without a plan line is all text, and so is one whose pieces do not tokenise
/// as the whole.
pub fn completion_segments(policy: &Policy, completion: &str) -> Result<Segments, TrainError> {
    let all_text = |policy: &Policy| -> Result<Segments, TrainError> {
        let ids = policy
            .tok
            .encode(completion)
            .map_err(|e| TrainError::Policy(e.into()))?;
        Ok(vec![(ids, Role::Text)])
    };
    let Some(p) = completion.find(PLAN_LINE).map(|i| i + 1) else {
        return all_text(policy);
    };
    let plan_end = completion[p..]
        .find('\n')
        .map_or(completion.len(), |i| p + i + 1);
    let end = completion[plan_end.saturating_sub(1)..]
        .find(REASONING_END)
        .map_or(plan_end, |i| plan_end - 1 + i + 1)
        .max(plan_end);
    let n = completion.len();
    let pieces = [
        (0..p, Role::Text),
        (p..plan_end, Role::Answer),
        (plan_end..end, Role::Text),
        (end..n, Role::Answer),
    ];
    let pieces: Vec<_> = pieces.into_iter().filter(|(r, _)| !r.is_empty()).collect();
    match segment_ids(policy, completion, &pieces)? {
        Some(s) => Ok(s),
        None => all_text(policy),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The plan line (first, as the reasoning now writes it, or last, as older datasets do)
    /// and everything from `</REASONING>` on are the answer; the rest is text; the pieces'
    /// tokens are the whole completion's.
    #[test]
    fn the_plan_line_and_the_controls_are_the_answer_wherever_the_plan_stands() {
        let first = "<REASONING>\nPlan: optimal from position x=0.302 m.\nWe start here.\nMore text.\n</REASONING>\n<CONTROLS>\n0.100, -0.200\n</CONTROLS>";
        let last = "<REASONING>\nWe start here.\nPlan: optimal from position x=0.302 m.\n</REASONING>\n<CONTROLS>\n0.100, -0.200\n</CONTROLS>";
        let spec = llmctrl_lm::TinySpec {
            hidden_size: 16,
            intermediate_size: 32,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 8,
            vocab_size: 300,
            max_position_embeddings: 256,
        };
        let corpus = vec![first.to_string(), last.to_string()];
        let policy = Policy::tiny_with(&corpus, &spec, 0, &Device::Cpu).unwrap();
        let decode = |ids: &[u32]| policy.tok.decode(ids).unwrap();
        for (text, plan_piece) in [(first, 1), (last, 1)] {
            let segments = completion_segments(&policy, text).unwrap();
            let joined: Vec<u32> = segments.iter().flat_map(|(ids, _)| ids.clone()).collect();
            assert_eq!(joined, policy.tok.encode(text).unwrap());
            let roles: Vec<Role> = segments.iter().map(|(_, r)| *r).collect();
            let plan = decode(&segments[plan_piece].0);
            assert_eq!(plan, "Plan: optimal from position x=0.302 m.\n", "{text}");
            assert_eq!(segments[plan_piece].1, Role::Answer);
            let tail = decode(&segments.last().unwrap().0);
            assert!(tail.starts_with("</REASONING>\n<CONTROLS>"), "{tail}");
            assert_eq!(*roles.last().unwrap(), Role::Answer);
            assert!(roles[..plan_piece].iter().all(|r| *r == Role::Text));
        }
        // No plan line: all text, nothing weighted.
        let plain = completion_segments(&policy, "<REASONING>\nno plan\n</REASONING>").unwrap();
        assert!(plain.iter().all(|(_, r)| *r == Role::Text));
    }
}
