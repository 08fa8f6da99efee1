//! The compact corpus (`llmctrl_tasks::corpus`) tokenised into [`Example`]s: the forms
//! pretraining trains on and SFT replays (prompt kinds, reasoning fillers, scrambled digits,
//! value weights).

use llmctrl_tasks::CompactExample;

use crate::example::{segment_ids, Example, Role};
use crate::policy::Policy;
use crate::step::{mix_seed, unit_draw, TrainError};
use crate::value_weights::{profile_of, segment_scales, ValueProfiles};

/// Where the scored part of a compact answer starts: after the plan line's first word. The
/// `<REASONING>` tag and `Plan:` go with the prompt, so the corpus never teaches that a
/// reasoning starts with the plan line: scored, it did (SFT with replay answered with the
/// plan line alone, 98 tokens). Scoring from `Plan:` on was not enough, since the last prompt
/// token's row predicts the first scored token, `Plan` itself.
const SCORED_AFTER: &str = "Plan:";

/// What a tokenised corpus is for: pretraining scores the whole compact answer; SFT's
/// replay leaves the step from the plan line to `</REASONING>` out of the loss, because in a
/// demonstration the reasoning goes on after its plan line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CorpusUse {
    Pretrain,
    Replay,
}

/// How [`tokenize_corpus`] writes a corpus.
#[derive(Debug, Clone, PartialEq)]
pub struct CorpusForm {
    pub usage: CorpusUse,
    /// Every other example with the user prompt alone.
    pub user_only: bool,
    /// Every this many examples with a reasoning between the plan line and the controls.
    pub reasoning_every: usize,
    /// Share of the others with no prompt (`PretrainConfig::bare_share`).
    pub bare_share: f64,
    /// With a sensitivity per control value
    /// ([`sensitivity_profile`](crate::value_weights::sensitivity_profile)), the control digits
    /// are weighted by what an error in each costs at the end of the horizon
    /// ([`value_scales`](crate::value_weights::value_scales)).
    /// One profile per system (`value_weights::sensitivity_profiles`).
    pub value_profiles: Option<ValueProfiles>,
    pub seed: u64,
}

impl CorpusForm {
    /// The compact answers behind their full prompts, nothing else.
    pub fn plain(usage: CorpusUse, seed: u64) -> Self {
        Self {
            usage,
            user_only: false,
            reasoning_every: 0,
            bare_share: 0.0,
            value_profiles: None,
            seed,
        }
    }
}

/// Tokenises corpus examples: the prompt as SFT tokenises a demonstration's, with the
/// answer's opening tag and `Plan:`, then the plan line and the controls, which are in the
/// loss. Every other example carries the user prompt alone (`user_only`): behind the
/// 250-token system prompt alone, the copy of the state into the plan line was not found in
/// 200 steps, and learned without it, it did not carry over to the full prompt. The mix
/// learns it on the short form and keeps it on the long one.
///
/// With `reasoning_every` = k > 0, every k-th example (full prompt) carries, between its plan
/// line and its controls, the first lines of an optimal demonstration's reasoning (a random
/// number of them, all to none: seeded by `seed` and the index), read but not scored. The
/// controls then learn to find the plan line's start at every distance an answer puts
/// between them, not only right before them.
pub fn tokenize_corpus(
    policy: &Policy,
    corpus: &[CompactExample],
    form: &CorpusForm,
) -> Result<Vec<Example>, TrainError> {
    corpus
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let long = form.reasoning_every > 0 && i % form.reasoning_every == 0;
            let draw = unit_draw(form.seed, i as u64, 13);
            let bare = !long && draw < form.bare_share;
            let prompt = if form.user_only && !long && i % 2 == 1 {
                &c.user_prompt
            } else {
                &c.prompt
            };
            let enc = |t: &str| {
                policy
                    .tok
                    .encode(t)
                    .map_err(|e| TrainError::Policy(e.into()))
            };
            let (head, answer) = split_answer(&c.completion);
            let mut ids = if bare {
                Vec::new()
            } else {
                policy.prompt_ids(prompt)?
            };
            ids.extend(enc(head)?);
            // Pretraining reads a random number of the reasoning's lines, as written; SFT's
            // replay reads the whole reasoning in half its draws, with its digits scrambled
            // (rows 20-25 of docs/control-quality.md: the scrambled form cost pretraining's
            // map, 0.128 against 0.056, and kept SFT's controls on the plan line).
            let filler = if long {
                let k = mix_seed(form.seed, i as u64, 11);
                match form.usage {
                    CorpusUse::Pretrain => {
                        reasoning_prefix(&c.long_completion, k, false).to_string()
                    }
                    CorpusUse::Replay => scramble_digits(
                        reasoning_prefix(&c.long_completion, k, true),
                        mix_seed(form.seed, i as u64, 17),
                    ),
                }
            } else {
                String::new()
            };
            let mut pieces = answer_pieces(answer, &filler, form.usage);
            if bare {
                // With no prompt the plan line's start cannot be predicted, only read.
                pieces[0].1 = Role::Context;
            }
            let text: String = pieces.iter().map(|(t, _)| *t).collect();
            let mut ranges = Vec::with_capacity(pieces.len());
            let mut at = 0;
            for (t, role) in &pieces {
                ranges.push((at..at + t.len(), *role));
                at += t.len();
            }
            match segment_ids(policy, &text, &ranges)? {
                Some(segments) => {
                    let scales = match &form.value_profiles {
                        Some(profiles) => Some(segment_scales(
                            policy,
                            &segments,
                            profile_of(profiles, c.system)?,
                        )?),
                        None => None,
                    };
                    let e = Example::from_segments(ids, segments, policy.eos());
                    Ok(match scales {
                        Some(s) => e.with_scales(s),
                        None => e,
                    })
                }
                None => Ok(Example::new(ids, enc(answer)?, Some(0), policy.eos())),
            }
        })
        .collect()
}

/// The pieces of a compact answer after `Plan:` (` optimal from … .\n</REASONING>\n<CONTROLS>\n
/// 0.1, …\n</CONTROLS>`) with `filler` after the plan line, and the role of each.
fn answer_pieces<'a>(answer: &'a str, filler: &'a str, usage: CorpusUse) -> Vec<(&'a str, Role)> {
    let plan_end = answer.find('\n').map_or(answer.len(), |i| i + 1);
    let controls = answer
        .find(CONTROLS_OPEN)
        .map_or(plan_end, |i| i + CONTROLS_OPEN.len())
        .max(plan_end);
    let (plan, rest) = answer.split_at(plan_end);
    let (transition, values) = rest.split_at(controls - plan_end);
    let step = match (usage, filler.is_empty()) {
        (CorpusUse::Pretrain, true) => Role::Answer,
        _ => Role::Context,
    };
    let mut pieces = vec![(plan, Role::Answer)];
    if !filler.is_empty() {
        pieces.push((filler, Role::Context));
    }
    pieces.push((transition, step));
    pieces.push((values, Role::Answer));
    pieces.retain(|(t, _)| !t.is_empty());
    pieces
}

const CONTROLS_OPEN: &str = "<CONTROLS>\n";
/// `text` with every digit replaced by a random one (seeded), signs, points and words kept.
///
/// A reasoning's numbers (distances, predicted states, the effort, the cost) all follow from
/// the controls in a demonstration, so controls trained behind them learn to read them. A
/// model writes them wrong, and its controls followed its own wrong numbers (row 23 of
/// docs/control-quality.md: right plan line, controls −1.000, −0.000, …). Behind scrambled
/// numbers, the plan line is the one thing the controls can read.
fn scramble_digits(text: &str, seed: u64) -> String {
    let mut state = seed;
    text.chars()
        .map(|ch| {
            if ch.is_ascii_digit() {
                state = mix_seed(state, 1, 19);
                char::from(b'0' + (state % 10) as u8)
            } else {
                ch
            }
        })
        .collect()
}

/// The first lines of the reasoning after the plan line of `long` (a whole optimal answer
/// that opens with its plan line): as many as `k` picks from none to all, or, with
/// `whole_half`, all of them for half the draws (the distance of a whole answer).
fn reasoning_prefix(long: &str, k: u64, whole_half: bool) -> &str {
    let Some(start) = long
        .find('\n')
        .and_then(|a| long[a + 1..].find('\n').map(|b| a + 1 + b + 1))
    else {
        return "";
    };
    let end = long.find("</REASONING>").unwrap_or(start).max(start);
    let body = &long[start..end];
    let cuts: Vec<usize> = std::iter::once(0)
        .chain(body.match_indices('\n').map(|(i, _)| i + 1))
        .collect();
    let take = if whole_half && (k >> 32) & 1 == 1 {
        body.len()
    } else {
        cuts[(k % cuts.len() as u64) as usize]
    };
    &body[..take]
}

/// The answer's opening (up to and with the plan line's `Plan:`) and the scored rest.
pub(crate) fn split_answer(completion: &str) -> (&str, &str) {
    let at = completion
        .find(SCORED_AFTER)
        .map_or(0, |i| i + SCORED_AFTER.len());
    completion.split_at(at)
}
#[cfg(test)]
mod tests {
    use super::*;

    /// Nothing before the plan line's numbers is scored: not the opening tag, and not the
    /// word `Plan`, which the row of the opening tag would learn to predict.
    #[test]
    fn the_scored_answer_starts_inside_the_plan_line() {
        let text = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\n</REASONING>\n<CONTROLS>\n0.1\n</CONTROLS>";
        let (head, scored) = split_answer(text);
        assert_eq!(head, "<REASONING>\nPlan:");
        assert!(scored.starts_with(" optimal from [x=0.1"));
        assert_eq!(format!("{head}{scored}"), text);
    }

    const LONG: &str = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\nWe start here.\nA second line.\n</REASONING>\n<CONTROLS>\n0.1, 0.2\n</CONTROLS>";

    /// The filler is whole lines of the reasoning after the plan line: none, some or all.
    #[test]
    fn the_reasoning_prefix_is_whole_lines_after_the_plan_line() {
        let picks: Vec<&str> = (0..3).map(|k| reasoning_prefix(LONG, k, true)).collect();
        assert_eq!(
            picks,
            ["", "We start here.\n", "We start here.\nA second line.\n"]
        );
        assert_eq!(reasoning_prefix(LONG, 3, true), "");
        let whole = "We start here.\nA second line.\n";
        assert_eq!(reasoning_prefix(LONG, 1 << 32, true), whole);
        // Without whole_half, 2^32 picks as any k does: 2^32 mod 3 = 1 line.
        assert_eq!(reasoning_prefix(LONG, 1 << 32, false), "We start here.\n");
        assert_eq!(reasoning_prefix("no lines", 1, true), "");
    }

    /// Pieces join back to a whole answer; only the plan line and the control values are
    /// scored once a reasoning or SFT's replay sits between them.
    #[test]
    fn pieces_score_the_plan_line_and_the_controls() {
        let compact = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\n</REASONING>\n<CONTROLS>\n0.1, 0.2\n</CONTROLS>";
        let (head, answer) = split_answer(compact);
        let filler = reasoning_prefix(LONG, 2, false);
        let long = answer_pieces(answer, filler, CorpusUse::Pretrain);
        let text: String = long.iter().map(|(t, _)| *t).collect();
        assert_eq!(format!("{head}{text}"), LONG);
        let roles: Vec<Role> = long.iter().map(|(_, r)| *r).collect();
        assert_eq!(
            roles,
            [Role::Answer, Role::Context, Role::Context, Role::Answer]
        );
        assert_eq!(long[3].0, "0.1, 0.2\n</CONTROLS>");
        let plain = answer_pieces(answer, "", CorpusUse::Pretrain);
        assert!(plain.iter().all(|(_, r)| *r == Role::Answer));
        let replay = answer_pieces(answer, "", CorpusUse::Replay);
        let roles: Vec<Role> = replay.iter().map(|(_, r)| *r).collect();
        assert_eq!(roles, [Role::Answer, Role::Context, Role::Answer]);
        assert_eq!(replay[1].0, "</REASONING>\n<CONTROLS>\n");
    }

    /// Scrambling keeps everything but the digits, and is reproducible.
    #[test]
    fn scrambled_text_keeps_its_shape() {
        let text = "x = -0.168, v = 0.010 after 5 steps; cost 2.420.\n";
        let a = scramble_digits(text, 3);
        assert_eq!(a, scramble_digits(text, 3));
        assert_ne!(a, text);
        assert_eq!(a.len(), text.len());
        for (x, y) in a.chars().zip(text.chars()) {
            assert_eq!(x.is_ascii_digit(), y.is_ascii_digit());
            if !y.is_ascii_digit() {
                assert_eq!(x, y);
            }
        }
    }
}
