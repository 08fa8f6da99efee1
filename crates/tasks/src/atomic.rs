//! Whole-file writes that a reader, a crash or a second writer never sees half done: the bytes
//! go to a temporary file beside the target, are synced, and are renamed over it. Every file
//! llmctrl writes for a user (datasets, configs, logs' finished copies, evaluations, reports,
//! checkpoints) goes through here.

use std::io::Write;
use std::path::Path;

/// A temporary name no other writer uses: the process id and a per-process counter, so that
/// two processes (or two threads) writing the same file each rename a whole file of their own
/// into place and the last one wins, instead of interleaving their bytes.
pub fn temp_name(name: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    format!(
        ".{name}.tmp-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, Ordering::Relaxed)
    )
}

/// Writes `bytes` to `path` atomically, creating its directory if needed. On failure the
/// temporary file is removed and `path` keeps what it held.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".into());
    let tmp = dir.join(temp_name(&name));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn concurrent_writers_leave_one_whole_file() {
        let dir = std::env::temp_dir().join(format!("llmctrl-atomic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("data.jsonl");
        // Eight writers, each a file of its own repeated line; the survivor is one of them.
        let contents: Vec<Vec<u8>> = (0..8u8)
            .map(|i| format!("{{\"writer\":{i}}}\n").repeat(20_000).into_bytes())
            .collect();
        std::thread::scope(|s| {
            for c in &contents {
                let path = &path;
                s.spawn(move || {
                    for _ in 0..5 {
                        write_atomic(path, c).unwrap();
                    }
                });
            }
        });
        let got = std::fs::read(&path).unwrap();
        assert!(
            contents.contains(&got),
            "a torn file of {} bytes",
            got.len()
        );
        // No temporary file is left behind.
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(left.len(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_keeps_the_old_file() {
        let dir = std::env::temp_dir().join(format!("llmctrl-atomic-f-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("keep.txt");
        write_atomic(&path, b"old").unwrap();
        // A directory in the way of the rename makes the write fail after the temp file.
        let blocked = dir.join("sub");
        std::fs::create_dir_all(blocked.join("x")).unwrap();
        assert!(write_atomic(&blocked, b"new").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let left = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(left, 2, "the temp file was left behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
