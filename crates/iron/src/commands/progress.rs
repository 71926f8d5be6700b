//! Progress bars and status lines shared by the subcommands: [`Bars`] is the
//! [`iron_pipeline::Progress`] of the command line (indicatif bars and lines on stderr).

use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};

/// A bar counting `len` items of `what`, with rate and ETA, drawn on stderr.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:32}] {pos}/{len} {per_sec} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_owned());
    pb
}

/// The progress of a library call on the terminal: one [`bar`] per loop, status lines on
/// stderr.
#[derive(Default)]
pub struct Bars {
    bar: Mutex<Option<ProgressBar>>,
}

impl Bars {
    fn slot(&self) -> std::sync::MutexGuard<'_, Option<ProgressBar>> {
        self.bar.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl iron_pipeline::Progress for Bars {
    fn start(&self, what: &str, total: usize) {
        *self.slot() = Some(bar(total as u64, what));
    }

    fn advance(&self) {
        if let Some(b) = &*self.slot() {
            b.inc(1);
        }
    }

    fn finish(&self) {
        if let Some(b) = self.slot().take() {
            b.finish_and_clear();
        }
    }

    fn note(&self, message: &str) {
        eprintln!("{message}");
    }
}
