//! What both training loops share: the error type, one clipped optimizer step, optimizer
//! state in checkpoints, the per-step random streams and the progress bar.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use llmctrl_lm::{AdamW, AdamWConfig};
use thiserror::Error;

use crate::checkpoint::{self, CheckpointError, Position};
use crate::config::ConfigError;
use crate::policy::{Policy, PolicyError};
use crate::schedule::WarmupCosine;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("tensor op failed: {0}")]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Lm(#[from] llmctrl_lm::LmError),
    /// The message names the log's path ([`crate::logs::JsonlLog`]); not a `#[source]`, so
    /// an error chain says it once.
    #[error("writing the log: {0}")]
    Io(std::io::Error),
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("interrupted; a checkpoint is in {0}: rerun with --resume to continue")]
    Interrupted(PathBuf),
    #[error("{0}")]
    Invalid(String),
}

impl From<std::io::Error> for TrainError {
    fn from(e: std::io::Error) -> Self {
        TrainError::Io(e)
    }
}

/// Clips the global gradient norm to `max_norm` (when > 0), takes the optimizer step, and
/// returns the norm before clipping.
pub fn clip_and_step(
    opt: &mut AdamW,
    vars: &[Var],
    grads: &mut GradStore,
    max_norm: f64,
) -> Result<f64, TrainError> {
    let norm = llmctrl_lm::optim::grad_norm(vars, grads)?;
    if !norm.is_finite() {
        return Err(TrainError::Diverged(format!("gradient norm is {norm}")));
    }
    if max_norm > 0.0 && norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * scale)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    opt.step(grads)?;
    Ok(norm)
}

/// The optimizer's moments as safetensors bytes (`m.<i>`, `v.<i>` in variable order).
pub fn optimizer_bytes(opt: &AdamW) -> Result<Vec<u8>, TrainError> {
    let mut map = HashMap::new();
    for (i, (m, v)) in opt.moments().into_iter().enumerate() {
        map.insert(format!("m.{i:05}"), m);
        map.insert(format!("v.{i:05}"), v);
    }
    Ok(crate::policy::tensors_to_bytes(&map)?)
}

/// Restores moments saved by [`optimizer_bytes`] and the step count.
pub fn load_optimizer(
    opt: &mut AdamW,
    bytes: &[u8],
    step: usize,
    device: &Device,
) -> Result<(), TrainError> {
    let mut map = crate::policy::tensors_from_bytes(bytes, device)?;
    let n = map.len() / 2;
    let mut moments: Vec<(Tensor, Tensor)> = Vec::with_capacity(n);
    for i in 0..n {
        let m = map.remove(&format!("m.{i:05}"));
        let v = map.remove(&format!("v.{i:05}"));
        match (m, v) {
            (Some(m), Some(v)) => moments.push((m, v)),
            _ => {
                return Err(TrainError::Invalid(format!(
                    "optimizer state lacks the moments of variable {i}"
                )))
            }
        }
    }
    opt.restore(step, moments)?;
    Ok(())
}

/// Saves the trainable tensors, the optimizer state and the position atomically in `dir`.
pub fn save_state(
    policy: &Policy,
    opt: &AdamW,
    dir: &Path,
    pos: &Position,
) -> Result<(), TrainError> {
    let mut files = BTreeMap::new();
    files.insert(
        TRAINABLE.to_string(),
        crate::policy::tensors_to_bytes(&policy.trainable_tensors())?,
    );
    files.insert(OPTIMIZER.to_string(), optimizer_bytes(opt)?);
    checkpoint::save(dir, &files, pos)?;
    Ok(())
}

/// Restores what [`save_state`] wrote, refusing a checkpoint of another seed.
pub fn restore_state(
    policy: &Policy,
    opt: &mut AdamW,
    dir: &Path,
    seed: u64,
    device: &Device,
) -> Result<Position, TrainError> {
    let (pos, files) = checkpoint::load(dir)?;
    if pos.seed != seed {
        return Err(TrainError::Invalid(format!(
            "checkpoint {} was made with seed {}, the config says {seed}",
            dir.display(),
            pos.seed
        )));
    }
    let file = |name: &str| {
        files.get(name).ok_or_else(|| {
            TrainError::Invalid(format!("checkpoint {} lacks {name}", dir.display()))
        })
    };
    let tensors = crate::policy::tensors_from_bytes(file(TRAINABLE)?, device)?;
    policy.set_trainable_tensors(&tensors)?;
    load_optimizer(opt, file(OPTIMIZER)?, pos.step, device)?;
    Ok(pos)
}

const TRAINABLE: &str = "trainable.safetensors";
const OPTIMIZER: &str = "optimizer.safetensors";

/// AdamW over `vars` and its warm-up + cosine schedule, both peaking at `lr`.
pub fn optimizer(
    vars: &[Var],
    lr: f64,
    weight_decay: f64,
    warmup_steps: usize,
    total_steps: usize,
) -> Result<(AdamW, WarmupCosine), TrainError> {
    let opt = AdamW::new(
        vars.to_vec(),
        AdamWConfig {
            lr,
            weight_decay,
            ..AdamWConfig::default()
        },
    )?;
    let schedule = WarmupCosine {
        peak: lr,
        warmup_steps,
        total_steps,
    };
    Ok((opt, schedule))
}

/// Writes a stage report as pretty JSON, atomically.
pub fn write_report<T: serde::Serialize>(path: &Path, report: &T) -> Result<(), TrainError> {
    let bytes =
        serde_json::to_vec_pretty(report).map_err(|e| TrainError::Invalid(e.to_string()))?;
    checkpoint::write_atomic(path, &bytes)?;
    Ok(())
}

/// Reads the `report.json` a finished stage wrote in `dir`.
pub fn read_report<T: serde::de::DeserializeOwned>(dir: &Path) -> Result<T, TrainError> {
    let p = crate::stage_dir::report(dir);
    let text = std::fs::read_to_string(&p)
        .map_err(|e| TrainError::Invalid(format!("{}: {e}", p.display())))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Invalid(format!("{}: {e}", p.display())))
}

/// Reads a float that JSON may hold as `null`: serde_json writes NaN (e.g. "no answer
/// parsed, so no mean final error") as null.
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A seed for stream `stream` of step `step`: every random draw of a step comes from
/// (run seed, step), so a resumed run draws exactly what an uninterrupted one would.
pub fn mix_seed(seed: u64, step: u64, stream: u64) -> u64 {
    // SplitMix64 finaliser over a combination of the three.
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(step.wrapping_mul(0xD1B5_4A32_D192_ED03))
        .wrapping_add(stream.wrapping_mul(0x8CB9_2BA7_2F3D_8DD7));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform draw in [0, 1) from [`mix_seed`]'s stream: its top 53 bits as an f64.
pub fn unit_draw(seed: u64, step: u64, stream: u64) -> f64 {
    (mix_seed(seed, step, stream) >> 11) as f64 / (1u64 << 53) as f64
}

/// A seeded Fisher–Yates permutation of 0..n.
pub fn permutation(n: usize, seed: u64) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    let mut state = seed;
    for i in (1..n).rev() {
        state = mix_seed(state, i as u64, 3);
        let j = (state % (i as u64 + 1)) as usize;
        p.swap(i, j);
    }
    p
}

/// A progress bar on stderr showing step, message and ETA (none when `show` is false).
pub fn progress_bar(
    show: bool,
    total: usize,
    start: usize,
    stage: &str,
) -> Option<indicatif::ProgressBar> {
    if !show {
        return None;
    }
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{stage} {{bar:30}} {{pos}}/{{len}} {{msg}} eta {{eta}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(start as u64);
    Some(bar)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_draws_lie_in_the_unit_interval_and_spread_over_it() {
        let draws: Vec<f64> = (0..4000).map(|i| unit_draw(3, i, 5)).collect();
        assert!(draws.iter().all(|&u| (0.0..1.0).contains(&u)));
        // Each tenth of [0, 1) holds about 400 of 4000 uniform draws.
        for k in 0..10 {
            let lo = k as f64 / 10.0;
            let n = draws.iter().filter(|&&u| u >= lo && u < lo + 0.1).count();
            assert!((300..500).contains(&n), "tenth {k} holds {n} draws");
        }
    }

    #[test]
    fn permutations_are_permutations_and_seeds_differ() {
        let p = permutation(100, 7);
        let mut s = p.clone();
        s.sort();
        assert_eq!(s, (0..100).collect::<Vec<_>>());
        assert_ne!(p, permutation(100, 8));
        assert_eq!(p, permutation(100, 7));
        assert_ne!(mix_seed(1, 2, 0), mix_seed(1, 3, 0));
    }
}
