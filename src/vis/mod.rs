//! vis (in progress).
