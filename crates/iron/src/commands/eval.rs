//! `iron eval RUN --data DATA`: renders the held-out split with the run's latest stage-2
//! checkpoint under the learned flash and measures it against the dataset's ground truth
//! (`iron_pipeline::eval`): writes `RUN/eval/metrics.json` and the per-view images, and prints
//! the per-view table.

use std::path::PathBuf;

use anyhow::Result;
use iron_pipeline::compare::Scores;
use iron_pipeline::eval::{AOV_COMPARISONS, EvalOptions, EvalReport, evaluate};

use super::progress::Bars;

/// Arguments of `iron eval`.
#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {
    /// Run folder with a trained stage 2 (its latest `stage2/ckpt_<iter>.safetensors` is used),
    /// or an ASSET folder written by `iron export`.
    pub run: PathBuf,
    /// Dataset folder whose split (`DATA/<split>/cam_dict_norm.json`, `image/`, and the
    /// `aov/` ground truth of `iron synth` when present) is rendered and compared.
    #[arg(long)]
    pub data: PathBuf,
    /// Ground-truth mesh for the Chamfer distance [default: DATA/gt_mesh.ply when present].
    #[arg(long)]
    pub gt_mesh: Option<PathBuf>,
    /// The split to evaluate.
    #[arg(long, default_value = "test")]
    pub split: String,
}

/// Runs `iron eval`.
pub fn run(a: &EvalArgs) -> Result<()> {
    let report = evaluate(
        &EvalOptions {
            run: a.run.clone(),
            data: a.data.clone(),
            gt_mesh: a.gt_mesh.clone(),
            split: a.split.clone(),
        },
        &Bars::default(),
    )?;
    print_report(&report);
    Ok(())
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.digits$}"))
}

/// Prints what `iron eval` prints: the per-view table, the Chamfer distance, the notes and
/// where the files are.
pub fn print_report(report: &EvalReport) {
    const DIGITS: [usize; 11] = [2, 2, 4, 4, 2, 2, 2, 4, 4, 4, 4];
    const WIDTHS: [usize; 11] = [7, 7, 7, 7, 8, 7, 7, 7, 7, 7, 7];
    let heads: Vec<String> = Scores::COLUMNS
        .iter()
        .zip(WIDTHS)
        .map(|(h, w)| format!("{h:>w$}"))
        .collect();
    println!("{:<14} {}", "view", heads.join(" "));
    let row = |name: &str, scores: &Scores| {
        let cells: Vec<String> = scores
            .columns()
            .iter()
            .zip(DIGITS)
            .zip(WIDTHS)
            .map(|((v, d), w)| format!("{:>w$}", cell(*v, d)))
            .collect();
        println!("{name:<14} {}", cells.join(" "));
    };
    for v in &report.views {
        row(&v.name, &v.scores);
    }
    let s = &report.summary;
    row("all", &s.scores);
    println!(
        "(PSNR/SSIM of gamma-encoded images; PSNR_m inside the true mask; normal: mean angle in \
         degrees; kd: diffuse-albedo PSNR, kd_s after one global scale{}; ks_err: specular \
         albedo mean |error|, ks_s after the same scale; α: roughness |error|; errors over \
         pixels both masks cover)",
        s.diffuse_albedo_scale
            .map(|k| format!(" = {k:.4}"))
            .unwrap_or_default()
    );
    if let Some(c) = report.chamfer_l1 {
        println!("Chamfer L1 (IRON protocol) of RUN/mesh.ply to the true mesh: {c:.6e}");
    }
    for line in report.calibration.iter().flat_map(|c| c.lines()) {
        println!("calibration: {line}");
    }
    for n in &report.notes {
        println!("note: {n}");
    }
    println!(
        "evaluated {} views in {:.1} s: {} (and <view>_{{prediction,truth,side_by_side}}.png, \
         <view>_{{{}}}_side_by_side.png)",
        report.views.len(),
        report.seconds,
        report.metrics_path.display(),
        AOV_COMPARISONS.join(",")
    );
}
