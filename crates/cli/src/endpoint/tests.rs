use super::*;

#[test]
fn the_base_url_is_found_in_each_form_users_give() {
    for u in [
        "http://127.0.0.1:8000",
        "http://127.0.0.1:8000/",
        "http://127.0.0.1:8000/v1",
        "http://127.0.0.1:8000/v1/",
        "http://127.0.0.1:8000/v1/chat/completions",
    ] {
        assert_eq!(base_url(u).unwrap(), "http://127.0.0.1:8000/v1", "{u}");
    }
    assert!(base_url("127.0.0.1:8000").is_err());
}

fn reply(text: &str, finish: &str, stop_reason: Option<Value>) -> Reply {
    Reply {
        text: text.into(),
        finish_reason: Some(finish.into()),
        stop_reason,
        completion_tokens: None,
    }
}

#[test]
fn a_dropped_stop_string_is_put_back_only_when_it_was_the_stop() {
    let cut = "<REASONING>r</REASONING><CONTROLS>1, 2";
    // No stop_reason (OpenAI, llama.cpp): an unclosed <CONTROLS> and a `stop` finish.
    assert!(restore_stop(&reply(cut, "stop", None)).1);
    // vLLM / llmctrl serve say which stop it was.
    assert!(restore_stop(&reply(cut, "stop", Some(json!(CONTROLS_END)))).1);
    assert!(!restore_stop(&reply(cut, "stop", Some(json!(0)))).1);
    assert!(!restore_stop(&reply(cut, "length", None)).1);
    let whole = format!("{cut}{CONTROLS_END}");
    assert_eq!(restore_stop(&reply(&whole, "stop", None)), (whole, false));
}

#[test]
fn error_replies_give_their_message_and_only_some_are_retried() {
    let e = r#"{"error": {"message": "the model 'x' does not exist", "type": "invalid_request_error"}}"#;
    assert_eq!(error_message(e), "the model 'x' does not exist");
    assert!(retryable(429) && retryable(503) && !retryable(400) && !retryable(404));
}
