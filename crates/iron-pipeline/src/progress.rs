//! How a long library call tells its caller what it is doing: the start, steps and end of its
//! loops (the `iron` command draws a progress bar) and status lines (it prints them on stderr).
//! The methods take `&self` and the trait is `Sync`, so that parallel loops can report too.

/// The observer of a long call. Every method does nothing by default.
pub trait Progress: Sync {
    /// A loop over `total` items starts; `what` names it in a few words (`rendering`).
    fn start(&self, _what: &str, _total: usize) {}
    /// One more item of the current loop is done.
    fn advance(&self) {}
    /// The current loop ended. A call that fails inside a loop returns its error without
    /// calling this (the command's bar stays as it was, above the error).
    fn finish(&self) {}
    /// A status line for the user, as the command prints it (`rendering 8 cameras of …`).
    fn note(&self, _message: &str) {}
}

/// A [`Progress`] that ignores everything (tests, callers that want no output).
#[derive(Clone, Copy, Debug, Default)]
pub struct Quiet;

impl Progress for Quiet {}
