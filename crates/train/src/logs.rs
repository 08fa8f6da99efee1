//! Training logs: one JSON object per line, cut back to the checkpoint's position on resume
//! so that a resumed run's log reads like an uninterrupted one.

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

pub struct JsonlLog {
    path: PathBuf,
    file: File,
    lines: usize,
}

impl JsonlLog {
    /// Opens `path` for a fresh run (truncating it) or for a resume (keeping its first
    /// `keep_lines` lines and dropping any written after the checkpoint).
    pub fn open(path: &Path, keep_lines: Option<usize>) -> std::io::Result<Self> {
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

    pub fn write(&mut self, value: &serde_json::Value) -> std::io::Result<()> {
        // One write call per line: a concurrent reader or a kill never sees half a line.
        let line = format!("{value}\n");
        self.file.write_all(line.as_bytes())?;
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
}
