//! The servers. `llmctrl serve` (this module's [`App`]): a policy behind the OpenAI API
//! (`/v1/models`, `/v1/completions`, `/v1/chat/completions`, streamed or not, and `/health`),
//! its requests batched together by the [`engine`]. `llmctrl serve-reward` ([`reward`]):
//! rewards for RL engines. Both run on [`http`] (limits, timeouts, the worker pool, SIGTERM)
//! and answer faults with [`openai::ApiError`]'s object.

pub mod engine;
pub mod http;
pub mod openai;
pub mod reward;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use llmctrl_lm::generation::SamplingConfig;
use serde_json::{json, Value};

use engine::{Engine, Event, Finish, Job, SubmitError};
use http::{respond_error, respond_json, EventStream, Request};
use openai::{ApiError, Options, Prompt};

/// What the request handlers share.
pub struct App {
    pub engine: Engine,
    /// The model id clients name (`/v1/models`).
    pub name: String,
    /// Unix time the server started (the model object's `created`).
    pub created: u64,
    /// Chat requests are rendered with ChatML (the tokenizer has that template) or as plain
    /// text (llmctrl's own policies).
    pub chatml: bool,
    /// Token ids that end a chat turn besides the tokenizer's EOS (`<|im_end|>`).
    pub chat_stop_ids: Vec<u32>,
    /// The new-token budget of a request that gives none.
    pub default_max_tokens: usize,
    /// Seeds of requests that give none: `seed + request number`.
    pub seed: u64,
    pub stopping: Arc<AtomicBool>,
    pub log_requests: bool,
    next_id: AtomicU64,
}

impl App {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        engine: Engine,
        name: String,
        default_max_tokens: usize,
        seed: u64,
        stopping: Arc<AtomicBool>,
        log_requests: bool,
    ) -> App {
        let tok = engine.tokenizer.clone();
        let chatml = tok
            .chat_template
            .as_deref()
            .is_some_and(|t| t.contains("<|im_start|>"));
        let mut chat_stop_ids = tok.eos_ids.clone();
        if chatml {
            if let Some(id) = tok.token_id("<|im_end|>") {
                if !chat_stop_ids.contains(&id) {
                    chat_stop_ids.push(id);
                }
            }
        }
        App {
            engine,
            name,
            created: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            chatml,
            chat_stop_ids,
            default_max_tokens,
            seed,
            stopping,
            log_requests,
            next_id: AtomicU64::new(0),
        }
    }

    /// Routes one request.
    pub fn handle(&self, req: Request, body: Vec<u8>) {
        let t0 = Instant::now();
        let method = req.method().to_string();
        let path = req.path().to_string();
        let status = match (method.as_str(), path.as_str()) {
            ("GET", "/health") => self.health(req),
            ("GET", "/v1/models") => {
                let v = json!({"object": "list", "data": [self.model_object()]});
                send_json(req, 200, &v)
            }
            ("GET", p) if p.starts_with("/v1/models/") => {
                let id = &p["/v1/models/".len()..];
                if id == self.name {
                    send_json(req, 200, &self.model_object())
                } else {
                    send_error(req, &self.unknown_model(id))
                }
            }
            ("POST", "/v1/completions") => self.completions(req, &body),
            ("POST", "/v1/chat/completions") => self.chat(req, &body),
            (_, "/health" | "/v1/models" | "/v1/completions" | "/v1/chat/completions") => {
                let e = ApiError::new(
                    405,
                    "invalid_request_error",
                    format!("{method} is not allowed on {path}"),
                );
                send_error(req, &e)
            }
            _ => {
                let e = ApiError::new(
                    404,
                    "not_found_error",
                    format!(
                        "no route {method} {path} (this server has GET /health, GET /v1/models, POST /v1/completions, POST /v1/chat/completions)"
                    ),
                );
                send_error(req, &e)
            }
        };
        if self.log_requests {
            eprintln!(
                "{method} {path} {status} {:.1} ms",
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
    }

    fn health(&self, req: Request) -> u16 {
        let s = &self.engine.stats;
        let stopping = self.stopping.load(Ordering::SeqCst);
        let v = json!({
            "status": if stopping { "stopping" } else { "ok" },
            "model": self.name,
            "active": s.active.load(Ordering::SeqCst),
            "queued": s.queued.load(Ordering::SeqCst),
            "completed": s.completed.load(Ordering::Relaxed),
            "generated_tokens": s.generated_tokens.load(Ordering::Relaxed),
            "decode_steps": s.steps.load(Ordering::Relaxed),
        });
        send_json(req, if stopping { 503 } else { 200 }, &v)
    }

    fn model_object(&self) -> Value {
        json!({
            "id": self.name,
            "object": "model",
            "created": self.created,
            "owned_by": "llmctrl",
            "max_model_len": self.engine.max_positions,
        })
    }

    fn unknown_model(&self, asked: &str) -> ApiError {
        let mut e = ApiError::new(
            404,
            "invalid_request_error",
            format!(
                "the model '{asked}' does not exist; this server serves '{}'",
                self.name
            ),
        )
        .with_code("model_not_found");
        e.param = Some("model".into());
        e
    }

    fn check_model(&self, o: &Options) -> Result<(), ApiError> {
        if o.model == self.name {
            Ok(())
        } else {
            Err(self.unknown_model(&o.model))
        }
    }

    fn completions(&self, req: Request, body: &[u8]) -> u16 {
        let parsed = openai::parse_completion(body).and_then(|r| {
            self.check_model(&r.options)?;
            let tok = &self.engine.tokenizer;
            let prompts = r
                .prompts
                .iter()
                .map(|p| match p {
                    Prompt::Text(s) => encode(tok, s),
                    Prompt::Tokens(ids) => {
                        let v = tok.vocab_size().max(1);
                        match ids.iter().find(|&&t| t as usize >= v) {
                            Some(t) => Err(ApiError::invalid(
                                "prompt",
                                format!("prompt: token id {t} is outside the vocabulary of {v}"),
                            )),
                            None => Ok(ids.clone()),
                        }
                    }
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok((prompts, r.options))
        });
        match parsed {
            Ok((prompts, o)) => self.generate(req, prompts, o, Kind::Text),
            Err(e) => send_error(req, &e),
        }
    }

    fn chat(&self, req: Request, body: &[u8]) -> u16 {
        let parsed = openai::parse_chat(body).and_then(|r| {
            self.check_model(&r.options)?;
            let text = openai::render_chat(&r.messages, self.chatml);
            Ok((vec![encode(&self.engine.tokenizer, &text)?], r.options))
        });
        match parsed {
            Ok((prompts, o)) => self.generate(req, prompts, o, Kind::Chat),
            Err(e) => send_error(req, &e),
        }
    }

    /// Submits n completions per prompt and answers, streamed or whole.
    fn generate(&self, req: Request, prompts: Vec<Vec<u32>>, o: Options, kind: Kind) -> u16 {
        let number = self.next_id.fetch_add(1, Ordering::Relaxed);
        let max_pos = self.engine.max_positions;
        for p in &prompts {
            if p.is_empty() {
                return send_error(
                    req,
                    &ApiError::invalid("prompt", "the prompt is empty (it encodes to no tokens)"),
                );
            }
            if p.len() >= max_pos {
                let e = ApiError::invalid(
                    if kind == Kind::Chat { "messages" } else { "prompt" },
                    format!(
                        "the prompt has {} tokens; this model's context holds {max_pos} (prompt + completion)",
                        p.len()
                    ),
                )
                .with_code("context_length_exceeded");
                return send_error(req, &e);
            }
        }
        let (tx, rx) = mpsc::channel();
        let seed = o.seed.unwrap_or(self.seed.wrapping_add(number));
        let eos_ids = if kind == Kind::Chat {
            self.chat_stop_ids.clone()
        } else {
            Vec::new()
        };
        let mut index = 0;
        for p in &prompts {
            // The budget is clipped to the context: the completion ends with `length` there.
            let budget = o
                .max_tokens
                .unwrap_or(self.default_max_tokens)
                .min(max_pos - p.len());
            for choice in 0..o.n {
                let sampling = SamplingConfig {
                    greedy: o.temperature == 0.0,
                    temperature: o.temperature.max(1e-6),
                    top_k: o.top_k,
                    top_p: o.top_p,
                    min_p: o.min_p,
                    max_new_tokens: budget,
                    stop_strings: o.stop.clone(),
                    eos_ids: eos_ids.clone(),
                    seed: seed.wrapping_add(choice as u64),
                };
                let job = Job {
                    prompt: p.clone(),
                    sampling,
                    include_stop: o.include_stop,
                    index,
                    events: tx.clone(),
                };
                if let Err(e) = self.engine.submit(job) {
                    let e = match e {
                        SubmitError::Overloaded => ApiError::new(
                            503,
                            "server_error",
                            "the server's queue is full; retry later",
                        ),
                        SubmitError::Stopped => {
                            ApiError::new(503, "server_error", "the server is stopping")
                        }
                    };
                    // The jobs already queued see the closed channel and end.
                    return send_error(req, &e);
                }
                index += 1;
            }
        }
        drop(tx);
        let ids = Ids {
            id: format!(
                "{}-{number:08x}",
                if kind == Kind::Chat {
                    "chatcmpl"
                } else {
                    "cmpl"
                }
            ),
            created: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            model: self.name.clone(),
            kind,
            prompt_tokens: prompts.iter().map(Vec::len).sum(),
        };
        if o.stream {
            stream(req, rx, index, &ids, o.include_usage)
        } else {
            whole(req, rx, index, &ids)
        }
    }
}

fn encode(tok: &llmctrl_lm::Tokenizer, text: &str) -> Result<Vec<u32>, ApiError> {
    tok.encode(text)
        .map_err(|e| ApiError::new(500, "server_error", format!("tokenizing the prompt: {e}")))
}

fn send_json(req: Request, status: u16, v: &Value) -> u16 {
    let _ = respond_json(req, status, v);
    status
}

fn send_error(req: Request, e: &ApiError) -> u16 {
    let _ = respond_error(req, e);
    e.status
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Text,
    Chat,
}

/// What every object of one response carries.
struct Ids {
    id: String,
    created: u64,
    model: String,
    kind: Kind,
    prompt_tokens: usize,
}

impl Ids {
    fn object(&self, chunk: bool) -> &'static str {
        match (self.kind, chunk) {
            (Kind::Text, _) => "text_completion",
            (Kind::Chat, false) => "chat.completion",
            (Kind::Chat, true) => "chat.completion.chunk",
        }
    }

    fn wrap(&self, chunk: bool, choices: Vec<Value>, usage: Value) -> Value {
        json!({
            "id": self.id,
            "object": self.object(chunk),
            "created": self.created,
            "model": self.model,
            "choices": choices,
            "usage": usage,
        })
    }
}

/// Waits for all `n` choices and sends one response.
fn whole(req: Request, rx: Receiver<(usize, Event)>, n: usize, ids: &Ids) -> u16 {
    let mut texts = vec![String::new(); n];
    let mut done: BTreeMap<usize, Finish> = BTreeMap::new();
    for (i, ev) in rx.iter() {
        match ev {
            Event::Text(t) => texts[i].push_str(&t),
            Event::Done(f) => {
                done.insert(i, f);
            }
            Event::Failed(why) => {
                let e = ApiError::new(500, "server_error", format!("generation failed: {why}"));
                return send_error(req, &e);
            }
        }
        if done.len() == n {
            break;
        }
    }
    if done.len() < n {
        let e = ApiError::new(500, "server_error", "the engine stopped before answering");
        return send_error(req, &e);
    }
    let choices = texts
        .into_iter()
        .enumerate()
        .map(|(i, text)| {
            let f = &done[&i];
            let reason = openai::finish_reason(f.reason);
            match ids.kind {
                Kind::Text => json!({
                    "index": i, "text": text, "logprobs": null, "finish_reason": reason,
                    "stop_reason": f.stop,
                }),
                Kind::Chat => json!({
                    "index": i,
                    "message": {"role": "assistant", "content": text},
                    "logprobs": null,
                    "finish_reason": reason,
                    "stop_reason": f.stop,
                }),
            }
        })
        .collect();
    let usage = usage_of(ids.prompt_tokens, &done);
    send_json(req, 200, &ids.wrap(false, choices, usage))
}

/// Token counts: each prompt once (not once per choice, as OpenAI counts them), every choice's
/// completion.
fn usage_of(prompt_tokens: usize, done: &BTreeMap<usize, Finish>) -> Value {
    let completion: usize = done.values().map(|f| f.completion_tokens).sum();
    openai::usage(prompt_tokens, completion)
}

/// Sends each piece of text as it comes, as server-sent events.
fn stream(
    req: Request,
    rx: Receiver<(usize, Event)>,
    n: usize,
    ids: &Ids,
    include_usage: bool,
) -> u16 {
    let Ok(mut out) = EventStream::start(req) else {
        return 499;
    };
    let usage_field = if include_usage {
        Some(Value::Null)
    } else {
        None
    };
    let chunk = |choice: Value| {
        let mut v = ids.wrap(true, vec![choice], Value::Null);
        if usage_field.is_none() {
            v.as_object_mut().map(|o| o.remove("usage"));
        }
        v
    };
    if ids.kind == Kind::Chat {
        for i in 0..n {
            let first = chunk(json!({
                "index": i, "delta": {"role": "assistant", "content": ""},
                "logprobs": null, "finish_reason": null,
            }));
            if out.send(&first).is_err() {
                return 499;
            }
        }
    }
    let mut done: BTreeMap<usize, Finish> = BTreeMap::new();
    for (i, ev) in rx.iter() {
        let v = match ev {
            Event::Text(t) => chunk(match ids.kind {
                Kind::Text => {
                    json!({"index": i, "text": t, "logprobs": null, "finish_reason": null})
                }
                Kind::Chat => {
                    json!({"index": i, "delta": {"content": t}, "logprobs": null, "finish_reason": null})
                }
            }),
            Event::Done(f) => {
                let reason = openai::finish_reason(f.reason);
                let v = chunk(match ids.kind {
                    Kind::Text => {
                        json!({"index": i, "text": "", "logprobs": null, "finish_reason": reason, "stop_reason": f.stop})
                    }
                    Kind::Chat => {
                        json!({"index": i, "delta": {}, "logprobs": null, "finish_reason": reason, "stop_reason": f.stop})
                    }
                });
                done.insert(i, f);
                v
            }
            Event::Failed(why) => {
                let e = ApiError::new(500, "server_error", format!("generation failed: {why}"));
                let _ = out.send(&e.to_json());
                return 500;
            }
        };
        // A failed write: the client has gone; dropping `rx` cancels its rows.
        if out.send(&v).is_err() {
            return 499;
        }
        if done.len() == n {
            break;
        }
    }
    if done.len() < n {
        let e = ApiError::new(500, "server_error", "the engine stopped before answering");
        let _ = out.send(&e.to_json());
        return 500;
    }
    if include_usage
        && out
            .send(&ids.wrap(true, Vec::new(), usage_of(ids.prompt_tokens, &done)))
            .is_err()
    {
        return 499;
    }
    let _ = out.finish();
    200
}
