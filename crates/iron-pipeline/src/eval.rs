//! What `iron eval RUN --data DATA` does, as [`evaluate`]: renders the held-out split with the
//! run's latest stage-2 checkpoint (or an exported asset) under the learned flash and measures
//! it against the dataset's ground truth: image PSNR (whole image and inside the true mask)
//! and SSIM, Chamfer L1 of `RUN/mesh.ply` (IRON's protocol), normal angular error, silhouette
//! IoU and, when the split has the true material AOVs of `iron synth`, diffuse-albedo PSNR (raw
//! and after one global scale), specular-albedo and roughness errors. Writes
//! `RUN/eval/metrics.json` and, per view, `<stem>_prediction.png`, `<stem>_truth.png` and
//! `<stem>_side_by_side.png`, and for each AOV the truth has
//! `<stem>_{normal,diffuse_albedo,specular_albedo,roughness}_side_by_side.png` (prediction |
//! truth; what `iron report` shows). The table `iron eval` prints is in the returned
//! [`EvalReport`].

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use iron_core::dataset::{output_stems, read_cam_dict};
use iron_core::geometry::{ChamferReport, chamfer_l1, read_mesh};
use iron_core::image::{ChannelMode, ExrPrecision, PngDepth, read_exr, write_exr, write_png};
use iron_core::paths::{NamedPath, ensure_disjoint, join_inside};
use iron_neural::stage2::{RenderLight, Stage2Render};

use crate::calibration::CalibrationReport;
use crate::compare::{Summary, Truth, ViewMetrics, compare_view, summarize};
use crate::progress::Progress;
use crate::render::Source;
use crate::visualize::{grey_display, linear_display, normal_display, side_by_side};

/// What [`evaluate`] evaluates.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Run folder with a trained stage 2 (its latest `stage2/ckpt_<iter>.safetensors` is
    /// used), or an ASSET folder written by `iron export`. `RUN/eval/` receives the results.
    pub run: PathBuf,
    /// Dataset folder whose split (`DATA/<split>/cam_dict_norm.json`, `image/`, and the
    /// `aov/` ground truth of `iron synth` when present) is rendered and compared.
    pub data: PathBuf,
    /// Ground-truth mesh for the Chamfer distance (`None`: `DATA/gt_mesh.ply` when present).
    pub gt_mesh: Option<PathBuf>,
    /// The split to evaluate (`test`).
    pub split: String,
}

/// What [`evaluate`] measured and wrote (what `metrics.json` holds, for the command to print).
#[derive(Clone, Debug)]
pub struct EvalReport {
    /// Each view's scores, in the split's camera order.
    pub views: Vec<ViewMetrics>,
    /// The scores of the whole split.
    pub summary: Summary,
    /// Chamfer L1 (IRON protocol) of `RUN/mesh.ply` to the true mesh, scene units.
    pub chamfer_l1: Option<f64>,
    /// What the run learned about the capture, with its errors when the dataset has the truth
    /// (`None`: no calibration learned, or an exported asset).
    pub calibration: Option<CalibrationReport>,
    /// Why something was not measured.
    pub notes: Vec<String>,
    /// `RUN/eval/metrics.json`.
    pub metrics_path: PathBuf,
    /// Seconds spent rendering, comparing and writing (after the Chamfer distance).
    pub seconds: f64,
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
    /// What the run learned about the capture.
    calibration: Option<CalibrationReport>,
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

/// Opens what `iron eval` renders, with messages that say which command makes it; a stage 2
/// that stopped early is evaluated with a warning through `progress`.
fn open_source(run: &Path, progress: &dyn Progress) -> Result<Source> {
    ensure!(
        run.is_dir(),
        "{} is not a run folder (train one with `iron train DATA --out {}`)",
        run.display(),
        run.display()
    );
    let source = Source::open(run).map_err(|e| {
        let hint = if run.join("stage1").is_dir() && !run.join("stage2").is_dir() {
            format!(
                "{} has stage 1 only: `iron eval` needs a finished stage 2 \
                 (`iron train DATA --out {} --stage 2`)",
                run.display(),
                run.display()
            )
        } else {
            format!(
                "`iron eval` needs a finished stage 2 in {} \
                 (`iron train DATA --out {} --stage all`)",
                run.display(),
                run.display()
            )
        };
        e.context(hint)
    })?;
    source.note_warnings(progress);
    if let Source::Network(r) = &source
        && r.iteration < r.config.stage2.train.iterations
    {
        progress.note(&format!(
            "warning: stage 2 of {} stopped at iteration {} of {}: evaluating that checkpoint \
             (finish it with `iron train DATA --out {} --stage 2 --resume`)",
            run.display(),
            r.iteration,
            r.config.stage2.train.iterations,
            run.display()
        ));
    }
    Ok(source)
}

/// Evaluates `options.run` on the split (module docs): writes `RUN/eval/metrics.json` and the
/// images, reports `evaluating … on N views of …` and one step per view through `progress`, and
/// returns the scores.
pub fn evaluate(options: &EvalOptions, progress: &dyn Progress) -> Result<EvalReport> {
    ensure!(
        !options.split.contains(['/', '\\']),
        "--split {:?} must name a split folder of the dataset (train, test), not a path",
        options.split
    );
    let split_dir = join_inside(&options.data, &options.split)
        .with_context(|| format!("--split {:?}", options.split))?;
    let cam_file = split_dir.join("cam_dict_norm.json");
    if !cam_file.is_file() {
        bail!(
            "{} has no `{}` split ({} is missing): `iron eval` renders held-out views with their \
             photos (`iron synth` writes a test split; pass another with --split)",
            options.data.display(),
            options.split,
            cam_file.display()
        );
    }
    let cams = read_cam_dict(&cam_file)?;
    ensure!(!cams.is_empty(), "{} holds no cameras", cam_file.display());
    let stems = output_stems(cams.iter().map(|(k, _)| k.as_str()))
        .with_context(|| format!("{}: camera names name the output files", cam_file.display()))?;
    let gt_mesh = match &options.gt_mesh {
        Some(m) => {
            ensure!(m.is_file(), "--gt-mesh {} does not exist", m.display());
            Some(m.clone())
        }
        None => Some(options.data.join("gt_mesh.ply")).filter(|p| p.is_file()),
    };
    let source = open_source(&options.run, progress)?;
    let out = options.run.join("eval");
    ensure_disjoint(
        NamedPath::new("RUN/eval", &out),
        &[NamedPath::new("--data", &options.data)],
    )?;
    writable_dir(&out)?;
    progress.note(&format!(
        "evaluating {} on {} views of {}",
        source.describe(),
        cams.len(),
        split_dir.display()
    ));

    let mut notes = Vec::new();
    let mesh_path = options.run.join("mesh.ply");
    let chamfer = match &gt_mesh {
        None => {
            notes.push(format!(
                "Chamfer L1 skipped: no ground-truth mesh ({} is missing; pass --gt-mesh)",
                options.data.join("gt_mesh.ply").display()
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
    progress.start("evaluating", cams.len());
    let mut views = Vec::with_capacity(cams.len());
    // Views are evaluated one at a time and their pictures written at once, except the
    // diffuse-albedo comparison, which needs the split's albedo scale (known after the last
    // view): its two halves wait as float EXR (exact) in a temporary folder inside RUN/eval.
    let pending = tempfile::Builder::new()
        .prefix(".iron-eval-")
        .tempdir_in(&out)
        .with_context(|| format!("creating a temporary folder in {}", out.display()))?;
    let mut albedo_stems = Vec::new();
    for ((name, cam), stem) in cams.iter().zip(&stems) {
        let truth = Truth::load(&split_dir, name, stem, source.noflash())?;
        let Some(gt_image) = &truth.image else {
            bail!(
                "{} has no photo for camera `{name}` ({} is missing)",
                split_dir.display(),
                split_dir.join("image").join(name).display()
            );
        };
        let r = source
            .render(cam, RenderLight::Flash)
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
        if write_aov_comparisons(&out, pending.path(), stem, &r, &truth)? {
            albedo_stems.push(stem);
        }
        progress.advance();
    }
    progress.finish();
    let summary = summarize(&mut views);
    let scale = summary.diffuse_albedo_scale.unwrap_or(1.0) as f32;
    for stem in albedo_stems {
        write_albedo_comparison(&out, pending.path(), stem, scale)?;
    }
    drop(pending);
    if summary.scores.diffuse_albedo_psnr.is_none() {
        notes.push(format!(
            "material errors skipped: {} has no ground-truth material AOVs \
             (aov/<view>_{{diffuse_albedo,specular_albedo,roughness}}.exr)",
            split_dir.display()
        ));
    }
    if summary.scores.normal_error_deg.is_none() {
        notes.push(format!(
            "normal error skipped: {} has no ground-truth normals (aov/<view>_normal.exr) or \
             masks",
            split_dir.display()
        ));
    }
    let calibration = match &source {
        Source::Network(r) => CalibrationReport::gather(r, &options.data)?,
        Source::Asset { .. } => None,
    };
    let chamfer_l1 = chamfer.as_ref().map(|c| c.report.chamfer_l1);
    let file = MetricsFile {
        run: options.run.display().to_string(),
        data: options.data.display().to_string(),
        split: &options.split,
        source: source.describe(),
        chamfer_l1,
        chamfer,
        calibration: calibration.clone(),
        notes,
        summary: &summary,
        views: &views,
    };
    let metrics_path = out.join("metrics.json");
    std::fs::write(&metrics_path, serde_json::to_string_pretty(&file)? + "\n")
        .with_context(|| format!("cannot write {}", metrics_path.display()))?;
    let notes = file.notes;
    Ok(EvalReport {
        views,
        summary,
        chamfer_l1,
        calibration,
        notes,
        metrics_path,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The AOVs written as `<stem>_<kind>_side_by_side.png` (prediction | truth), in order.
pub const AOV_COMPARISONS: [&str; 4] = ["normal", "diffuse_albedo", "specular_albedo", "roughness"];

/// Writes `<stem>_<kind>_side_by_side.png` for each AOV the truth has, but the diffuse albedo:
/// its halves (prediction at scale 1, truth) go to `pending` as `<stem>_{pred,truth}.exr` for
/// [`write_albedo_comparison`]; returns whether they did. Normals are shown as `(n + 1) / 2`,
/// the specular albedo as it is, roughness α as grey.
fn write_aov_comparisons(
    out: &Path,
    pending: &Path,
    stem: &str,
    r: &Stage2Render,
    truth: &Truth,
) -> Result<bool> {
    let Some(mask) = &truth.mask else {
        return Ok(false);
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
        for (half, img) in [
            ("pred", linear_display(&r.albedo, &r.mask, 1.0)),
            ("truth", linear_display(kd, mask, 1.0)),
        ] {
            write_exr(
                pending.join(format!("{stem}_{half}.exr")),
                &img,
                ExrPrecision::F32,
            )?;
        }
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
    Ok(truth.materials.is_some())
}

/// Writes `<stem>_diffuse_albedo_side_by_side.png` from the halves [`write_aov_comparisons`]
/// left in `pending`: the predicted albedo times the split's global scale `albedo_scale` (what
/// the scaled albedo PSNR compares) next to the truth.
fn write_albedo_comparison(
    out: &Path,
    pending: &Path,
    stem: &str,
    albedo_scale: f32,
) -> Result<()> {
    let half = |h: &str| read_exr(pending.join(format!("{stem}_{h}.exr")), ChannelMode::Rgb);
    let pred = half("pred")?.map(|v| albedo_scale * v);
    write_png(
        out.join(format!("{stem}_diffuse_albedo_side_by_side.png")),
        &side_by_side(&pred, &half("truth")?),
        PngDepth::Eight,
    )
}
