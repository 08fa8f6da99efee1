//! Training logs: one JSON object per line, cut back to the checkpoint's position on resume
//! so that a resumed run's log reads like an uninterrupted one.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// One line of `logs/grpo.jsonl`: what a GRPO step measured (TRL's logged quantities).
///
/// The fields are declared in alphabetical order because that is the key order of the lines:
/// they were first written through `serde_json::json!`, which sorts keys (no `preserve_order`).
/// Every field but `step` and `reward_mean` may be missing from a line (logs written before it
/// existed) and reads as `None`; unknown fields are ignored, so the log can grow. A non-finite
/// value is written as `null` and reads back as `None`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct GrpoStep {
    /// Mean fraction of clipped probability ratios over the step's updates.
    #[serde(default)]
    pub clip_fraction: Option<f64>,
    /// Mean completion length, tokens.
    #[serde(default)]
    pub completion_len: Option<f64>,
    /// Weighted reward components (lqr, terminal, constraint, format, aux), means over the step.
    #[serde(default)]
    pub components: BTreeMap<String, f64>,
    /// Mean final error of the answers that parsed.
    #[serde(default)]
    pub final_error_mean: Option<f64>,
    /// Fraction of answers that follow the protocol (format reward 1).
    #[serde(default)]
    pub format_compliance: Option<f64>,
    /// Mean gradient norm before clipping over the step's updates.
    #[serde(default)]
    pub grad_norm: Option<f64>,
    /// Mean KL to the reference over the step's updates.
    #[serde(default)]
    pub kl: Option<f64>,
    /// Learning rate of the step.
    #[serde(default)]
    pub lr: Option<f64>,
    /// Mean clipped policy loss over the step's updates.
    #[serde(default)]
    pub policy_loss: Option<f64>,
    /// The step's closed-loop replans (`closed_loop_every`): for each of its states, the step
    /// j its group planned from (0: the full horizon). Absent when training open loop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replan_steps: Option<Vec<usize>>,
    pub reward_mean: f64,
    #[serde(default)]
    pub reward_std: Option<f64>,
    /// The total reward of every completion of the step (G per state).
    #[serde(default)]
    pub rewards: Vec<f64>,
    /// Steps done, counting this one.
    pub step: usize,
    /// Seconds spent in the backward passes.
    #[serde(default)]
    pub time_backward_s: Option<f64>,
    /// Seconds spent generating completions.
    #[serde(default)]
    pub time_generation_s: Option<f64>,
    /// Seconds spent simulating answers for their rewards.
    #[serde(default)]
    pub time_simulation_s: Option<f64>,
    /// Optimizer updates made (groups with a zero advantage everywhere make none).
    #[serde(default)]
    pub updates: Option<usize>,
    /// Fraction of the step's groups whose rewards were all equal.
    #[serde(default)]
    pub zero_std_fraction: Option<f64>,
}

/// One line of `logs/sft.jsonl`, tagged by `kind`: what the SFT stage writes and what the
/// report reads. Optional fields may be missing from older logs and read as `None`; unknown
/// fields are ignored and unknown kinds read as `Other`, so the log can grow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SftLine {
    Train(TrainStep),
    Eval(SftEvalLine),
    /// Any other kind of line (a header, a checkpoint note); never written.
    #[serde(other)]
    Other,
}

/// One line of `logs/pretrain.jsonl`, tagged by `kind` as [`SftLine`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PretrainLine {
    Train(TrainStep),
    Eval(PretrainEvalLine),
    #[serde(other)]
    Other,
}

/// An optimizer step of SFT or pretraining. A non-finite value is written as `null` and reads
/// back as `None`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainStep {
    /// Steps done, counting this one.
    pub step: usize,
    /// Mean loss of the step's micro-batches (weighted completion NLL).
    pub loss: f64,
    /// Learning rate of the step.
    #[serde(default)]
    pub lr: Option<f64>,
    /// Gradient norm before clipping.
    #[serde(default)]
    pub grad_norm: Option<f64>,
    /// Scored tokens of the step.
    #[serde(default)]
    pub tokens: Option<usize>,
    /// Wall seconds of the step.
    #[serde(default)]
    pub step_s: Option<f64>,
}

/// A periodic SFT evaluation: held-out loss and greedy answers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftEvalLine {
    pub step: usize,
    /// Mean completion-token NLL on held-out records.
    #[serde(default)]
    pub eval_loss: Option<f64>,
    /// Fraction of greedy answers that follow the protocol.
    #[serde(default)]
    pub format_compliance: Option<f64>,
    /// Fraction of greedy answers whose controls could be read.
    #[serde(default)]
    pub parse_success: Option<f64>,
    /// Mean final error of the parsed answers.
    #[serde(default)]
    pub final_error_mean: Option<f64>,
    /// Mean J_model / J_expert of the parsed answers.
    #[serde(default)]
    pub cost_ratio_mean: Option<f64>,
    /// Greedy answers generated.
    #[serde(default)]
    pub answers: Option<usize>,
}

/// A periodic pretraining evaluation: control-token loss and greedy answers from the compact
/// prompt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainEvalLine {
    pub step: usize,
    /// Mean NLL of the control tokens on held-out examples.
    #[serde(default)]
    pub eval_loss: Option<f64>,
    /// Fraction of greedy answers whose controls could be read.
    #[serde(default)]
    pub parse_success: Option<f64>,
    /// Mean |a_model − a_expert| over every control value of the parsed answers.
    #[serde(default)]
    pub control_mae: Option<f64>,
    /// Mean final error of the parsed answers, simulated.
    #[serde(default)]
    pub final_error_mean: Option<f64>,
    /// Mean final error of zero control from the same starts.
    #[serde(default)]
    pub zero_final_error_mean: Option<f64>,
    /// Greedy answers generated.
    #[serde(default)]
    pub answers: Option<usize>,
}

/// `e` with `path` in its message, of the same kind (the exit status goes by the kind).
fn named(path: &Path, e: std::io::Error) -> std::io::Error {
    std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
}

pub struct JsonlLog {
    path: PathBuf,
    file: File,
    lines: usize,
}

impl JsonlLog {
    /// Opens `path` for a fresh run (truncating it) or for a resume (keeping its first
    /// `keep_lines` lines and dropping any written after the checkpoint). An error names the
    /// path.
    pub fn open(path: &Path, keep_lines: Option<usize>) -> std::io::Result<Self> {
        Self::open_unnamed(path, keep_lines).map_err(|e| named(path, e))
    }

    fn open_unnamed(path: &Path, keep_lines: Option<usize>) -> std::io::Result<Self> {
        if let Some(dir) = path.parent() {
            fs::create_dir_all(dir)?;
        }
        let kept: Vec<String> = match keep_lines {
            Some(n) if path.exists() => BufReader::new(File::open(path)?)
                .lines()
                .take(n)
                .collect::<Result<_, _>>()?,
            _ => Vec::new(),
        };
        // The kept lines replace the file atomically, so a kill here loses nothing; the steps
        // to come are appended one whole line per write.
        let mut text = String::new();
        for l in &kept {
            text.push_str(l);
            text.push('\n');
        }
        llmctrl_tasks::atomic::write_atomic(path, text.as_bytes())?;
        let file = OpenOptions::new().append(true).open(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            lines: kept.len(),
        })
    }

    /// Appends `record` as one compact JSON line. An error names the path.
    pub fn write<T: Serialize>(&mut self, record: &T) -> std::io::Result<()> {
        let mut line = serde_json::to_string(record).map_err(|e| named(&self.path, e.into()))?;
        line.push('\n');
        // One write call per line: a concurrent reader or a kill never sees half a line.
        self.file
            .write_all(line.as_bytes())
            .map_err(|e| named(&self.path, e))?;
        self.lines += 1;
        Ok(())
    }

    pub fn lines(&self) -> usize {
        self.lines
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sft_lines_round_trip_and_old_lines_read() {
        let lines = [
            SftLine::Train(TrainStep {
                step: 3,
                loss: 1.25,
                lr: Some(1e-3),
                grad_norm: Some(0.5),
                tokens: Some(4096),
                step_s: Some(2.0),
            }),
            SftLine::Eval(SftEvalLine {
                step: 3,
                eval_loss: Some(0.75),
                format_compliance: Some(1.0),
                parse_success: Some(1.0),
                final_error_mean: None,
                cost_ratio_mean: Some(4.0),
                answers: Some(10),
            }),
        ];
        for l in &lines {
            let text = serde_json::to_string(l).unwrap();
            assert_eq!(&serde_json::from_str::<SftLine>(&text).unwrap(), l);
        }
        // a NaN is written as null and reads back as None
        let nan = SftLine::Train(TrainStep {
            step: 1,
            loss: 2.0,
            lr: None,
            grad_norm: Some(f64::NAN),
            tokens: None,
            step_s: None,
        });
        let text = serde_json::to_string(&nan).unwrap();
        assert!(text.contains("\"grad_norm\":null"), "{text}");
        // the untyped lines of earlier versions (sorted keys, extra fields) still read
        let old = "{\"grad_norm\":0.3,\"kind\":\"train\",\"loss\":2.5,\"lr\":1e-4,\"step\":1,\"step_s\":0.1,\"tokens\":99}";
        match serde_json::from_str::<SftLine>(old).unwrap() {
            SftLine::Train(t) => assert_eq!((t.step, t.loss, t.tokens), (1, 2.5, Some(99))),
            other => panic!("{other:?}"),
        }
        let header = "{\"kind\":\"header\",\"model\":\"tiny\"}";
        assert_eq!(
            serde_json::from_str::<SftLine>(header).unwrap(),
            SftLine::Other
        );
        let pre = "{\"kind\":\"eval\",\"step\":100,\"eval_loss\":0.5,\"control_mae\":0.01}";
        match serde_json::from_str::<PretrainLine>(pre).unwrap() {
            PretrainLine::Eval(e) => assert_eq!(e.control_mae, Some(0.01)),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn resume_cuts_the_log_back_to_the_checkpoint() {
        let p = std::env::temp_dir().join(format!("llmctrl-log-{}.jsonl", std::process::id()));
        let mut log = JsonlLog::open(&p, None).unwrap();
        for step in 0..5 {
            log.write(&serde_json::json!({ "step": step })).unwrap();
        }
        drop(log);
        let mut log = JsonlLog::open(&p, Some(3)).unwrap();
        assert_eq!(log.lines(), 3);
        log.write(&serde_json::json!({ "step": 3 })).unwrap();
        let text = fs::read_to_string(&p).unwrap();
        let steps: Vec<i64> = text
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                    .as_i64()
                    .unwrap()
            })
            .collect();
        assert_eq!(steps, vec![0, 1, 2, 3]);
        fs::remove_file(&p).unwrap();
    }

    /// The line as grpo.rs wrote it before [`GrpoStep`] existed, key for key.
    fn json_macro_line(v: &[f64; 17], rewards: &[f64], step: usize, updates: usize) -> String {
        serde_json::json!({
            "step": step,
            "reward_mean": v[0],
            "reward_std": v[1],
            "rewards": rewards,
            "components": {
                "lqr": v[2],
                "terminal": v[3],
                "constraint": v[4],
                "format": v[5],
                "aux": v[6],
            },
            "zero_std_fraction": v[7],
            "kl": v[8],
            "clip_fraction": v[9],
            "policy_loss": v[10],
            "grad_norm": v[11],
            "updates": updates,
            "lr": v[12],
            "completion_len": v[13],
            "format_compliance": v[14],
            "final_error_mean": v[15],
            "time_generation_s": v[16],
            "time_simulation_s": v[16] * 0.5,
            "time_backward_s": v[16] * 3.0,
        })
        .to_string()
    }

    fn struct_line(v: &[f64; 17], rewards: &[f64], step: usize, updates: usize) -> String {
        let components = [
            ("lqr", v[2]),
            ("terminal", v[3]),
            ("constraint", v[4]),
            ("format", v[5]),
            ("aux", v[6]),
        ];
        serde_json::to_string(&GrpoStep {
            step,
            reward_mean: v[0],
            reward_std: Some(v[1]),
            rewards: rewards.to_vec(),
            components: components
                .into_iter()
                .map(|(k, x)| (k.to_string(), x))
                .collect(),
            zero_std_fraction: Some(v[7]),
            kl: Some(v[8]),
            clip_fraction: Some(v[9]),
            policy_loss: Some(v[10]),
            // Training open loop writes no replans: the line keeps the macro's bytes.
            replan_steps: None,
            grad_norm: Some(v[11]),
            updates: Some(updates),
            lr: Some(v[12]),
            completion_len: Some(v[13]),
            format_compliance: Some(v[14]),
            final_error_mean: Some(v[15]),
            time_generation_s: Some(v[16]),
            time_simulation_s: Some(v[16] * 0.5),
            time_backward_s: Some(v[16] * 3.0),
        })
        .unwrap()
    }

    #[test]
    fn a_grpo_step_writes_the_bytes_the_json_macro_wrote() {
        let cases: [[f64; 17]; 3] = [
            [
                0.123456789,
                0.5,
                -0.25,
                1.0,
                0.0,
                1.0,
                1e-17,
                0.0,
                3.2e-5,
                0.01,
                -0.731,
                12.5,
                1e-4,
                381.0,
                1.0,
                0.0042,
                17.25,
            ],
            // Non-finite values (no answer parsed, a diverged loss) become `null` both ways.
            [
                f64::NAN,
                f64::INFINITY,
                -0.0,
                f64::MAX,
                f64::MIN_POSITIVE,
                -1.0,
                0.1 + 0.2,
                1.0 / 3.0,
                f64::NEG_INFINITY,
                2.0f64.powi(60),
                -1e300,
                5e-324,
                3e-4,
                0.0,
                0.0,
                f64::NAN,
                0.0,
            ],
            [1.0; 17],
        ];
        let rewards = [0.0, 1.5, -2.25e-3, f64::NAN, 1e21];
        for (i, v) in cases.iter().enumerate() {
            for (step, updates) in [(0, 0), (1, 8), (usize::MAX, 123)] {
                let r = &rewards[..i + 2];
                assert_eq!(
                    struct_line(v, r, step, updates),
                    json_macro_line(v, r, step, updates),
                    "case {i}, step {step}"
                );
            }
        }
    }
}
