//! `iron report RUN`: one self-contained HTML page about a run (`iron_pipeline::report`): the
//! metrics table, test views next to the truth, training curves, a relit turntable and the
//! config. A run without an evaluation is evaluated first with `--data`.

use std::path::PathBuf;

use anyhow::Result;
use iron_pipeline::report::{ReportFiles, ReportOptions, write_report};

use super::progress::Bars;

/// Arguments of `iron report`.
#[derive(clap::Args, Clone, Debug)]
pub struct ReportArgs {
    /// Run folder (trained with `iron train`, evaluated with `iron eval`).
    pub run: PathBuf,
    /// Dataset to evaluate on when `RUN/eval/metrics.json` does not exist yet (runs `iron eval`
    /// first); its test cameras also place the turntable.
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Exported asset (`iron export`) shown in the turntable [default: the run's networks].
    #[arg(long)]
    pub asset: Option<PathBuf>,
    /// The page to write [default: RUN/report.html]. `turntable.png` is written beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Turntable frames.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Turntable frame size in pixels (square).
    #[arg(long, default_value_t = 160)]
    pub frame_size: u32,
}

/// Runs `iron report`.
pub fn run(a: &ReportArgs) -> Result<()> {
    let files = write_report(
        &ReportOptions {
            run: a.run.clone(),
            data: a.data.clone(),
            asset: a.asset.clone(),
            out: a.out.clone(),
            frames: a.frames,
            frame_size: a.frame_size,
        },
        &Bars::default(),
        &mut super::eval::print_report,
    )?;
    print_files(&files);
    Ok(())
}

/// Prints where the report is.
pub fn print_files(files: &ReportFiles) {
    println!(
        "report: {} (turntable: {})",
        files.page.display(),
        files.turntable.display()
    );
}
