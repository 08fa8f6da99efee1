//! What the CLI's integration tests share: the binary, a scratch directory and, for the
//! servers, [`http`].

pub mod http;

use std::path::PathBuf;
use std::process::Command;

/// The `llmctrl` binary on one thread: the resume checks compare bytes, and floating-point
/// sums must not depend on how work is split between threads.
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_llmctrl"));
    c.env("RAYON_NUM_THREADS", "1");
    c
}

/// A fresh, empty directory for the test `tag` of this process.
// Not every test binary writes files.
#[allow(dead_code)]
pub fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("llmctrl-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
