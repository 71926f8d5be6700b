//! Peak memory and time of an export at the defaults (512 samples along the shortest axis,
//! 2048² textures) on the `blob` scene. A measurement, not a check of behaviour (that is in
//! `export_pipeline.rs`), and slow on 2 cores, so it only runs on request:
//! `cargo test --release -p iron-core --test export_memory -- --ignored --nocapture`.

use iron_core::DVec3;
use iron_core::brdf::Material;
use iron_core::camera::Camera;
use iron_core::export::{ExportOptions, export_asset};
use iron_core::render::Light;
use iron_core::synth::scenes::{Blob, SyntheticScene};

fn vm_hwm_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    let kib: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kib / 1024.0
}

#[test]
#[ignore = "measurement at full resolution (about a minute on 2 cores); run with --ignored"]
fn peak_memory_of_a_default_export() {
    let scene = Blob;
    let sdf = |p: &[DVec3]| anyhow::Ok(p.iter().map(|&q| scene.sdf(q)).collect::<Vec<f64>>());
    let mats = |p: &[DVec3], _: &[DVec3]| {
        anyhow::Ok(
            p.iter()
                .map(|&q| scene.material(q))
                .collect::<Vec<Material>>(),
        )
    };
    let dir = tempfile::tempdir().unwrap();
    let camera = Camera::look_at(
        DVec3::new(0.0, 0.5, 3.0),
        DVec3::ZERO,
        DVec3::Y,
        40.0,
        512,
        512,
    );
    let t = std::time::Instant::now();
    let report = export_asset(
        &sdf,
        &mats,
        &Light::flash(20.0),
        Some(&camera),
        &dir.path().join("asset"),
        &ExportOptions::default(),
    )
    .unwrap();
    println!(
        "default export of blob: grid {:?}, {} vertices, {} triangles, {} charts, packing {:.3}, \
         stages {:?} s, total {:.1} s, peak RSS {:.0} MiB",
        report.grid_dims,
        report.manifest.vertices,
        report.manifest.triangles,
        report.manifest.unwrap.charts,
        report.manifest.unwrap.packing_efficiency,
        report.seconds,
        t.elapsed().as_secs_f64(),
        vm_hwm_mib()
    );
    for f in std::fs::read_dir(dir.path().join("asset")).unwrap() {
        let f = f.unwrap();
        println!(
            "  {} {} bytes",
            f.file_name().to_string_lossy(),
            f.metadata().unwrap().len()
        );
    }
    assert!(report.manifest.watertight);
}
