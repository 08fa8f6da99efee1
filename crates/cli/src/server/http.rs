//! The HTTP side every llmctrl server shares (`serve`, `serve-reward`): the listener, a
//! bounded pool of connection workers, read and write timeouts, request-size limits,
//! keep-alive, server-sent events, and a clean stop on SIGTERM or SIGINT (stop accepting, let
//! the requests in flight finish within a grace period, then return).
//!
//! Handlers are plain functions of a request whose head and body are already read and
//! bounded here; limits and timeouts are this layer's, not code in each handler.
//!
//! What a client cannot do to the server: hold a worker longer than the read timeout by
//! sending slowly or not at all (the whole request, head and body, must arrive within it, and
//! an idle keep-alive connection is closed after it; while others wait for a worker, an idle
//! keep-alive connection yields at once and a silent new one after a second); make it buffer
//! more than the body limit (413) or a head larger than [`MAX_HEAD_BYTES`] (431); take more
//! than the pool's workers and its queue (the next connection gets 503 at once). Every
//! refusal is a JSON error object. What it can still do: hold workers with many requests that
//! trickle in just within the read timeout each; there is no per-client limit, so keep the
//! servers on a private network.
//!
//! Long because it is one connection life cycle (accept, queue, read under one deadline,
//! dispatch, write, keep-alive, drain on stop), whose limits only read right side by side.

use std::collections::VecDeque;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::openai::ApiError;

/// What the server accepts and how long it waits.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest request body; a larger one gets 413.
    pub max_body_bytes: usize,
    /// Connections handled at once: the pool's workers (a stream and a keep-alive connection
    /// hold one each; an idle keep-alive connection gives its worker up to a waiting one).
    pub max_in_flight: usize,
    /// Connections that may wait for a worker; the next one gets 503 at once.
    pub max_queue: usize,
    /// How long requests in flight may take to finish after SIGTERM.
    pub shutdown_grace: Duration,
    /// How long a client may take to send one whole request (head and body) and to take each
    /// write of the answer; an idle keep-alive connection is closed after it.
    pub read_timeout: Duration,
}

/// The largest request head (request line and headers).
pub const MAX_HEAD_BYTES: usize = 32 << 10;

/// Headers a request may have.
const MAX_HEADERS: usize = 100;

/// A body larger than the limit is read and dropped up to this size after the 413 is sent,
/// so that the client, still sending, reads the 413 instead of a reset connection; past it
/// the connection is closed.
const DRAIN_CAP: u64 = 64 << 20;

/// How long a new connection may send nothing while others wait for a worker (at most the
/// read timeout).
const SILENT_GRACE: Duration = Duration::from_secs(1);

/// How often a worker waiting on an idle connection looks whether the server is stopping.
const STOP_POLL: Duration = Duration::from_millis(100);

/// A request handler: the request and its whole body.
pub type Handler = dyn Fn(Request<'_>, Vec<u8>) + Send + Sync;

pub mod shutdown {
    //! SIGTERM and SIGINT ask the server to stop; a second one ends the process at once.

    use std::sync::atomic::{AtomicBool, Ordering};

    static STOP: AtomicBool = AtomicBool::new(false);

    extern "C" fn on_signal(_: libc::c_int) {
        if STOP.swap(true, Ordering::SeqCst) {
            // SAFETY: _exit is async-signal-safe.
            unsafe { libc::_exit(130) };
        }
    }

    /// Installs the handlers of SIGTERM and SIGINT.
    pub fn install() {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: the handler only touches an atomic and calls _exit.
        unsafe {
            libc::signal(libc::SIGTERM, handler);
            libc::signal(libc::SIGINT, handler);
        }
    }

    /// A client that hangs up must fail a write, not end the server.
    pub fn ignore_sigpipe() {
        // SAFETY: SIG_IGN is a valid action.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_IGN);
        }
    }

    pub fn requested() -> bool {
        STOP.load(Ordering::SeqCst)
    }
}

/// One client connection: the socket and the bytes read ahead of the current request.
pub struct Connection {
    stream: TcpStream,
    buf: Vec<u8>,
    /// Whether the connection stays open after the current answer.
    keep_alive: bool,
    /// Whether the current request has been answered.
    answered: bool,
    read_timeout: Duration,
}

/// A request whose head and body have been read; answered by [`respond_json`],
/// [`respond_error`] or [`EventStream::start`].
pub struct Request<'a> {
    method: String,
    url: String,
    /// `x` of HTTP/1.x.
    minor: u8,
    conn: &'a mut Connection,
}

impl Request<'_> {
    pub fn method(&self) -> &str {
        &self.method
    }

    /// The path, without the query.
    pub fn path(&self) -> &str {
        self.url.split('?').next().unwrap_or("")
    }
}

fn header_of<'h>(headers: &'h [(String, String)], name: &str) -> Option<&'h str> {
    headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case(name))
        .map(|(_, v)| v.as_str())
}

fn reason(status: u16) -> &'static str {
    match status {
        100 => "Continue",
        200 => "OK",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        413 => "Content Too Large",
        417 => "Expectation Failed",
        422 => "Unprocessable Content",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        501 => "Not Implemented",
        503 => "Service Unavailable",
        505 => "HTTP Version Not Supported",
        _ => "Status",
    }
}

/// The bytes of a whole JSON response.
fn json_response(status: u16, v: &Value, keep_alive: bool) -> Vec<u8> {
    let body = serde_json::to_vec(v).unwrap_or_default();
    let mut out = format!(
        "HTTP/1.1 {status} {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{}\r\n",
        reason(status),
        body.len(),
        if keep_alive {
            ""
        } else {
            "Connection: close\r\n"
        }
    )
    .into_bytes();
    out.extend(body);
    out
}

pub fn respond_json(req: Request<'_>, status: u16, v: &Value) -> std::io::Result<()> {
    let conn = req.conn;
    conn.answered = true;
    if shutdown::requested() {
        conn.keep_alive = false;
    }
    let bytes = json_response(status, v, conn.keep_alive);
    let sent = conn.stream.write_all(&bytes);
    if sent.is_err() {
        conn.keep_alive = false;
    }
    sent
}

pub fn respond_error(req: Request<'_>, e: &ApiError) -> std::io::Result<()> {
    respond_json(req, e.status, &e.to_json())
}

/// Answers with an error and closes the connection (the transport's own refusals).
fn refuse(conn: &mut Connection, e: &ApiError) {
    conn.keep_alive = false;
    conn.answered = true;
    let _ = conn
        .stream
        .write_all(&json_response(e.status, &e.to_json(), false));
}

/// A worker's connections, handed over by the accepting thread.
struct Pool {
    state: Mutex<PoolState>,
    ready: Condvar,
    /// Most workers.
    max: usize,
    /// Most connections waiting for a busy worker.
    max_queue: usize,
}

#[derive(Default)]
struct PoolState {
    /// Accepted connections and when each was queued.
    waiting: VecDeque<(TcpStream, Instant)>,
    idle: usize,
    threads: usize,
    busy: usize,
    closed: bool,
}

impl Pool {
    fn lock(&self) -> std::sync::MutexGuard<'_, PoolState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Connections accepted and not yet finished.
    fn in_flight(&self) -> usize {
        let st = self.lock();
        st.busy + st.waiting.len()
    }

    /// Whether connections wait for a worker (an idle keep-alive connection then gives its
    /// worker up).
    fn contended(&self) -> bool {
        let st = self.lock();
        // Workers that are idle or starting take the first of them.
        st.waiting.len() > st.threads - st.busy
    }

    /// Hands `stream` to an idle worker, a new one or the queue; gives it back when all
    /// `max` workers are busy and `max_queue` connections wait.
    fn dispatch(self: &Arc<Self>, stream: TcpStream, work: &Arc<Work>) -> Result<(), TcpStream> {
        let mut st = self.lock();
        let now = Instant::now();
        if st.idle > st.waiting.len() {
            st.waiting.push_back((stream, now));
            self.ready.notify_one();
            return Ok(());
        }
        if st.threads >= self.max {
            // Every connection accepted and not finished, against the workers and the queue.
            if st.busy + st.waiting.len() >= self.max + self.max_queue {
                return Err(stream);
            }
            st.waiting.push_back((stream, now));
            return Ok(());
        }
        st.threads += 1;
        st.waiting.push_back((stream, now));
        drop(st);
        let (pool, work) = (self.clone(), work.clone());
        let spawned = std::thread::Builder::new()
            .name("llmctrl-http".into())
            .spawn(move || pool.worker(&work));
        if let Err(e) = spawned {
            eprintln!("warning: cannot start a connection worker: {e}");
            let mut st = self.lock();
            st.threads -= 1;
            // No worker will take it: answer 503.
            if st.threads == 0 {
                if let Some((s, _)) = st.waiting.pop_back() {
                    return Err(s);
                }
            }
        }
        Ok(())
    }

    fn worker(&self, work: &Work) {
        loop {
            let (stream, queued) = {
                let mut st = self.lock();
                st.idle += 1;
                loop {
                    if let Some(s) = st.waiting.pop_front() {
                        st.idle -= 1;
                        st.busy += 1;
                        break s;
                    }
                    if st.closed {
                        st.idle -= 1;
                        st.threads -= 1;
                        return;
                    }
                    st = self.ready.wait(st).unwrap_or_else(|e| e.into_inner());
                }
            };
            // A panic in a handler is a bug: it costs its connection, not the worker.
            let _ = catch_unwind(AssertUnwindSafe(|| work.connection(stream, queued, self)));
            self.lock().busy -= 1;
        }
    }

    fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }
}

/// What every worker needs.
struct Work {
    limits: Limits,
    handler: Arc<Handler>,
}

/// Why a request could not be read.
enum ReadFault {
    /// The client closed or reset the connection, or went quiet between requests: close
    /// without an answer.
    Gone,
    /// Answer with this error and close.
    Refuse(ApiError),
}

fn too_large(n: String, limit: usize) -> ApiError {
    ApiError::new(
        413,
        "invalid_request_error",
        format!("the request body has {n} bytes; this server accepts at most {limit} (--max-request-bytes)"),
    )
    .with_code("request_too_large")
}

fn malformed(message: impl Into<String>) -> ApiError {
    ApiError::new(400, "invalid_request_error", message).with_code("malformed_request")
}

fn head_too_large(message: String) -> ApiError {
    ApiError::new(431, "invalid_request_error", message).with_code("request_header_too_large")
}

fn timed_out(what: &str, timeout: Duration) -> ApiError {
    ApiError::new(
        408,
        "invalid_request_error",
        format!(
            "{what} did not arrive within {:.1} s (--read-timeout)",
            timeout.as_secs_f64()
        ),
    )
    .with_code("request_timeout")
}

/// A parsed request head.
struct Head {
    method: String,
    url: String,
    minor: u8,
    headers: Vec<(String, String)>,
}

impl Connection {
    /// Reads more bytes, waiting until `deadline` at most; 0 at the end of the stream.
    fn fill(&mut self, deadline: Instant) -> std::io::Result<usize> {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(ErrorKind::TimedOut.into());
        }
        self.stream.set_read_timeout(Some(left))?;
        let mut chunk = [0u8; 16 << 10];
        loop {
            match self.stream.read(&mut chunk) {
                Ok(n) => {
                    self.buf.extend_from_slice(&chunk[..n]);
                    return Ok(n);
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return Err(ErrorKind::TimedOut.into())
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Waits for the first byte of the next request; false when the client closed, stayed
    /// idle past the read timeout, stayed idle past `grace` while other connections wait for
    /// a worker (`contended`), or the server is stopping.
    fn await_request(&mut self, grace: Duration, contended: &dyn Fn() -> bool) -> bool {
        let since = Instant::now();
        let idle_until = since + self.read_timeout;
        while self.buf.is_empty() {
            if shutdown::requested() || (since.elapsed() >= grace && contended()) {
                return false;
            }
            let now = Instant::now();
            if now >= idle_until {
                return false;
            }
            match self.fill((now + STOP_POLL).min(idle_until)) {
                Ok(0) => return false,
                Ok(_) => {}
                Err(e) if e.kind() == ErrorKind::TimedOut => {}
                Err(_) => return false,
            }
        }
        true
    }

    /// Reads more of `part` of the request by `deadline`: a timeout is a 408; the end of the
    /// stream is the fault `ended` gives (none: the client is gone).
    fn more(
        &mut self,
        deadline: Instant,
        part: &str,
        ended: impl FnOnce() -> Option<ApiError>,
    ) -> Result<(), ReadFault> {
        match self.fill(deadline) {
            Ok(0) => Err(ended().map_or(ReadFault::Gone, ReadFault::Refuse)),
            Ok(_) => Ok(()),
            Err(e) if e.kind() == ErrorKind::TimedOut => {
                Err(ReadFault::Refuse(timed_out(part, self.read_timeout)))
            }
            Err(_) => Err(ReadFault::Gone),
        }
    }

    /// The head of the next request, which must be whole by `deadline`.
    fn read_head(&mut self, deadline: Instant) -> Result<Head, ReadFault> {
        let too_long = || {
            ReadFault::Refuse(head_too_large(format!(
                "the request head (request line and headers) is longer than {MAX_HEAD_BYTES} bytes"
            )))
        };
        let end = loop {
            if let Some(at) = find(&self.buf, b"\r\n\r\n") {
                break at;
            }
            if self.buf.len() > MAX_HEAD_BYTES {
                return Err(too_long());
            }
            // TLS, HTTP/2 frames, binary noise: refused at once rather than at the timeout.
            let first_line = self.buf.split(|&b| b == b'\n').next().unwrap_or(&[]);
            if first_line
                .iter()
                .any(|&b| b >= 0x7f || (b < 0x20 && b != b'\r'))
            {
                return Err(ReadFault::Refuse(malformed(
                    "this is not an HTTP/1.x request (TLS? this server speaks plain HTTP)",
                )));
            }
            self.more(deadline, "the request head", || None)?;
        };
        if end > MAX_HEAD_BYTES {
            return Err(too_long());
        }
        let raw: Vec<u8> = self.buf.drain(..end + 4).collect();
        parse_head(&raw[..end]).map_err(ReadFault::Refuse)
    }

    /// `n` bytes of body, which must have arrived by `deadline`.
    fn read_exact_body(&mut self, n: usize, deadline: Instant) -> Result<Vec<u8>, ReadFault> {
        while self.buf.len() < n {
            let got = self.buf.len();
            self.more(deadline, "the request body", || {
                Some(malformed(format!(
                    "the body ended after {got} of the {n} bytes its Content-Length announced"
                )))
            })?;
        }
        Ok(self.buf.drain(..n).collect())
    }

    /// One line of a chunked body (without its CRLF).
    fn read_line(&mut self, deadline: Instant) -> Result<Vec<u8>, ReadFault> {
        loop {
            if let Some(at) = find(&self.buf, b"\r\n") {
                let line: Vec<u8> = self.buf.drain(..at + 2).take(at).collect();
                return Ok(line);
            }
            if self.buf.len() > 4096 {
                return Err(ReadFault::Refuse(malformed(
                    "a chunk-size line of the chunked body is longer than 4096 bytes",
                )));
            }
            self.more(deadline, "the request body", || {
                Some(malformed("the chunked body ended before its last chunk"))
            })?;
        }
    }

    /// A `Transfer-Encoding: chunked` body of at most `limit` bytes.
    fn read_chunked_body(&mut self, limit: usize, deadline: Instant) -> Result<Vec<u8>, ReadFault> {
        let mut body = Vec::new();
        loop {
            let line = self.read_line(deadline)?;
            let text = String::from_utf8_lossy(&line);
            let size_text = text.split(';').next().unwrap_or("").trim();
            let size = usize::from_str_radix(size_text, 16).map_err(|_| {
                ReadFault::Refuse(malformed(format!(
                    "'{size_text}' is not a chunk size (hexadecimal) in the chunked body"
                )))
            })?;
            if size == 0 {
                // Trailer fields, then the empty line.
                while !self.read_line(deadline)?.is_empty() {}
                return Ok(body);
            }
            if body.len().saturating_add(size) > limit {
                return Err(ReadFault::Refuse(too_large(
                    format!("more than {limit}"),
                    limit,
                )));
            }
            body.extend(self.read_exact_body(size, deadline)?);
            if !self.read_line(deadline)?.is_empty() {
                return Err(ReadFault::Refuse(malformed(
                    "a chunk of the chunked body is longer than its size",
                )));
            }
        }
    }

    /// Reads and drops up to `n` bytes, until `deadline` at most.
    fn discard(&mut self, mut n: u64, deadline: Instant) {
        self.buf.clear();
        while n > 0 {
            match self.fill(deadline) {
                Ok(0) | Err(_) => return,
                Ok(k) => {
                    n = n.saturating_sub(k as u64);
                    self.buf.clear();
                }
            }
        }
    }

    /// The body `head` announces, bounded by `limit`; sends `100 Continue` when the client
    /// waits for it.
    fn read_body(
        &mut self,
        head: &Head,
        limit: usize,
        deadline: Instant,
    ) -> Result<Vec<u8>, ReadFault> {
        let lengths: Vec<&str> = head
            .headers
            .iter()
            .filter(|(k, _)| k.eq_ignore_ascii_case("content-length"))
            .map(|(_, v)| v.trim())
            .collect();
        let chunked = match header_of(&head.headers, "transfer-encoding") {
            None => false,
            Some(te) if te.trim().eq_ignore_ascii_case("chunked") => true,
            Some(te) => {
                return Err(ReadFault::Refuse(ApiError::new(
                    501,
                    "invalid_request_error",
                    format!(
                    "Transfer-Encoding '{te}' is not supported (send Content-Length, or chunked)"
                ),
                )))
            }
        };
        if chunked && !lengths.is_empty() {
            return Err(ReadFault::Refuse(malformed(
                "the request has both Content-Length and Transfer-Encoding",
            )));
        }
        let length = match lengths.first() {
            None => None,
            Some(first) => {
                if lengths.iter().any(|l| l != first) {
                    return Err(ReadFault::Refuse(malformed(
                        "the request has several different Content-Length headers",
                    )));
                }
                Some(first.parse::<u64>().map_err(|_| {
                    ReadFault::Refuse(malformed(format!(
                        "Content-Length '{first}' is not a byte count"
                    )))
                })?)
            }
        };
        let expects = match header_of(&head.headers, "expect") {
            None => false,
            Some(e) if e.trim().eq_ignore_ascii_case("100-continue") => true,
            Some(e) => {
                return Err(ReadFault::Refuse(ApiError::new(
                    417,
                    "invalid_request_error",
                    format!("Expect '{e}' is not supported"),
                )))
            }
        };
        if let Some(n) = length {
            if n > limit as u64 {
                let e = too_large(n.to_string(), limit);
                // A client that waits for 100 Continue sends nothing more; one that does
                // not is still sending: read what it sends so that it reads the answer.
                let drain = if expects || n > DRAIN_CAP {
                    0
                } else {
                    n - self.buf.len().min(n as usize) as u64
                };
                refuse(self, &e);
                self.discard(drain, deadline);
                return Err(ReadFault::Gone);
            }
        }
        let has_body = chunked || length.is_some_and(|n| n > 0);
        if expects && has_body && head.minor >= 1 && self.buf.is_empty() {
            let continued = self.stream.write_all(b"HTTP/1.1 100 Continue\r\n\r\n");
            if continued.is_err() {
                return Err(ReadFault::Gone);
            }
        }
        match (chunked, length) {
            (true, _) => self.read_chunked_body(limit, deadline),
            (false, Some(n)) => self.read_exact_body(n as usize, deadline),
            (false, None) => Ok(Vec::new()),
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn is_token(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"!#$%&'*+-.^_`|~".contains(&b))
}

fn parse_head(raw: &[u8]) -> Result<Head, ApiError> {
    let text =
        std::str::from_utf8(raw).map_err(|_| malformed("the request head is not UTF-8 text"))?;
    let mut lines = text.split("\r\n");
    let line = lines.next().unwrap_or("");
    let not_a_request_line = || {
        malformed(format!(
            "'{}' is not an HTTP request line (METHOD /path HTTP/1.1)",
            line.chars().take(80).collect::<String>()
        ))
    };
    let parts: Vec<&str> = line.split(' ').collect();
    let [method, url, version] = parts[..] else {
        return Err(not_a_request_line());
    };
    if !is_token(method) || url.is_empty() {
        return Err(not_a_request_line());
    }
    let minor = match version {
        "HTTP/1.1" => 1,
        "HTTP/1.0" => 0,
        v if v.starts_with("HTTP/") => {
            return Err(ApiError::new(
                505,
                "invalid_request_error",
                format!("{v} is not supported: this server speaks HTTP/1.0 and HTTP/1.1"),
            ))
        }
        _ => return Err(not_a_request_line()),
    };
    let mut headers = Vec::new();
    for h in lines {
        let Some((name, value)) = h.split_once(':') else {
            return Err(malformed(format!(
                "'{}' is not a header line (Name: value)",
                h.chars().take(80).collect::<String>()
            )));
        };
        if !is_token(name) {
            return Err(malformed(format!(
                "'{}' is not a header name",
                name.chars().take(80).collect::<String>()
            )));
        }
        headers.push((name.to_string(), value.trim().to_string()));
        if headers.len() > MAX_HEADERS {
            return Err(head_too_large(format!(
                "the request has more than {MAX_HEADERS} headers"
            )));
        }
    }
    Ok(Head {
        method: method.to_string(),
        url: url.to_string(),
        minor,
        headers,
    })
}

impl Work {
    /// Serves the requests of one connection until it closes, errs, idles out or the server
    /// stops.
    fn connection(&self, stream: TcpStream, queued: Instant, pool: &Pool) {
        let t = self.limits.read_timeout;
        // How long a new connection may stay silent while others wait for a worker.
        let grace = t.min(SILENT_GRACE);
        let contended = || pool.contended();
        if queued.elapsed() >= grace && contended() {
            // It waited in the queue: if it has sent nothing since, it yields at once (a flood
            // of silent connections drains at the speed of the queue, not of the timeout).
            let sent = stream.set_nonblocking(true).is_ok()
                && matches!(stream.peek(&mut [0u8; 1]), Ok(n) if n > 0);
            if !sent {
                return;
            }
        }
        if stream.set_nonblocking(false).is_err() || stream.set_write_timeout(Some(t)).is_err() {
            return;
        }
        let _ = stream.set_nodelay(true);
        let mut conn = Connection {
            stream,
            buf: Vec::new(),
            keep_alive: true,
            answered: false,
            read_timeout: t,
        };
        // A new connection may stay silent for `grace` when others wait; between requests a
        // keep-alive one yields at once.
        let mut first = true;
        while conn.await_request(if first { grace } else { Duration::ZERO }, &contended) {
            first = false;
            // The whole request, head and body, must arrive within the read timeout.
            let deadline = Instant::now() + t;
            let read = conn.read_head(deadline).and_then(|head| {
                let body = conn.read_body(&head, self.limits.max_body_bytes, deadline)?;
                Ok((head, body))
            });
            let (head, body) = match read {
                Ok(r) => r,
                Err(ReadFault::Refuse(e)) => {
                    refuse(&mut conn, &e);
                    break;
                }
                Err(ReadFault::Gone) => break,
            };
            let wants_close = header_of(&head.headers, "connection")
                .is_some_and(|c| c.to_ascii_lowercase().contains("close"));
            conn.keep_alive = head.minor >= 1 && !wants_close && !shutdown::requested();
            conn.answered = false;
            let req = Request {
                method: head.method,
                url: head.url,
                minor: head.minor,
                conn: &mut conn,
            };
            let handled = catch_unwind(AssertUnwindSafe(|| (self.handler)(req, body)));
            if !conn.answered {
                let e = ApiError::new(500, "server_error", "the request was not answered (a bug)");
                refuse(&mut conn, &e);
            }
            if handled.is_err() || !conn.keep_alive {
                break;
            }
        }
        let _ = conn.stream.shutdown(Shutdown::Both);
    }
}

/// `HOST:PORT`, with an IPv6 host in brackets.
pub fn listen_address(host: &str, port: u16) -> String {
    if host.contains(':') && !host.starts_with('[') {
        format!("[{host}]:{port}")
    } else {
        format!("{host}:{port}")
    }
}

/// A `--read-timeout` value: seconds, more than 0 and at most a day.
pub fn parse_timeout(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(s) if s > 0.0 && s <= 86_400.0 => Ok(s),
        _ => Err(format!(
            "'{text}' is not a timeout: expected seconds, more than 0 and at most 86400"
        )),
    }
}

/// Binds `addr`, prints `listening on http://ADDR` on stderr (with the port the system chose
/// when it was 0), and serves until SIGTERM or SIGINT. `stopping` is set when the stop begins
/// (the health endpoint reports it). Returns the number of connections still unfinished when
/// the grace period ended.
pub fn serve(
    addr: &str,
    limits: Limits,
    stopping: Arc<AtomicBool>,
    handler: Arc<Handler>,
) -> anyhow::Result<usize> {
    shutdown::install();
    shutdown::ignore_sigpipe();
    let listener = TcpListener::bind(addr)
        .and_then(|l| l.set_nonblocking(true).map(|()| l))
        .map_err(|e| {
            crate::input::input_error(format!(
                "--host/--port {addr}: cannot listen there: {e} (is another server on that port?)"
            ))
        })?;
    match listener.local_addr() {
        Ok(a) => eprintln!("listening on http://{a}"),
        Err(_) => eprintln!("listening on {addr}"),
    }
    let pool = Arc::new(Pool {
        state: Mutex::new(PoolState::default()),
        ready: Condvar::new(),
        max: limits.max_in_flight.max(1),
        max_queue: limits.max_queue,
    });
    let work = Arc::new(Work { limits, handler });
    let fd = listener.as_raw_fd();
    while !shutdown::requested() {
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd; a signal ends the wait early (EINTR), which is wanted.
        let ready = unsafe { libc::poll(&mut pfd, 1, STOP_POLL.as_millis() as libc::c_int) };
        if ready <= 0 {
            continue;
        }
        let stream = match listener.accept() {
            Ok((s, _)) => s,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) => {
                continue
            }
            Err(e) => {
                // Out of file descriptors, say: wait for connections to end.
                eprintln!("warning: accepting a connection failed: {e}");
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        if let Err(stream) = pool.dispatch(stream, &work) {
            overloaded(stream, limits.max_in_flight);
        }
    }
    stopping.store(true, Ordering::SeqCst);
    drop(listener);
    pool.close();
    let n = pool.in_flight();
    if n > 0 {
        eprintln!(
            "stopping: waiting up to {} s for {n} connection(s) in flight",
            limits.shutdown_grace.as_secs()
        );
    }
    let t0 = Instant::now();
    while pool.in_flight() > 0 && t0.elapsed() < limits.shutdown_grace {
        std::thread::sleep(Duration::from_millis(20));
    }
    let left = pool.in_flight();
    if left > 0 {
        eprintln!("stopped with {left} connection(s) unfinished after the grace period");
    } else {
        eprintln!("stopped");
    }
    Ok(left)
}

/// Answers 503 on a connection no worker can take, without waiting on the client.
fn overloaded(stream: TcpStream, max: usize) {
    let e = ApiError::new(
        503,
        "server_error",
        format!(
            "the server is handling {max} connections, its limit, and its queue is full (--max-connections, --max-queue); retry later"
        ),
    );
    let _ = stream.set_nonblocking(true);
    let _ = (&stream).write_all(&json_response(503, &e.to_json(), false));
    let _ = stream.shutdown(Shutdown::Write);
    // What the client already sent, so that closing does not reset the connection under the
    // answer.
    let mut sink = [0u8; 16 << 10];
    while matches!((&stream).read(&mut sink), Ok(n) if n > 0) {}
}

/// A server-sent-events response: `data: JSON` events, each flushed as it is sent, chunked on
/// HTTP/1.1, and the connection closed at the end.
pub struct EventStream<'a> {
    out: &'a mut TcpStream,
    chunked: bool,
    closed: bool,
}

impl<'a> EventStream<'a> {
    /// Sends the status line and headers.
    pub fn start(req: Request<'a>) -> std::io::Result<EventStream<'a>> {
        let chunked = req.minor >= 1;
        let conn = req.conn;
        conn.answered = true;
        conn.keep_alive = false;
        let mut head = String::from("HTTP/1.1 200 OK\r\n");
        head.push_str("Content-Type: text/event-stream\r\n");
        head.push_str("Cache-Control: no-cache\r\n");
        head.push_str("Connection: close\r\n");
        if chunked {
            head.push_str("Transfer-Encoding: chunked\r\n");
        }
        head.push_str("\r\n");
        let out = &mut conn.stream;
        out.write_all(head.as_bytes())?;
        out.flush()?;
        Ok(EventStream {
            out,
            chunked,
            closed: false,
        })
    }

    fn write(&mut self, data: &[u8]) -> std::io::Result<()> {
        if self.chunked {
            let mut framed = format!("{:x}\r\n", data.len()).into_bytes();
            framed.extend_from_slice(data);
            framed.extend_from_slice(b"\r\n");
            self.out.write_all(&framed)?;
        } else {
            self.out.write_all(data)?;
        }
        self.out.flush()
    }

    /// One event; an error means the client has gone.
    pub fn send(&mut self, v: &Value) -> std::io::Result<()> {
        let mut data = b"data: ".to_vec();
        data.extend(serde_json::to_vec(v).unwrap_or_default());
        data.extend(b"\n\n");
        self.write(&data)
    }

    /// `data: [DONE]` and the end of the body.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.write(b"data: [DONE]\n\n")?;
        self.closed = true;
        if self.chunked {
            self.out.write_all(b"0\r\n\r\n")?;
        }
        self.out.flush()
    }
}

impl Drop for EventStream<'_> {
    fn drop(&mut self) {
        if !self.closed && self.chunked {
            // End the body so the client sees a complete (if short) stream.
            let _ = self.out.write_all(b"0\r\n\r\n");
            let _ = self.out.flush();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_head_is_read_or_refused_with_the_reason() {
        let h =
            parse_head(b"POST /v1/reward?x=1 HTTP/1.1\r\nHost: a\r\nContent-Length:  12 ").unwrap();
        assert_eq!(
            (h.method.as_str(), h.url.as_str(), h.minor),
            ("POST", "/v1/reward?x=1", 1)
        );
        assert_eq!(header_of(&h.headers, "content-length"), Some("12"));
        for (raw, status, needle) in [
            (&b"HELLO"[..], 400, "request line"),
            (b"GET / HTTP/2.0", 505, "HTTP/2.0"),
            (b"GET / HTTP/1.1\r\nno colon", 400, "header line"),
            (b"GET / HTTP/1.1\r\nbad name: x", 400, "header name"),
            (b"GET /\xff HTTP/1.1", 400, "UTF-8"),
        ] {
            let e = parse_head(raw).err().unwrap();
            assert_eq!(e.status, status, "{}", e.message);
            assert!(e.message.contains(needle), "{}", e.message);
        }
        let many: String = (0..=MAX_HEADERS).map(|i| format!("\r\nX-{i}: y")).collect();
        let e = parse_head(format!("GET / HTTP/1.1{many}").as_bytes())
            .err()
            .unwrap();
        assert_eq!(e.status, 431);
    }
}
