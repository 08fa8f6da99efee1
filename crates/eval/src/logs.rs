//! Readers of the training logs (`logs/sft.jsonl`, `logs/grpo.jsonl`). Fields the plots do not
//! use are ignored and missing optional fields are `None`, so the logs can grow.

use std::io::BufRead;
use std::path::Path;

use serde::de::DeserializeOwned;

use crate::error::EvalError;

/// The lines of `logs/sft.jsonl`: the types the SFT stage writes.
pub use llmctrl_train::logs::{SftEvalLine as SftEval, SftLine, TrainStep as SftTrain};

/// The SFT log split by kind.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SftLog {
    pub train: Vec<SftTrain>,
    pub eval: Vec<SftEval>,
}

/// One line of `logs/grpo.jsonl`, the type the training stage writes.
pub use llmctrl_train::logs::GrpoStep;

/// Reads a JSONL file (blank lines skipped; a bad line names its number).
pub(crate) fn read_lines<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, EvalError> {
    let f = std::fs::File::open(path).map_err(|e| EvalError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|e| EvalError::io(path, e))?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).map_err(|e| EvalError::Parse {
            path: path.display().to_string(),
            line: i + 1,
            why: e.to_string(),
        })?);
    }
    Ok(out)
}

/// Reads an SFT log.
pub fn read_sft(path: &Path) -> Result<SftLog, EvalError> {
    let mut log = SftLog::default();
    for e in read_lines::<SftLine>(path)? {
        match e {
            SftLine::Train(t) => log.train.push(t),
            SftLine::Eval(e) => log.eval.push(e),
            SftLine::Other => {}
        }
    }
    Ok(log)
}

/// Reads a GRPO log; lines without `step` and `reward_mean` are an error that names the line.
pub fn read_grpo(path: &Path) -> Result<Vec<GrpoStep>, EvalError> {
    read_lines(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readers_ignore_extra_fields_and_unknown_kinds() {
        let dir = std::env::temp_dir().join(format!("llmctrl-eval-logs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sft = dir.join("sft.jsonl");
        std::fs::write(
            &sft,
            "{\"kind\":\"train\",\"step\":1,\"loss\":2.5,\"lr\":1e-4,\"grad_norm\":0.3,\"tokens\":99}\n\
             \n{\"kind\":\"header\",\"model\":\"tiny\"}\n\
             {\"kind\":\"eval\",\"step\":1,\"eval_loss\":2.0,\"format_compliance\":0.5,\"new\":1}\n",
        )
        .unwrap();
        let log = read_sft(&sft).unwrap();
        assert_eq!(log.train.len(), 1);
        assert_eq!(log.train[0].loss, 2.5);
        assert_eq!(log.eval[0].format_compliance, Some(0.5));
        assert_eq!(log.eval[0].parse_success, None);
        let grpo = dir.join("grpo.jsonl");
        std::fs::write(
            &grpo,
            "{\"step\":0,\"reward_mean\":0.1,\"reward_std\":0.2,\"rewards\":[0.0,0.2],\"components\":{\"lqr\":0.05},\"time_backward_s\":1.0}\n\
             {\"step\":1}\n",
        )
        .unwrap();
        let err = read_grpo(&grpo).unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
        std::fs::write(
            &grpo,
            "{\"step\":0,\"reward_mean\":0.1,\"rewards\":[0.0,0.2],\"components\":{\"lqr\":0.05}}\n",
        )
        .unwrap();
        let g = read_grpo(&grpo).unwrap();
        assert_eq!(g[0].rewards, vec![0.0, 0.2]);
        assert_eq!(g[0].components["lqr"], 0.05);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_grpo_line_written_by_training_reads_back_field_for_field() {
        let dir = std::env::temp_dir().join(format!("llmctrl-eval-grpo-{}", std::process::id()));
        let path = dir.join("grpo.jsonl");
        let written = GrpoStep {
            clip_fraction: Some(0.125),
            completion_len: Some(381.5),
            components: [
                ("aux", 0.0),
                ("constraint", -0.5),
                ("format", 1.0),
                ("lqr", 0.731),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
            final_error_mean: Some(0.0042),
            format_compliance: Some(0.75),
            grad_norm: Some(12.5),
            kl: Some(3.2e-5),
            lr: Some(1e-4),
            policy_loss: Some(-0.1 - 0.2),
            replan_steps: Some(vec![0, 5]),
            reward_mean: 0.123456789,
            reward_std: Some(1.0 / 3.0),
            rewards: vec![0.0, 1.5, -2.25e-3, 1e21],
            step: 7,
            time_backward_s: Some(3.0),
            time_generation_s: Some(17.25),
            time_simulation_s: Some(0.5),
            updates: Some(8),
            zero_std_fraction: Some(0.25),
        };
        let mut log = llmctrl_train::logs::JsonlLog::open(&path, None).unwrap();
        log.write(&written).unwrap();
        // No parsed answer: the mean final error is NaN, written as null, read as None.
        log.write(&GrpoStep {
            step: 8,
            final_error_mean: Some(f64::NAN),
            ..written.clone()
        })
        .unwrap();
        drop(log);
        let read = read_grpo(&path).unwrap();
        assert_eq!(read[0], written);
        assert_eq!(
            read[1],
            GrpoStep {
                step: 8,
                final_error_mean: None,
                ..written
            }
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
