//! The pipeline's library calls on a case small enough for a test: a tiny synthetic sphere
//! dataset, an asset exported from the sphere's analytic fields (standing in for a trained
//! run), then `render_cameras`, `evaluate` and `write_report` on that asset, with a counting
//! `Progress` to check what they report.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use iron_core::DVec3;
use iron_core::dataset::read_cam_dict;
use iron_core::export::{BakeOptions, ExportOptions, ExtractOptions, UnwrapOptions, export_asset};
use iron_core::render::Light;
use iron_core::synth::Layout;
use iron_core::synth::scenes::{Sphere, SyntheticScene};
use iron_neural::stage2::RenderLight;
use iron_pipeline::Progress;
use iron_pipeline::eval::{EvalOptions, evaluate};
use iron_pipeline::render::{AOV_KINDS, RenderOptions, render_cameras};
use iron_pipeline::report::{ReportOptions, write_report};
use iron_pipeline::synth::{SynthOptions, Written, is_complete, synthesize};

/// Counts the loop steps and keeps the status lines.
#[derive(Default)]
struct Counting {
    started: AtomicUsize,
    advanced: AtomicUsize,
    finished: AtomicUsize,
    notes: Mutex<Vec<String>>,
}

impl Progress for Counting {
    fn start(&self, _what: &str, _total: usize) {
        self.started.fetch_add(1, Ordering::Relaxed);
    }
    fn advance(&self) {
        self.advanced.fetch_add(1, Ordering::Relaxed);
    }
    fn finish(&self) {
        self.finished.fetch_add(1, Ordering::Relaxed);
    }
    fn note(&self, message: &str) {
        self.notes.lock().unwrap().push(message.to_owned());
    }
}

impl Counting {
    fn counts(&self) -> [usize; 3] {
        [&self.started, &self.advanced, &self.finished].map(|c| c.swap(0, Ordering::Relaxed))
    }
    fn take_notes(&self) -> Vec<String> {
        std::mem::take(&mut *self.notes.lock().unwrap())
    }
}

#[test]
fn render_evaluate_and_report_an_asset_of_the_sphere() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let progress = Counting::default();

    // The dataset: 1 train and 2 test views of 32x32 pixels.
    let synth = synthesize(
        &SynthOptions {
            scene: "sphere".into(),
            mesh: None,
            diffuse: None,
            specular: None,
            roughness: None,
            cameras: None,
            out: data.clone(),
            train_views: 1,
            test_views: 2,
            width: 32,
            height: None,
            fov: 40.0,
            distance: 2.5,
            layout: Layout::Sphere,
            light: 20.0,
            supersample: 1,
            force: false,
            capture: iron_core::synth::CaptureEffects::default(),
        },
        &progress,
    )
    .unwrap();
    assert!(is_complete(&data));
    assert!(matches!(
        synth.written,
        Written::Dataset {
            train: 1,
            test: 2,
            ..
        }
    ));
    assert!(
        synth
            .summary_line()
            .starts_with("wrote 1 train + 2 test views (32x32)")
    );
    assert_eq!(progress.counts(), [1, 3, 1]);
    assert!(progress.take_notes()[0].starts_with("meshing scene 'sphere'"));

    // The asset, from the analytic fields.
    let asset = tmp.path().join("asset");
    let sdf = |p: &[DVec3]| anyhow::Ok(p.iter().map(|&q| Sphere.sdf(q)).collect::<Vec<_>>());
    let mats = |p: &[DVec3], _: &[DVec3]| {
        anyhow::Ok(p.iter().map(|&q| Sphere.material(q)).collect::<Vec<_>>())
    };
    let camera = read_cam_dict(data.join("test/cam_dict_norm.json")).unwrap()[0]
        .1
        .clone();
    export_asset(
        &sdf,
        &mats,
        &Light::flash(20.0),
        Some(&camera),
        &asset,
        &ExportOptions {
            extract: ExtractOptions {
                samples_shortest: 48,
                coarse_resolution: 32,
                ..ExtractOptions::default()
            },
            bake: BakeOptions {
                size: 128,
                dilation_texels: 4,
                chunk_points: 4096,
            },
            unwrap: UnwrapOptions::default(),
            force: false,
        },
    )
    .unwrap();

    // `iron render` of the test split: files, and the comparison with the truth.
    let out = tmp.path().join("render");
    let rendered = render_cameras(
        &RenderOptions {
            source: asset.clone(),
            cameras: data.join("test"),
            out: out.clone(),
            light: RenderLight::Flash,
            downscale: 1,
            force: false,
        },
        &progress,
    )
    .unwrap();
    assert_eq!((rendered.views, rendered.summary.views), (2, 2));
    assert_eq!(progress.counts(), [1, 2, 1]);
    let notes = progress.take_notes();
    assert!(
        notes[0].starts_with("rendering 2 cameras of") && notes[0].contains("reference renderer"),
        "{notes:?}"
    );
    assert!(out.join("image/0.png").is_file());
    for kind in AOV_KINDS {
        assert!(out.join(format!("aov/1_{kind}.exr")).is_file(), "{kind}");
    }
    let lines = rendered.summary.short_lines();
    assert!(
        lines[0].starts_with("PSNR against the images") && lines[1].contains("diffuse albedo PSNR"),
        "{lines:?}"
    );

    // `iron eval` of the asset: metrics.json, the images, and scores near perfect.
    let eval = evaluate(
        &EvalOptions {
            run: asset.clone(),
            data,
            gt_mesh: None,
            split: "test".into(),
        },
        &progress,
    )
    .unwrap();
    assert_eq!(progress.counts(), [1, 2, 1]);
    assert!(progress.take_notes()[0].starts_with("evaluating the asset"));
    assert_eq!(eval.views.len(), 2);
    assert!(eval.metrics_path.is_file());
    let s = &eval.summary.scores;
    assert!(s.psnr.unwrap() > 25.0, "PSNR {:?}", s.psnr);
    assert!(s.mask_iou.unwrap() > 0.9, "IoU {:?}", s.mask_iou);
    assert!(s.roughness_median_abs_error.unwrap() < 0.05);
    assert!(eval.chamfer_l1.unwrap() < 0.01, "{:?}", eval.chamfer_l1);
    assert!(eval.notes.is_empty(), "{:?}", eval.notes);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&eval.metrics_path).unwrap()).unwrap();
    assert_eq!(json["summary"]["psnr"].as_f64(), s.psnr);
    assert_eq!(json["chamfer_l1"].as_f64(), eval.chamfer_l1);
    for f in ["0_side_by_side.png", "1_roughness_side_by_side.png"] {
        assert!(asset.join("eval").join(f).is_file(), "{f}");
    }

    // The report: the evaluation exists, so none is run; the turntable renders the asset.
    let mut evaluated = 0;
    let files = write_report(
        &ReportOptions {
            run: asset.clone(),
            data: None,
            asset: None,
            out: None,
            frames: 2,
            frame_size: 16,
        },
        &progress,
        &mut |_| evaluated += 1,
    )
    .unwrap();
    assert_eq!(evaluated, 0);
    assert_eq!(files.page, asset.join("report.html"));
    assert!(files.turntable.is_file());
    let html = std::fs::read_to_string(&files.page).unwrap();
    assert!(html.contains("Metrics") && html.contains("2 frames of"));
    assert!(progress.take_notes()[0].starts_with("rendering a 2-frame turntable"));
}

#[test]
fn errors_name_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    std::fs::create_dir_all(run.join("stage1")).unwrap();
    let e = format!(
        "{:#}",
        evaluate(
            &EvalOptions {
                run: run.clone(),
                data: tmp.path().to_path_buf(),
                gt_mesh: None,
                split: "val".into(),
            },
            &iron_pipeline::Quiet,
        )
        .unwrap_err()
    );
    assert!(e.contains("no `val` split"), "{e}");
    let e = format!(
        "{:#}",
        write_report(
            &ReportOptions {
                run,
                data: None,
                asset: None,
                out: None,
                frames: 1,
                frame_size: 16,
            },
            &iron_pipeline::Quiet,
            &mut |_| {},
        )
        .unwrap_err()
    );
    assert!(
        e.contains("has no evaluation") && e.contains("iron eval"),
        "{e}"
    );
}
