//! The OpenAI API's shapes: request bodies of `/v1/completions` and `/v1/chat/completions` read
//! into what the engine needs, the response and stream-chunk objects, and the error object
//! (`{"error": {"message", "type", "param", "code"}}`).
//!
//! Fields the API defines but llmctrl cannot honour (log-probabilities, penalties, logit bias,
//! `echo`, `best_of`, tools) are refused by name rather than ignored, so a client never gets an
//! answer computed without the setting it asked for. Fields it does not know are ignored, as
//! OpenAI-compatible servers do. `top_k`, `min_p` and `include_stop_str_in_output` are vLLM's
//! extensions.

use serde_json::{json, Map, Value};

/// An error response.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: u16,
    pub message: String,
    /// OpenAI's `type`: `invalid_request_error`, `not_found_error`, `server_error`, ...
    pub kind: &'static str,
    pub param: Option<String>,
    pub code: Option<&'static str>,
}

impl ApiError {
    /// A 400 about one field.
    pub fn invalid(param: &str, message: impl Into<String>) -> Self {
        ApiError {
            status: 400,
            message: message.into(),
            kind: "invalid_request_error",
            param: Some(param.to_string()),
            code: None,
        }
    }

    /// A 400 about the request as a whole.
    pub fn bad_request(message: impl Into<String>) -> Self {
        ApiError {
            status: 400,
            message: message.into(),
            kind: "invalid_request_error",
            param: None,
            code: None,
        }
    }

    pub fn new(status: u16, kind: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            message: message.into(),
            kind,
            param: None,
            code: None,
        }
    }

    pub fn with_code(mut self, code: &'static str) -> Self {
        self.code = Some(code);
        self
    }

    pub fn to_json(&self) -> Value {
        json!({
            "error": {
                "message": self.message,
                "type": self.kind,
                "param": self.param,
                "code": self.code,
            }
        })
    }
}

/// One prompt of a text-completion request.
#[derive(Debug, Clone, PartialEq)]
pub enum Prompt {
    Text(String),
    Tokens(Vec<u32>),
}

/// One chat message (text content only).
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// `system`, `user` or `assistant` (`developer` is read as `system`).
    pub role: String,
    pub content: String,
}

/// What either endpoint asks for, besides its input.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    pub model: String,
    /// Choices per prompt.
    pub n: usize,
    pub stream: bool,
    /// `stream_options.include_usage`: a last chunk with the token counts.
    pub include_usage: bool,
    /// Most new tokens; `None`: what the context and the server's cap leave.
    pub max_tokens: Option<usize>,
    /// 0 = greedy.
    pub temperature: f64,
    pub top_p: f64,
    /// 0 = off.
    pub top_k: usize,
    pub min_p: f64,
    pub seed: Option<u64>,
    pub stop: Vec<String>,
    pub include_stop: bool,
}

/// A `/v1/completions` body.
#[derive(Debug, Clone, PartialEq)]
pub struct CompletionRequest {
    pub prompts: Vec<Prompt>,
    pub options: Options,
}

/// A `/v1/chat/completions` body.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatRequest {
    pub messages: Vec<Message>,
    pub options: Options,
}

/// Most prompts in one completions request, and most choices per prompt.
pub const MAX_PROMPTS: usize = 64;
pub const MAX_N: usize = 16;
/// Most stop strings (OpenAI allows 4; vLLM more).
pub const MAX_STOPS: usize = 16;

/// The request body as a JSON object.
pub fn object(body: &[u8]) -> Result<Map<String, Value>, ApiError> {
    let v: Value = serde_json::from_slice(body).map_err(|e| {
        ApiError::bad_request(format!(
            "the request body is not valid JSON ({e}); send a JSON object"
        ))
    })?;
    match v {
        Value::Object(m) => Ok(m),
        other => Err(ApiError::bad_request(format!(
            "the request body is JSON {}, expected an object",
            kind_of(&other)
        ))),
    }
}

/// What kind of JSON value `v` is, for messages (`a string`, `an array`).
pub fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// `m[key]`, with `null` read as absent.
pub fn get<'a>(m: &'a Map<String, Value>, key: &str) -> Option<&'a Value> {
    m.get(key).filter(|v| !v.is_null())
}

fn number(m: &Map<String, Value>, key: &str) -> Result<Option<f64>, ApiError> {
    match get(m, key) {
        None => Ok(None),
        Some(Value::Number(n)) => n
            .as_f64()
            .filter(|x| x.is_finite())
            .map(Some)
            .ok_or_else(|| ApiError::invalid(key, format!("{key}: {n} is not a finite number"))),
        Some(v) => Err(ApiError::invalid(
            key,
            format!("{key}: expected a number, got {}", kind_of(v)),
        )),
    }
}

fn integer(m: &Map<String, Value>, key: &str) -> Result<Option<i64>, ApiError> {
    match get(m, key) {
        None => Ok(None),
        Some(Value::Number(n)) => n
            .as_i64()
            .map(Some)
            .ok_or_else(|| ApiError::invalid(key, format!("{key}: expected an integer, got {n}"))),
        Some(v) => Err(ApiError::invalid(
            key,
            format!("{key}: expected an integer, got {}", kind_of(v)),
        )),
    }
}

fn boolean(m: &Map<String, Value>, key: &str) -> Result<bool, ApiError> {
    match get(m, key) {
        None => Ok(false),
        Some(Value::Bool(b)) => Ok(*b),
        Some(v) => Err(ApiError::invalid(
            key,
            format!("{key}: expected true or false, got {}", kind_of(v)),
        )),
    }
}

fn in_range(key: &str, x: f64, lo: f64, hi: f64, what: &str) -> Result<f64, ApiError> {
    if x < lo || x > hi {
        return Err(ApiError::invalid(key, format!("{key}: {x} is not {what}")));
    }
    Ok(x)
}

/// Settings the API defines that llmctrl does not implement: refused when they would change
/// the answer.
fn refuse_unsupported(m: &Map<String, Value>) -> Result<(), ApiError> {
    for key in [
        "presence_penalty",
        "frequency_penalty",
        "repetition_penalty",
    ] {
        if let Some(x) = number(m, key)? {
            let neutral = if key == "repetition_penalty" {
                1.0
            } else {
                0.0
            };
            if x != neutral {
                return Err(ApiError::invalid(
                    key,
                    format!("{key} is not supported by llmctrl serve (leave it out or {neutral})"),
                ));
            }
        }
    }
    if let Some(Value::Object(b)) = get(m, "logit_bias") {
        if !b.is_empty() {
            return Err(ApiError::invalid(
                "logit_bias",
                "logit_bias is not supported by llmctrl serve",
            ));
        }
    }
    match get(m, "logprobs") {
        None | Some(Value::Bool(false)) => {}
        Some(_) => {
            return Err(ApiError::invalid(
                "logprobs",
                "logprobs are not supported by llmctrl serve",
            ))
        }
    }
    if boolean(m, "echo")? {
        return Err(ApiError::invalid(
            "echo",
            "echo is not supported by llmctrl serve",
        ));
    }
    if get(m, "suffix").is_some_and(|s| s.as_str() != Some("")) {
        return Err(ApiError::invalid(
            "suffix",
            "suffix is not supported by llmctrl serve",
        ));
    }
    if integer(m, "best_of")?.is_some_and(|b| b > 1) {
        return Err(ApiError::invalid(
            "best_of",
            "best_of > 1 is not supported by llmctrl serve",
        ));
    }
    if get(m, "tools").is_some_and(|t| t.as_array().is_none_or(|a| !a.is_empty())) {
        return Err(ApiError::invalid(
            "tools",
            "tools are not supported by llmctrl serve",
        ));
    }
    Ok(())
}

fn options(m: &Map<String, Value>) -> Result<Options, ApiError> {
    refuse_unsupported(m)?;
    let model = match get(m, "model") {
        Some(Value::String(s)) => s.clone(),
        Some(v) => {
            return Err(ApiError::invalid(
                "model",
                format!("model: expected a string, got {}", kind_of(v)),
            ))
        }
        None => {
            return Err(ApiError::invalid(
                "model",
                "model: required (GET /v1/models lists the served model)",
            ))
        }
    };
    let n = match integer(m, "n")? {
        None => 1,
        Some(n) if (1..=MAX_N as i64).contains(&n) => n as usize,
        Some(n) => {
            return Err(ApiError::invalid(
                "n",
                format!("n: {n} is not between 1 and {MAX_N}"),
            ))
        }
    };
    // The chat API's newer name wins when both are given.
    let key = if get(m, "max_completion_tokens").is_some() {
        "max_completion_tokens"
    } else {
        "max_tokens"
    };
    let max_tokens = match integer(m, key)? {
        None => None,
        Some(k) if k >= 1 => Some(k as usize),
        Some(k) => {
            return Err(ApiError::invalid(
                key,
                format!("{key}: {k} is not a positive number of tokens"),
            ))
        }
    };
    let temperature = match number(m, "temperature")? {
        None => 1.0,
        Some(t) => in_range("temperature", t, 0.0, 2.0, "between 0 and 2")?,
    };
    let top_p = match number(m, "top_p")? {
        None => 1.0,
        Some(p) if p > 0.0 && p <= 1.0 => p,
        Some(p) => {
            return Err(ApiError::invalid(
                "top_p",
                format!("top_p: {p} is not in (0, 1]"),
            ))
        }
    };
    let top_k = match integer(m, "top_k")? {
        // vLLM: -1 (and 0) turn top-k off.
        None | Some(-1) | Some(0) => 0,
        Some(k) if k > 0 => k as usize,
        Some(k) => {
            return Err(ApiError::invalid(
                "top_k",
                format!("top_k: {k} is not a positive integer (or -1 for off)"),
            ))
        }
    };
    let min_p = match number(m, "min_p")? {
        None => 0.0,
        Some(p) => in_range("min_p", p, 0.0, 1.0, "between 0 and 1")?,
    };
    let seed = integer(m, "seed")?.map(|s| s as u64);
    let stop = match get(m, "stop") {
        None => Vec::new(),
        Some(Value::String(s)) => vec![s.clone()],
        Some(Value::Array(a)) => {
            let mut out = Vec::new();
            for v in a {
                match v {
                    Value::String(s) => out.push(s.clone()),
                    v => {
                        return Err(ApiError::invalid(
                            "stop",
                            format!("stop: expected strings, got {}", kind_of(v)),
                        ))
                    }
                }
            }
            out
        }
        Some(v) => {
            return Err(ApiError::invalid(
                "stop",
                format!(
                    "stop: expected a string or an array of strings, got {}",
                    kind_of(v)
                ),
            ))
        }
    };
    if stop.len() > MAX_STOPS {
        return Err(ApiError::invalid(
            "stop",
            format!(
                "stop: {} strings; at most {MAX_STOPS} are accepted",
                stop.len()
            ),
        ));
    }
    if stop.iter().any(String::is_empty) {
        return Err(ApiError::invalid("stop", "stop: a stop string is empty"));
    }
    let stream = boolean(m, "stream")?;
    let include_usage = match get(m, "stream_options") {
        None => false,
        Some(Value::Object(o)) => boolean(o, "include_usage")?,
        Some(v) => {
            return Err(ApiError::invalid(
                "stream_options",
                format!("stream_options: expected an object, got {}", kind_of(v)),
            ))
        }
    };
    Ok(Options {
        model,
        n,
        stream,
        include_usage,
        max_tokens,
        temperature,
        top_p,
        top_k,
        min_p,
        seed,
        stop,
        include_stop: boolean(m, "include_stop_str_in_output")?,
    })
}

fn token_ids(a: &[Value]) -> Option<Vec<u32>> {
    a.iter()
        .map(|v| v.as_u64().and_then(|t| u32::try_from(t).ok()))
        .collect()
}

/// Reads a `/v1/completions` body. `prompt` is a string, an array of strings, an array of
/// token ids or an array of such arrays.
pub fn parse_completion(body: &[u8]) -> Result<CompletionRequest, ApiError> {
    let m = object(body)?;
    let options = options(&m)?;
    let bad = |why: &str| ApiError::invalid("prompt", format!("prompt: {why}"));
    let prompts = match get(&m, "prompt") {
        None => return Err(bad("required")),
        Some(Value::String(s)) => vec![Prompt::Text(s.clone())],
        Some(Value::Array(a)) if a.is_empty() => return Err(bad("an empty array")),
        Some(Value::Array(a)) if a.iter().all(Value::is_string) => a
            .iter()
            .filter_map(|v| v.as_str().map(|s| Prompt::Text(s.to_string())))
            .collect(),
        Some(Value::Array(a)) if a.iter().all(Value::is_number) => vec![Prompt::Tokens(
            token_ids(a).ok_or_else(|| bad("token ids must be integers >= 0"))?,
        )],
        Some(Value::Array(a)) if a.iter().all(Value::is_array) => a
            .iter()
            .map(|v| {
                let ids = v.as_array().map(Vec::as_slice).unwrap_or_default();
                token_ids(ids)
                    .map(Prompt::Tokens)
                    .ok_or_else(|| bad("token ids must be integers >= 0"))
            })
            .collect::<Result<_, _>>()?,
        Some(v) => {
            return Err(bad(&format!(
                "expected a string, an array of strings or of token ids, got {}",
                kind_of(v)
            )))
        }
    };
    if prompts.len() > MAX_PROMPTS {
        return Err(bad(&format!(
            "{} prompts; at most {MAX_PROMPTS} per request",
            prompts.len()
        )));
    }
    if prompts.len() * options.n > MAX_PROMPTS {
        return Err(ApiError::invalid(
            "n",
            format!(
                "{} prompts × n = {} asks for {} completions; at most {MAX_PROMPTS} per request",
                prompts.len(),
                options.n,
                prompts.len() * options.n
            ),
        ));
    }
    Ok(CompletionRequest { prompts, options })
}

/// Reads a `/v1/chat/completions` body. A message's `content` is a string or an array of
/// `{"type": "text", "text": ...}` parts.
pub fn parse_chat(body: &[u8]) -> Result<ChatRequest, ApiError> {
    let m = object(body)?;
    let options = options(&m)?;
    let list = match get(&m, "messages") {
        Some(Value::Array(a)) if !a.is_empty() => a,
        Some(Value::Array(_)) => {
            return Err(ApiError::invalid(
                "messages",
                "messages: an empty array (give at least one user message)",
            ))
        }
        Some(v) => {
            return Err(ApiError::invalid(
                "messages",
                format!("messages: expected an array, got {}", kind_of(v)),
            ))
        }
        None => return Err(ApiError::invalid("messages", "messages: required")),
    };
    let mut messages = Vec::with_capacity(list.len());
    for (i, v) in list.iter().enumerate() {
        let param = format!("messages[{i}]");
        let bad = |why: String| ApiError::invalid(&param, format!("{param}: {why}"));
        let Value::Object(o) = v else {
            return Err(bad(format!("expected an object, got {}", kind_of(v))));
        };
        let role = match o.get("role").and_then(Value::as_str) {
            Some("system") | Some("developer") => "system",
            Some("user") => "user",
            Some("assistant") => "assistant",
            Some(r) => {
                return Err(bad(format!(
                    "role '{r}' is not supported (system, developer, user, assistant)"
                )))
            }
            None => return Err(bad("no string `role`".into())),
        };
        let content = match o.get("content") {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Array(parts)) => {
                let mut s = String::new();
                for p in parts {
                    match (p.get("type").and_then(Value::as_str), p.get("text")) {
                        (Some("text"), Some(Value::String(t))) => s.push_str(t),
                        _ => {
                            return Err(bad(
                                "only text content parts ({\"type\": \"text\", \"text\": ...}) are supported"
                                    .into(),
                            ))
                        }
                    }
                }
                s
            }
            Some(Value::Null) | None if role == "assistant" => String::new(),
            Some(v) => {
                return Err(bad(format!(
                    "content: expected a string or text parts, got {}",
                    kind_of(v)
                )))
            }
            None => return Err(bad("no `content`".into())),
        };
        messages.push(Message {
            role: role.to_string(),
            content,
        });
    }
    Ok(ChatRequest { messages, options })
}

/// The model's input text for a conversation. With a ChatML template (Qwen, SmolLM): each
/// message as `<|im_start|>role\ncontent<|im_end|>\n`, then the assistant's turn, as
/// `Tokenizer::chat_prompt` renders a system and a user turn. Without one (llmctrl's own
/// policies, trained on plain text): the contents joined by blank lines and a final newline,
/// which for a system and a user message is the text `llmctrl eval` and training feed the
/// model (`system + "\n\n" + user + "\n"`).
pub fn render_chat(messages: &[Message], chatml: bool) -> String {
    if chatml {
        let mut s = String::new();
        for m in messages {
            s.push_str(&format!(
                "<|im_start|>{}\n{}<|im_end|>\n",
                m.role, m.content
            ));
        }
        s.push_str("<|im_start|>assistant\n");
        s
    } else {
        let parts: Vec<&str> = messages.iter().map(|m| m.content.as_str()).collect();
        llmctrl_tasks::prompt::render_prompt(&parts.join("\n\n"))
    }
}

/// OpenAI's `finish_reason` for an engine's.
pub fn finish_reason(r: llmctrl_lm::FinishReason) -> &'static str {
    use llmctrl_lm::FinishReason::*;
    match r {
        Eos | StopString => "stop",
        MaxTokens | ContextLimit => "length",
    }
}

pub fn usage(prompt: usize, completion: usize) -> Value {
    json!({
        "prompt_tokens": prompt,
        "completion_tokens": completion,
        "total_tokens": prompt + completion,
    })
}

#[cfg(test)]
mod tests;
