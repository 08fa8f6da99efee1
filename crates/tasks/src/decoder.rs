//! The action decoder: from a model's free text to N admissible controls and a typed list of
//! everything that was wrong with the text (DESIGN.md §5). It never panics, whatever the text.

use std::sync::OnceLock;

use llmctrl_control::system::System;
use regex::Regex;
use serde::{Deserialize, Serialize};

/// The four tags of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Tag {
    #[serde(rename = "<REASONING>")]
    ReasoningOpen,
    #[serde(rename = "</REASONING>")]
    ReasoningClose,
    #[serde(rename = "<CONTROLS>")]
    ControlsOpen,
    #[serde(rename = "</CONTROLS>")]
    ControlsClose,
}

impl Tag {
    pub fn text(self) -> &'static str {
        match self {
            Tag::ReasoningOpen => "<REASONING>",
            Tag::ReasoningClose => "</REASONING>",
            Tag::ControlsOpen => "<CONTROLS>",
            Tag::ControlsClose => "</CONTROLS>",
        }
    }
}

/// One thing wrong with an answer. Steps and indices count from 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "defect", rename_all = "snake_case")]
pub enum Defect {
    /// A protocol tag is absent.
    MissingTag { tag: Tag },
    /// The reasoning section is present but holds no text.
    EmptyReasoning,
    /// The reasoning's length is outside the protocol's 150–250 words.
    ReasoningLength { words: usize },
    /// No number could be read as a control: the safe fallback (zero control) is used.
    NoControls,
    /// The number of control steps differs from N: extra steps are dropped, missing steps are
    /// filled with zero control.
    WrongCount { expected: usize, got: usize },
    /// A vector has the wrong number of components: missing ones are zero, extra ones dropped.
    WrongDimension {
        step: usize,
        expected: usize,
        got: usize,
    },
    /// A multi-input system's controls were written without `[…]` brackets.
    MissingBrackets,
    /// Numbers outside any bracketed vector in a multi-input answer (ignored).
    StrayValues { count: usize },
    /// Text in the controls section that is not a number (ignored).
    NonNumeric { text: String },
    /// A value that is NaN or infinite (replaced by zero control).
    NonFinite { step: usize, index: usize },
    /// A value outside its bound, clipped to it.
    Clipped {
        step: usize,
        index: usize,
        value: f64,
        clipped: f64,
    },
    /// An angle outside its interval, wrapped into it. Not a fault: angles are periodic.
    Wrapped {
        step: usize,
        index: usize,
        value: f64,
        wrapped: f64,
    },
    /// Non-blank text outside the two tagged sections.
    ExtraText { chars: usize },
}

impl Defect {
    /// What the defect costs in R_format (DESIGN.md §6). Bounded per defect, so a wild answer
    /// is penalised in proportion to how wrong it is without a cliff.
    pub fn format_penalty(&self) -> f64 {
        match self {
            Defect::MissingTag { .. } => 0.25,
            Defect::EmptyReasoning => 0.25,
            // Up to the empty reasoning's penalty for a one-word reasoning; a long one costs
            // less (it still explains), up to 0.1 at twice the maximum.
            Defect::ReasoningLength { words } => {
                if *words < crate::reasoning::MIN_WORDS {
                    let min = crate::reasoning::MIN_WORDS as f64;
                    0.25 * (min - *words as f64) / min
                } else {
                    let max = crate::reasoning::MAX_WORDS as f64;
                    0.1 * ((*words as f64 - max) / max).min(1.0)
                }
            }
            Defect::NoControls => 1.0,
            Defect::WrongCount { expected, got } => {
                let off = (*got as f64 - *expected as f64).abs() / (*expected).max(1) as f64;
                0.5 * off.min(2.0)
            }
            Defect::WrongDimension { .. } => 0.05,
            Defect::MissingBrackets => 0.1,
            Defect::StrayValues { .. } => 0.05,
            Defect::NonNumeric { .. } => 0.05,
            Defect::NonFinite { .. } => 0.1,
            // Clipping is priced by R_constraint, wrapping is not a fault.
            Defect::Clipped { .. } | Defect::Wrapped { .. } => 0.0,
            Defect::ExtraText { chars } => 0.1 * (*chars as f64 / 40.0).min(1.0),
        }
    }

    /// Whether the defect breaks the format (as opposed to clipping or wrapping a value).
    pub fn is_format_fault(&self) -> bool {
        !matches!(self, Defect::Clipped { .. } | Defect::Wrapped { .. })
    }
}

impl std::fmt::Display for Defect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Defect::MissingTag { tag } => write!(f, "missing tag {}", tag.text()),
            Defect::EmptyReasoning => write!(f, "the reasoning section is empty"),
            Defect::ReasoningLength { words } => write!(
                f,
                "the reasoning has {words} words; the protocol asks for {}-{}",
                crate::reasoning::MIN_WORDS,
                crate::reasoning::MAX_WORDS
            ),
            Defect::NoControls => write!(f, "no control values found: using zero control"),
            Defect::WrongCount { expected, got } => {
                write!(f, "expected {expected} control steps, found {got}")
            }
            Defect::WrongDimension {
                step,
                expected,
                got,
            } => write!(
                f,
                "step {step}: expected {expected} components, found {got}"
            ),
            Defect::MissingBrackets => write!(f, "control vectors are not in [...] brackets"),
            Defect::StrayValues { count } => {
                write!(f, "{count} values outside any [...] vector were ignored")
            }
            Defect::NonNumeric { text } => write!(f, "not a number: {text:?}"),
            Defect::NonFinite { step, index } => {
                write!(f, "step {step}, component {index}: not finite, set to zero")
            }
            Defect::Clipped {
                step,
                index,
                value,
                clipped,
            } => write!(
                f,
                "step {step}, component {index}: {value} is out of bounds, clipped to {clipped}"
            ),
            Defect::Wrapped {
                step,
                index,
                value,
                wrapped,
            } => write!(
                f,
                "step {step}, component {index}: angle {value} wrapped to {wrapped}"
            ),
            Defect::ExtraText { chars } => {
                write!(f, "{chars} characters of text outside the tagged sections")
            }
        }
    }
}

/// What the decoder made of an answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decoded {
    /// Row-major N × m, every value admissible (clipped, or wrapped for angles).
    pub controls: Vec<f64>,
    /// The reasoning text, when the section was found.
    pub reasoning: Option<String>,
    pub defects: Vec<Defect>,
    /// True when nothing could be read and the controls are the safe zero-control fallback.
    pub fallback: bool,
}

impl Decoded {
    /// Whether the answer follows the protocol (clipping and wrapping aside).
    pub fn format_ok(&self) -> bool {
        !self.fallback && self.defects.iter().all(|d| !d.is_format_fault())
    }

    /// Sum of the format penalties of all defects.
    pub fn format_penalty(&self) -> f64 {
        self.defects.iter().map(Defect::format_penalty).sum()
    }
}

/// The safe control of each channel: zero, brought into its interval.
pub fn zero_control(sys: &dyn System) -> Vec<f64> {
    let one: Vec<f64> = sys.controls().iter().map(|c| c.admit(0.0)).collect();
    one.repeat(sys.steps())
}

fn tag_regex() -> &'static Regex {
    static RE: OnceLock<Regex> = OnceLock::new();
    RE.get_or_init(|| {
        Regex::new(r"(?i)<\s*(/?)\s*(reasoning|controls)\s*>").expect("the tag pattern is valid")
    })
}

fn token_regex() -> &'static Regex {
    static RE: OnceLock<Regex> = OnceLock::new();
    RE.get_or_init(|| {
        Regex::new(
            r"(?i)[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?|[+-]?(?:nan|inf(?:inity)?)\b|\[|\]",
        )
        .expect("the token pattern is valid")
    })
}

/// Where each tag first occurs (byte span), in order of the protocol.
struct TagSpans {
    spans: [Option<(usize, usize)>; 4],
}

fn find_tags(text: &str) -> TagSpans {
    let mut spans = [None; 4];
    for c in tag_regex().captures_iter(text) {
        let whole = c.get(0).expect("group 0 always exists");
        let close = c.get(1).is_some_and(|g| !g.as_str().is_empty());
        let controls = c
            .get(2)
            .is_some_and(|g| g.as_str().eq_ignore_ascii_case("controls"));
        let idx = match (controls, close) {
            (false, false) => 0,
            (false, true) => 1,
            (true, false) => 2,
            (true, true) => 3,
        };
        let span = (whole.start(), whole.end());
        // The first opening tag wins; a closing tag counts only after its opening tag.
        let after_open = idx % 2 == 0 || spans[idx - 1].is_none_or(|(_, e)| span.0 >= e);
        if spans[idx].is_none() && after_open {
            spans[idx] = Some(span);
        }
    }
    TagSpans { spans }
}

/// One token of the controls section.
enum Token {
    Number(f64),
    Open,
    Close,
}

fn tokenize(region: &str, defects: &mut Vec<Defect>) -> Vec<Token> {
    let mut tokens = Vec::new();
    let mut last = 0;
    let mut non_numeric = 0usize;
    let mut note_gap = |gap: &str, defects: &mut Vec<Defect>| {
        let junk = gap.trim_matches(|c: char| c.is_whitespace() || ",;()".contains(c));
        let junk: String = junk
            .split(|c: char| c.is_whitespace() || ",;".contains(c))
            .filter(|w| !w.is_empty())
            .collect::<Vec<_>>()
            .join(" ");
        if !junk.is_empty() {
            non_numeric += 1;
            // A long tail of junk is one defect per run, reported at most 10 times.
            if non_numeric <= 10 {
                defects.push(Defect::NonNumeric {
                    text: junk.chars().take(40).collect(),
                });
            }
        }
    };
    for m in token_regex().find_iter(region) {
        note_gap(&region[last..m.start()], defects);
        last = m.end();
        let s = m.as_str();
        tokens.push(match s {
            "[" => Token::Open,
            "]" => Token::Close,
            _ => Token::Number(s.parse::<f64>().unwrap_or_else(|_| {
                // "inf"/"nan" spellings the float parser does not take.
                if s.to_ascii_lowercase().contains("nan") {
                    f64::NAN
                } else if s.starts_with('-') {
                    f64::NEG_INFINITY
                } else {
                    f64::INFINITY
                }
            })),
        });
    }
    note_gap(&region[last..], defects);
    tokens
}

/// Groups the tokens into steps of `m` values.
fn group_steps(tokens: &[Token], m: usize, defects: &mut Vec<Defect>) -> Vec<Vec<f64>> {
    let numbers = || {
        tokens.iter().filter_map(|t| match t {
            Token::Number(x) => Some(*x),
            _ => None,
        })
    };
    if m == 1 {
        return numbers().map(|x| vec![x]).collect();
    }
    let has_brackets = tokens.iter().any(|t| matches!(t, Token::Open));
    if !has_brackets {
        let flat: Vec<f64> = numbers().collect();
        if !flat.is_empty() {
            defects.push(Defect::MissingBrackets);
        }
        return flat.chunks(m).map(|c| c.to_vec()).collect();
    }
    let mut steps = Vec::new();
    let mut current: Option<Vec<f64>> = None;
    let mut stray = 0usize;
    for t in tokens {
        match t {
            Token::Open => {
                if let Some(v) = current.take() {
                    steps.push(v);
                }
                current = Some(Vec::new());
            }
            Token::Close => {
                if let Some(v) = current.take() {
                    steps.push(v);
                }
            }
            Token::Number(x) => match current.as_mut() {
                Some(v) => v.push(*x),
                None => stray += 1,
            },
        }
    }
    if let Some(v) = current.take() {
        steps.push(v);
    }
    if stray > 0 {
        defects.push(Defect::StrayValues { count: stray });
    }
    steps.retain(|v| !v.is_empty());
    steps
}

fn count_outside(text: &str, kept: &[(usize, usize)]) -> usize {
    text.char_indices()
        .filter(|(i, c)| !c.is_whitespace() && !kept.iter().any(|&(a, b)| *i >= a && *i < b))
        .count()
}

/// Decodes `text` into controls for `sys`. Never panics; see [`Defect`] for what it reports.
pub fn decode(sys: &dyn System, text: &str) -> Decoded {
    let text = text.replace('\u{2212}', "-");
    let (n, m) = (sys.steps(), sys.control_dim().max(1));
    let mut defects = Vec::new();
    let tags = find_tags(&text);
    let [ro, rc, co, cc] = tags.spans;
    for (span, tag) in tags.spans.iter().zip([
        Tag::ReasoningOpen,
        Tag::ReasoningClose,
        Tag::ControlsOpen,
        Tag::ControlsClose,
    ]) {
        if span.is_none() {
            defects.push(Defect::MissingTag { tag });
        }
    }

    // The reasoning: between its tags, or up to the controls when the closing tag is missing.
    let reasoning_span = match (ro, rc) {
        (Some((_, s)), Some((e, _))) if e >= s => Some((s, e)),
        (Some((_, s)), _) => Some((s, co.map_or(text.len(), |c| c.0.max(s)))),
        (None, Some((e, _))) => Some((0, e)),
        (None, None) => None,
    };
    let reasoning = reasoning_span.map(|(s, e)| text[s..e].trim().to_string());
    match reasoning.as_deref().map(crate::answer::word_count) {
        Some(0) => defects.push(Defect::EmptyReasoning),
        Some(words)
            if !(crate::reasoning::MIN_WORDS..=crate::reasoning::MAX_WORDS).contains(&words) =>
        {
            defects.push(Defect::ReasoningLength { words })
        }
        _ => {}
    }

    // The controls: between their tags; with one tag missing, to the end or from the
    // reasoning; with both missing, whatever follows the reasoning.
    let after_reasoning = rc.map(|r| r.1).or(ro.map(|_| text.len())).unwrap_or(0);
    let controls_span = match (co, cc) {
        (Some((_, s)), Some((e, _))) if e >= s => Some((s, e)),
        (Some((_, s)), _) => Some((s, text.len())),
        (None, Some((e, _))) => Some((after_reasoning.min(e), e)),
        (None, None) if rc.is_some() => Some((after_reasoning, text.len())),
        (None, None) => None,
    };

    let mut kept = Vec::new();
    if let Some((s, e)) = reasoning_span {
        kept.push((ro.map_or(s, |t| t.0), rc.map_or(e, |t| t.1)));
    }
    if let Some((s, e)) = controls_span {
        kept.push((co.map_or(s, |t| t.0), cc.map_or(e, |t| t.1)));
    }
    if reasoning_span.is_some() || controls_span.is_some() {
        let chars = count_outside(&text, &kept);
        if chars > 0 {
            defects.push(Defect::ExtraText { chars });
        }
    }

    let steps = match controls_span {
        Some((s, e)) => {
            let tokens = tokenize(&text[s..e], &mut defects);
            group_steps(&tokens, m, &mut defects)
        }
        None => Vec::new(),
    };
    if steps.is_empty() {
        defects.push(Defect::NoControls);
        return Decoded {
            controls: zero_control(sys),
            reasoning,
            defects,
            fallback: true,
        };
    }
    if steps.len() != n {
        defects.push(Defect::WrongCount {
            expected: n,
            got: steps.len(),
        });
    }

    let zero = zero_control(sys);
    let mut controls = Vec::with_capacity(n * m);
    for step in 0..n {
        let row = steps.get(step);
        if let Some(row) = row {
            if row.len() != m {
                defects.push(Defect::WrongDimension {
                    step,
                    expected: m,
                    got: row.len(),
                });
            }
        }
        for index in 0..m {
            let ch = &sys.controls()[index];
            let safe = zero[step * m + index];
            let Some(&value) = row.and_then(|r| r.get(index)) else {
                controls.push(safe);
                continue;
            };
            if !value.is_finite() {
                defects.push(Defect::NonFinite { step, index });
                controls.push(safe);
                continue;
            }
            let admitted = ch.admit(value);
            if admitted != value {
                defects.push(if ch.periodic {
                    Defect::Wrapped {
                        step,
                        index,
                        value,
                        wrapped: admitted,
                    }
                } else {
                    Defect::Clipped {
                        step,
                        index,
                        value,
                        clipped: admitted,
                    }
                });
            }
            controls.push(admitted);
        }
    }
    Decoded {
        controls,
        reasoning,
        defects,
        fallback: false,
    }
}
