//! `iron demo`: the whole pipeline on a built-in scene (`iron_pipeline::demo`): synthesize the
//! dataset (or reuse it), train both stages with the `cpu` preset shortened for a demo, export
//! the asset, evaluate it against the ground truth, write `DIR/report.html` and print a
//! summary. Re-running into the same folder resumes (a finished step is skipped, an interrupted
//! training continues from its checkpoint).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Result;
use iron_neural::engine::Observer;
use iron_neural::engine::train::{TrainOutcome, TrainRequest};
use iron_pipeline::Progress;
use iron_pipeline::demo::{DemoObserver, DemoOptions, DemoOutcome, DemoSummary, run_demo};
use iron_pipeline::eval::EvalReport;
use iron_pipeline::export::ExportReport;
use iron_pipeline::report::ReportFiles;
use iron_pipeline::synth::SynthReport;

use super::progress::Bars;
use super::train::{BarObserver, print_outcome, stop_on_ctrl_c};

/// Arguments of `iron demo`.
#[derive(clap::Args, Clone, Debug)]
pub struct DemoArgs {
    /// Output folder: data/ (the dataset), run/ (training), asset/ (export), run/eval/.
    /// Re-running into it resumes instead of starting over.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Built-in scene (sphere, blob, frame).
    #[arg(long, default_value = "blob")]
    pub scene: String,
    /// A coarse but recognizable result in about 1 minute on 2 cores (fewer, smaller views; fewer
    /// iterations) instead of about 4.5.
    #[arg(long)]
    pub quick: bool,
    /// Image width and height of the synthesized views (default 256, or 128 with --quick).
    #[arg(long)]
    pub width: Option<u32>,
    /// Override a training config key on top of the demo's settings, as `iron train --set`
    /// (e.g. `--set stage1.train.iterations=300`, `--set stage2.train.iterations=100`).
    /// Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

/// Every step printed as its own command prints it.
#[derive(Default)]
struct Terminal {
    bars: Bars,
    training: BarObserver,
}

impl DemoObserver for Terminal {
    fn progress(&self) -> &dyn Progress {
        &self.bars
    }
    fn training(&mut self) -> &mut dyn Observer {
        &mut self.training
    }
    fn stop_flag(&mut self) -> Result<Arc<AtomicBool>> {
        stop_on_ctrl_c()
    }
    fn training_ended(&mut self) {
        self.training.finish();
    }
    fn synthesized(&mut self, report: &SynthReport) {
        eprintln!("{}", report.summary_line());
    }
    fn trained(&mut self, request: &TrainRequest, outcome: &TrainOutcome, seconds: f64) {
        print_outcome(&request.data, &request.out, "all", outcome, seconds);
    }
    fn exported(&mut self, report: &ExportReport) {
        super::export::print_report(report);
    }
    fn evaluated(&mut self, report: &EvalReport) {
        super::eval::print_report(report);
    }
    fn reported(&mut self, files: &ReportFiles) {
        super::report::print_files(files);
    }
}

/// Runs `iron demo`.
pub fn run(a: &DemoArgs) -> Result<()> {
    let options = DemoOptions {
        out: a.out.clone(),
        scene: a.scene.clone(),
        quick: a.quick,
        width: a.width,
        overrides: a.overrides.clone(),
    };
    match run_demo(&options, &mut Terminal::default())? {
        DemoOutcome::Finished(summary) => print_summary(&summary),
        DemoOutcome::Interrupted => std::process::exit(130),
    }
    Ok(())
}

/// The summary table and the files.
fn print_summary(s: &DemoSummary) {
    let num = |v: Option<f64>| v.unwrap_or(f64::NAN);
    println!();
    println!(
        "iron demo: '{}' scene{}",
        s.scene,
        if s.quick { " (quick)" } else { "" }
    );
    let rows = [
        (
            "stage 1 (NeuS), training s",
            format!("{:.1}", s.stage_seconds[0]),
        ),
        (
            "stage 2 (edge-aware PBR), training s",
            format!("{:.1}", s.stage_seconds[1]),
        ),
        (
            "Chamfer L1 to the true mesh",
            format!("{:.2e}", num(s.chamfer_l1)),
        ),
        ("test PSNR, dB", format!("{:.2}", num(s.psnr))),
        ("test SSIM", format!("{:.4}", num(s.ssim))),
        (
            "diffuse albedo PSNR (one global scale), dB",
            format!("{:.2}", num(s.diffuse_albedo_psnr_scaled)),
        ),
        (
            "roughness median |error|",
            format!("{:.4}", num(s.roughness_median_abs_error)),
        ),
        ("total time now, s", format!("{:.1}", s.seconds)),
    ];
    for (k, v) in rows {
        println!("  {k:<44} {v:>10}");
    }
    println!("files:");
    println!(
        "  report    {} (open it in a browser: views, materials, curves, turntable)",
        s.report.display()
    );
    println!("  dataset   {}", s.data.display());
    println!(
        "  run       {} (checkpoints, validation images, mesh.ply)",
        s.run.display()
    );
    println!(
        "  asset     {} (mesh.obj/mtl, model.glb, scene.xml, maps)",
        s.asset.display()
    );
    println!(
        "  eval      {} (metrics.json, prediction/truth side by side)",
        s.eval.display()
    );
}
