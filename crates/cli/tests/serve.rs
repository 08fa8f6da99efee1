//! `llmctrl serve` as clients use it, and misuse it: the OpenAI endpoints, streamed and not,
//! concurrent requests decoded together with the same answers as one alone, each kind of bad
//! request answered with an error (or a clean close) while the server keeps serving, a clean
//! stop on SIGTERM; and `llmctrl eval --endpoint` against it, resumed and with failing requests.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

mod common;

use common::http::{assert_error, post, request, Server};
use common::{bin, tmp};

/// A small HF directory of the built-in model, with a context long enough for eval prompts.
fn model_dir(root: &Path) -> PathBuf {
    let text = "Control a double integrator. <REASONING> push back </REASONING> <CONTROLS> 0.1, 0.2 </CONTROLS>";
    common::tiny_model_dir(root, "policy", text, 4096)
}

/// `llmctrl serve` of `model` as `policy`, on a free port.
fn start(model: &Path, extra: &[&str]) -> Server {
    Server::spawn(
        bin()
            .args([
                "serve",
                "--port",
                "0",
                "--served-model-name",
                "policy",
                "--model",
            ])
            .arg(model)
            .args(extra),
    )
}

/// The text of a greedy completion of `prompt`.
fn complete(addr: &str, prompt: &str, max_tokens: usize) -> String {
    let r = post(
        addr,
        "/v1/completions",
        &json!({"model": "policy", "prompt": prompt, "max_tokens": max_tokens, "temperature": 0}),
    );
    let v = r.json();
    assert_eq!(r.status, 200, "{v}");
    assert_eq!(v["object"], "text_completion");
    assert_eq!(v["usage"]["completion_tokens"], max_tokens, "{v}");
    v["choices"][0]["text"].as_str().unwrap().to_string()
}

#[test]
fn bad_requests_get_errors_and_the_server_keeps_serving() {
    let root = tmp("serve-bad");
    let server = start(&model_dir(&root), &[]);
    let a = server.addr.as_str();
    let before = complete(a, "Control a double integrator.", 8);

    assert_error(
        &request(
            a,
            "POST",
            "/v1/chat/completions",
            b"{\"model\": \"policy\", ",
        ),
        400,
        "not valid JSON",
    );
    let v = assert_error(
        &post(
            a,
            "/v1/completions",
            &json!({"model": "gpt-9", "prompt": "x"}),
        ),
        404,
        "gpt-9",
    );
    assert_eq!(v["error"]["code"], "model_not_found");
    let v = assert_error(
        &post(
            a,
            "/v1/completions",
            &json!({"model": "policy", "prompt": "x", "max_tokens": -1}),
        ),
        400,
        "max_tokens",
    );
    assert_eq!(v["error"]["param"], "max_tokens");
    // A 10 MB prompt: refused by size before it is parsed.
    let huge = json!({"model": "policy", "prompt": "x".repeat(10 << 20)});
    let v = assert_error(&post(a, "/v1/completions", &huge), 413, "at most");
    assert_eq!(v["error"]["code"], "request_too_large");
    // A prompt that fits the body limit but not the model's context.
    let long = json!({"model": "policy", "prompt": "Control ".repeat(6000), "max_tokens": 4});
    let v = assert_error(&post(a, "/v1/completions", &long), 400, "context");
    assert_eq!(v["error"]["code"], "context_length_exceeded");
    assert_error(&request(a, "GET", "/v1/completions", b""), 405, "GET");
    assert_error(&request(a, "GET", "/v2/nothing", b""), 404, "no route");
    assert_error(
        &post(
            a,
            "/v1/chat/completions",
            &json!({"model": "policy", "messages": []}),
        ),
        400,
        "messages",
    );

    // A client that disconnects mid-stream: its row leaves the batch.
    {
        let mut s = TcpStream::connect(a).unwrap();
        let body =
            json!({"model": "policy", "prompt": "Control", "max_tokens": 3000, "stream": true})
                .to_string();
        write!(
            s,
            "POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        )
        .unwrap();
        let mut first = [0u8; 256];
        let n = s.read(&mut first).unwrap();
        assert!(String::from_utf8_lossy(&first[..n]).contains("200 OK"));
        drop(s);
    }
    let t0 = Instant::now();
    loop {
        let h = request(a, "GET", "/health", b"").json();
        assert_eq!(h["status"], "ok");
        if h["active"] == 0 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the abandoned stream still decodes: {h}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The server still answers, and answers the same.
    assert_eq!(complete(a, "Control a double integrator.", 8), before);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn concurrent_requests_share_the_batch_and_get_the_answer_of_one_alone() {
    let root = tmp("serve-batch");
    let model = model_dir(&root);
    let server = start(&model, &[]);
    let a = server.addr.clone();
    let prompts: Vec<String> = (0..8)
        .map(|i| format!("Control a double integrator from x = 0.{i}."))
        .collect();
    let alone: Vec<String> = prompts.iter().map(|p| complete(&a, p, 24)).collect();
    let steps_before = request(&a, "GET", "/health", b"").json()["decode_steps"]
        .as_u64()
        .unwrap();
    let together: Vec<String> = std::thread::scope(|s| {
        let hs: Vec<_> = prompts
            .iter()
            .map(|p| {
                let a = a.clone();
                s.spawn(move || complete(&a, p, 24))
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(together, alone);
    let steps = request(&a, "GET", "/health", b"").json()["decode_steps"]
        .as_u64()
        .unwrap()
        - steps_before;
    // Alone, 8 requests of 24 tokens take 8 × 23 steps; batched, rows share steps.
    assert!(
        steps < 8 * 23,
        "{steps} decode steps: the requests were not batched"
    );

    // The served answer is `llmctrl generate`'s for the same prompt and sampler.
    let out = bin()
        .args(["generate", "--greedy", "--max-tokens", "24", "--prompt"])
        .arg(&prompts[0])
        .arg("--model")
        .arg(&model)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let generated = String::from_utf8_lossy(&out.stdout);
    assert_eq!(generated.strip_suffix('\n').unwrap_or(&generated), alone[0]);

    // Streaming: the events put together are the whole answer; n choices, usage at the end.
    let r = post(
        &a,
        "/v1/chat/completions",
        &json!({"model": "policy", "temperature": 0, "max_tokens": 24, "stream": true,
                "stream_options": {"include_usage": true},
                "messages": [{"role": "user", "content": prompts[0]}]}),
    );
    assert_eq!(r.status, 200);
    let text = String::from_utf8(r.body).unwrap();
    let events: Vec<&str> = text
        .split("\n\n")
        .filter_map(|e| e.strip_prefix("data: "))
        .collect();
    assert_eq!(events.last(), Some(&"[DONE]"), "{text}");
    let mut streamed = String::new();
    for e in &events[..events.len() - 1] {
        let v: Value = serde_json::from_str(e).unwrap();
        assert_eq!(v["object"], "chat.completion.chunk");
        if let Some(c) = v["choices"][0]["delta"]["content"].as_str() {
            streamed.push_str(c);
        }
    }
    let last: Value = serde_json::from_str(events[events.len() - 2]).unwrap();
    assert_eq!(last["usage"]["completion_tokens"], 24, "{last}");
    // A chat of one user turn to a model without a chat template is the plain prompt + "\n".
    let plain = complete(&a, &format!("{}\n", prompts[0]), 24);
    assert_eq!(streamed, plain);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn sigterm_lets_a_running_stream_finish_then_stops() {
    let root = tmp("serve-term");
    let mut server = start(&model_dir(&root), &[]);
    let a = server.addr.clone();
    let streaming = std::thread::spawn(move || {
        post(
            &a,
            "/v1/completions",
            &json!({"model": "policy", "prompt": "Control", "max_tokens": 4000, "stream": true,
                    "temperature": 0}),
        )
    });
    // Wait until the stream is running.
    let t0 = Instant::now();
    while request(&server.addr, "GET", "/health", b"").json()["active"] == 0 {
        assert!(t0.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut child = server.child.take().unwrap();
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let r = streaming.join().unwrap();
    let text = String::from_utf8(r.body).unwrap();
    assert!(text.trim_end().ends_with("data: [DONE]"), "{text}");
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{}", server.stderr());
    std::thread::sleep(Duration::from_millis(100));
    assert!(server.stderr().contains("stopped"), "{}", server.stderr());
    assert!(TcpStream::connect(&server.addr).is_err());
    let _ = std::fs::remove_dir_all(&root);
}

fn data_dir(root: &Path) -> PathBuf {
    common::dataset(root, "double_integrator", 50)
}

fn per_state(dir: &Path, controller: &str) -> Vec<Value> {
    std::fs::read_to_string(dir.join("per_state.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["controller"] == controller)
        .collect()
}

fn eval(args: &[&str], data: &Path, out: &Path) -> std::process::Output {
    bin()
        .args([
            "eval",
            "--system",
            "double_integrator",
            "--limit",
            "4",
            "--max-tokens",
            "12",
        ])
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

#[test]
fn eval_endpoint_scores_a_served_model_as_the_local_one_and_resumes() {
    let root = tmp("serve-eval");
    let model = model_dir(&root);
    let data = data_dir(&root);
    let server = start(&model, &[]);
    let url = server.url();
    let local = root.join("local");
    let out = eval(
        &["--model", model.to_str().unwrap(), "--name", "local"],
        &data,
        &local,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (api, dir) in [(None, "served"), (Some("--chat"), "served-chat")] {
        let served = root.join(dir);
        let mut args = vec!["--endpoint", &url, "--served-model", "policy", "--json"];
        args.extend(api);
        let out = eval(&args, &data, &served);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // Greedy answers through the API are the local model's, state by state.
        let (l, s) = (per_state(&local, "local"), per_state(&served, "policy"));
        assert_eq!(l.len(), 4);
        for (l, s) in l.iter().zip(&s) {
            assert_eq!(l["answer"]["response"], s["answer"]["response"], "{dir}");
            assert_eq!(l["answer"]["tokens"], s["answer"]["tokens"]);
            assert_eq!(l["metrics"], s["metrics"]);
        }
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        let rows: Vec<&str> = v["summary"]["controllers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap())
            .collect();
        assert_eq!(rows, ["expert", "zero", "policy"]);
    }

    // Rerunning finds the log and asks for --resume; resumed, it asks for nothing again.
    let served = root.join("served");
    let again = ["--endpoint", url.as_str(), "--served-model", "policy"];
    let out = eval(&again, &data, &served);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--resume"));
    let log = served.join("endpoint").join("policy.answers.jsonl");
    // As if interrupted after two answers, the second half-written.
    let kept: Vec<String> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .take(2)
        .map(str::to_string)
        .collect();
    std::fs::write(
        &log,
        format!("{}\n{}", kept[0], &kept[1][..kept[1].len() / 2]),
    )
    .unwrap();
    let mut resumed = again.to_vec();
    resumed.push("--resume");
    let out = eval(&resumed, &data, &served);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("1 from an earlier run, 3 asked now, 0 failed"),
        "{err}"
    );
    let l = per_state(&local, "local");
    for (l, s) in l.iter().zip(&per_state(&served, "policy")) {
        assert_eq!(l["answer"]["response"], s["answer"]["response"]);
    }

    // Resuming with other settings is refused by name.
    let mut other = resumed.clone();
    other.extend(["--sample", "--temperature", "0.7"]);
    let out = eval(&other, &data, &served);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("other settings"));

    // A server that is not there: every request fails, each state records why, the run ends
    // with its summary.
    drop(server);
    let gone = root.join("gone");
    let out = eval(
        &[
            "--endpoint",
            url.as_str(),
            "--served-model",
            "policy",
            "--retries",
            "1",
        ],
        &data,
        &gone,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = per_state(&gone, "policy");
    assert_eq!(rows.len(), 4);
    for r in &rows {
        let e = r["answer"]["error"].as_str().unwrap();
        assert!(e.contains("request failed"), "{e}");
        assert_eq!(r["answer"]["fallback"], true);
    }
    let _ = std::fs::remove_dir_all(&root);
}
