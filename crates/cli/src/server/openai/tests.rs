use super::*;

#[test]
fn a_negative_max_tokens_is_refused_by_name() {
    let e = parse_completion(br#"{"model": "m", "prompt": "x", "max_tokens": -5}"#).unwrap_err();
    assert_eq!(e.status, 400);
    assert_eq!(e.param.as_deref(), Some("max_tokens"));
    assert!(e.message.contains("-5"), "{}", e.message);
}

#[test]
fn malformed_json_gets_an_error_object() {
    let e = parse_chat(b"{\"model\": ").unwrap_err();
    let v = e.to_json();
    assert_eq!(v["error"]["type"], "invalid_request_error");
    assert!(v["error"]["message"]
        .as_str()
        .unwrap()
        .contains("not valid JSON"));
}

#[test]
fn prompts_come_as_text_or_token_ids() {
    let one = parse_completion(br#"{"model": "m", "prompt": "hi"}"#).unwrap();
    assert_eq!(one.prompts, vec![Prompt::Text("hi".into())]);
    let ids = parse_completion(br#"{"model": "m", "prompt": [[1, 2], [3]]}"#).unwrap();
    assert_eq!(
        ids.prompts,
        vec![Prompt::Tokens(vec![1, 2]), Prompt::Tokens(vec![3])]
    );
    assert!(parse_completion(br#"{"model": "m", "prompt": [1, -2]}"#).is_err());
}

#[test]
fn defaults_follow_the_api_and_vllm_extensions_are_read() {
    let r = parse_chat(
        br#"{"model": "m", "messages": [{"role": "user", "content": "u"}],
                 "top_k": -1, "min_p": 0.1, "stop": "</CONTROLS>", "seed": 3,
                 "include_stop_str_in_output": true, "stream": true,
                 "stream_options": {"include_usage": true}}"#,
    )
    .unwrap();
    let o = r.options;
    assert_eq!(
        (o.temperature, o.top_p, o.top_k, o.min_p),
        (1.0, 1.0, 0, 0.1)
    );
    assert_eq!(o.stop, vec!["</CONTROLS>".to_string()]);
    assert!(o.include_stop && o.stream && o.include_usage);
    assert_eq!(o.seed, Some(3));
}

#[test]
fn settings_that_would_change_the_answer_are_refused() {
    let e = parse_completion(br#"{"model": "m", "prompt": "x", "frequency_penalty": 0.5}"#)
        .unwrap_err();
    assert_eq!(e.param.as_deref(), Some("frequency_penalty"));
    let e = parse_completion(br#"{"model": "m", "prompt": "x", "logprobs": 2}"#).unwrap_err();
    assert_eq!(e.param.as_deref(), Some("logprobs"));
}

#[test]
fn a_system_and_user_turn_render_as_training_did() {
    let m = vec![
        Message {
            role: "system".into(),
            content: "S".into(),
        },
        Message {
            role: "user".into(),
            content: "U".into(),
        },
    ];
    assert_eq!(render_chat(&m, false), "S\n\nU\n");
    assert_eq!(
        render_chat(&m, true),
        "<|im_start|>system\nS<|im_end|>\n<|im_start|>user\nU<|im_end|>\n<|im_start|>assistant\n"
    );
}
