//! The controllers an evaluation compares: the optimal expert (the record's controls), zero
//! control, and language-model policies (a model, optionally with a LoRA adapter, answering the
//! record's prompt).

use std::path::Path;

use llmctrl_lm::generation::SamplingConfig;
use llmctrl_lm::{Model, Tokenizer};
use llmctrl_tasks::prompt;
use serde::{Deserialize, Serialize};

use crate::error::EvalError;

/// What kind of controller a row of the summary is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControllerKind {
    /// The optimal expert's controls stored in the record.
    Expert,
    /// Zero control (the safe fallback; the bottom of the R_lqr scale).
    Zero,
    /// A language model answering the prompt.
    Model,
}

/// How a model policy picks tokens.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Decoding {
    /// The most likely token at every step (the evaluation default: deterministic).
    Greedy,
    /// Sampled with a seeded RNG (same seed, same answers).
    Sampled {
        temperature: f64,
        min_p: f64,
        top_p: f64,
        seed: u64,
    },
}

/// How a record's system and user prompts become the model's input text. Training and
/// evaluation must use the same rendering.
#[derive(Debug, Clone, Copy)]
pub enum PromptStyle {
    /// `system + "\n\n" + user + "\n"`: the record's `prompt` field rendered as the training
    /// stage renders it (`llmctrl_tasks::prompt::render_prompt`).
    Plain,
    /// The tokenizer's ChatML template (system and user turns, then the assistant's turn);
    /// plain when the tokenizer has none.
    Chat,
    /// A renderer given by the caller (e.g. the one the training stage used).
    Custom(fn(&Tokenizer, &str, &str) -> String),
}

/// The model's input text for one problem.
pub fn render_prompt(tok: &Tokenizer, system: &str, user: &str, style: PromptStyle) -> String {
    match style {
        PromptStyle::Plain => plain_prompt(system, user),
        PromptStyle::Chat => tok
            .chat_prompt(Some(system), user)
            .unwrap_or_else(|| plain_prompt(system, user)),
        PromptStyle::Custom(f) => f(tok, system, user),
    }
}

/// The plain rendering: the training stage's text for a record with these prompts.
fn plain_prompt(system: &str, user: &str) -> String {
    prompt::render_prompt(&prompt::prompt_text(system, user))
}

/// A language-model controller.
pub struct ModelPolicy {
    /// The row name in the summary, e.g. `sft` or `grpo`.
    pub name: String,
    /// What was loaded, for the report (`runs/x/sft`, `tiny`, a .gguf path).
    pub source: String,
    pub model: Model,
    pub tokenizer: Tokenizer,
    pub decoding: Decoding,
    pub prompt_style: PromptStyle,
    /// Most new tokens per answer (cut further when the prompt nears the context length).
    pub max_new_tokens: usize,
}

impl ModelPolicy {
    /// A greedy policy with plain prompts and a 768-token answer budget.
    pub fn new(name: &str, source: &str, model: Model, tokenizer: Tokenizer) -> Self {
        Self {
            name: name.to_string(),
            source: source.to_string(),
            model,
            tokenizer,
            decoding: Decoding::Greedy,
            prompt_style: PromptStyle::Plain,
            max_new_tokens: 768,
        }
    }

    pub fn with_decoding(mut self, d: Decoding) -> Self {
        self.decoding = d;
        self
    }

    pub fn with_prompt_style(mut self, s: PromptStyle) -> Self {
        self.prompt_style = s;
        self
    }

    pub fn with_max_new_tokens(mut self, n: usize) -> Self {
        self.max_new_tokens = n;
        self
    }

    /// The sampler settings of this policy for answers of at most `max_new_tokens`.
    pub fn sampling(&self, max_new_tokens: usize) -> SamplingConfig {
        let base = SamplingConfig {
            max_new_tokens,
            stop_strings: vec!["</CONTROLS>".into()],
            ..SamplingConfig::default()
        };
        match self.decoding {
            Decoding::Greedy => SamplingConfig {
                greedy: true,
                ..base
            },
            Decoding::Sampled {
                temperature,
                min_p,
                top_p,
                seed,
            } => SamplingConfig {
                greedy: false,
                temperature,
                min_p,
                top_p,
                seed,
                ..base
            },
        }
    }
}

/// One row of the comparison.
pub enum Controller {
    Expert,
    Zero,
    Model(Box<ModelPolicy>),
    /// Answers another engine generated (vLLM, TRL's logged completions), by record id.
    Completions(Box<CompletionSet>),
}

/// Completions generated elsewhere, by record id: read from a JSONL file (vLLM, TRL's logged
/// completions) or asked of an OpenAI-compatible endpoint.
pub struct CompletionSet {
    pub name: String,
    pub source: String,
    pub answers: std::collections::HashMap<String, String>,
    /// What the engine said besides the text, by record id, when it said it.
    pub details: std::collections::HashMap<String, CompletionDetail>,
    /// Records the engine failed to answer, with why: each is a defect of its state (zero
    /// control is simulated and the answer's `error` says why), not a failed evaluation.
    pub failures: std::collections::HashMap<String, String>,
    /// The row's description in the report (default: "SOURCE (completions generated
    /// elsewhere)").
    pub description: Option<String>,
}

/// The engine's account of one completion.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct CompletionDetail {
    /// Tokens of the completion, as the engine counted them.
    pub tokens: usize,
    pub finish: Option<llmctrl_lm::FinishReason>,
    /// Wall time of the request, s.
    pub seconds: f64,
}

impl CompletionSet {
    /// An empty set named `name`, from `source`.
    pub fn new(name: &str, source: &str) -> Self {
        Self {
            name: name.to_string(),
            source: source.to_string(),
            answers: Default::default(),
            details: Default::default(),
            failures: Default::default(),
            description: None,
        }
    }

    /// Reads `path`; a line without an id or a text, or an id given twice, is an error that
    /// names the line.
    pub fn read(name: &str, path: &Path) -> Result<Self, EvalError> {
        let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
        let mut answers = std::collections::HashMap::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let bad = |why: String| EvalError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                why,
            };
            let v: serde_json::Value =
                serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
            let field = |keys: &[&str]| {
                keys.iter()
                    .find_map(|k| v.get(*k).and_then(|x| x.as_str()).map(str::to_string))
            };
            let id = field(&["record_id", "id"])
                .ok_or_else(|| bad("no string `record_id` (or `id`)".into()))?;
            let completion = field(&["completion", "response", "text"])
                .ok_or_else(|| bad("no string `completion` (or `response`, `text`)".into()))?;
            if answers.insert(id.clone(), completion).is_some() {
                return Err(bad(format!("record {id} is answered twice")));
            }
        }
        let mut set = Self::new(name, &path.display().to_string());
        set.answers = answers;
        Ok(set)
    }
}

impl Controller {
    pub fn model(p: ModelPolicy) -> Self {
        Controller::Model(Box::new(p))
    }

    pub fn name(&self) -> &str {
        match self {
            Controller::Expert => "expert",
            Controller::Zero => "zero",
            Controller::Model(p) => &p.name,
            Controller::Completions(c) => &c.name,
        }
    }

    pub fn kind(&self) -> ControllerKind {
        match self {
            Controller::Expert => ControllerKind::Expert,
            Controller::Zero => ControllerKind::Zero,
            Controller::Model(_) | Controller::Completions(_) => ControllerKind::Model,
        }
    }

    /// What the row is, for the report: the model source and decoding for a model.
    pub fn source(&self) -> String {
        match self {
            Controller::Expert => "optimal expert (record's expert controls)".into(),
            Controller::Zero => "zero control".into(),
            Controller::Model(p) => match p.decoding {
                Decoding::Greedy => format!("{} (greedy)", p.source),
                Decoding::Sampled {
                    temperature, seed, ..
                } => format!("{} (sampled, T = {temperature}, seed {seed})", p.source),
            },
            Controller::Completions(c) => c
                .description
                .clone()
                .unwrap_or_else(|| format!("{} (completions generated elsewhere)", c.source)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_lm::tokenizer::train_bpe;
    use llmctrl_tasks::dataset::generate_record;
    use llmctrl_tasks::{Strategy, Task};

    #[test]
    fn plain_prompt_is_the_text_training_encodes() {
        let task = Task::new("double_integrator").unwrap();
        let r = generate_record(&task, 7, 0, Strategy::Optimal).unwrap();
        let tok = train_bpe(std::slice::from_ref(&r.prompt), 300).unwrap();
        // The text `llmctrl_train::policy::Policy::prompt_ids` encodes for this record.
        let trained_on = prompt::render_prompt(&r.prompt);
        let plain = render_prompt(&tok, &r.system_prompt, &r.user_prompt, PromptStyle::Plain);
        assert_eq!(plain, trained_on);
        assert_eq!(plain, format!("{}\n\n{}\n", r.system_prompt, r.user_prompt));
        // A tokenizer without a chat template falls back to the same text.
        if tok
            .chat_prompt(Some(&r.system_prompt), &r.user_prompt)
            .is_none()
        {
            let chat = render_prompt(&tok, &r.system_prompt, &r.user_prompt, PromptStyle::Chat);
            assert_eq!(chat, trained_on);
        }
    }
}
