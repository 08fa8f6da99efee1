//! `llmctrl serve`: a model (optionally with a LoRA adapter) behind the OpenAI API, with
//! concurrent requests decoded together in one running batch.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use crate::args::ModelArgs;
use crate::input::input_error;
use crate::server::engine::{Engine, EngineLimits};
use crate::server::http::{self, Limits};
use crate::server::App;
use llmctrl_lm::DecodeFormat;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub model: ModelArgs,
    /// The model id clients name in requests and `/v1/models` lists (default: the adapter's or
    /// model's directory name).
    #[arg(long)]
    pub served_model_name: Option<String>,
    /// Address to listen on. Keep 127.0.0.1 unless the port is protected: the server has no
    /// authentication.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port to listen on (0: any free port; the one chosen is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Completions decoded together in the running batch; more wait in the queue.
    #[arg(long, default_value_t = 32)]
    pub max_batch: usize,
    /// Completions that may wait for a place in the batch; beyond, requests get 503.
    #[arg(long, default_value_t = 256)]
    pub max_queue: usize,
    /// Connections handled at once (streams and idle keep-alive connections included);
    /// beyond, connections get 503.
    #[arg(long, default_value_t = 512)]
    pub max_connections: usize,
    /// Largest request body in bytes; a larger one gets 413.
    #[arg(long, default_value_t = 1 << 20)]
    pub max_request_bytes: usize,
    /// New tokens of a request that sets no max_tokens (always clipped to the context).
    #[arg(long, default_value_t = 1024)]
    pub max_tokens: usize,
    /// Seconds a client may take to send a whole request (and to take each write of the
    /// answer); a slower one gets 408, an idle keep-alive connection is closed.
    #[arg(long, default_value_t = 30.0, value_parser = crate::server::http::parse_timeout)]
    pub read_timeout: f64,
    /// Seconds requests in flight may take to finish after SIGTERM or Ctrl-C.
    #[arg(long, default_value_t = 30)]
    pub shutdown_timeout: u64,
    /// Seed of the requests that give no `seed` (request k uses seed + k).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one line per request (method, path, status, time) on stderr.
    #[arg(long)]
    pub log_requests: bool,
    /// How the decode step holds the weights: `f32` (what the model computes) or `q8` (8-bit
    /// blocks of 32, a quarter of the bytes: faster on large models, each weight off by at
    /// most half its block's scale). Prefill always runs in f32.
    #[arg(long, default_value = "f32", value_parser = parse_decode_weights)]
    pub decode_weights: DecodeFormat,
}

fn parse_decode_weights(s: &str) -> Result<DecodeFormat, String> {
    DecodeFormat::parse(s).ok_or_else(|| format!("'{s}': expected f32 or q8"))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.max_batch == 0 || args.max_queue == 0 || args.max_connections == 0 {
        return Err(input_error(
            "--max-batch, --max-queue and --max-connections must be at least 1",
        ));
    }
    if args.max_tokens == 0 {
        return Err(input_error("--max-tokens 0: expected at least 1 token"));
    }
    let name = args
        .served_model_name
        .clone()
        .unwrap_or_else(|| args.model.default_name());
    if name.trim().is_empty() {
        return Err(input_error(
            "--served-model-name: give a non-empty model id",
        ));
    }
    let (model, tok) = super::generate::load_model(&args.model, args.seed)?;
    eprintln!(
        "serving {} as '{name}': {} parameters, context {}, up to {} completions per batch, \
         {:?} decode weights",
        args.model.model,
        model.num_params(),
        model.cfg.max_position_embeddings,
        args.max_batch,
        args.decode_weights
    );
    let limits = EngineLimits {
        max_batch: args.max_batch,
        max_queue: args.max_queue,
    };
    let (engine, engine_thread) = Engine::start(model, tok, limits, args.decode_weights)?;
    let stopping = Arc::new(AtomicBool::new(false));
    let app = Arc::new(App::new(
        engine,
        name,
        args.max_tokens,
        args.seed,
        stopping.clone(),
        args.log_requests,
    ));
    let handler: Arc<http::Handler> = {
        let app = app.clone();
        Arc::new(move |req, body| app.handle(req, body))
    };
    let http_limits = Limits {
        max_body_bytes: args.max_request_bytes,
        max_in_flight: args.max_connections,
        // Beyond the connections, 503 at once: a queued stream would wait for a whole one.
        max_queue: 0,
        shutdown_grace: Duration::from_secs(args.shutdown_timeout),
        read_timeout: Duration::from_secs_f64(args.read_timeout),
    };
    let addr = http::listen_address(&args.host, args.port);
    let unfinished = http::serve(&addr, http_limits, stopping, handler)?;
    // The last engine handles go with the app and the handler: the engine thread then ends.
    // Requests still running after the grace period hold handles of their own; the process
    // ends without waiting for them.
    drop(app);
    if unfinished == 0 {
        let _ = engine_thread.join();
    }
    Ok(())
}
