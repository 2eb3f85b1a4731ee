//! The typed error of every reader and writer in [`crate::data`] and [`crate::vis`].
//!
//! Each variant names the file (or the configuration) and the problem, so a bad KITTI folder
//! is reported as, e.g., "`…/flow_occ/000003_10.png`: 8-bit PNG where 16-bit is required".

use std::path::{Path, PathBuf};

/// Everything that can go wrong while reading or writing the data layer's files.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or folder that the layout requires does not exist.
    #[error("{path}: missing ({what})")]
    Missing {
        /// The path that was looked for.
        path: PathBuf,
        /// What the file was needed for.
        what: String,
    },
    /// An operating-system error other than "not found".
    #[error("{path}: {source}")]
    Io {
        /// The file being read or written.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The PNG could not be decoded or encoded.
    #[error("{path}: PNG error: {message}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The decoder's or encoder's message.
        message: String,
    },
    /// The PNG has the wrong bit depth (for example 8-bit where KITTI requires 16-bit).
    #[error("{path}: {found}-bit PNG where {expected} is required")]
    BitDepth {
        /// The file.
        path: PathBuf,
        /// What the format requires, e.g. "16-bit".
        expected: String,
        /// The bit depth found.
        found: u8,
    },
    /// The PNG has the wrong number of channels.
    #[error("{path}: {found} channel(s) where {expected} is required")]
    Channels {
        /// The file.
        path: PathBuf,
        /// What the format requires, e.g. "3 (RGB)".
        expected: String,
        /// The channel count found.
        found: usize,
    },
    /// Two things that must have the same size do not (left vs right, image vs ground truth).
    #[error("{path}: size {found_w}x{found_h} does not match {what} ({expected_w}x{expected_h})")]
    SizeMismatch {
        /// The file whose size is wrong.
        path: PathBuf,
        /// What it was compared with.
        what: String,
        /// Expected width.
        expected_w: usize,
        /// Expected height.
        expected_h: usize,
        /// Found width.
        found_w: usize,
        /// Found height.
        found_h: usize,
    },
    /// A text file (calibration, poses, times) has a malformed line.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number (0 when the problem is the file as a whole).
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A calibration key the format requires is absent.
    #[error("{path}: key `{key}` not found")]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The key, e.g. `P_rect_02`.
        key: String,
    },
    /// A value that must be finite (or positive, or in range) is not.
    #[error("{path}: invalid value: {message}")]
    InvalidValue {
        /// The file (being read or written).
        path: PathBuf,
        /// Which value and why.
        message: String,
    },
    /// A folder or file does not have the expected layout (e.g. no frames, or a calibration
    /// file with neither kind's keys).
    #[error("{path}: {message}")]
    Layout {
        /// The folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// JSON (de)serialisation failed.
    #[error("{path}: JSON error: {message}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The serde message.
        message: String,
    },
}

impl DataError {
    /// Wraps an I/O error, turning "not found" into [`DataError::Missing`].
    pub fn io(path: &Path, what: &str, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            DataError::Missing {
                path: path.to_path_buf(),
                what: what.to_string(),
            }
        } else {
            DataError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }

    /// A [`DataError::Parse`] for `path` at 1-based `line`.
    pub fn parse(path: &Path, line: usize, message: impl Into<String>) -> Self {
        DataError::Parse {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// A [`DataError::InvalidValue`] for `path`.
    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        DataError::InvalidValue {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// A [`DataError::SizeMismatch`].
    pub fn size(path: &Path, what: &str, expected: (usize, usize), found: (usize, usize)) -> Self {
        DataError::SizeMismatch {
            path: path.to_path_buf(),
            what: what.to_string(),
            expected_w: expected.0,
            expected_h: expected.1,
            found_w: found.0,
            found_h: found.1,
        }
    }
}

/// Result alias of the data layer.
pub type Result<T> = std::result::Result<T, DataError>;
