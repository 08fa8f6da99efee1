//! Ctrl-C: the first one asks the training loop to save a checkpoint and stop.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Once;

static STOP: AtomicBool = AtomicBool::new(false);
static INSTALL: Once = Once::new();

/// Installs the Ctrl-C handler once per process (a second Ctrl-C still kills the process,
/// since the handler only sets a flag the loop polls between steps).
pub fn install() {
    INSTALL.call_once(|| {
        let _ = ctrlc::set_handler(|| {
            if STOP.swap(true, Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!("\ninterrupt: saving a checkpoint after this step (Ctrl-C again to abort)");
        });
    });
}

pub fn requested() -> bool {
    STOP.load(Ordering::SeqCst)
}
