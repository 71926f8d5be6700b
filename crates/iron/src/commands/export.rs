//! `iron export`: a trained run (stage 2) to an ASSET folder of files Blender, glTF viewers and
//! Mitsuba open (`iron_pipeline::export`): a watertight principal-axis marching-cubes mesh, UV
//! atlas, baked diffuse albedo / specular albedo / roughness maps, OBJ+MTL, GLB, Mitsuba 3 XML
//! and PLY.

use std::path::PathBuf;

use anyhow::Result;
use iron_pipeline::export::{ExportReport, ExportRunOptions, export_run};

use super::progress::Bars;

/// Arguments of `iron export`.
#[derive(clap::Args, Clone, Debug)]
pub struct ExportArgs {
    /// Run folder with a trained stage 2 (its latest `stage2/ckpt_<iter>.safetensors`).
    pub run: PathBuf,
    /// Output ASSET folder (refused if it exists, unless `--force` and it is one of ours).
    #[arg(long)]
    pub out: PathBuf,
    /// Marching-cubes samples along the object's shortest principal axis.
    #[arg(long, default_value_t = 512)]
    pub resolution: usize,
    /// Texture width and height in texels.
    #[arg(long, default_value_t = 2048)]
    pub texture_size: usize,
    /// Cameras for the Mitsuba sensor: a split folder (e.g. DATA/test) or its
    /// `cam_dict_norm.json`; its first camera is used. Without it, a 512x512 camera at
    /// distance 2.5 on +z looking at the origin.
    #[arg(long)]
    pub cameras: Option<PathBuf>,
    /// Replace an existing ASSET folder written by iron.
    #[arg(long)]
    pub force: bool,
}

/// Runs `iron export`.
pub fn run(a: &ExportArgs) -> Result<()> {
    let report = export_run(
        &ExportRunOptions {
            run: a.run.clone(),
            out: a.out.clone(),
            resolution: a.resolution,
            texture_size: a.texture_size,
            cameras: a.cameras.clone(),
            force: a.force,
        },
        &Bars::default(),
    )?;
    print_report(&report);
    Ok(())
}

/// Prints what `iron export` prints: the asset's figures and timings.
pub fn print_report(report: &ExportReport) {
    let (asset, m) = (&report.asset, &report.asset.manifest);
    println!(
        "asset: {} ({} vertices, {} triangles, {}watertight; grid {:?}; UV packing {:.2}; {}² \
         maps)",
        asset.folder.display(),
        m.vertices,
        m.triangles,
        if m.watertight { "" } else { "NOT " },
        asset.grid_dims,
        m.unwrap.packing_efficiency,
        m.texture_size
    );
    println!(
        "  mesh.obj + mesh.mtl, model.glb, scene.xml, mesh.ply, *_albedo.png/exr, roughness; \
         {:.1} s (extract {:.1}, unwrap {:.1}, bake {:.1}, write {:.1}), peak RSS {:.0} MiB",
        report.seconds,
        asset.seconds[0],
        asset.seconds[1],
        asset.seconds[2],
        asset.seconds[3],
        report.peak_rss_mb
    );
}
