//! OpenRLHF's remote reward: a batch of `query` (prompt + response), `prompts` and `labels`
//! (the dataset's `--label_key` column) answered with `rewards`, `scores` and `extra_logs`.
//!
//! The shapes are those of OpenRLHF's `remote_rm_fn_ray` / `request_api_wrapper`
//! (`openrlhf/utils/remote_rm_utils.py`), which posts `{"query": [...], "prompts": [...],
//! "labels": [...]}`, and of its custom `reward_func(queries, prompts, labels)`. Versions that
//! merge the answers of several reward servers concatenate every `extra_logs` entry and split
//! it per sample, so each entry holds one number per row, as `rewards` does.
//!
//! Where a row's system and start come from: its label. A label is JSON text (or a JSON value)
//! `{"system": ..., "initial_state": [...]}`, as `llmctrl.openrlhf.dataset` writes it, or a
//! bare start (a list of numbers, JSON text of one, or the CLI's `"0.5,-0.3"`) whose system is
//! the caller's default (`$LLMCTRL_SYSTEM` in Python, the first `--system` of
//! `llmctrl serve-reward`). The Python adapter and the server both read labels here.

use std::collections::{BTreeMap, HashMap};

use llmctrl_tasks::input::not_a_number;
use llmctrl_tasks::Task;
use serde_json::{json, Value};

use crate::rewards::{score_batch, RowError, Scored, StateSpec};

/// One row of a batch, read from its label, prompt and query.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// The system as the label (or the default) names it.
    pub system: String,
    pub state: StateSpec,
    /// The model's answer: the query without its prompt.
    pub response: String,
}

/// Where a default system comes from, named in the message of a label that needs one:
/// `"$LLMCTRL_SYSTEM"`, `"serve-reward --system"`.
#[derive(Debug, Clone, Copy)]
pub struct Defaults<'a> {
    pub system: Option<&'a str>,
    pub source: &'a str,
}

/// The system and start of `label` (row `i`).
pub fn read_label(
    label: &Value,
    defaults: Defaults<'_>,
    i: usize,
) -> Result<(String, StateSpec), String> {
    let what = format!("labels[{i}]");
    let label = match label {
        Value::String(text) => {
            let text = text.trim();
            match serde_json::from_str::<Value>(text) {
                Ok(v @ (Value::Object(_) | Value::Array(_))) => v,
                // The CLI's "0.5,-0.3" (and a one-dimensional "0.5"): a bare state.
                _ => Value::String(text.to_string()),
            }
        }
        other => other.clone(),
    };
    if let Value::Object(fields) = &label {
        let named = match fields.get("system") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) if s.trim().is_empty() => None,
            Some(Value::String(s)) => Some(s.trim().to_string()),
            Some(other) => {
                return Err(format!(
                    "{what}: 'system' must be a system name, got {other}"
                ))
            }
        };
        let system = named
            .or_else(|| defaults.system.map(String::from))
            .ok_or_else(|| {
                format!(
                    "{what}: no 'system' in the label and no default system ({} is unset)",
                    defaults.source
                )
            })?;
        return Ok((system, state_value(&label, &what)?));
    }
    let Some(system) = defaults.system else {
        return Err(format!(
            "{what}: a bare state needs a default system ({} is unset); or write labels \
             {{\"system\", \"initial_state\"}} as llmctrl.openrlhf.dataset does",
            defaults.source
        ));
    };
    Ok((system.to_string(), state_value(&label, &what)?))
}

/// A start from a label cell: a list of numbers, JSON text of one, the CLI's text, or an
/// object with `initial_state`.
pub fn state_value(value: &Value, what: &str) -> Result<StateSpec, String> {
    match value {
        Value::Object(fields) => match fields.get("initial_state") {
            Some(v) => state_value(v, what),
            None => Err(format!("{what}: an object without 'initial_state'")),
        },
        Value::String(text) => {
            let text = text.trim();
            if text.starts_with('[') || text.starts_with('{') {
                let v: Value = serde_json::from_str(text)
                    .map_err(|e| format!("{what}: '{text}' is not JSON ({e})"))?;
                state_value(&v, what)
            } else {
                Ok(StateSpec::Text(text.to_string()))
            }
        }
        Value::Array(items) => items
            .iter()
            .map(|x| {
                x.as_f64()
                    .ok_or_else(|| format!("{what}: {}", not_a_number(&x.to_string())))
            })
            .collect::<Result<Vec<_>, _>>()
            .map(StateSpec::Values),
        other => Err(format!(
            "{what}: expected {{\"system\", \"initial_state\"}}, a list of numbers or a text \
             such as '0.5,-0.3', got {other}"
        )),
    }
}

/// The answer in `query`: what follows the prompt. The prompt's own numbers (bounds, the
/// state) must not reach the decoder.
pub fn response_of<'a>(query: &'a str, prompt: Option<&str>) -> &'a str {
    match prompt {
        Some(p) if !p.is_empty() => {
            if let Some(rest) = query.strip_prefix(p) {
                rest
            } else if let Some(at) = query.find(p) {
                &query[at + p.len()..]
            } else {
                query
            }
        }
        _ => query,
    }
}

/// The rows of a batch. `prompts` may be shorter (empty: the queries are the answers alone);
/// `labels` must match `queries`.
pub fn read_rows(
    queries: &[String],
    prompts: &[Option<String>],
    labels: &[Value],
    defaults: Defaults<'_>,
) -> Result<Vec<Row>, String> {
    if queries.len() != labels.len() || (!prompts.is_empty() && prompts.len() != queries.len()) {
        return Err(format!(
            "query, prompts and labels differ in length: {}, {}, {} (one label per query)",
            queries.len(),
            prompts.len(),
            labels.len()
        ));
    }
    queries
        .iter()
        .zip(labels)
        .enumerate()
        .map(|(i, (q, label))| {
            let (system, state) = read_label(label, defaults, i)?;
            let prompt = prompts.get(i).and_then(|p| p.as_deref());
            Ok(Row {
                system,
                state,
                response: response_of(q, prompt).to_string(),
            })
        })
        .collect()
}

/// Scores rows that may belong to different systems (a mixed dataset): one batch per
/// system, the results back in row order. `task_of` finds a system's task; its fault (an
/// unknown system) and every row's are reported as `labels[i]: …`.
pub fn score_rows<'t>(
    rows: &[Row],
    task_of: &dyn Fn(&str) -> Result<&'t Task, String>,
    progress: f64,
) -> Result<Vec<Scored>, String> {
    let mut by_system: HashMap<&str, Vec<usize>> = HashMap::new();
    let mut order: Vec<&str> = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        by_system
            .entry(r.system.as_str())
            .or_insert_with(|| {
                order.push(r.system.as_str());
                Vec::new()
            })
            .push(i);
    }
    let mut out: Vec<Option<Scored>> = vec![None; rows.len()];
    for system in order {
        let members = &by_system[system];
        let task = task_of(system).map_err(|e| format!("labels[{}]: {e}", members[0]))?;
        let states = members
            .iter()
            .map(|&i| {
                rows[i]
                    .state
                    .resolve(task.system())
                    .map_err(|e| format!("labels[{i}]: {e}"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let texts: Vec<String> = members.iter().map(|&i| rows[i].response.clone()).collect();
        let scored = score_batch(task, &states, &texts, progress)
            .map_err(|RowError { row, message }| format!("labels[{}]: {message}", members[row]))?;
        for (&i, s) in members.iter().zip(scored) {
            out[i] = Some(s);
        }
    }
    Ok(out.into_iter().flatten().collect())
}

/// The per-sample logs: each component and whether the answer was parsed, one number per
/// row. (J and the final error are left out: a rollout that fails has none, and a JSON null
/// or a NaN would break the engine's tensors; `llmctrl.reward` and `/v1/reward` give them.)
pub fn extra_logs(results: &[Scored]) -> BTreeMap<&'static str, Vec<f64>> {
    let mut logs: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    for s in results {
        let r = &s.reward;
        for (k, v) in [
            ("llmctrl/lqr", r.lqr),
            ("llmctrl/terminal", r.terminal),
            ("llmctrl/constraint", r.constraint),
            ("llmctrl/format", r.format),
            ("llmctrl/aux", r.aux),
            ("llmctrl/parsed", if r.parsed { 1.0 } else { 0.0 }),
        ] {
            logs.entry(k).or_default().push(v);
        }
    }
    logs
}

/// OpenRLHF's answer: `rewards` (trained on), `scores` (for dynamic filtering; the same
/// totals) and [`extra_logs`].
pub fn reply(results: &[Scored]) -> Value {
    let totals: Vec<f64> = results.iter().map(|s| s.reward.total).collect();
    json!({
        "rewards": totals,
        "scores": totals,
        "extra_logs": extra_logs(results),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_control::systems::by_name;

    const NONE: Defaults<'static> = Defaults {
        system: None,
        source: "$LLMCTRL_SYSTEM",
    };
    const DI: Defaults<'static> = Defaults {
        system: Some("double_integrator"),
        source: "$LLMCTRL_SYSTEM",
    };

    #[test]
    fn labels_name_the_system_and_start_or_fall_back_to_the_default() {
        let full =
            json!(r#"{"system": "van_der_pol", "initial_state": [0.5, -0.3], "record_id": "x"}"#);
        assert_eq!(
            read_label(&full, NONE, 0).unwrap(),
            ("van_der_pol".into(), StateSpec::Values(vec![0.5, -0.3]))
        );
        let object = json!({"initial_state": "0.1,0.2"});
        assert_eq!(
            read_label(&object, DI, 0).unwrap(),
            (
                "double_integrator".into(),
                StateSpec::Text("0.1,0.2".into())
            )
        );
        assert_eq!(
            read_label(&json!("[0.1, 0.2]"), DI, 0).unwrap().1,
            StateSpec::Values(vec![0.1, 0.2])
        );
        assert_eq!(
            read_label(&json!(" 0.1,0.2 "), DI, 0).unwrap().1,
            StateSpec::Text("0.1,0.2".into())
        );
        assert_eq!(
            read_label(&json!([0.1, 0.2]), DI, 0).unwrap().1,
            StateSpec::Values(vec![0.1, 0.2])
        );
        let e = read_label(&json!("[0.1, 0.2]"), NONE, 3).unwrap_err();
        assert!(
            e.starts_with("labels[3]: a bare state") && e.contains("LLMCTRL_SYSTEM"),
            "{e}"
        );
        let e = read_label(&json!({"initial_state": [0.1]}), NONE, 0).unwrap_err();
        assert!(e.contains("no 'system'"), "{e}");
        let e = read_label(&json!({"system": "double_integrator"}), NONE, 0).unwrap_err();
        assert!(e.contains("without 'initial_state'"), "{e}");
        let e = read_label(&json!([0.1, "x"]), DI, 0).unwrap_err();
        assert!(e.contains("'\"x\"' is not a number"), "{e}");
        let e = read_label(&json!(true), DI, 0).unwrap_err();
        assert!(e.contains("got true"), "{e}");
    }

    #[test]
    fn the_response_is_the_query_without_its_prompt() {
        assert_eq!(response_of("PROMPT answer", Some("PROMPT ")), "answer");
        assert_eq!(response_of("<s>PROMPT answer", Some("PROMPT ")), "answer");
        assert_eq!(response_of("answer", Some("elsewhere")), "answer");
        assert_eq!(response_of("answer", None), "answer");
    }

    #[test]
    fn mixed_systems_are_scored_each_with_its_own_task_in_row_order() {
        let di = Task::from_system(by_name("double_integrator").unwrap());
        let vdp = Task::from_system(by_name("van_der_pol").unwrap());
        let task_of = |name: &str| -> Result<&Task, String> {
            match name {
                "double_integrator" => Ok(&di),
                "van_der_pol" => Ok(&vdp),
                _ => Err(format!("unknown system '{name}'")),
            }
        };
        let answer =
            "<REASONING>x</REASONING><CONTROLS>-1, -0.5, 0, 0, 0, 0, 0, 0, 0, 0</CONTROLS>";
        let labels = vec![
            json!({"system": "van_der_pol", "initial_state": [0.5, -0.3]}),
            json!("0.5,-0.3"),
        ];
        let queries = vec![format!("P{answer}"), format!("P{answer}")];
        let prompts = vec![Some("P".to_string()), Some("P".to_string())];
        let rows = read_rows(&queries, &prompts, &labels, DI).unwrap();
        let got = score_rows(&rows, &task_of, 1.0).unwrap();
        for (task, g) in [&vdp, &di].iter().zip(&got) {
            let s0 = [0.5, -0.3];
            let reference = task.reference(&s0).unwrap();
            assert_eq!(g.reward, task.reward(&s0, &reference, answer, 1.0));
        }
        assert_ne!(got[0].reward.total, got[1].reward.total);
        let v = reply(&got);
        assert_eq!(v["rewards"], v["scores"]);
        assert_eq!(v["extra_logs"]["llmctrl/lqr"].as_array().unwrap().len(), 2);

        let unknown = vec![json!({"system": "pendulum", "initial_state": [0.1, 0.0]})];
        let rows = read_rows(&queries[..1], &[], &unknown, DI).unwrap();
        let e = score_rows(&rows, &task_of, 1.0).unwrap_err();
        assert_eq!(e, "labels[0]: unknown system 'pendulum'");
        let out_of_box = vec![json!("1e9,0")];
        let rows = read_rows(&queries[..1], &[], &out_of_box, DI).unwrap();
        let e = score_rows(&rows, &task_of, 1.0).unwrap_err();
        assert!(e.starts_with("labels[0]: --state:"), "{e}");
        let e = read_rows(&queries, &[], &out_of_box, DI).unwrap_err();
        assert!(e.contains("differ in length"), "{e}");
    }
}
