//! `iron demo`: the main job on the built-in scene. For now it synthesizes the built-in
//! dataset with the reference renderer (or reuses it) and reports what it holds;
//! reconstruction joins when the training stages land.

use super::synth::{SynthArgs, is_complete};
use anyhow::Result;
use iron_core::dataset::IronDataset;
use iron_core::geometry::read_mesh;
use iron_core::synth::Layout;
use std::path::PathBuf;

/// Arguments of `iron demo`.
#[derive(clap::Args, Clone, Debug)]
pub struct DemoArgs {
    /// Output folder (re-running into it reuses what is there).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Built-in scene (sphere, blob, frame).
    #[arg(long, default_value = "blob")]
    pub scene: String,
    /// A smaller, faster configuration (fewer, smaller views).
    #[arg(long)]
    pub quick: bool,
}

pub fn run(a: &DemoArgs) -> Result<()> {
    let data = a.out.join("data");
    if is_complete(&data) {
        eprintln!("reusing the dataset in {}", data.display());
    } else {
        let (views, size) = if a.quick { (32, 128) } else { (64, 256) };
        let synth = SynthArgs {
            scene: a.scene.clone(),
            mesh: None,
            diffuse: None,
            specular: None,
            roughness: None,
            cameras: None,
            out: data.clone(),
            train_views: views,
            test_views: 8,
            width: size,
            height: None,
            fov: 40.0,
            distance: 2.5,
            layout: Layout::Sphere,
            light: 20.0,
            supersample: 2,
            force: true,
        };
        super::synth::run(&synth)?;
    }
    let ds = IronDataset::load(&data)?;
    for w in &ds.warnings {
        eprintln!("warning: {w}");
    }
    let gt = read_mesh(&data.join("gt_mesh.ply"))?;
    let first = &ds.train.views[0];
    let coverage = |v: &iron_core::dataset::View| {
        v.mask
            .as_ref()
            .map(|m| m.data.iter().filter(|&&x| x > 0.5).count() as f64 / m.data.len() as f64)
            .unwrap_or(0.0)
    };
    let mean_cov = ds.train.views.iter().map(coverage).sum::<f64>() / ds.train.len() as f64;
    let test = ds.test.as_ref().map(|t| t.len()).unwrap_or(0);
    println!("demo dataset: {}", data.display());
    println!("  scene             {}", a.scene);
    println!(
        "  views             {} train, {test} test, {}x{} px",
        ds.train.len(),
        first.camera.width,
        first.camera.height
    );
    println!(
        "  flash intensity   {}",
        ds.light
            .map(|l| l.to_string())
            .unwrap_or_else(|| "unknown".into())
    );
    println!(
        "  object coverage   {:.1}% of the pixels (mean over train views)",
        100.0 * mean_cov
    );
    println!(
        "  ground truth      gt_mesh.ply: {} vertices, {} triangles, watertight: {}; test/aov/: normal, depth, albedo, specular albedo, roughness maps",
        gt.positions.len(),
        gt.triangles.len(),
        gt.is_watertight()
    );
    println!(
        "  files             train/ test/ (cam_dict_norm.json, image/, mask/), light.txt, gt_materials.json"
    );
    println!("reconstruction (stage 1 and 2 training) is not part of this build yet.");
    Ok(())
}
