//! Continuous batching over the batched KV-cache decode of `llmctrl-lm`.
//!
//! One engine thread owns the model. Each loop turn it
//! 1. admits the requests that arrived (up to `max_batch` rows): each prompt is prefilled on its
//!    own and its cache row joins the running batch;
//! 2. samples one token for every row from that row's logits, with the row's own sampler
//!    settings and seeded RNG, and sends the new text to the row's client;
//! 3. drops the rows that ended (EOS, a stop string, the token budget, or a client that went
//!    away) and runs one [`DecodeWeights::step`] for the rest.
//!
//! So a request joins the batch at the next step after it arrives and leaves it at the step it
//! ends; nobody waits for the slowest row of a batch. The decode step of a row does not depend
//! on the other rows (each has its own cache and position), so a served answer is the answer
//! `llmctrl generate` and `llmctrl eval` give for the same prompt and sampler.
//!
//! A prompt's prefill runs between two decode steps and holds the running rows for its
//! duration (no chunked prefill).

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;

use llmctrl_lm::generation::{sample_token, FinishReason, SamplingConfig};
use llmctrl_lm::{DecodeFormat, DecodeWeights, KvCache, Model, Tokenizer};
use rand::rngs::StdRng;
use rand::SeedableRng;

/// One completion to generate.
pub struct Job {
    /// The prompt's token ids (not empty, shorter than the model's context).
    pub prompt: Vec<u32>,
    /// Sampler settings; `max_new_tokens` is the budget, `stop_strings` end the completion.
    pub sampling: SamplingConfig,
    /// Keep a matched stop string at the end of the text (vLLM's
    /// `include_stop_str_in_output`); OpenAI's default drops it.
    pub include_stop: bool,
    /// Which choice of its request this is.
    pub index: usize,
    /// Where the text goes; a closed receiver cancels the job at the next step.
    pub events: Sender<(usize, Event)>,
}

/// What a job reports, in order: text deltas, then one `Done` or one `Failed`.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Text(String),
    Done(Finish),
    Failed(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Finish {
    pub reason: FinishReason,
    /// The stop string that ended the text (vLLM's `stop_reason`).
    pub stop: Option<String>,
    pub prompt_tokens: usize,
    pub completion_tokens: usize,
}

/// Counters the health endpoint and the logs show.
#[derive(Default)]
pub struct EngineStats {
    /// Jobs submitted and not yet admitted.
    pub queued: AtomicUsize,
    /// Rows in the running batch.
    pub active: AtomicUsize,
    pub completed: AtomicU64,
    pub generated_tokens: AtomicU64,
    pub steps: AtomicU64,
}

/// How large the running batch and its queue may grow.
#[derive(Debug, Clone, Copy)]
pub struct EngineLimits {
    /// Rows decoded together.
    pub max_batch: usize,
    /// Jobs waiting for a row; more are refused (HTTP 503).
    pub max_queue: usize,
}

/// Why a job was not taken.
#[derive(Debug, Clone, PartialEq)]
pub enum SubmitError {
    /// The queue is full.
    Overloaded,
    /// The engine thread has stopped (it failed, or the server is stopping).
    Stopped,
}

/// The handle request handlers submit jobs through; clones share the engine. When the last one
/// is dropped, the engine finishes its running rows and its thread ends.
#[derive(Clone)]
pub struct Engine {
    tx: SyncSender<Job>,
    pub stats: Arc<EngineStats>,
    pub tokenizer: Arc<Tokenizer>,
    /// The model's context length (prompt + completion).
    pub max_positions: usize,
}

impl Engine {
    /// Starts the engine thread on `model`; its decode weights are built here, once, held as
    /// `format`.
    pub fn start(
        model: Model,
        tokenizer: Tokenizer,
        limits: EngineLimits,
        format: DecodeFormat,
    ) -> anyhow::Result<(Engine, JoinHandle<()>)> {
        let weights = DecodeWeights::with_format(&model, format)?;
        let (tx, rx) = mpsc::sync_channel(limits.max_queue.max(1));
        let stats = Arc::new(EngineStats::default());
        let tokenizer = Arc::new(tokenizer);
        let max_positions = model.cfg.max_position_embeddings;
        let worker = Worker {
            model,
            weights,
            tokenizer: tokenizer.clone(),
            stats: stats.clone(),
            max_batch: limits.max_batch.max(1),
            rows: Vec::new(),
            cache: KvCache::default(),
        };
        let thread = std::thread::Builder::new()
            .name("llmctrl-engine".into())
            .spawn(move || worker.run(rx))?;
        Ok((
            Engine {
                tx,
                stats,
                tokenizer,
                max_positions,
            },
            thread,
        ))
    }

    /// Queues `job`; its events arrive on the job's sender.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        self.stats.queued.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(job) {
            Ok(()) => Ok(()),
            Err(e) => {
                self.stats.queued.fetch_sub(1, Ordering::SeqCst);
                Err(match e {
                    TrySendError::Full(_) => SubmitError::Overloaded,
                    TrySendError::Disconnected(_) => SubmitError::Stopped,
                })
            }
        }
    }
}

/// A running completion.
struct Row {
    job: Job,
    rng: StdRng,
    /// Logits (V,) of the next token.
    logits: Vec<f32>,
    tokens: Vec<u32>,
    text: TextStream,
    eos: Vec<u32>,
}

struct Worker {
    model: Model,
    weights: DecodeWeights,
    tokenizer: Arc<Tokenizer>,
    stats: Arc<EngineStats>,
    max_batch: usize,
    /// Row i of `rows` is row i of `cache`.
    rows: Vec<Row>,
    cache: KvCache,
}

impl Worker {
    fn run(mut self, rx: Receiver<Job>) {
        loop {
            if self.rows.is_empty() {
                // Idle: wait for work; every handle dropped means the server is done.
                match rx.recv() {
                    Ok(job) => self.admit(job),
                    Err(_) => return,
                }
            }
            while self.rows.len() < self.max_batch {
                match rx.try_recv() {
                    Ok(job) => self.admit(job),
                    Err(TryRecvError::Empty) | Err(TryRecvError::Disconnected) => break,
                }
            }
            self.stats.active.store(self.rows.len(), Ordering::SeqCst);
            if !self.rows.is_empty() {
                self.step();
            }
            self.stats.active.store(self.rows.len(), Ordering::SeqCst);
        }
    }

    /// Prefills `job`'s prompt and adds its row to the batch (or reports why not).
    fn admit(&mut self, job: Job) {
        self.stats.queued.fetch_sub(1, Ordering::SeqCst);
        let max_pos = self.model.cfg.max_position_embeddings;
        if job.prompt.is_empty() || job.prompt.len() >= max_pos {
            let why = format!(
                "the prompt has {} tokens; the model's context holds {max_pos} (prompt + completion)",
                job.prompt.len()
            );
            let _ = job.events.send((job.index, Event::Failed(why)));
            return;
        }
        let (mut row, logits) = match self.model.prefill(&job.prompt) {
            Ok(r) => r,
            Err(e) => {
                let _ = job
                    .events
                    .send((job.index, Event::Failed(format!("prefill: {e}"))));
                return;
            }
        };
        // Room for every new position up front (as `generate` does): growing the cache step
        // by step copies it again and again.
        let kv_row = self.model.cfg.num_kv_heads() * self.model.cfg.head_dim();
        let room = job.sampling.max_new_tokens.min(max_pos) * kv_row;
        for (k, v) in row.layers.iter_mut() {
            k.reserve(room);
            v.reserve(room);
        }
        self.cache.rows.push(row);
        let eos = if job.sampling.eos_ids.is_empty() {
            self.tokenizer.eos_ids.clone()
        } else {
            job.sampling.eos_ids.clone()
        };
        self.rows.push(Row {
            rng: StdRng::seed_from_u64(job.sampling.seed),
            text: TextStream::new(job.sampling.stop_strings.clone(), job.include_stop),
            logits,
            tokens: Vec::new(),
            eos,
            job,
        });
    }

    /// Samples one token per row, reports it, retires the rows that ended and decodes the rest.
    fn step(&mut self) {
        let max_pos = self.model.cfg.max_position_embeddings;
        let mut keep = Vec::with_capacity(self.rows.len());
        let mut next = Vec::with_capacity(self.rows.len());
        for (r, row) in self.rows.iter_mut().enumerate() {
            let (t, _logprob) = match sample_token(&row.logits, &row.job.sampling, &mut row.rng) {
                Ok(x) => x,
                Err(e) => {
                    let _ = row
                        .job
                        .events
                        .send((row.job.index, Event::Failed(format!("sampling: {e}"))));
                    keep.push(false);
                    continue;
                }
            };
            row.tokens.push(t);
            self.stats.generated_tokens.fetch_add(1, Ordering::Relaxed);
            let mut finish = None;
            let mut stop = None;
            let delta = if row.eos.contains(&t) {
                finish = Some(FinishReason::Eos);
                String::new()
            } else {
                match row.text.push(&self.tokenizer, &row.tokens) {
                    Ok(Pushed { text, stopped }) => {
                        if stopped.is_some() {
                            finish = Some(FinishReason::StopString);
                            stop = stopped;
                        }
                        text
                    }
                    Err(e) => {
                        let _ = row
                            .job
                            .events
                            .send((row.job.index, Event::Failed(format!("decoding: {e}"))));
                        keep.push(false);
                        continue;
                    }
                }
            };
            if finish.is_none() {
                if row.tokens.len() >= row.job.sampling.max_new_tokens {
                    finish = Some(FinishReason::MaxTokens);
                } else if self.cache.rows[r].len + 1 >= max_pos {
                    finish = Some(FinishReason::ContextLimit);
                }
            }
            let mut alive = true;
            let mut delta = delta;
            if finish.is_some() && !matches!(finish, Some(FinishReason::StopString)) {
                delta.push_str(&row.text.finish(&self.tokenizer, &row.tokens));
            }
            if !delta.is_empty() {
                alive = row
                    .job
                    .events
                    .send((row.job.index, Event::Text(delta)))
                    .is_ok();
            }
            if let Some(reason) = finish {
                let done = Finish {
                    reason,
                    stop: stop.take(),
                    prompt_tokens: row.job.prompt.len(),
                    completion_tokens: row.tokens.len(),
                };
                let _ = row.job.events.send((row.job.index, Event::Done(done)));
                self.stats.completed.fetch_add(1, Ordering::Relaxed);
                alive = false;
            }
            keep.push(alive);
            if alive {
                next.push(t);
            }
        }
        let mut i = 0;
        self.rows.retain(|_| {
            let k = keep[i];
            i += 1;
            k
        });
        self.cache.retain(&keep);
        if self.rows.is_empty() {
            return;
        }
        match self.weights.step(&next, &mut self.cache) {
            Ok(flat) => {
                let vocab = self.model.cfg.vocab_size;
                for (row, l) in self.rows.iter_mut().zip(flat.chunks_exact(vocab)) {
                    row.logits.clear();
                    row.logits.extend_from_slice(l);
                }
                self.stats.steps.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                // A failed step leaves the caches in an unknown state: every row ends.
                for row in self.rows.drain(..) {
                    let _ = row
                        .job
                        .events
                        .send((row.job.index, Event::Failed(format!("decode step: {e}"))));
                }
                self.cache.rows.clear();
            }
        }
    }
}

/// What one new token added to a completion's text.
#[derive(Debug, PartialEq)]
pub struct Pushed {
    /// Text that may be sent now.
    pub text: String,
    /// The stop string that was completed; `text` is then the last of the completion.
    pub stopped: Option<String>,
}

/// The text of a completion as its tokens arrive: incremental detokenisation (a token's text
/// is the growth of the decoded text of a few tokens before it, so multi-byte characters
/// split across tokens come out whole), and stop strings that hold back any tail that may
/// still become one.
pub struct TextStream {
    stops: Vec<String>,
    include_stop: bool,
    /// Tokens before `prefix_offset` are decoded and final.
    prefix_offset: usize,
    read_offset: usize,
    /// All final text so far.
    text: String,
    /// Bytes of `text` already sent.
    sent: usize,
}

impl TextStream {
    pub fn new(stops: Vec<String>, include_stop: bool) -> Self {
        TextStream {
            stops: stops.into_iter().filter(|s| !s.is_empty()).collect(),
            include_stop,
            prefix_offset: 0,
            read_offset: 0,
            text: String::new(),
            sent: 0,
        }
    }

    /// Adds the newest token (the last of `tokens`, which holds the whole completion).
    pub fn push(&mut self, tok: &Tokenizer, tokens: &[u32]) -> llmctrl_lm::Result<Pushed> {
        let before = tok.decode(&tokens[self.prefix_offset..self.read_offset])?;
        let after = tok.decode(&tokens[self.prefix_offset..])?;
        if after.len() > before.len() && !after.ends_with('\u{FFFD}') {
            if let Some(new) = after.get(before.len()..) {
                if after.starts_with(before.as_str()) {
                    self.text.push_str(new);
                    self.prefix_offset = self.read_offset;
                    self.read_offset = tokens.len();
                }
            }
        }
        // A stop string may only end in the new text: search from where it could start.
        let longest = self.stops.iter().map(String::len).max().unwrap_or(0);
        let mut from = self.sent.saturating_sub(longest);
        while !self.text.is_char_boundary(from) {
            from -= 1;
        }
        let hit = self
            .stops
            .iter()
            .filter_map(|s| self.text[from..].find(s.as_str()).map(|p| (from + p, s)))
            .min_by_key(|&(at, s)| (at, s.len()));
        if let Some((at, stop)) = hit {
            let (len, stop) = (stop.len(), stop.clone());
            let end = if self.include_stop { at + len } else { at };
            let end = end.max(self.sent);
            let out = self.text[self.sent..end].to_string();
            self.text.truncate(end);
            self.sent = end;
            return Ok(Pushed {
                text: out,
                stopped: Some(stop),
            });
        }
        // Hold back the longest tail that is the start of a stop string.
        let mut safe = self.text.len();
        for s in &self.stops {
            for k in (1..s.len()).rev() {
                if self.text.len() >= k && s.is_char_boundary(k) && self.text.ends_with(&s[..k]) {
                    safe = safe.min(self.text.len() - k);
                    break;
                }
            }
        }
        let safe = safe.max(self.sent);
        let out = self.text[self.sent..safe].to_string();
        self.sent = safe;
        Ok(Pushed {
            text: out,
            stopped: None,
        })
    }

    /// The rest of the text once the completion has ended without a stop string: what was
    /// held back, and the tokens that did not yet make whole characters (decoded lossily).
    pub fn finish(&mut self, tok: &Tokenizer, tokens: &[u32]) -> String {
        if self.read_offset < tokens.len() {
            let before = tok
                .decode(&tokens[self.prefix_offset..self.read_offset])
                .unwrap_or_default();
            let after = tok
                .decode(&tokens[self.prefix_offset..])
                .unwrap_or_default();
            if let Some(new) = after.strip_prefix(before.as_str()) {
                self.text.push_str(new);
            }
            self.prefix_offset = tokens.len();
            self.read_offset = tokens.len();
        }
        let out = self.text[self.sent..].to_string();
        self.sent = self.text.len();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokenizer() -> Tokenizer {
        let corpus = ["<CONTROLS> 0.1, 0.2 </CONTROLS> héllo wörld"; 4];
        llmctrl_lm::tokenizer::train_bpe(&corpus, 300).unwrap()
    }

    /// Feeds `text` token by token and returns what was sent and whether a stop ended it.
    fn stream(text: &str, stops: &[&str], include: bool) -> (String, bool) {
        let tok = tokenizer();
        let ids = tok.encode(text).unwrap();
        let mut s = TextStream::new(stops.iter().map(|s| s.to_string()).collect(), include);
        let mut out = String::new();
        for n in 1..=ids.len() {
            let p = s.push(&tok, &ids[..n]).unwrap();
            out.push_str(&p.text);
            if p.stopped.is_some() {
                return (out, true);
            }
        }
        out.push_str(&s.finish(&tok, &ids));
        (out, false)
    }

    #[test]
    fn streamed_text_is_the_decoded_text() {
        let text = "héllo wörld 0.1, 0.2";
        assert_eq!(stream(text, &[], false), (text.to_string(), false));
    }

    #[test]
    fn a_stop_string_ends_the_text_and_is_dropped_or_kept() {
        let text = "<CONTROLS> 0.1, 0.2 </CONTROLS> héllo";
        assert_eq!(
            stream(text, &["</CONTROLS>"], false),
            ("<CONTROLS> 0.1, 0.2 ".to_string(), true)
        );
        assert_eq!(
            stream(text, &["</CONTROLS>"], true),
            ("<CONTROLS> 0.1, 0.2 </CONTROLS>".to_string(), true)
        );
        // A stop string split over several tokens.
        assert_eq!(
            stream("héllo wörld", &["lo wö"], false),
            ("hél".to_string(), true)
        );
    }

    #[test]
    fn a_tail_that_might_start_a_stop_string_is_held_then_released() {
        // "wör" could begin "wörx" until the text ends.
        assert_eq!(
            stream("héllo wör", &["wörx"], false),
            ("héllo wör".to_string(), false)
        );
    }
}
