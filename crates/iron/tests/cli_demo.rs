//! `iron demo --quick` end to end at a tiny size: every step's files, the summary, a resumed
//! re-run that reuses everything, and metrics that beat the untrained starting point.

use iron_core::geometry::{chamfer_l1, icosphere, read_mesh};

mod common;
use common::iron;

#[test]
fn quick_demo_runs_the_whole_pipeline_and_beats_the_initial_sphere() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let args = [
        "demo",
        "--quick",
        "--out",
        out.to_str().unwrap(),
        "--width",
        "48",
        "--set",
        "stage1.train.iterations=200",
        "--set",
        "stage1.train.schedule.end=200",
        "--set",
        "stage1.renderer.anneal_end=100",
        "--set",
        "stage1.output.mesh_resolution=48",
        "--set",
        "stage2.train.iterations=30",
        "--set",
        "stage2.train.patch_size=32",
        "--set",
        "stage2.train.sdf_warmup=10",
        "--set",
        "stage2.output.mesh_resolution=48",
    ];
    let o = iron(&args);
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for f in [
        "data/train/cam_dict_norm.json",
        "data/gt_mesh.ply",
        "run/mesh.ply",
        "run/stage2/mesh.ply",
        "run/eval/metrics.json",
        "run/eval/0_side_by_side.png",
        "asset/model.glb",
        "asset/mesh.obj",
        "asset/scene.xml",
        "report.html",
        "turntable.png",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    for row in [
        "Chamfer L1",
        "test PSNR",
        "diffuse albedo PSNR",
        "roughness",
    ] {
        assert!(stdout.contains(row), "summary lacks {row}:\n{stdout}");
    }
    // Better than the untrained network: the geometric initialization is a sphere of radius 0.5.
    let gt = read_mesh(&out.join("data/gt_mesh.ply")).unwrap();
    let initial = chamfer_l1(&icosphere(0.5, 4), &gt).unwrap().chamfer_l1;
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run/eval/metrics.json")).unwrap())
            .unwrap();
    let trained = m["chamfer_l1"].as_f64().unwrap();
    assert!(
        trained < 0.7 * initial,
        "Chamfer: initial sphere {initial}, trained {trained}"
    );
    let psnr = m["summary"]["psnr"].as_f64().unwrap();
    assert!(psnr > 15.0, "test PSNR {psnr}");

    check_report(
        &std::fs::read_to_string(out.join("report.html")).unwrap(),
        8,
    );

    // `iron report` on its own: a run without an evaluation is refused with the command that
    // makes one; an evaluated run gets its page, the turntable from the networks.
    let run = out.join("run");
    let bare = tmp.path().join("bare_run");
    std::fs::create_dir_all(&bare).unwrap();
    let stderr = common::fails(&iron(&["report", bare.to_str().unwrap()]));
    assert!(stderr.contains("iron eval"), "{stderr}");
    let page = tmp.path().join("alone/page.html");
    common::ok(&iron(&[
        "report",
        run.to_str().unwrap(),
        "--out",
        page.to_str().unwrap(),
        "--frames",
        "2",
        "--frame-size",
        "32",
    ]));
    let html = std::fs::read_to_string(&page).unwrap();
    check_report(&html, 2);
    assert!(
        html.contains("stage-2 iteration"),
        "turntable of the networks"
    );

    // Re-running reuses every step.
    let o = iron(&args);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    for step in [
        "reusing the dataset",
        "reusing the trained run",
        "reusing the asset",
    ] {
        assert!(stderr.contains(step), "{step}:\n{stderr}");
    }
}

/// The page is self-contained and has every section: inlined images (5 per test view and the
/// turntable), inline SVG charts, the metrics and the config; nothing is fetched.
fn check_report(html: &str, frames: usize) {
    assert!(html.starts_with("<!DOCTYPE html>"));
    let images = html.matches("src=\"data:image/png;base64,").count();
    assert_eq!(
        images,
        8 * 5 + 1,
        "8 views x (image, normals, 3 materials) + turntable"
    );
    assert!(
        html.matches("<svg").count() >= 4,
        "loss and PSNR charts of both stages"
    );
    for section in [
        "Metrics",
        "Chamfer L1",
        "Test views",
        "Training curves",
        "stage 1 (NeuS): loss",
        "stage 2 (PBR): PSNR",
        "Turntable",
        "Config",
        "[stage1.sdf]",
    ] {
        assert!(html.contains(section), "report lacks `{section}`");
    }
    assert!(html.contains(&format!("{frames} frames of")));
    for external in ["src=\"http", "href=\"http", "<script", "<link", "url("] {
        assert!(
            !html.contains(external),
            "report fetches something: `{external}`"
        );
    }
}
