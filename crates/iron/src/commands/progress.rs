//! Progress bars shared by the subcommands.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar counting `len` items of `what`, with rate and ETA, drawn on stderr.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:32}] {pos}/{len} {per_sec} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}
