//! What the eval crate's integration tests share: solved records and a scratch directory.

use std::path::PathBuf;

use llmctrl_tasks::dataset::generate_record;
use llmctrl_tasks::{Record, Strategy, Task};

/// The first `n` solved records of `system` (seed 7, the expert's demonstrations).
pub fn records(system: &str, n: usize) -> Vec<Record> {
    let task = Task::new(system).unwrap();
    (0..n)
        .map(|i| generate_record(&task, 7, i, Strategy::Optimal).unwrap())
        .collect()
}

/// A fresh, empty directory for the test `name` of this process.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("llmctrl-eval-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
