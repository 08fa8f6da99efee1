//! `llmctrl serve-reward`: llmctrl's rewards over HTTP, for RL engines that call a remote
//! reward. The numbers are those of `llmctrl reward` and the Python `llmctrl.reward()`
//! (`llmctrl_eval::rewards`).
//!
//! - `POST /get_reward`: OpenRLHF's remote reward model (`--remote_rm_url
//!   http://HOST:PORT/get_reward`): `{"query": [...], "prompts": [...], "labels": [...]}` →
//!   `{"rewards": [...], "scores": [...], "extra_logs": {...}}`, each row's system and start
//!   read from its label as the Python adapter reads them (`llmctrl_eval::openrlhf`).
//! - `POST /v1/reward`: llmctrl's batch, `{"system", "states", "completions", "progress"}` →
//!   `{"system", "progress", "rewards", "results"}`, one `llmctrl reward --json` object per
//!   completion.
//! - `GET /health`.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

use llmctrl_control::systems::{by_name, NAMES};
use llmctrl_eval::openrlhf::{self, Defaults};
use llmctrl_eval::rewards::{score_batch, Scored, StateSpec};
use llmctrl_tasks::input::check_progress;
use llmctrl_tasks::Task;
use serde_json::{json, Map, Value};

use super::http::{respond_error, respond_json, Request};
use super::openai::{get, kind_of, object, ApiError};

/// The systems requests may name: every built-in, and the system files the server was
/// started with (by their name, their path as given and their full path). A client cannot
/// make the server read a file.
pub struct Systems {
    tasks: BTreeMap<String, Arc<Task>>,
    /// The system of labels that name none: the first `--system`.
    default: Option<String>,
}

impl Systems {
    /// The built-ins and `loaded` (each `--system` value with its system), the first of
    /// `loaded` the default.
    pub fn new(loaded: Vec<(String, Box<dyn llmctrl_control::system::System>)>) -> Systems {
        let mut tasks: BTreeMap<String, Arc<Task>> = NAMES
            .iter()
            .filter_map(|n| by_name(n).map(|s| (n.to_string(), Arc::new(Task::from_system(s)))))
            .collect();
        let mut default = None;
        for (value, sys) in loaded {
            let name = sys.name().to_string();
            let task = Arc::new(Task::from_system(sys));
            default.get_or_insert_with(|| name.clone());
            if let Ok(full) = std::fs::canonicalize(&value) {
                tasks.insert(full.to_string_lossy().to_string(), task.clone());
            }
            tasks.insert(value, task.clone());
            tasks.insert(name, task);
        }
        Systems { tasks, default }
    }

    /// The names requests may use (built-ins and the files' system names).
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .tasks
            .values()
            .map(|t| t.system().name().to_string())
            .collect();
        names.sort();
        names.dedup();
        names
    }

    pub fn default_system(&self) -> Option<&str> {
        self.default.as_deref()
    }

    pub fn task(&self, name: &str) -> Result<&Task, String> {
        self.tasks.get(name.trim()).map(Arc::as_ref).ok_or_else(|| {
            format!(
                "unknown system '{name}': this server knows {} (a system file is served when \
                 the server starts with --system FILE)",
                self.names().join(", ")
            )
        })
    }
}

/// What the request handlers share.
pub struct RewardApp {
    pub systems: Systems,
    /// The GRPO progress of requests that give none (OpenRLHF's never do).
    pub progress: f64,
    /// Most completions in one request.
    pub max_batch: usize,
    pub stopping: Arc<AtomicBool>,
    pub log_requests: bool,
    requests: AtomicU64,
    completions: AtomicU64,
}

const ROUTES: &str = "GET /health, POST /get_reward (OpenRLHF), POST /v1/reward";

impl RewardApp {
    pub fn new(
        systems: Systems,
        progress: f64,
        max_batch: usize,
        stopping: Arc<AtomicBool>,
        log_requests: bool,
    ) -> RewardApp {
        RewardApp {
            systems,
            progress,
            max_batch,
            stopping,
            log_requests,
            requests: AtomicU64::new(0),
            completions: AtomicU64::new(0),
        }
    }

    /// Routes one request.
    pub fn handle(&self, req: Request<'_>, body: Vec<u8>) {
        let t0 = Instant::now();
        let method = req.method().to_string();
        let path = req.path().to_string();
        let answer = match (method.as_str(), path.as_str()) {
            ("GET", "/health") => Ok(self.health()),
            ("POST", "/get_reward") => self.openrlhf(&body).map(|v| (200, v)),
            ("POST", "/v1/reward") => self.batch(&body).map(|v| (200, v)),
            (_, "/health" | "/get_reward" | "/v1/reward") => Err(ApiError::new(
                405,
                "invalid_request_error",
                format!("{method} is not allowed on {path}"),
            )),
            _ => Err(ApiError::new(
                404,
                "not_found_error",
                format!("no route {method} {path} (this server has {ROUTES})"),
            )),
        };
        let (status, n) = match answer {
            Ok((status, v)) => {
                let n = v["rewards"].as_array().map_or(0, Vec::len);
                let _ = respond_json(req, status, &v);
                (status, n)
            }
            Err(e) => {
                let _ = respond_error(req, &e);
                (e.status, 0)
            }
        };
        if status == 200 && n > 0 {
            self.requests.fetch_add(1, Ordering::Relaxed);
            self.completions.fetch_add(n as u64, Ordering::Relaxed);
        }
        if self.log_requests {
            eprintln!(
                "{method} {path} {status} {n} completions {:.1} ms",
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
    }

    fn health(&self) -> (u16, Value) {
        let stopping = self.stopping.load(Ordering::SeqCst);
        let v = json!({
            "status": if stopping { "stopping" } else { "ok" },
            "systems": self.systems.names(),
            "default_system": self.systems.default_system(),
            "progress": self.progress,
            "requests": self.requests.load(Ordering::Relaxed),
            "completions": self.completions.load(Ordering::Relaxed),
        });
        (if stopping { 503 } else { 200 }, v)
    }

    /// A batch of `n` completions within `--max-batch` (each distinct start costs an expert
    /// solve: one request must not hold the cores for minutes).
    fn check_batch(&self, n: usize) -> Result<(), ApiError> {
        if n <= self.max_batch {
            return Ok(());
        }
        Err(ApiError::new(
            413,
            "invalid_request_error",
            format!(
                "the request has {n} completions; this server scores at most {} per request (--max-batch): split the batch",
                self.max_batch
            ),
        )
        .with_code("batch_too_large"))
    }

    fn progress_of(&self, m: &Map<String, Value>) -> Result<f64, ApiError> {
        let Some(p) = get(m, "progress") else {
            return Ok(self.progress);
        };
        let p = p.as_f64().ok_or_else(|| {
            ApiError::invalid(
                "progress",
                format!("progress: expected a number in [0, 1], got {}", kind_of(p)),
            )
        })?;
        check_progress(p).map_err(|e| ApiError::invalid("progress", e.0))?;
        Ok(p)
    }

    /// OpenRLHF's `{"query", "prompts", "labels"}`.
    fn openrlhf(&self, body: &[u8]) -> Result<Value, ApiError> {
        let m = object(body)?;
        let queries = strings(&m, "query")?;
        self.check_batch(queries.len())?;
        let prompts = match get(&m, "prompts") {
            None => Vec::new(),
            Some(_) => list(&m, "prompts", "")?
                .iter()
                .map(|p| p.as_str().map(String::from))
                .collect(),
        };
        let labels = list(
            &m,
            "labels",
            "one per query ({\"system\", \"initial_state\"} or a bare start)",
        )?;
        let progress = self.progress_of(&m)?;
        let defaults = Defaults {
            system: self.systems.default_system(),
            source: "serve-reward --system",
        };
        let rows = openrlhf::read_rows(&queries, &prompts, labels, defaults)
            .map_err(|e| ApiError::invalid("labels", e))?;
        let scored = openrlhf::score_rows(&rows, &|name| self.systems.task(name), progress)
            .map_err(|e| ApiError::invalid("labels", e))?;
        Ok(openrlhf::reply(&scored))
    }

    /// llmctrl's `{"system", "states", "completions", "progress"}`.
    fn batch(&self, body: &[u8]) -> Result<Value, ApiError> {
        let m = object(body)?;
        let name = match get(&m, "system") {
            Some(Value::String(s)) => s.clone(),
            None => self
                .systems
                .default_system()
                .map(String::from)
                .ok_or_else(|| {
                    ApiError::invalid(
                        "system",
                        "system: required (a built-in name, or a system file the server was started with)",
                    )
                })?,
            Some(other) => {
                return Err(ApiError::invalid(
                    "system",
                    format!("system: expected a system name, got {}", kind_of(other)),
                ))
            }
        };
        let task = self
            .systems
            .task(&name)
            .map_err(|e| ApiError::invalid("system", e))?;
        let states: Vec<StateSpec> = list(
            &m,
            "states",
            "one start per completion (a list of numbers or a text such as '0.5,-0.3')",
        )?
        .iter()
        .enumerate()
        .map(|(i, s)| openrlhf::state_value(s, &format!("states[{i}]")))
        .collect::<Result<_, _>>()
        .map_err(|e| ApiError::invalid("states", e))?;
        let texts = strings(&m, "completions")?;
        self.check_batch(texts.len())?;
        if states.len() != texts.len() {
            return Err(ApiError::invalid(
                "states",
                format!(
                    "states and completions differ in length: {} states, {} completions (give each completion its own state)",
                    states.len(),
                    texts.len()
                ),
            ));
        }
        let progress = self.progress_of(&m)?;
        let s0 = states
            .iter()
            .enumerate()
            .map(|(i, s)| {
                s.resolve(task.system())
                    .map_err(|e| ApiError::invalid("states", format!("states[{i}]: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let scored = score_batch(task, &s0, &texts, progress).map_err(|e| {
            // The state passed its checks; the expert or zero control failed on it.
            ApiError::new(
                422,
                "invalid_request_error",
                format!("states[{}]: {}", e.row, e.message),
            )
        })?;
        Ok(json!({
            "system": task.system().name(),
            "progress": progress,
            "rewards": scored.iter().map(|s| s.reward.total).collect::<Vec<_>>(),
            "results": scored.iter().map(Scored::to_json).collect::<Vec<_>>(),
        }))
    }
}

/// `m[key]`, a list; `needed` says what it holds, for the message when it is missing.
fn list<'m>(m: &'m Map<String, Value>, key: &str, needed: &str) -> Result<&'m [Value], ApiError> {
    match get(m, key) {
        Some(Value::Array(a)) => Ok(a),
        None => Err(ApiError::invalid(key, format!("{key}: required, {needed}"))),
        Some(other) => Err(ApiError::invalid(
            key,
            format!("{key}: expected a list, got {}", kind_of(other)),
        )),
    }
}

/// `m[key]` as a list of strings.
fn strings(m: &Map<String, Value>, key: &str) -> Result<Vec<String>, ApiError> {
    list(m, key, "a list of strings")?
        .iter()
        .enumerate()
        .map(|(i, s)| {
            s.as_str().map(String::from).ok_or_else(|| {
                ApiError::invalid(
                    key,
                    format!("{key}[{i}]: expected a string, got {}", kind_of(s)),
                )
            })
        })
        .collect()
}
