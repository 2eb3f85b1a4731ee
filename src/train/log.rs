//! What a run tells the user: an indicatif progress bar (phase, step, losses, images/s, ETA)
//! and a JSONL metrics log, one object per line.

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Appends JSON lines to `RUN/metrics.jsonl`.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens (appending) the log in `run_dir`.
    pub fn open(run_dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(run_dir)?;
        let path = run_dir.join("metrics.jsonl");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        Ok(MetricsLog { path, file })
    }

    /// Writes one record as a JSON line.
    pub fn write(&mut self, record: &impl Serialize) -> std::io::Result<()> {
        let line = serde_json::to_string(record).map_err(std::io::Error::other)?;
        writeln!(self.file, "{line}")?;
        self.file.flush()
    }

    /// Where the log is.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// A progress bar for one phase, hidden when stderr is not a terminal or `quiet` is set.
pub struct PhaseProgress {
    bar: ProgressBar,
    start: Instant,
    images: usize,
}

impl PhaseProgress {
    /// A bar of `total` steps labelled `label` (e.g. "phase 2").
    pub fn new(label: &str, total: usize, quiet: bool) -> Self {
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(total as u64)
        };
        bar.set_style(
            ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {msg} (ETA {eta})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(label.to_string());
        PhaseProgress {
            bar,
            start: Instant::now(),
            images: 0,
        }
    }

    /// Advances one step that processed `images` images, showing `losses`.
    pub fn step(&mut self, images: usize, losses: &str) {
        self.images += images;
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        self.bar
            .set_message(format!("{losses} {:.1} img/s", self.images as f64 / secs));
        self.bar.inc(1);
    }

    /// Moves the bar to `pos` steps (after a resume).
    pub fn step_to(&mut self, pos: usize) {
        self.bar.set_position(pos as u64);
    }

    /// Prints a line above the bar.
    pub fn println(&self, line: &str) {
        self.bar.println(line);
    }

    /// Seconds since the bar was created.
    pub fn elapsed(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Closes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
