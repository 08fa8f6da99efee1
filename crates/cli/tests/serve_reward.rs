//! `llmctrl serve-reward` as RL engines use it and as careless or hostile clients misuse it:
//! its rewards are the task's reward function for the same inputs (llmctrl's batch endpoint
//! and OpenRLHF's, system files included); malformed, truncated, oversized and slow requests
//! each get an error (or the connection is closed at the read timeout) while the server keeps
//! serving everyone else; a full pool answers 503; SIGTERM stops it cleanly.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use llmctrl_control::systems::by_name;
use llmctrl_tasks::Task;
use serde_json::{json, Value};

mod common;

use common::bin;
use common::http::{assert_error, post, request, Reply, Server};

/// The read timeout the servers of these tests run with.
const READ_TIMEOUT: Duration = Duration::from_millis(500);

fn pendulum() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/systems/pendulum.toml")
}

/// `serve-reward` on a free port, with READ_TIMEOUT unless `extra` sets one.
fn start(extra: &[&str]) -> Server {
    let timeout = if extra.contains(&"--read-timeout") {
        vec![]
    } else {
        vec!["--read-timeout", "0.5"]
    };
    Server::spawn(
        bin()
            .args([
                "serve-reward",
                "--port",
                "0",
                "--max-request-bytes",
                "65536",
            ])
            .args(timeout)
            .args(extra),
    )
}

/// Answers of every kind: the expert's plan, a good plan cut short, one out of bounds, none.
fn answers(task: &Task, s0: &[f64]) -> Vec<String> {
    let sol = llmctrl_control::experts::solve(
        task.system(),
        s0,
        None,
        &llmctrl_control::cost::CostWeights::for_system(task.system()),
    )
    .unwrap();
    let m = task.system().control_dim();
    let lines: Vec<String> = sol
        .trajectory
        .controls
        .chunks(m)
        .map(|u| {
            let parts: Vec<String> = u.iter().map(|x| format!("{x:.3}")).collect();
            if m == 1 {
                parts[0].clone()
            } else {
                format!("[{}]", parts.join(", "))
            }
        })
        .collect();
    let sep = if m == 1 { ", " } else { "\n" };
    let plan = format!(
        "<REASONING>\nThe state is away from the target; push it back and brake.\n</REASONING>\n<CONTROLS>\n{}\n</CONTROLS>",
        lines.join(sep)
    );
    let cut = plan[..plan.len() / 2 + 20].to_string();
    vec![
        plan,
        cut,
        "<REASONING>full push</REASONING><CONTROLS>9, 9, 9, 9, 9, 9, 9, 9, 9, 9</CONTROLS>".into(),
        "I cannot answer that.".into(),
    ]
}

/// The reward function of the task, as `llmctrl reward --json` prints it.
fn expected(task: &Task, s0: &[f64], text: &str, progress: f64) -> Value {
    let reference = task.reference(s0).unwrap();
    serde_json::to_value(task.reward(s0, &reference, text, progress)).unwrap()
}

#[test]
fn rewards_are_the_task_reward_of_each_completion_on_both_endpoints() {
    let file = pendulum();
    let server = start(&["--system", file.to_str().unwrap()]);
    let a = server.addr.as_str();
    let di = Task::from_system(by_name("double_integrator").unwrap());
    let pend = Task::from_system(
        llmctrl_tasks::input::load_system(file.to_str().unwrap())
            .unwrap()
            .sys,
    );

    // llmctrl's batch: two GRPO groups, states as numbers and as the CLI's text.
    let starts = [[0.5, -0.3], [-0.2, 0.4]];
    let mut states = Vec::new();
    let mut texts = Vec::new();
    for s0 in &starts {
        for t in answers(&di, s0) {
            states.push(json!(s0));
            texts.push(t);
        }
    }
    states[1] = json!("0.5,-0.3");
    let r = post(
        a,
        "/v1/reward",
        &json!({"system": "double_integrator", "states": states, "completions": texts, "progress": 0.3}),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["system"], "double_integrator");
    let results = v["results"].as_array().unwrap();
    assert_eq!(results.len(), texts.len());
    for (i, (res, text)) in results.iter().zip(&texts).enumerate() {
        let s0 = starts[i / 4];
        let want = expected(&di, &s0, text, 0.3);
        assert_eq!(res["reward"], want, "completion {i}");
        assert_eq!(v["rewards"][i], want["total"]);
        let reference = serde_json::to_value(di.reference(&s0).unwrap()).unwrap();
        assert_eq!(res["reference"], reference);
    }
    // The answers differ, and so do their rewards (the test would pass on a constant).
    assert!(v["rewards"][0].as_f64() > v["rewards"][3].as_f64(), "{v}");

    // The default system (the first --system) and the server's progress (1.0).
    let t = answers(&pend, &[0.2, -0.1]).remove(0);
    let r = post(
        a,
        "/v1/reward",
        &json!({"states": [[0.2, -0.1]], "completions": [t]}),
    );
    assert_eq!(
        r.json()["results"][0]["reward"],
        expected(&pend, &[0.2, -0.1], &t, 1.0)
    );

    // OpenRLHF: labels as llmctrl.openrlhf.dataset writes them, a bare start (the default
    // system), and a JSON list; queries are prompt + answer.
    let prompt = "You control a system. Give the controls.\n";
    let di_answers = answers(&di, &starts[0]);
    let rows = [
        (
            json!({"system": "double_integrator", "initial_state": starts[0], "record_id": "x"})
                .to_string(),
            di_answers[0].clone(),
        ),
        (
            json!({"system": "double_integrator", "initial_state": starts[0]}).to_string(),
            di_answers[2].clone(),
        ),
        ("0.2,-0.1".to_string(), t.clone()),
        ("[0.2, -0.1]".to_string(), "nothing".to_string()),
    ];
    let queries: Vec<String> = rows
        .iter()
        .map(|(_, ans)| format!("{prompt}{ans}"))
        .collect();
    let labels: Vec<&str> = rows.iter().map(|(l, _)| l.as_str()).collect();
    let r = post(
        a,
        "/get_reward",
        &json!({"query": queries, "prompts": vec![prompt; 4], "labels": labels}),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    let want: Vec<Value> = [
        expected(&di, &starts[0], &rows[0].1, 1.0),
        expected(&di, &starts[0], &rows[1].1, 1.0),
        expected(&pend, &[0.2, -0.1], &rows[2].1, 1.0),
        expected(&pend, &[0.2, -0.1], &rows[3].1, 1.0),
    ]
    .to_vec();
    for (i, w) in want.iter().enumerate() {
        assert_eq!(v["rewards"][i], w["total"], "row {i}");
        assert_eq!(v["scores"][i], w["total"], "row {i}");
        assert_eq!(v["extra_logs"]["llmctrl/lqr"][i], w["lqr"], "row {i}");
        assert_eq!(v["extra_logs"]["llmctrl/format"][i], w["format"], "row {i}");
        let parsed = if w["parsed"] == true { 1.0 } else { 0.0 };
        assert_eq!(v["extra_logs"]["llmctrl/parsed"][i], parsed, "row {i}");
    }
}

/// Connects with a read timeout long enough for every refusal of these tests.
fn connect(addr: &str) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s
}

/// Everything the server sends until it closes, and how long that took.
fn read_all(mut s: TcpStream) -> (Vec<u8>, Duration) {
    let t0 = Instant::now();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    (raw, t0.elapsed())
}

fn valid(addr: &str) -> Value {
    let r = post(
        addr,
        "/v1/reward",
        &json!({"system": "double_integrator", "states": [[0.5, -0.3]],
                "completions": ["<CONTROLS>-1, -0.5, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>"]}),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    r.json()
}

#[test]
fn bad_truncated_oversized_and_slow_requests_get_errors_and_the_server_keeps_serving() {
    let mut server = start(&[
        "--max-connections",
        "4",
        "--max-queue",
        "4",
        "--max-batch",
        "8",
    ]);
    let a = server.addr.clone();
    let a = a.as_str();
    let before = valid(a);

    // Malformed and wrong-shaped bodies, unknown systems, NaN states, wrong routes.
    assert_error(
        &request(a, "POST", "/v1/reward", b"{\"system\": "),
        400,
        "not valid JSON",
    );
    assert_error(
        &request(a, "POST", "/get_reward", b"[1, 2]"),
        400,
        "expected an object",
    );
    let bad = [
        (
            json!({"system": "double_integrator", "states": {"x": 1}, "completions": []}),
            "states: expected a list",
        ),
        (
            json!({"system": "mars", "states": [], "completions": []}),
            "unknown system 'mars'",
        ),
        (
            json!({"system": "/etc/passwd", "states": [[0, 0]], "completions": ["x"]}),
            "unknown system",
        ),
        (
            json!({"system": "double_integrator", "states": ["nan,0"], "completions": ["x"]}),
            "not finite",
        ),
        (
            json!({"system": "double_integrator", "states": [[0.1]], "completions": ["x"]}),
            "2 state values",
        ),
        (
            json!({"system": "double_integrator", "states": [[0.1, 0]], "completions": [1]}),
            "completions[0]",
        ),
        (
            json!({"system": "double_integrator", "states": [[0.1, 0]], "completions": ["x", "y"]}),
            "differ in length",
        ),
        (
            json!({"system": "double_integrator", "states": [[0.1, 0]], "completions": ["x"], "progress": 2}),
            "outside [0, 1]",
        ),
    ];
    for (body, needle) in &bad {
        assert_error(&post(a, "/v1/reward", body), 400, needle);
    }
    assert_error(
        &request(
            a,
            "POST",
            "/v1/reward",
            br#"{"system": "double_integrator", "states": [[NaN, 0]], "completions": ["x"]}"#,
        ),
        400,
        "not valid JSON",
    );
    let openrlhf_bad = [
        (json!({"query": ["x"]}), "labels: required"),
        (
            json!({"query": ["x"], "labels": ["0.1,0"]}),
            "a bare state needs a default system",
        ),
        (
            json!({"query": ["x"], "labels": [{"system": "mars", "initial_state": [0, 0]}]}),
            "labels[0]: unknown system",
        ),
        (
            json!({"query": ["x", "y"], "labels": ["0,0"]}),
            "differ in length",
        ),
    ];
    for (body, needle) in &openrlhf_bad {
        assert_error(&post(a, "/get_reward", body), 400, needle);
    }
    let v = assert_error(
        &post(
            a,
            "/v1/reward",
            &json!({"system": "double_integrator", "states": vec![[0.1, 0.0]; 9], "completions": vec!["x"; 9]}),
        ),
        413,
        "at most 8 per request",
    );
    assert_eq!(v["error"]["code"], "batch_too_large");
    assert_error(&request(a, "GET", "/v1/reward", b""), 405, "GET");
    assert_error(&request(a, "GET", "/admin", b""), 404, "no route");

    // Oversized: refused by size, whether the client sends the body or waits for 100 Continue.
    let huge = vec![b'x'; 100_000];
    let v = assert_error(
        &request(a, "POST", "/v1/reward", &huge),
        413,
        "at most 65536",
    );
    assert_eq!(v["error"]["code"], "request_too_large");
    let mut s = connect(a);
    s.write_all(
        b"POST /v1/reward HTTP/1.1\r\nContent-Length: 100000000\r\nExpect: 100-continue\r\n\r\n",
    )
    .unwrap();
    let (raw, took) = read_all(s);
    assert_eq!(Reply::parse(&raw).status, 413);
    assert!(took < READ_TIMEOUT, "{took:?}");
    let mut s = connect(a);
    let head = format!(
        "GET /health HTTP/1.1\r\nX-Pad: {}\r\n\r\n",
        "p".repeat(40_000)
    );
    let _ = s.write_all(head.as_bytes());
    assert_eq!(Reply::parse(&read_all(s).0).status, 431);

    // Truncated: the body ends before its Content-Length (the client half-closes, or hangs up).
    let mut s = connect(a);
    s.write_all(b"POST /v1/reward HTTP/1.1\r\nContent-Length: 1000\r\n\r\n{\"system\": \"double")
        .unwrap();
    s.shutdown(Shutdown::Write).unwrap();
    assert_error(
        &Reply::parse(&read_all(s).0),
        400,
        "ended after 18 of the 1000 bytes",
    );
    let mut s = connect(a);
    s.write_all(b"POST /v1/reward HTTP/1.1\r\nContent-Length: 1000\r\n\r\n{\"sys")
        .unwrap();
    drop(s);
    // Not HTTP at all (a TLS hello): refused at once.
    let mut s = connect(a);
    s.write_all(&[0x16, 0x03, 0x01, 0x02, 0x00, 0x01, 0x00])
        .unwrap();
    let (raw, took) = read_all(s);
    assert_error(&Reply::parse(&raw), 400, "not an HTTP/1.x request");
    assert!(took < READ_TIMEOUT, "{took:?}");

    // Slow: a connection that sends nothing is closed at the read timeout; a head trickled
    // byte by byte, and a body that stalls, get 408 then; meanwhile others are served.
    let silent = connect(a);
    let mut stalled = connect(a);
    stalled
        .write_all(b"POST /v1/reward HTTP/1.1\r\nContent-Length: 100\r\n\r\n{\"sys")
        .unwrap();
    let trickled = std::thread::spawn({
        let mut s = connect(a);
        move || {
            let t0 = Instant::now();
            for b in b"POST /v1/reward HTTP/1.1\r\nHost: x\r\nX-Slow: yes\r\n" {
                if s.write_all(&[*b]).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let (raw, _) = read_all(s);
            (raw, t0.elapsed())
        }
    });
    let t0 = Instant::now();
    assert_eq!(valid(a)["rewards"], before["rewards"]);
    assert!(
        t0.elapsed() < READ_TIMEOUT,
        "a slow client held up another one"
    );
    let (raw, took) = read_all(silent);
    assert!(raw.is_empty(), "{}", String::from_utf8_lossy(&raw));
    assert!(
        took < 4 * READ_TIMEOUT,
        "an idle connection stayed open {took:?}"
    );
    let (raw, took) = read_all(stalled);
    assert_error(&Reply::parse(&raw), 408, "did not arrive within 0.5 s");
    assert!(took < 4 * READ_TIMEOUT, "{took:?}");
    let (raw, took) = trickled.join().unwrap();
    assert_error(&Reply::parse(&raw), 408, "request head did not arrive");
    assert!(took < 4 * READ_TIMEOUT, "{took:?}");

    // A full pool (4 workers, 4 waiting, each on a request that has begun): the next
    // connection gets 503 at once; once they time out, the server serves again.
    let holders: Vec<TcpStream> = (0..8)
        .map(|_| {
            let mut s = connect(a);
            s.write_all(b"GET /health HTTP/1.1\r\n").unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(100));
    let t0 = Instant::now();
    let v = assert_error(&request(a, "GET", "/health", b""), 503, "--max-queue");
    assert!(t0.elapsed() < READ_TIMEOUT, "{v}");
    for h in holders {
        assert_eq!(Reply::parse(&read_all(h).0).status, 408);
    }
    assert_eq!(request(a, "GET", "/health", b"").status, 200);

    // Still serving, with the same answer; then a clean stop.
    assert_eq!(valid(a), before);
    assert_eq!(server.terminate(), Some(0), "{}", server.stderr());
    std::thread::sleep(Duration::from_millis(100));
    assert!(server.stderr().contains("stopped"), "{}", server.stderr());
}

#[test]
fn many_clients_at_once_get_the_answer_of_one_alone() {
    let server = start(&[]);
    let a = server.addr.clone();
    let body = |i: usize| {
        let x = -0.9 + 0.1 * i as f64;
        json!({"system": "van_der_pol", "states": vec![[x, 0.2]; 4],
               "completions": vec![format!("<CONTROLS>{x}, 0, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>"); 4]})
    };
    let alone: Vec<Value> = (0..16)
        .map(|i| post(&a, "/v1/reward", &body(i)).json())
        .collect();
    let together: Vec<Value> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..16)
            .map(|i| {
                let a = a.clone();
                s.spawn(move || post(&a, "/v1/reward", &body(i)))
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().unwrap())
            .collect::<Vec<Reply>>()
    })
    .iter()
    .map(|r| {
        assert_eq!(r.status, 200);
        r.json()
    })
    .collect();
    assert_eq!(together, alone);
    let health = request(&a, "GET", "/health", b"").json();
    assert_eq!(health["requests"], 32);
    assert_eq!(health["completions"], 128);
}

#[test]
fn a_flood_of_silent_connections_drains_long_before_the_read_timeout() {
    // 2 workers and 2 places in the queue, a read timeout of 30 s.
    let server = start(&[
        "--read-timeout",
        "30",
        "--max-connections",
        "2",
        "--max-queue",
        "2",
    ]);
    let a = server.addr.as_str();
    let silent: Vec<TcpStream> = (0..4).map(|_| connect(a)).collect();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(request(a, "GET", "/health", b"").status, 503);
    // The workers' silent connections yield after a second, the queued ones at once, so a
    // client that comes later is served, not refused.
    std::thread::sleep(Duration::from_millis(1200));
    let t0 = Instant::now();
    valid(a);
    assert!(t0.elapsed() < Duration::from_secs(2), "{:?}", t0.elapsed());
    // (A silent connection nobody waits behind may keep its worker up to the read timeout.)
    drop(silent);
}
