//! Run guards: non-finite losses and gradients, and Ctrl-C.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, Ordering};

static INTERRUPTED: AtomicBool = AtomicBool::new(false);
static INSTALL: Once = Once::new();

/// Installs a Ctrl-C handler (once per process) that asks running loops to checkpoint and stop.
pub fn install_ctrlc_handler() {
    INSTALL.call_once(|| {
        // If another handler is already installed (e.g. by an embedding program) we keep it.
        let _ = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst));
    });
}

/// Whether Ctrl-C was pressed since the last [`clear_interrupt`].
pub fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// Simulates a Ctrl-C (for tests) or clears it.
pub fn set_interrupted(on: bool) {
    INTERRUPTED.store(on, Ordering::SeqCst);
}

/// Resets the interrupt flag.
pub fn clear_interrupt() {
    set_interrupted(false);
}

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A loss term or a gradient was NaN or infinite.
    #[error(
        "phase {phase}, step {step}: {what} is not finite ({value}); stopped, the last good checkpoint is kept at {checkpoint}"
    )]
    NonFinite {
        /// Training phase (0 = stereo pre-training).
        phase: u8,
        /// Optimiser step at which it happened.
        step: usize,
        /// Which term or parameter.
        what: String,
        /// The value seen.
        value: f64,
        /// Where the last good checkpoint is.
        checkpoint: String,
    },
    /// Reading data, configs or checkpoints failed.
    #[error("{0}")]
    Io(String),
}
