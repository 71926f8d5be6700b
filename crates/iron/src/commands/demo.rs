//! `iron demo`: the whole pipeline on a built-in scene: synthesize the dataset (or reuse it),
//! train both stages with the `cpu` preset shortened for a demo, export the asset, evaluate
//! it against the ground truth, write `DIR/report.html` and print a summary. Re-running into the same folder resumes
//! (a finished step is skipped, an interrupted training continues from its checkpoint).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use iron_core::synth::Layout;
use iron_neural::logging::read_metrics;

use super::export::ExportArgs;
use super::synth::{SynthArgs, is_complete};
use super::train::TrainArgs;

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
    /// iterations) instead of about 2.5.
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

/// The sizes of one demo configuration.
struct DemoPlan {
    train_views: usize,
    width: u32,
    /// `--set` overrides of both stages on top of the `cpu` preset.
    overrides: Vec<String>,
    export_resolution: usize,
    texture_size: usize,
}

impl DemoPlan {
    fn new(a: &DemoArgs) -> Self {
        let set = |v: &[&str]| {
            v.iter()
                .map(|s| s.to_string())
                .chain(a.overrides.iter().cloned())
                .collect::<Vec<_>>()
        };
        if a.quick {
            Self {
                train_views: 32,
                width: a.width.unwrap_or(128),
                overrides: set(&[
                    "stage1.train.rays_per_batch=128",
                    "stage1.train.iterations=500",
                    "stage1.train.schedule.warm_up=50",
                    "stage1.train.schedule.end=500",
                    "stage1.renderer.anneal_end=200",
                    "stage1.output.validate_every=250",
                    "stage1.output.checkpoint_every=250",
                    "stage1.output.mesh_resolution=96",
                    "stage2.train.iterations=150",
                    "stage2.train.patch_size=48",
                    "stage2.train.sdf_warmup=50",
                    "stage2.output.validate_every=150",
                    "stage2.output.checkpoint_every=150",
                    "stage2.output.mesh_resolution=96",
                ]),
                export_resolution: 128,
                texture_size: 512,
            }
        } else {
            Self {
                train_views: 64,
                width: a.width.unwrap_or(256),
                overrides: set(&[
                    "stage1.train.rays_per_batch=128",
                    "stage1.train.iterations=2000",
                    "stage1.train.schedule.end=2000",
                    "stage1.output.validate_every=1000",
                    "stage2.train.iterations=700",
                    "stage2.output.validate_every=350",
                ]),
                export_resolution: 256,
                texture_size: 1024,
            }
        }
    }
}

/// Runs `iron demo`.
pub fn run(a: &DemoArgs) -> Result<()> {
    let plan = DemoPlan::new(a);
    let start = Instant::now();
    let data = a.out.join("data");
    let run = a.out.join("run");
    let asset = a.out.join("asset");

    // 1. The dataset.
    if is_complete(&data) {
        eprintln!("[1/5] reusing the dataset in {}", data.display());
    } else {
        eprintln!("[1/5] synthesizing the '{}' scene", a.scene);
        super::synth::run(&SynthArgs {
            scene: a.scene.clone(),
            mesh: None,
            diffuse: None,
            specular: None,
            roughness: None,
            cameras: None,
            out: data.clone(),
            train_views: plan.train_views,
            test_views: 8,
            width: plan.width,
            height: None,
            fov: 40.0,
            distance: 2.5,
            layout: Layout::Sphere,
            light: 20.0,
            supersample: 2,
            force: true,
        })?;
    }

    // 2. Both stages (skipped when stage 2 finished; resumed when a run was interrupted).
    if run.join("stage2").join("mesh.ply").is_file() {
        eprintln!("[2/5] reusing the trained run in {}", run.display());
    } else {
        let resume = run.join("config.toml").is_file();
        eprintln!(
            "[2/5] {} both stages into {} (cpu preset, demo length)",
            if resume { "resuming" } else { "training" },
            run.display()
        );
        super::train::run(&TrainArgs {
            data: data.clone(),
            out: run.clone(),
            // A resumed run keeps the config it was started with (RUN/config.toml).
            preset: (!resume).then(|| "cpu".into()),
            overrides: plan.overrides.clone(),
            stage: "all".into(),
            iters: None,
            seed: None,
            no_edge_sampling: false,
            metal: false,
            resume,
            force: false,
        })?;
    }

    // 3. The asset.
    if asset.join(iron_core::export::FILE_MANIFEST).is_file() {
        eprintln!("[3/5] reusing the asset in {}", asset.display());
    } else {
        eprintln!("[3/5] exporting the asset");
        super::export::run(&ExportArgs {
            run: run.clone(),
            out: asset.clone(),
            resolution: plan.export_resolution,
            texture_size: plan.texture_size,
            cameras: Some(data.join("test")),
            force: true,
        })?;
    }

    // 4. Evaluation against the ground truth (RUN/eval/metrics.json, side-by-side images).
    eprintln!("[4/5] evaluating the test views");
    super::eval::run(&super::eval::EvalArgs {
        run: run.clone(),
        data: data.clone(),
        gt_mesh: None,
        split: "test".into(),
    })?;
    let metrics_path = run.join("eval").join("metrics.json");
    let metrics: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&metrics_path)
            .with_context(|| format!("reading {}", metrics_path.display()))?,
    )
    .with_context(|| format!("parsing {}", metrics_path.display()))?;
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let summary = &metrics["summary"];

    // 5. The report (DIR/report.html), with the asset in the turntable.
    eprintln!("[5/5] writing the report");
    let report = a.out.join("report.html");
    super::report::run(&super::report::ReportArgs {
        run: run.clone(),
        data: Some(data.clone()),
        asset: Some(asset.clone()),
        out: Some(report.clone()),
        frames: 8,
        frame_size: if a.quick { 96 } else { 160 },
    })?;

    let (s1, s2) = stage_seconds(&run)?;
    println!();
    println!(
        "iron demo: '{}' scene{}",
        a.scene,
        if a.quick { " (quick)" } else { "" }
    );
    let rows = [
        ("stage 1 (NeuS), training s", format!("{s1:.1}")),
        ("stage 2 (edge-aware PBR), training s", format!("{s2:.1}")),
        (
            "Chamfer L1 to the true mesh",
            format!("{:.2e}", num(&metrics["chamfer_l1"])),
        ),
        ("test PSNR, dB", format!("{:.2}", num(&summary["psnr"]))),
        ("test SSIM", format!("{:.4}", num(&summary["ssim"]))),
        (
            "diffuse albedo PSNR (one global scale), dB",
            format!("{:.2}", num(&summary["diffuse_albedo_psnr_scaled"])),
        ),
        (
            "roughness median |error|",
            format!("{:.4}", num(&summary["roughness_median_abs_error"])),
        ),
        (
            "total time now, s",
            format!("{:.1}", start.elapsed().as_secs_f64()),
        ),
    ];
    for (k, v) in rows {
        println!("  {k:<44} {v:>10}");
    }
    println!("files:");
    println!(
        "  report    {} (open it in a browser: views, materials, curves, turntable)",
        report.display()
    );
    println!("  dataset   {}", data.display());
    println!(
        "  run       {} (checkpoints, validation images, mesh.ply)",
        run.display()
    );
    println!(
        "  asset     {} (mesh.obj/mtl, model.glb, scene.xml, maps)",
        asset.display()
    );
    println!(
        "  eval      {} (metrics.json, prediction/truth side by side)",
        run.join("eval").display()
    );
    Ok(())
}

/// Accumulated training seconds of each stage, from the last record of each in metrics.jsonl.
fn stage_seconds(run: &Path) -> Result<(f64, f64)> {
    let path = run.join("metrics.jsonl");
    let recs = read_metrics(&path).with_context(|| format!("reading {}", path.display()))?;
    let last = |stage: u32| {
        recs.iter()
            .rev()
            .find(|r| r.stage == stage)
            .map(|r| r.seconds)
            .unwrap_or(0.0)
    };
    Ok((last(1), last(2)))
}
