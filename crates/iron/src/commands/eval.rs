//! `iron eval RUN --data DATA`: renders the held-out split with the run's latest stage-2
//! checkpoint under the learned flash and measures it against the dataset's ground truth:
//! image PSNR (whole image and inside the true mask) and SSIM, Chamfer L1 of `RUN/mesh.ply`
//! (IRON's protocol), normal angular error, silhouette IoU and, when the split has the true
//! material AOVs of `iron synth`, diffuse-albedo PSNR (raw and after one global scale),
//! specular-albedo and roughness errors. Writes `RUN/eval/metrics.json` and, per view,
//! `<stem>_prediction.png`, `<stem>_truth.png` and `<stem>_side_by_side.png`, and for each AOV
//! the truth has `<stem>_{normal,diffuse_albedo,specular_albedo,roughness}_side_by_side.png`
//! (prediction | truth; what `iron report` shows).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use iron_core::dataset::read_cam_dict;
use iron_core::geometry::{ChamferReport, chamfer_l1, read_mesh};
use iron_core::image::{PngDepth, write_png};
use iron_neural::stage2::{RenderLight, Stage2Render};

use super::compare::{Scores, Summary, Truth, ViewMetrics, compare_view, summarize};
use super::progress::bar;
use super::render::Source;
use super::visualize::{grey_display, linear_display, normal_display, side_by_side};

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

/// The Chamfer part of `metrics.json`.
#[derive(serde::Serialize)]
struct ChamferEntry {
    mesh: String,
    gt_mesh: String,
    #[serde(flatten)]
    report: ChamferReport,
}

/// `RUN/eval/metrics.json`.
#[derive(serde::Serialize)]
struct MetricsFile<'a> {
    run: String,
    data: String,
    split: &'a str,
    /// What was rendered (checkpoint and iteration, or asset).
    source: String,
    /// Chamfer L1 (IRON protocol) of `RUN/mesh.ply` to the true mesh, scene units.
    chamfer_l1: Option<f64>,
    chamfer: Option<ChamferEntry>,
    /// Why something was not measured.
    notes: Vec<String>,
    summary: &'a Summary,
    views: &'a [ViewMetrics],
}

/// Creates `dir` and checks that a file can be written there (before minutes of rendering).
fn writable_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the output folder {}", dir.display()))?;
    let probe = dir.join(".iron_eval_write_test");
    std::fs::write(&probe, b"")
        .with_context(|| format!("the output folder {} is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Opens what `iron eval` renders, with messages that say which command makes it.
fn open_source(run: &Path) -> Result<Source> {
    ensure!(
        run.is_dir(),
        "{} is not a run folder (train one with `iron train DATA --out {}`)",
        run.display(),
        run.display()
    );
    let source = Source::open(run).map_err(|e| {
        let hint = if run.join("stage1").is_dir() && !run.join("stage2").is_dir() {
            format!(
                "{} has stage 1 only: `iron eval` needs a finished stage 2 (`iron train DATA --out {} --stage 2`)",
                run.display(),
                run.display()
            )
        } else {
            format!(
                "`iron eval` needs a finished stage 2 in {} (`iron train DATA --out {} --stage all`)",
                run.display(),
                run.display()
            )
        };
        e.context(hint)
    })?;
    if let Source::Network(r) = &source
        && r.iteration < r.config.stage2.train.iterations
    {
        eprintln!(
            "warning: stage 2 of {} stopped at iteration {} of {}: evaluating that checkpoint (finish it with `iron train DATA --out {} --stage 2 --resume`)",
            run.display(),
            r.iteration,
            r.config.stage2.train.iterations,
            run.display()
        );
    }
    Ok(source)
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |v| format!("{v:.digits$}"))
}

fn print_table(views: &[ViewMetrics], s: &Summary) {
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
    for v in views {
        row(&v.name, &v.scores);
    }
    row("all", &s.scores);
    println!(
        "(PSNR/SSIM of gamma-encoded images; PSNR_m inside the true mask; normal: mean angle in degrees; kd: diffuse-albedo PSNR, kd_s after one global scale{}; ks_err: specular albedo mean |error|, ks_s after the same scale; α: roughness |error|; errors over pixels both masks cover)",
        s.diffuse_albedo_scale
            .map(|k| format!(" = {k:.4}"))
            .unwrap_or_default()
    );
}

/// Runs `iron eval`.
pub fn run(a: &EvalArgs) -> Result<()> {
    let split_dir = a.data.join(&a.split);
    let cam_file = split_dir.join("cam_dict_norm.json");
    if !cam_file.is_file() {
        bail!(
            "{} has no `{}` split ({} is missing): `iron eval` renders held-out views with their photos (`iron synth` writes a test split; pass another with --split)",
            a.data.display(),
            a.split,
            cam_file.display()
        );
    }
    let cams = read_cam_dict(&cam_file)?;
    ensure!(!cams.is_empty(), "{} holds no cameras", cam_file.display());
    let gt_mesh = match &a.gt_mesh {
        Some(m) => {
            ensure!(m.is_file(), "--gt-mesh {} does not exist", m.display());
            Some(m.clone())
        }
        None => Some(a.data.join("gt_mesh.ply")).filter(|p| p.is_file()),
    };
    let source = open_source(&a.run)?;
    let out = a.run.join("eval");
    writable_dir(&out)?;
    eprintln!(
        "evaluating {} on {} views of {}",
        source.describe(),
        cams.len(),
        split_dir.display()
    );

    let mut notes = Vec::new();
    let mesh_path = a.run.join("mesh.ply");
    let chamfer = match &gt_mesh {
        None => {
            notes.push(format!(
                "Chamfer L1 skipped: no ground-truth mesh ({} is missing; pass --gt-mesh)",
                a.data.join("gt_mesh.ply").display()
            ));
            None
        }
        Some(_) if !mesh_path.is_file() => {
            notes.push(format!(
                "Chamfer L1 skipped: the run has no mesh ({} is missing)",
                mesh_path.display()
            ));
            None
        }
        Some(gt) => {
            let report = chamfer_l1(
                &read_mesh(&mesh_path).context("reading the run's mesh")?,
                &read_mesh(gt).context("reading the ground-truth mesh")?,
            )
            .with_context(|| {
                format!(
                    "Chamfer distance between {} and {}",
                    mesh_path.display(),
                    gt.display()
                )
            })?;
            Some(ChamferEntry {
                mesh: mesh_path.display().to_string(),
                gt_mesh: gt.display().to_string(),
                report,
            })
        }
    };

    let start = Instant::now();
    let pb = bar(cams.len() as u64, "evaluating");
    let mut views = Vec::with_capacity(cams.len());
    let mut renders = Vec::with_capacity(cams.len());
    for (name, cam) in &cams {
        let stem = Path::new(name)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or(name)
            .to_string();
        let truth = Truth::load(&split_dir, name, &stem)?;
        let Some(gt_image) = &truth.image else {
            bail!(
                "{} has no photo for camera `{name}` ({} is missing)",
                split_dir.display(),
                split_dir.join("image").join(name).display()
            );
        };
        let r = source
            .render(cam, RenderLight::Collocated)
            .with_context(|| format!("rendering camera `{name}`"))?;
        let pred = r.color.map(|v| v.clamp(0.0, 1.0));
        let truth_img = gt_image.map(|v| v.clamp(0.0, 1.0));
        for (file, img) in [
            (format!("{stem}_prediction.png"), &pred),
            (format!("{stem}_truth.png"), &truth_img),
            (
                format!("{stem}_side_by_side.png"),
                &side_by_side(&pred, &truth_img),
            ),
        ] {
            write_png(out.join(file), img, PngDepth::Eight)?;
        }
        views.push(compare_view(name, &r, &truth, true)?);
        renders.push((stem, r, truth));
        pb.inc(1);
    }
    pb.finish_and_clear();
    let summary = summarize(&mut views);
    let scale = summary.diffuse_albedo_scale.unwrap_or(1.0) as f32;
    for (stem, r, truth) in &renders {
        write_aov_comparisons(&out, stem, r, truth, scale)?;
    }
    if summary.scores.diffuse_albedo_psnr.is_none() {
        notes.push(format!(
            "material errors skipped: {} has no ground-truth material AOVs (aov/<view>_{{diffuse_albedo,specular_albedo,roughness}}.exr)",
            split_dir.display()
        ));
    }
    if summary.scores.normal_error_deg.is_none() {
        notes.push(format!(
            "normal error skipped: {} has no ground-truth normals (aov/<view>_normal.exr) or masks",
            split_dir.display()
        ));
    }
    let file = MetricsFile {
        run: a.run.display().to_string(),
        data: a.data.display().to_string(),
        split: &a.split,
        source: source.describe(),
        chamfer_l1: chamfer.as_ref().map(|c| c.report.chamfer_l1),
        chamfer,
        notes,
        summary: &summary,
        views: &views,
    };
    let json_path = out.join("metrics.json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&file)? + "\n")
        .with_context(|| format!("cannot write {}", json_path.display()))?;

    print_table(&views, &summary);
    if let Some(c) = file.chamfer_l1 {
        println!("Chamfer L1 (IRON protocol) of RUN/mesh.ply to the true mesh: {c:.6e}");
    }
    for n in &file.notes {
        println!("note: {n}");
    }
    println!(
        "evaluated {} views in {:.1} s: {} (and <view>_{{prediction,truth,side_by_side}}.png, <view>_{{{}}}_side_by_side.png)",
        views.len(),
        start.elapsed().as_secs_f64(),
        json_path.display(),
        AOV_COMPARISONS.join(",")
    );
    Ok(())
}

/// The AOVs written as `<stem>_<kind>_side_by_side.png` (prediction | truth), in order.
pub const AOV_COMPARISONS: [&str; 4] = ["normal", "diffuse_albedo", "specular_albedo", "roughness"];

/// Writes `<stem>_<kind>_side_by_side.png` for each AOV the truth has. The predicted diffuse
/// albedo is shown times the split's global scale `albedo_scale` (what the scaled albedo PSNR
/// compares), the specular albedo as it is; normals as `(n + 1) / 2`, roughness α as grey.
fn write_aov_comparisons(
    out: &Path,
    stem: &str,
    r: &Stage2Render,
    truth: &Truth,
    albedo_scale: f32,
) -> Result<()> {
    let Some(mask) = &truth.mask else {
        return Ok(());
    };
    let mut pairs = Vec::new();
    if let Some(n) = &truth.normal {
        pairs.push((
            "normal",
            normal_display(&r.normal, &r.mask),
            normal_display(n, mask),
        ));
    }
    if let Some((kd, ks, rough)) = &truth.materials {
        pairs.push((
            "diffuse_albedo",
            linear_display(&r.albedo, &r.mask, albedo_scale),
            linear_display(kd, mask, 1.0),
        ));
        pairs.push((
            "specular_albedo",
            linear_display(&r.specular_albedo, &r.mask, 1.0),
            linear_display(ks, mask, 1.0),
        ));
        pairs.push((
            "roughness",
            grey_display(&r.roughness, &r.mask),
            grey_display(rough, mask),
        ));
    }
    for (kind, pred, gt) in pairs {
        write_png(
            out.join(format!("{stem}_{kind}_side_by_side.png")),
            &side_by_side(&pred, &gt),
            PngDepth::Eight,
        )?;
    }
    Ok(())
}
