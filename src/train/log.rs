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
    steps: usize,
    /// `Some(seconds)`: the bar measures time towards a deadline, not steps.
    timed: Option<f64>,
    quiet: bool,
}

impl PhaseProgress {
    /// A bar of `total` steps labelled `label` (e.g. "phase 2").
    pub fn new(label: &str, total: usize, quiet: bool) -> Self {
        Self::build(
            label,
            total as u64,
            "{prefix:>8} [{bar:30}] {pos}/{len} {msg} (ETA {eta})",
            None,
            quiet,
        )
    }

    /// A bar for a phase that runs until a deadline `seconds` from now (the demo's budget):
    /// it fills with elapsed time (tenths of a second), and shows the step count, losses and
    /// images/s.
    pub fn until(label: &str, seconds: f64, quiet: bool) -> Self {
        Self::build(
            label,
            (seconds.max(0.0) * 10.0).ceil() as u64,
            "{prefix:>8} [{bar:30}] {elapsed}/{duration} {msg}",
            Some(seconds),
            quiet,
        )
    }

    fn build(label: &str, len: u64, template: &str, timed: Option<f64>, quiet: bool) -> Self {
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(len)
        };
        bar.set_style(
            ProgressStyle::with_template(template)
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(label.to_string());
        PhaseProgress {
            bar,
            start: Instant::now(),
            images: 0,
            steps: 0,
            timed,
            quiet,
        }
    }

    /// Advances one step that processed `images` images, showing `losses`.
    pub fn step(&mut self, images: usize, losses: &str) {
        self.images += images;
        self.steps += 1;
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = self.images as f64 / secs;
        match self.timed {
            None => {
                self.bar.set_message(format!("{losses} {rate:.1} img/s"));
                self.bar.inc(1);
            }
            Some(total) => {
                self.bar
                    .set_message(format!("step {} {losses} {rate:.1} img/s", self.steps));
                self.bar.set_position((secs.min(total) * 10.0) as u64);
            }
        }
    }

    /// Moves the bar to `pos` steps (after a resume).
    pub fn step_to(&mut self, pos: usize) {
        self.bar.set_position(pos as u64);
    }

    /// Prints a line above the bar — or, where the bar is not drawn (stderr is not a
    /// terminal: a log file, CI), as a plain line on stderr. Nothing when `quiet`.
    pub fn println(&self, line: &str) {
        if self.quiet {
            return;
        }
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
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
