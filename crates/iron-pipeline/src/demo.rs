//! What `iron demo` does, as [`run_demo`]: the whole pipeline on a built-in scene in five steps,
//! each a library call: synthesize the dataset ([`crate::synth`], or reuse it), train both
//! stages with the `cpu` preset shortened for a demo (`iron_neural::engine::train`), export the
//! asset ([`crate::export`]), evaluate it against the ground truth ([`crate::eval`]) and write
//! `DIR/report.html` ([`crate::report`]). Re-running into the same folder resumes (a finished
//! step is skipped, an interrupted training continues from its checkpoint). The demo's own
//! sizes are [`DemoSettings`]; a [`DemoObserver`] sees every step.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use iron_core::paths::{Made, is_empty_folder, made_by_iron, mark_folder, prepare_output_folder};
use iron_core::synth::Layout;
use iron_neural::engine::Observer;
use iron_neural::engine::train::{
    Stages, TrainOutcome, TrainRequest, open_training_views, plan, train,
};
use iron_neural::logging::read_metrics;

use crate::eval::{EvalOptions, EvalReport, evaluate};
use crate::export::{ExportReport, ExportRunOptions, export_run};
use crate::progress::Progress;
use crate::report::{ReportFiles, ReportOptions, write_report};
use crate::synth::{SynthOptions, SynthReport, is_complete, synthesize};

/// What `iron demo` was asked for.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Output folder: `data/` (the dataset), `run/` (training), `asset/` (export),
    /// `run/eval/`, `report.html`.
    pub out: PathBuf,
    /// Built-in scene (`sphere`, `blob`, `frame`).
    pub scene: String,
    /// The quick configuration (fewer, smaller views; fewer iterations).
    pub quick: bool,
    /// Image width and height of the synthesized views (`None`: the configuration's).
    pub width: Option<u32>,
    /// Training config overrides (`KEY=VALUE`) laid over the demo's own.
    pub overrides: Vec<String>,
}

/// The training overrides of the quick demo, on top of the `cpu` preset.
pub const QUICK_OVERRIDES: [&str; 15] = [
    "stage1.train.rays_per_batch=128",
    "stage1.train.iterations=500",
    "stage1.train.schedule.warm_up=50",
    "stage1.train.schedule.end=500",
    "stage1.renderer.anneal_end=200",
    "stage1.output.validate_every=250",
    "stage1.output.checkpoint_every=250",
    "stage1.output.mesh_resolution=96",
    "stage2.train.iterations=150",
    "stage2.train.schedule.alpha=1",
    "stage2.train.patch_size=48",
    "stage2.train.sdf_warmup=50",
    "stage2.output.validate_every=150",
    "stage2.output.checkpoint_every=150",
    "stage2.output.mesh_resolution=96",
];

/// The training overrides of the full demo, on top of the `cpu` preset: half its stage 1 with
/// smaller batches, a third of its stage 2 at constant rates (the preset's decay over the last
/// 400 of these iterations cost roughness: error 0.048 → 0.061 on the blob, 0.099 → 0.174 on
/// the frame, for 1.3 and 0.2 dB of test PSNR; docs/architecture.md, "Stage-2 schedule") with
/// the hash-grid material texture (detail at the
/// images' scale; the `fast` preset's 2^17 entries per level up to N = 1024, whose dense Adam
/// update costs a quarter of instant-NGP's 2^19) and empty-space skipping of the intersections
/// (about a third less time in the intersection, an eighth less in all on the blob).
pub const FULL_OVERRIDES: [&str; 11] = [
    "stage1.train.rays_per_batch=128",
    "stage1.train.iterations=3500",
    "stage1.train.schedule.end=3500",
    "stage1.output.validate_every=1750",
    "stage2.train.iterations=1100",
    "stage2.train.schedule.alpha=1",
    "stage2.output.validate_every=550",
    "stage2.texture.enabled=true",
    "stage2.texture.hash.log2_table=17",
    "stage2.texture.hash.max_resolution=1024",
    "stage2.occupancy.enabled=true",
];

/// The sizes of one demo configuration: the dataset, the training config, the export and the
/// report's turntable.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoSettings {
    /// Training views of the dataset.
    pub train_views: usize,
    /// Test views of the dataset.
    pub test_views: usize,
    /// Image width and height.
    pub width: u32,
    /// Horizontal field of view, degrees.
    pub fov: f64,
    /// Camera distance from the origin.
    pub distance: f64,
    /// Flash intensity of the photos.
    pub light: f64,
    /// N x N rays per pixel of the photos.
    pub supersample: u32,
    /// The preset of a new run.
    pub preset: &'static str,
    /// Overrides of both stages on top of `preset` (the demo's, then the user's).
    pub overrides: Vec<String>,
    /// Marching-cubes samples of the export along the shortest axis.
    pub export_resolution: usize,
    /// Texture size of the export.
    pub texture_size: usize,
    /// Turntable frames of the report.
    pub turntable_frames: usize,
    /// Turntable frame size, pixels.
    pub frame_size: u32,
}

impl DemoSettings {
    /// The settings of `options`: the quick or the full configuration, with its width and
    /// overrides.
    pub fn of(options: &DemoOptions) -> Self {
        let (train_views, width, demo_overrides, export_resolution, texture_size, frame_size) =
            if options.quick {
                (32, 128, &QUICK_OVERRIDES[..], 128, 512, 96)
            } else {
                (64, 256, &FULL_OVERRIDES[..], 256, 1024, 160)
            };
        Self {
            train_views,
            test_views: 8,
            width: options.width.unwrap_or(width),
            fov: 40.0,
            distance: 2.5,
            light: 20.0,
            supersample: 2,
            preset: "cpu",
            overrides: demo_overrides
                .iter()
                .map(|s| s.to_string())
                .chain(options.overrides.iter().cloned())
                .collect(),
            export_resolution,
            texture_size,
            turntable_frames: 8,
            frame_size,
        }
    }
}

/// What the caller of [`run_demo`] sees: status lines and loop progress of every step, the
/// training's observer and stop flag, and each step's report as it finishes (the `iron`
/// command prints them as its other commands do).
pub trait DemoObserver {
    /// Where the steps report status lines (`[1/5] …`) and the progress of their loops.
    fn progress(&self) -> &dyn Progress;
    /// The observer of training (iterations, checkpoints, validation).
    fn training(&mut self) -> &mut dyn Observer;
    /// The flag that stops training (at its next checkpoint), asked for once, right before
    /// training starts (the command installs its Ctrl-C handler then).
    fn stop_flag(&mut self) -> Result<Arc<AtomicBool>>;
    /// Training returned, successfully or not.
    fn training_ended(&mut self) {}
    /// Step 1 synthesized the dataset.
    fn synthesized(&mut self, _report: &SynthReport) {}
    /// Step 2 trained (`seconds`: since training started).
    fn trained(&mut self, _request: &TrainRequest, _outcome: &TrainOutcome, _seconds: f64) {}
    /// Step 3 exported the asset.
    fn exported(&mut self, _report: &ExportReport) {}
    /// Step 4 evaluated the run.
    fn evaluated(&mut self, _report: &EvalReport) {}
    /// Step 5 wrote the report.
    fn reported(&mut self, _files: &ReportFiles) {}
}

/// How [`run_demo`] ended.
#[derive(Clone, Debug)]
pub enum DemoOutcome {
    /// Every step finished.
    Finished(Box<DemoSummary>),
    /// Training was stopped by the stop flag (a checkpoint was written; re-running resumes).
    Interrupted,
}

/// The figures and files of a finished demo.
#[derive(Clone, Debug)]
pub struct DemoSummary {
    /// The scene.
    pub scene: String,
    /// Whether it was the quick configuration.
    pub quick: bool,
    /// Accumulated training seconds of stage 1 and stage 2 (`RUN/metrics.jsonl`).
    pub stage_seconds: [f64; 2],
    /// Chamfer L1 of the run's mesh to the true mesh.
    pub chamfer_l1: Option<f64>,
    /// Test PSNR (dB), the mean over the views.
    pub psnr: Option<f64>,
    /// Test SSIM.
    pub ssim: Option<f64>,
    /// Diffuse-albedo PSNR (dB) after one global scale.
    pub diffuse_albedo_psnr_scaled: Option<f64>,
    /// Median |error| of the roughness.
    pub roughness_median_abs_error: Option<f64>,
    /// Seconds since the demo started.
    pub seconds: f64,
    /// The dataset folder.
    pub data: PathBuf,
    /// The run folder.
    pub run: PathBuf,
    /// The ASSET folder.
    pub asset: PathBuf,
    /// The evaluation folder (`RUN/eval`).
    pub eval: PathBuf,
    /// The report page.
    pub report: PathBuf,
}

/// What the demo writes in its folder: a folder holding nothing else is an earlier demo's.
const DEMO_ENTRIES: [&str; 5] = ["data", "run", "asset", "report.html", "turntable.png"];

/// Makes `dir` the demo's folder: created (and marked) when missing or empty, reused when an
/// earlier demo made it (its marker, or only the entries a demo writes), refused otherwise,
/// before anything is written: the demo never writes into a folder it did not make.
fn prepare_demo_folder(dir: &Path) -> Result<()> {
    if !dir.exists() || (dir.is_dir() && is_empty_folder(dir)?) {
        return prepare_output_folder(dir, Made::Demo, false);
    }
    if made_by_iron(dir) == Some(Made::Demo) {
        return Ok(());
    }
    let names: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .map(|e| e.map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect::<std::io::Result<_>>()
        .with_context(|| format!("cannot read {}", dir.display()))?;
    if dir.is_dir() && names.iter().all(|n| DEMO_ENTRIES.contains(&n.as_str())) {
        return mark_folder(dir, Made::Demo);
    }
    bail!(
        "{} is not a demo folder (it holds files the demo did not write, e.g. \"{}\"); the demo \
         never writes into a folder it did not make: choose a new --out",
        dir.display(),
        names
            .iter()
            .find(|n| !DEMO_ENTRIES.contains(&n.as_str()))
            .map_or("", String::as_str)
    )
}

/// Runs the demo (module docs).
pub fn run_demo(options: &DemoOptions, observer: &mut dyn DemoObserver) -> Result<DemoOutcome> {
    let settings = DemoSettings::of(options);
    prepare_demo_folder(&options.out)?;
    let start = Instant::now();
    let data = options.out.join("data");
    let run = options.out.join("run");
    let asset = options.out.join("asset");

    // 1. The dataset.
    if is_complete(&data) {
        observer
            .progress()
            .note(&format!("[1/5] reusing the dataset in {}", data.display()));
    } else {
        observer
            .progress()
            .note(&format!("[1/5] synthesizing the '{}' scene", options.scene));
        let report = synthesize(
            &SynthOptions {
                scene: options.scene.clone(),
                mesh: None,
                diffuse: None,
                specular: None,
                roughness: None,
                cameras: None,
                out: data.clone(),
                train_views: settings.train_views,
                test_views: settings.test_views,
                width: settings.width,
                height: None,
                fov: settings.fov,
                distance: settings.distance,
                layout: Layout::Sphere,
                light: settings.light,
                supersample: settings.supersample,
                // An incomplete dataset of an interrupted demo is written again.
                force: true,
                capture: iron_core::synth::CaptureEffects::default(),
            },
            observer.progress(),
        )?;
        observer.synthesized(&report);
    }

    // 2. Both stages (skipped when stage 2 finished; resumed when a run was interrupted).
    if run.join("stage2").join("mesh.ply").is_file() {
        observer.progress().note(&format!(
            "[2/5] reusing the trained run in {}",
            run.display()
        ));
    } else {
        let resume = run.join("config.toml").is_file();
        observer.progress().note(&format!(
            "[2/5] {} both stages into {} (cpu preset, demo length)",
            if resume { "resuming" } else { "training" },
            run.display()
        ));
        let request = TrainRequest {
            data: data.clone(),
            out: run.clone(),
            // A resumed run keeps the config it was started with (RUN/config.toml).
            preset: (!resume).then(|| settings.preset.into()),
            overrides: settings.overrides.clone(),
            stages: Stages::All,
            iters: None,
            seed: None,
            no_edge_sampling: false,
            metal: false,
            resume,
            force: false,
            image_memory_mib: (iron_core::dataset::store::DEFAULT_MEMORY_BUDGET >> 20) as usize,
        };
        let plan = plan(&request)?;
        let dataset = open_training_views(&plan, &data)?;
        for w in &dataset.warnings {
            observer.progress().note(&format!("warning: {w}"));
        }
        let stop = observer.stop_flag()?;
        let start = Instant::now();
        let outcome = train(&plan, &dataset, &stop, observer.training());
        observer.training_ended();
        let outcome = outcome?;
        observer.trained(&request, &outcome, start.elapsed().as_secs_f64());
        if outcome.interrupted() {
            return Ok(DemoOutcome::Interrupted);
        }
    }

    // 3. The asset.
    if asset.join(iron_core::export::FILE_MANIFEST).is_file() {
        observer
            .progress()
            .note(&format!("[3/5] reusing the asset in {}", asset.display()));
    } else {
        observer.progress().note("[3/5] exporting the asset");
        let report = export_run(
            &ExportRunOptions {
                run: run.clone(),
                out: asset.clone(),
                resolution: settings.export_resolution,
                texture_size: settings.texture_size,
                cameras: Some(data.join("test")),
                force: true,
            },
            observer.progress(),
        )?;
        observer.exported(&report);
    }

    // 4. Evaluation against the ground truth (RUN/eval/metrics.json, side-by-side images).
    observer.progress().note("[4/5] evaluating the test views");
    let eval = evaluate(
        &EvalOptions {
            run: run.clone(),
            data: data.clone(),
            gt_mesh: None,
            split: "test".into(),
        },
        observer.progress(),
    )?;
    observer.evaluated(&eval);

    // 5. The report (DIR/report.html), with the asset in the turntable.
    observer.progress().note("[5/5] writing the report");
    let report = options.out.join("report.html");
    let files = write_report(
        &ReportOptions {
            run: run.clone(),
            data: Some(data.clone()),
            asset: Some(asset.clone()),
            out: Some(report.clone()),
            frames: settings.turntable_frames,
            frame_size: settings.frame_size,
        },
        observer.progress(),
        // Step 4 wrote RUN/eval/metrics.json: the report evaluates nothing itself.
        &mut |_| {},
    )?;
    observer.reported(&files);

    let stage_seconds = stage_seconds(&run)?;
    let s = &eval.summary.scores;
    Ok(DemoOutcome::Finished(Box::new(DemoSummary {
        scene: options.scene.clone(),
        quick: options.quick,
        stage_seconds,
        chamfer_l1: eval.chamfer_l1,
        psnr: s.psnr,
        ssim: s.ssim,
        diffuse_albedo_psnr_scaled: s.diffuse_albedo_psnr_scaled,
        roughness_median_abs_error: s.roughness_median_abs_error,
        seconds: start.elapsed().as_secs_f64(),
        eval: run.join("eval"),
        data,
        run,
        asset,
        report,
    })))
}

/// Accumulated training seconds of each stage, from the last record of each in metrics.jsonl.
fn stage_seconds(run: &Path) -> Result<[f64; 2]> {
    let path = run.join("metrics.jsonl");
    let recs = read_metrics(&path).with_context(|| format!("reading {}", path.display()))?;
    let last = |stage: u32| {
        recs.iter()
            .rev()
            .find(|r| r.stage == stage)
            .map_or(0.0, |r| r.seconds)
    };
    Ok([last(1), last(2)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_settings_put_the_users_overrides_last() {
        let mut options = DemoOptions {
            out: "out".into(),
            scene: "blob".into(),
            quick: true,
            width: None,
            overrides: vec!["stage2.train.iterations=3".into()],
        };
        let quick = DemoSettings::of(&options);
        assert_eq!(
            (quick.train_views, quick.width, quick.frame_size),
            (32, 128, 96)
        );
        assert_eq!(quick.overrides.len(), QUICK_OVERRIDES.len() + 1);
        assert_eq!(quick.overrides.last().unwrap(), "stage2.train.iterations=3");
        options.quick = false;
        options.width = Some(64);
        let full = DemoSettings::of(&options);
        assert_eq!((full.train_views, full.width), (64, 64));
        assert_eq!((full.export_resolution, full.texture_size), (256, 1024));
        assert_eq!(full.overrides[..FULL_OVERRIDES.len()], FULL_OVERRIDES);
    }

    /// Both demos' configs resolve on their preset, and their schedules end with their stages.
    #[test]
    fn the_demo_configs_resolve_without_warnings() {
        for overrides in [&QUICK_OVERRIDES[..], &FULL_OVERRIDES[..]] {
            let doc = iron_neural::config::RunConfig::builtin("cpu").unwrap();
            let cfg = iron_neural::config::RunConfig::resolve(doc, overrides).unwrap();
            for stage in [1, 2] {
                assert_eq!(cfg.schedule_warning(stage), None);
            }
        }
    }
}
