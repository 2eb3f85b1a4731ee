//! The `resflow` command line: argument parsing and one handler per subcommand.

pub mod args;

pub use args::{Cli, Command};

/// Any failure of a command, with a message for the user.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A bad argument value.
    #[error("{0}")]
    Usage(String),
    /// Anything else, already described.
    #[error("{0}")]
    Failed(String),
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        other => Err(CliError::Failed(format!("{other:?}: not wired yet"))),
    }
}
