//! What a command may do to an output directory that already holds something.
//!
//! - Finished results (a stage's `report.json`, an evaluation's `summary.json`) are never
//!   written over without `--force` (start over) or, where the command can continue,
//!   `--resume`.
//! - An interrupted stage (a `checkpoint/` without a report) is continued with `--resume` or
//!   discarded with `--force`; a plain rerun refuses rather than losing its progress.
//! - `--resume` with nothing to resume is an error, not a silent fresh start, and it checks
//!   that the config it continues with is the one the run started with.
//!
//! Every check runs before the command writes anything.

use std::path::Path;

use llmctrl_train::stage_dir;

use crate::input::input_error;

/// How a stage command was asked to treat its output directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// The directory held no run of this stage (or only the leftovers of one that failed
    /// before its first checkpoint).
    Fresh,
    /// Continue from `checkpoint/`.
    Resume,
}

/// Checks `out` for a stage called `what` (`SFT`, `GRPO`, `pretraining`) whose config is
/// `cfg`, and clears it under `force`. Returns whether training resumes.
pub fn stage_out<T: serde::Serialize>(
    out: &Path,
    what: &str,
    cfg: &T,
    resume: bool,
    force: bool,
) -> anyhow::Result<Start> {
    if resume && force {
        return Err(input_error(
            "--resume and --force exclude each other: --resume continues a run, --force discards it",
        ));
    }
    if out.exists() && !out.is_dir() {
        return Err(input_error(format!(
            "--out {} exists and is not a directory",
            out.display()
        )));
    }
    let finished = stage_dir::finished(out);
    let checkpoint = llmctrl_train::checkpoint::exists(&stage_dir::checkpoint(out));
    if resume {
        if !checkpoint {
            return Err(input_error(format!(
                "--resume: {} holds no checkpoint/ to continue from{}",
                out.display(),
                if finished {
                    " (its run finished; pass --force to train again)"
                } else {
                    " (run without --resume to start)"
                }
            )));
        }
        same_config(&stage_dir::config(out), cfg)?;
        return Ok(Start::Resume);
    }
    if force {
        let checkpoint = stage_dir::checkpoint(out);
        remove(&checkpoint)?;
        remove(&llmctrl_train::checkpoint::previous(&checkpoint))?;
        remove(&stage_dir::report(out))?;
        return Ok(Start::Fresh);
    }
    if finished {
        return Err(input_error(format!(
            "--out {} holds a finished {what} run (report.json): pass --force to overwrite it, or choose another --out",
            out.display()
        )));
    }
    if checkpoint {
        return Err(input_error(format!(
            "--out {} holds an interrupted {what} run (checkpoint/): pass --resume to continue it or --force to start over",
            out.display()
        )));
    }
    Ok(Start::Fresh)
}

fn remove(path: &Path) -> anyhow::Result<()> {
    let r = if path.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    };
    match r {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(anyhow::Error::new(e).context(format!("removing {}", path.display()))),
    }
}

/// The config saved in `saved` (TOML) must equal `cfg`; the error lists each key that differs.
pub fn same_config<T: serde::Serialize>(saved: &Path, cfg: &T) -> anyhow::Result<()> {
    let Ok(text) = std::fs::read_to_string(saved) else {
        // A run that predates config.toml, or one whose config was removed: nothing to hold
        // the resume to.
        return Ok(());
    };
    let old: toml::Value =
        toml::from_str(&text).map_err(|e| input_error(format!("{}: {e}", saved.display())))?;
    let new = toml::Value::try_from(cfg)?;
    let mut diffs = Vec::new();
    differences("", &old, &new, &mut diffs);
    if diffs.is_empty() {
        return Ok(());
    }
    Err(input_error(format!(
        "{} was started with a different config: {} (continue it with the original settings, or start over in another --out)",
        saved.parent().unwrap_or(saved).display(),
        diffs.join("; ")
    )))
}

fn differences(prefix: &str, old: &toml::Value, new: &toml::Value, out: &mut Vec<String>) {
    let key = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match (old, new) {
        (toml::Value::Table(a), toml::Value::Table(b)) => {
            let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                match (a.get(k), b.get(k)) {
                    (Some(x), Some(y)) => differences(&key(k), x, y, out),
                    (Some(x), None) => out.push(format!("{} was {x}, now unset", key(k))),
                    (None, Some(y)) => out.push(format!("{} was unset, now {y}", key(k))),
                    (None, None) => {}
                }
            }
        }
        (a, b) if !same_value(a, b) => out.push(format!("{prefix} was {a}, now {b}")),
        _ => {}
    }
}

/// Equal, counting an integer and a float of the same value as equal (TOML keeps the kind).
fn same_value(a: &toml::Value, b: &toml::Value) -> bool {
    match (a, b) {
        (toml::Value::Integer(x), toml::Value::Float(y))
        | (toml::Value::Float(y), toml::Value::Integer(x)) => (*x as f64) == *y,
        _ => a == b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Serialize)]
    struct Cfg {
        steps: usize,
        lr: f64,
    }

    fn dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("llmctrl-guard-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn finished_and_interrupted_runs_are_kept_unless_asked() {
        let d = dir("stage");
        let cfg = Cfg { steps: 4, lr: 1e-3 };
        assert_eq!(
            stage_out(&d, "SFT", &cfg, false, false).unwrap(),
            Start::Fresh
        );
        // --resume with nothing to resume is an error, not a fresh start.
        let e = stage_out(&d, "SFT", &cfg, true, false).unwrap_err();
        assert!(e.to_string().contains("no checkpoint"), "{e}");
        std::fs::create_dir_all(d.join("checkpoint")).unwrap();
        std::fs::write(d.join("checkpoint/manifest.json"), "{}").unwrap();
        std::fs::write(d.join("config.toml"), toml::to_string(&cfg).unwrap()).unwrap();
        let e = stage_out(&d, "SFT", &cfg, false, false).unwrap_err();
        assert!(e.to_string().contains("interrupted"), "{e}");
        assert_eq!(
            stage_out(&d, "SFT", &cfg, true, false).unwrap(),
            Start::Resume
        );
        // A resume with other settings names what differs.
        let other = Cfg { steps: 8, lr: 1e-3 };
        let e = stage_out(&d, "SFT", &other, true, false).unwrap_err();
        assert!(e.to_string().contains("steps was 4, now 8"), "{e}");
        std::fs::write(d.join("report.json"), "{}").unwrap();
        let e = stage_out(&d, "SFT", &cfg, false, false).unwrap_err();
        assert!(e.to_string().contains("finished"), "{e}");
        assert!(d.join("report.json").exists() && d.join("checkpoint").exists());
        assert!(stage_out(&d, "SFT", &cfg, true, true).is_err());
        // --force starts over: the old report and checkpoint are gone.
        assert_eq!(
            stage_out(&d, "SFT", &cfg, false, true).unwrap(),
            Start::Fresh
        );
        assert!(!d.join("report.json").exists() && !d.join("checkpoint").exists());
        std::fs::remove_dir_all(&d).unwrap();
    }
}
