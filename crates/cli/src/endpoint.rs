//! The client of `llmctrl eval --endpoint`: asks an OpenAI-compatible server (vLLM, a llama.cpp
//! server, a commercial API, `llmctrl serve`) for one answer per eval record, concurrently,
//! with timeouts and retries, and keeps every answer in a log beside the evaluation so that an
//! interrupted run resumes without asking again.
//!
//! The answers then go through the `--completions` path of the evaluation (a
//! [`CompletionSet`]): the same decoder, simulation, metrics, summary row and report as a local
//! model. A request that still fails after its retries is that state's defect (its answer is
//! empty, says why, and zero control is simulated), never the end of the run.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use llmctrl_eval::controller::CompletionDetail;
use llmctrl_eval::CompletionSet;
use llmctrl_lm::FinishReason;
use llmctrl_tasks::Record;
use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use crate::input::input_error;

/// The stop string of the answer protocol.
const CONTROLS_END: &str = "</CONTROLS>";
const CONTROLS_START: &str = "<CONTROLS>";

/// Which API the records are asked through.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Api {
    /// `/v1/chat/completions`: the record's system and user prompts as two messages; the
    /// server applies its chat template.
    Chat,
    /// `/v1/completions`: the plain text `system + "\n\n" + user + "\n"`, as a local model
    /// without `--chat` sees it.
    Completions,
}

/// Everything that decides the answers; a resumed run must ask with the same settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// The API base (`…/v1`).
    pub base_url: String,
    pub model: String,
    pub api: Api,
    pub max_tokens: usize,
    /// 0: greedy.
    pub temperature: f64,
    pub top_p: Option<f64>,
    pub top_k: Option<usize>,
    pub min_p: Option<f64>,
    pub seed: Option<u64>,
    /// Fields merged into every request body (`--request-json`).
    pub extra: Map<String, Value>,
}

/// How the requests are made; changing these does not change the answers.
#[derive(Debug, Clone)]
pub struct Transport {
    pub concurrency: usize,
    pub timeout: Duration,
    /// Retries after the first try, on 429, 5xx and connection faults.
    pub retries: usize,
    /// The first back-off; it doubles with each retry (a `Retry-After` header wins).
    pub backoff: Duration,
    /// The environment variable the API key is read from (the key itself is never printed or
    /// written).
    pub api_key_env: String,
    pub progress: bool,
}

/// The API base for a URL as users give it: `http://host:port`, `http://host:port/v1` or
/// `https://api.example.com/v1/` all name the same base `…/v1`.
pub fn base_url(url: &str) -> anyhow::Result<String> {
    let u = url.trim().trim_end_matches('/');
    if !(u.starts_with("http://") || u.starts_with("https://")) {
        return Err(input_error(format!(
            "--endpoint {url}: expected an http:// or https:// URL such as http://127.0.0.1:8000/v1"
        )));
    }
    for tail in ["/chat/completions", "/completions"] {
        if let Some(base) = u.strip_suffix(tail) {
            return Ok(base.to_string());
        }
    }
    if u.ends_with("/v1") {
        Ok(u.to_string())
    } else {
        Ok(format!("{u}/v1"))
    }
}

/// One answer as the log keeps it (`<row>.answers.jsonl`, one line per answered record).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Logged {
    pub record_id: String,
    pub completion: String,
    /// The server's `finish_reason`.
    pub finish_reason: Option<String>,
    pub completion_tokens: Option<usize>,
    pub seconds: f64,
    /// Whether `</CONTROLS>` was put back at the end: the server stopped on it and dropped it
    /// from the text, as OpenAI's API does with stop strings.
    #[serde(default)]
    pub restored_stop: bool,
}

/// Where the answers of row `name` are kept in the evaluation directory `out`.
pub fn log_paths(out: &Path, name: &str) -> (PathBuf, PathBuf) {
    let dir = out.join("endpoint");
    (
        dir.join(format!("{name}.answers.jsonl")),
        dir.join(format!("{name}.settings.json")),
    )
}

/// The answers already logged; a torn last line (the run was killed while writing it) is
/// skipped, so that record is asked again.
fn read_log(path: &Path) -> anyhow::Result<HashMap<String, Logged>> {
    let mut out = HashMap::new();
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(input_error(format!("reading {}: {e}", path.display()))),
    };
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        if let Ok(a) = serde_json::from_str::<Logged>(line) {
            out.insert(a.record_id.clone(), a);
        }
    }
    Ok(out)
}

/// What became of one request.
#[derive(Debug)]
enum Outcome {
    Answered(Logged),
    /// Failed for good: the reason, with the HTTP status when there was one.
    Failed(String),
}

/// The parts of a reply the evaluation uses.
#[derive(Debug, Clone, PartialEq)]
struct Reply {
    text: String,
    finish_reason: Option<String>,
    /// vLLM's (and `llmctrl serve`'s) `stop_reason`: the stop string that ended the text, a
    /// token id for EOS, or null; absent on servers without it.
    stop_reason: Option<Value>,
    completion_tokens: Option<usize>,
}

/// Reads a chat or text completion object.
fn parse_reply(api: Api, v: &Value) -> Result<Reply, String> {
    let choice = v
        .get("choices")
        .and_then(|c| c.get(0))
        .ok_or_else(|| format!("the reply has no choices: {}", clip(&v.to_string())))?;
    let text = match api {
        Api::Chat => choice
            .get("message")
            .and_then(|m| m.get("content"))
            .map(|c| c.as_str().unwrap_or("")),
        Api::Completions => choice.get("text").and_then(Value::as_str),
    }
    .ok_or_else(|| {
        format!(
            "the reply's choice has no text: {}",
            clip(&choice.to_string())
        )
    })?;
    Ok(Reply {
        text: text.to_string(),
        finish_reason: choice
            .get("finish_reason")
            .and_then(Value::as_str)
            .map(str::to_string),
        stop_reason: choice.get("stop_reason").cloned(),
        completion_tokens: v
            .get("usage")
            .and_then(|u| u.get("completion_tokens"))
            .and_then(Value::as_u64)
            .map(|n| n as usize),
    })
}

/// The answer text with `</CONTROLS>` put back when the server stopped on it and dropped it.
/// A server that reports `stop_reason` says so exactly; for one that does not (OpenAI, a
/// llama.cpp server), a `stop` finish after an unclosed `<CONTROLS>` is read as that stop (an
/// answer that ended by EOS right there is indistinguishable from it).
fn restore_stop(reply: &Reply) -> (String, bool) {
    let text = &reply.text;
    if reply.finish_reason.as_deref() != Some("stop") || text.trim_end().ends_with(CONTROLS_END) {
        return (text.clone(), false);
    }
    let stopped_on_it = match &reply.stop_reason {
        Some(Value::String(s)) => s == CONTROLS_END,
        Some(_) => false,
        None => text
            .rfind(CONTROLS_START)
            .is_some_and(|i| !text[i..].contains(CONTROLS_END)),
    };
    if stopped_on_it {
        (format!("{text}{CONTROLS_END}"), true)
    } else {
        (text.clone(), false)
    }
}

fn clip(s: &str) -> String {
    const MAX: usize = 300;
    if s.len() <= MAX {
        return s.to_string();
    }
    let mut end = MAX;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", &s[..end])
}

/// The request body for one record.
fn body(s: &Settings, rec: &Record) -> Value {
    let mut b = Map::new();
    b.insert("model".into(), json!(s.model));
    match s.api {
        Api::Chat => {
            b.insert(
                "messages".into(),
                json!([
                    {"role": "system", "content": rec.system_prompt},
                    {"role": "user", "content": rec.user_prompt},
                ]),
            );
        }
        Api::Completions => {
            b.insert(
                "prompt".into(),
                json!(format!("{}\n\n{}\n", rec.system_prompt, rec.user_prompt)),
            );
        }
    }
    b.insert("max_tokens".into(), json!(s.max_tokens));
    b.insert("temperature".into(), json!(s.temperature));
    b.insert("stop".into(), json!([CONTROLS_END]));
    b.insert("stream".into(), json!(false));
    if let Some(p) = s.top_p {
        b.insert("top_p".into(), json!(p));
    }
    if let Some(k) = s.top_k {
        b.insert("top_k".into(), json!(k));
    }
    if let Some(p) = s.min_p {
        b.insert("min_p".into(), json!(p));
    }
    if let Some(seed) = s.seed {
        b.insert("seed".into(), json!(seed));
    }
    for (k, v) in &s.extra {
        b.insert(k.clone(), v.clone());
    }
    Value::Object(b)
}

/// Whether a status is worth another try.
fn retryable(status: u16) -> bool {
    status == 429 || status == 408 || (500..600).contains(&status)
}

/// An error message from an error reply: OpenAI's `error.message`, or the text.
fn error_message(text: &str) -> String {
    serde_json::from_str::<Value>(text)
        .ok()
        .and_then(|v| {
            v.get("error").and_then(|e| {
                e.get("message")
                    .and_then(Value::as_str)
                    .map(str::to_string)
                    .or_else(|| e.as_str().map(str::to_string))
            })
        })
        .unwrap_or_else(|| clip(text.trim()))
}

struct Client {
    agent: ureq::Agent,
    url: String,
    key: Option<String>,
    transport: Transport,
    settings: Settings,
}

impl Client {
    fn new(settings: Settings, transport: Transport) -> Client {
        // ureq is built without a default TLS provider (no aws-lc and its C build): ring. rustls
        // marks it deprecated for want of post-quantum key exchange, which an evaluation's
        // prompts do not need.
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(transport.timeout))
            .http_status_as_error(false)
            .max_idle_connections_per_host(transport.concurrency.max(1))
            .build()
            .into();
        let path = match settings.api {
            Api::Chat => "/chat/completions",
            Api::Completions => "/completions",
        };
        let key = std::env::var(&transport.api_key_env)
            .ok()
            .filter(|k| !k.trim().is_empty());
        Client {
            agent,
            url: format!("{}{path}", settings.base_url),
            key,
            transport,
            settings,
        }
    }

    /// One try: the reply, or (retry?, why).
    fn try_once(&self, body: &Value) -> Result<Reply, (bool, String, Option<Duration>)> {
        let mut req = self
            .agent
            .post(&self.url)
            .header("Content-Type", "application/json");
        if let Some(k) = &self.key {
            req = req.header("Authorization", &format!("Bearer {k}"));
        }
        let resp = match req.send(body.to_string().as_bytes()) {
            Ok(r) => r,
            // Connection refused or reset, a timeout, DNS: the server may come back.
            Err(e) => return Err((true, format!("request failed: {e}"), None)),
        };
        let status = resp.status().as_u16();
        let retry_after = resp
            .headers()
            .get("retry-after")
            .and_then(|h| h.to_str().ok())
            .and_then(|s| s.trim().parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s >= 0.0)
            .map(|s| Duration::from_secs_f64(s.min(120.0)));
        let text = match resp.into_body().read_to_string() {
            Ok(t) => t,
            Err(e) => return Err((true, format!("reading the reply failed: {e}"), None)),
        };
        if status != 200 {
            let why = format!("HTTP {status}: {}", error_message(&text));
            return Err((retryable(status), why, retry_after));
        }
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            (
                false,
                format!("the reply is not JSON ({e}): {}", clip(&text)),
                None,
            )
        })?;
        parse_reply(self.settings.api, &v).map_err(|why| (false, why, None))
    }

    /// Asks for one record, retrying with back-off.
    fn ask(&self, rec: &Record) -> Outcome {
        let body = body(&self.settings, rec);
        let t0 = Instant::now();
        let mut wait = self.transport.backoff;
        let mut last = String::new();
        for attempt in 0..=self.transport.retries {
            match self.try_once(&body) {
                Ok(reply) => {
                    let (completion, restored_stop) = restore_stop(&reply);
                    return Outcome::Answered(Logged {
                        record_id: rec.id.clone(),
                        completion,
                        finish_reason: reply.finish_reason,
                        completion_tokens: reply.completion_tokens,
                        seconds: t0.elapsed().as_secs_f64(),
                        restored_stop,
                    });
                }
                Err((retry, why, after)) => {
                    last = why;
                    if !retry || attempt == self.transport.retries || stop_requested() {
                        break;
                    }
                    std::thread::sleep(after.unwrap_or(wait));
                    wait = (wait * 2).min(Duration::from_secs(60));
                }
            }
        }
        let tries = self.transport.retries + 1;
        Outcome::Failed(format!("{} ({} after up to {tries} tries)", last, self.url))
    }
}

fn stop_requested() -> bool {
    crate::server::http::shutdown::requested()
}

/// The finish of a logged answer, in the evaluation's terms.
fn finish_of(a: &Logged) -> Option<FinishReason> {
    match a.finish_reason.as_deref() {
        Some("stop") if a.completion.trim_end().ends_with(CONTROLS_END) => {
            Some(FinishReason::StopString)
        }
        Some("stop") => Some(FinishReason::Eos),
        Some("length") => Some(FinishReason::MaxTokens),
        _ => None,
    }
}

/// What [`answer_records`] did.
pub struct Answered {
    pub set: CompletionSet,
    /// Answers taken from the log of an earlier run.
    pub reused: usize,
    pub asked: usize,
    pub failed: usize,
    /// A stop was requested (Ctrl-C, SIGTERM) before every record was asked.
    pub interrupted: bool,
}

/// Asks the endpoint for every record that `out`'s log does not already answer, and returns
/// all the answers as a completion set named `name`. With `resume` false, an existing log is
/// discarded.
pub fn answer_records(
    name: &str,
    records: &[Record],
    settings: Settings,
    transport: Transport,
    out: &Path,
    resume: bool,
) -> anyhow::Result<Answered> {
    let (log_path, settings_path) = log_paths(out, name);
    let settings_json = serde_json::to_string_pretty(&settings)?;
    let mut have = HashMap::new();
    if resume {
        if let Ok(old) = std::fs::read_to_string(&settings_path) {
            let old: Settings = serde_json::from_str(&old).map_err(|e| {
                input_error(format!(
                    "{}: {e} (remove it to start over)",
                    settings_path.display()
                ))
            })?;
            if old != settings {
                return Err(input_error(format!(
                    "--resume: the answers in {} were asked with other settings ({}); ask with the same ones, or pass --force to start over",
                    log_path.display(),
                    settings_path.display()
                )));
            }
            have = read_log(&log_path)?;
        }
    } else {
        for p in [&log_path, &settings_path] {
            match std::fs::remove_file(p) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    return Err(anyhow::Error::new(e).context(format!("removing {}", p.display())))
                }
            }
        }
    }
    llmctrl_tasks::atomic::write_atomic(&settings_path, settings_json.as_bytes()).map_err(|e| {
        anyhow::Error::new(e).context(format!("writing {}", settings_path.display()))
    })?;
    let todo: Vec<&Record> = records
        .iter()
        .filter(|r| !have.contains_key(&r.id))
        .collect();
    let reused = records.len() - todo.len();
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| anyhow::Error::new(e).context(format!("opening {}", log_path.display())))?;
    let log = Mutex::new(log);
    let failures = Mutex::new(HashMap::new());
    let answered = Mutex::new(Vec::new());
    let write_error = Mutex::new(None);
    let concurrency = transport.concurrency.max(1).min(todo.len().max(1));
    let progress = transport.progress;
    let client = Arc::new(Client::new(settings.clone(), transport));
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let t0 = Instant::now();
    if progress && !todo.is_empty() {
        eprintln!(
            "endpoint {name}: asking {} for {} answers ({} already in {}), {concurrency} at a time",
            client.url,
            todo.len(),
            reused,
            log_path.display()
        );
    }
    std::thread::scope(|scope| {
        for _ in 0..concurrency {
            scope.spawn(|| loop {
                if stop_requested() {
                    return;
                }
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(rec) = todo.get(i) else { return };
                match client.ask(rec) {
                    Outcome::Answered(a) => {
                        let line = serde_json::to_string(&a).unwrap_or_default();
                        let mut f = log.lock().unwrap_or_else(|p| p.into_inner());
                        if let Err(e) = writeln!(f, "{line}").and_then(|_| f.flush()) {
                            write_error
                                .lock()
                                .unwrap_or_else(|p| p.into_inner())
                                .get_or_insert(e);
                        }
                        drop(f);
                        answered.lock().unwrap_or_else(|p| p.into_inner()).push(a);
                    }
                    Outcome::Failed(why) => {
                        failures
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .insert(rec.id.clone(), why);
                    }
                }
                let n = done.fetch_add(1, Ordering::SeqCst) + 1;
                if progress && (n.is_multiple_of(10) || n == todo.len()) {
                    let failed = failures.lock().map_or(0, |f| f.len());
                    eprintln!(
                        "endpoint {name}: {n}/{} answered ({failed} failed), {:.2} answers/s",
                        todo.len(),
                        n as f64 / t0.elapsed().as_secs_f64().max(1e-9)
                    );
                }
            });
        }
    });
    if let Some(e) = write_error.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(anyhow::Error::new(e).context(format!("appending to {}", log_path.display())));
    }
    let failures = failures.into_inner().unwrap_or_else(|p| p.into_inner());
    let new = answered.into_inner().unwrap_or_else(|p| p.into_inner());
    let asked = done.load(Ordering::SeqCst);
    let interrupted = asked < todo.len();
    let mut set = CompletionSet::new(name, &client.url);
    let failed = failures.len();
    for a in have.into_values().chain(new) {
        set.details.insert(
            a.record_id.clone(),
            CompletionDetail {
                tokens: a.completion_tokens.unwrap_or(0),
                finish: finish_of(&a),
                seconds: a.seconds,
            },
        );
        set.answers.insert(a.record_id, a.completion);
    }
    set.failures = failures;
    let s = &client.settings;
    let decoding = if s.temperature == 0.0 {
        "greedy".to_string()
    } else {
        format!(
            "sampled, T = {}{}",
            s.temperature,
            s.seed.map_or(String::new(), |x| format!(", seed {x}"))
        )
    };
    set.description = Some(format!(
        "{} model '{}' via {} ({decoding})",
        s.base_url,
        s.model,
        match s.api {
            Api::Chat => "/chat/completions",
            Api::Completions => "/completions",
        }
    ));
    Ok(Answered {
        set,
        reused,
        asked,
        failed,
        interrupted,
    })
}

#[cfg(test)]
mod tests;
