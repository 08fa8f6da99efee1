//! Checkpoints written atomically and verified on load.
//!
//! A checkpoint is a directory of files plus `manifest.json`, which records each file's size
//! and FNV-1a 64 hash and the training position (step, log lines). It is written to a fresh
//! temporary directory beside the target and renamed into place, so a crash leaves either the
//! old checkpoint or the new one, never a mixture; on load every file is checked against the
//! manifest, so a truncated or corrupted checkpoint is refused instead of half-loaded.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub const MANIFEST: &str = "manifest.json";

#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("checkpoint {dir}: {source}")]
    Io {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {dir} has no readable manifest.json ({why}); it is incomplete — delete it or resume from another")]
    NoManifest { dir: PathBuf, why: String },
    #[error("checkpoint {dir}: file {file} is {got} bytes, the manifest says {expected}: truncated or corrupt")]
    Size {
        dir: PathBuf,
        file: String,
        expected: u64,
        got: u64,
    },
    #[error("checkpoint {dir}: file {file} does not match its recorded hash: corrupt")]
    Hash { dir: PathBuf, file: String },
}

/// Where training stands, saved with the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Position {
    /// Optimizer steps completed.
    pub step: usize,
    /// The run's seed; per-step random streams derive from (seed, step).
    pub seed: u64,
    /// Lines of the training log that belong to steps ≤ `step`.
    pub log_lines: usize,
    /// Free-form stage data (e.g. the best eval metric so far).
    #[serde(default)]
    pub extra: BTreeMap<String, f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileEntry {
    size: u64,
    fnv1a64: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    position: Position,
    files: BTreeMap<String, FileEntry>,
}

/// FNV-1a, 64 bit: enough to catch truncation and bit rot, not meant against tampering.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn io(dir: &Path) -> impl Fn(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        dir: dir.to_path_buf(),
        source,
    }
}

/// Writes `files` (name → bytes) and the manifest to `dir` atomically.
pub fn save(
    dir: &Path,
    files: &BTreeMap<String, Vec<u8>>,
    position: &Position,
) -> Result<(), CheckpointError> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(io(dir))?;
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    let tmp = parent.join(llmctrl_tasks::atomic::temp_name(name));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mut entries = BTreeMap::new();
    for (file, bytes) in files {
        write_synced(&tmp.join(file), bytes).map_err(io(&tmp))?;
        entries.insert(
            file.clone(),
            FileEntry {
                size: bytes.len() as u64,
                fnv1a64: format!("{:016x}", fnv1a64(bytes)),
            },
        );
    }
    let manifest = Manifest {
        position: position.clone(),
        files: entries,
    };
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
    // The manifest goes last: a directory without one is never mistaken for a checkpoint.
    write_synced(&tmp.join(MANIFEST), &json).map_err(io(&tmp))?;
    // A directory cannot be renamed over another, so the old checkpoint steps aside to
    // `<name>.prev` first. At every instant one of the two is complete: `dir` only ever
    // appears by renaming a finished temporary directory, and `prev` is removed only once the
    // new `dir` is in place. `load` falls back to `prev` when a crash left no `dir`.
    let prev = previous(dir);
    if dir.exists() {
        if prev.exists() {
            fs::remove_dir_all(&prev).map_err(io(&prev))?;
        }
        fs::rename(dir, &prev).map_err(io(dir))?;
    }
    fs::rename(&tmp, dir).map_err(io(dir))?;
    if prev.exists() {
        fs::remove_dir_all(&prev).map_err(io(&prev))?;
    }
    Ok(())
}

/// Where the last checkpoint waits while a new one is renamed into `dir`.
pub fn previous(dir: &Path) -> PathBuf {
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    dir.with_file_name(format!("{name}.prev"))
}

/// Whether `dir` (or, after a crash mid-rotation, its previous copy) holds a checkpoint.
pub fn exists(dir: &Path) -> bool {
    dir.join(MANIFEST).exists() || previous(dir).join(MANIFEST).exists()
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut f = fs::File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Writes one file atomically (temp file in the same directory, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    llmctrl_tasks::atomic::write_atomic(path, bytes)
}

/// Reads and verifies a checkpoint: the position and every file's bytes. When `dir` is missing
/// (a crash between the two renames of [`save`]), the previous checkpoint is read instead.
pub fn load(dir: &Path) -> Result<(Position, BTreeMap<String, Vec<u8>>), CheckpointError> {
    if !dir.exists() && previous(dir).join(MANIFEST).exists() {
        return load_one(&previous(dir));
    }
    load_one(dir)
}

fn load_one(dir: &Path) -> Result<(Position, BTreeMap<String, Vec<u8>>), CheckpointError> {
    let text = fs::read(dir.join(MANIFEST)).map_err(|e| CheckpointError::NoManifest {
        dir: dir.to_path_buf(),
        why: e.to_string(),
    })?;
    let manifest: Manifest =
        serde_json::from_slice(&text).map_err(|e| CheckpointError::NoManifest {
            dir: dir.to_path_buf(),
            why: e.to_string(),
        })?;
    let mut files = BTreeMap::new();
    for (file, entry) in &manifest.files {
        let bytes = fs::read(dir.join(file)).map_err(io(dir))?;
        if bytes.len() as u64 != entry.size {
            return Err(CheckpointError::Size {
                dir: dir.to_path_buf(),
                file: file.clone(),
                expected: entry.size,
                got: bytes.len() as u64,
            });
        }
        if format!("{:016x}", fnv1a64(&bytes)) != entry.fnv1a64 {
            return Err(CheckpointError::Hash {
                dir: dir.to_path_buf(),
                file: file.clone(),
            });
        }
        files.insert(file.clone(), bytes);
    }
    Ok((manifest.position, files))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("llmctrl-ckpt-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    /// Issue 12, defect 10: the old rotation renamed the old checkpoint away before renaming
    /// the new one in, so a crash between the two left no `checkpoint/`. A crash there now
    /// leaves the previous checkpoint, which `load` and `exists` find.
    #[test]
    fn a_crash_between_the_renames_leaves_a_checkpoint() {
        let root = tmpdir("rotate");
        let dir = root.join("checkpoint");
        let (files, pos) = sample();
        save(&dir, &files, &pos).unwrap();
        // The state a crash after the first rename of the next save leaves behind.
        fs::rename(&dir, previous(&dir)).unwrap();
        assert!(!dir.exists());
        assert!(exists(&dir));
        let (p, f) = load(&dir).unwrap();
        assert_eq!((p, f), (pos.clone(), files.clone()));
        // The next save goes through, and the stale copy is gone afterwards.
        let newer = Position { step: 43, ..pos };
        save(&dir, &files, &newer).unwrap();
        assert_eq!(load(&dir).unwrap().0.step, 43);
        assert!(!previous(&dir).exists());
        // Two saves in a row never leave the directory without a complete checkpoint.
        save(&dir, &files, &newer).unwrap();
        assert!(dir.join(MANIFEST).exists() && !previous(&dir).exists());
        fs::remove_dir_all(&root).unwrap();
    }

    fn sample() -> (BTreeMap<String, Vec<u8>>, Position) {
        let mut files = BTreeMap::new();
        files.insert(
            "model.safetensors".to_string(),
            (0..=255u8).cycle().take(10_000).collect(),
        );
        files.insert("optimizer.safetensors".to_string(), vec![7u8; 333]);
        let pos = Position {
            step: 42,
            seed: 7,
            log_lines: 42,
            extra: BTreeMap::new(),
        };
        (files, pos)
    }

    #[test]
    fn round_trip_and_overwrite() {
        let root = tmpdir("rt");
        let dir = root.join("checkpoint");
        let (files, mut pos) = sample();
        save(&dir, &files, &pos).unwrap();
        let (p2, f2) = load(&dir).unwrap();
        assert_eq!((p2, f2), (pos.clone(), files.clone()));
        pos.step = 43;
        save(&dir, &files, &pos).unwrap();
        assert_eq!(load(&dir).unwrap().0.step, 43);
        // No temporary or old directories are left behind.
        let leftovers: Vec<_> = fs::read_dir(&root)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .collect();
        assert_eq!(leftovers.len(), 1, "{leftovers:?}");
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn truncated_corrupt_and_incomplete_checkpoints_are_refused() {
        let root = tmpdir("bad");
        let dir = root.join("checkpoint");
        let (files, pos) = sample();
        save(&dir, &files, &pos).unwrap();
        let model = dir.join("model.safetensors");
        let bytes = fs::read(&model).unwrap();
        fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
        let err = load(&dir).unwrap_err();
        assert!(matches!(err, CheckpointError::Size { .. }), "{err}");
        assert!(err.to_string().contains("truncated"));
        let mut flipped = bytes.clone();
        flipped[100] ^= 1;
        fs::write(&model, &flipped).unwrap();
        assert!(matches!(
            load(&dir).unwrap_err(),
            CheckpointError::Hash { .. }
        ));
        fs::remove_file(dir.join(MANIFEST)).unwrap();
        assert!(matches!(
            load(&dir).unwrap_err(),
            CheckpointError::NoManifest { .. }
        ));
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn fnv_matches_the_reference_vectors() {
        // From the FNV specification's test suite.
        assert_eq!(fnv1a64(b""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64(b"a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x85944171f73967e8);
    }
}
