//! `llmctrl serve-reward`: llmctrl's rewards over HTTP for RL engines that call a remote
//! reward (OpenRLHF's `--remote_rm_url`, or any client of `/v1/reward`).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use crate::input::{input_error, load_system};
use crate::server::http::{self, Limits};
use crate::server::reward::{RewardApp, Systems};

#[derive(clap::Args)]
pub struct Args {
    /// A system file such as examples/systems/pendulum.toml (docs/systems.md) or a built-in
    /// name, served besides the built-ins; repeat it for several. The first is the system of
    /// OpenRLHF labels that name none (bare starts) and of `/v1/reward` requests without
    /// `system`. Requests can name only the built-ins and these: a client never makes the
    /// server read a file.
    #[arg(long, value_parser = crate::args::SystemValue::default())]
    pub system: Vec<String>,
    /// Address to listen on. Keep 127.0.0.1 unless the port is protected: the server has no
    /// authentication.
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port to listen on (0: any free port; the one chosen is printed).
    #[arg(long, default_value_t = 8001)]
    pub port: u16,
    /// GRPO progress in [0, 1] of requests that give none (OpenRLHF's never do): it picks the
    /// curriculum weights (0–0.4 format-heavy, 0.4–0.8 balanced, 0.8–1 control-heavy).
    #[arg(long, default_value_t = 1.0)]
    pub progress: f64,
    /// Most completions in one request; a larger batch gets 413 (each distinct start costs an
    /// expert solve, up to 50 ms of a core).
    #[arg(long, default_value_t = 16384)]
    pub max_batch: usize,
    /// Connections handled at once (the pool's workers; the rewards themselves are computed
    /// on all cores); more wait in the queue.
    #[arg(long, default_value_t = 64)]
    pub max_connections: usize,
    /// Connections that may wait for a worker; beyond, connections get 503. A keep-alive
    /// connection gives its worker up between requests when others wait.
    #[arg(long, default_value_t = 1024)]
    pub max_queue: usize,
    /// Largest request body in bytes; a larger one gets 413.
    #[arg(long, default_value_t = 16 << 20)]
    pub max_request_bytes: usize,
    /// Seconds a client may take to send a whole request (and to take each write of the
    /// answer); a slower one gets 408 and is disconnected, an idle keep-alive connection is
    /// closed. Fractions are allowed (0.5).
    #[arg(long, default_value_t = 10.0, value_parser = http::parse_timeout)]
    pub read_timeout: f64,
    /// Seconds requests in flight may take to finish after SIGTERM or Ctrl-C.
    #[arg(long, default_value_t = 30)]
    pub shutdown_timeout: u64,
    /// Print one line per request (method, path, status, completions, time) on stderr.
    #[arg(long)]
    pub log_requests: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.max_connections == 0 || args.max_request_bytes == 0 || args.max_batch == 0 {
        return Err(input_error(
            "--max-connections, --max-request-bytes and --max-batch must be at least 1",
        ));
    }
    llmctrl_tasks::input::check_progress(args.progress).map_err(|e| input_error(e.0))?;
    let loaded = args
        .system
        .iter()
        .map(|value| load_system(value).map(|l| (value.clone(), l.sys)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let systems = Systems::new(loaded);
    eprintln!(
        "serving the rewards of {} at progress {}{}",
        systems.names().join(", "),
        args.progress,
        systems
            .default_system()
            .map(|s| format!(" (default system {s})"))
            .unwrap_or_default()
    );
    let stopping = Arc::new(AtomicBool::new(false));
    let app = Arc::new(RewardApp::new(
        systems,
        args.progress,
        args.max_batch,
        stopping.clone(),
        args.log_requests,
    ));
    let handler: Arc<http::Handler> = Arc::new(move |req, body| app.handle(req, body));
    let limits = Limits {
        max_body_bytes: args.max_request_bytes,
        max_in_flight: args.max_connections,
        max_queue: args.max_queue,
        shutdown_grace: Duration::from_secs(args.shutdown_timeout),
        read_timeout: Duration::from_secs_f64(args.read_timeout),
    };
    http::serve(
        &http::listen_address(&args.host, args.port),
        limits,
        stopping,
        handler,
    )?;
    Ok(())
}
