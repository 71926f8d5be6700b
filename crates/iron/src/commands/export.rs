//! `iron export`: a trained run (stage 2) to an ASSET folder of files Blender, glTF viewers and
//! Mitsuba open: a watertight principal-axis marching-cubes mesh, UV atlas, baked diffuse
//! albedo / specular albedo / roughness maps, OBJ+MTL, GLB, Mitsuba 3 XML and PLY
//! (`iron_core::export`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, ensure};
use candle_core::{DType, Tensor};
use iron_core::DVec3;
use iron_core::brdf::Material;
use iron_core::camera::Camera;
use iron_core::dataset::read_cam_dict;
use iron_core::export::{BakeOptions, ExportOptions, ExtractOptions, export_asset};
use iron_core::render::Light;
use iron_neural::stage2::{LoadedRun, load_run};

use super::bench::peak_rss_mb;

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
    ensure!(
        a.resolution >= 16,
        "--resolution {} is too small (at least 16)",
        a.resolution
    );
    ensure!(
        a.texture_size >= 64,
        "--texture-size {} is too small (at least 64)",
        a.texture_size
    );
    let camera = match &a.cameras {
        Some(p) => {
            let file = if p.is_dir() {
                p.join("cam_dict_norm.json")
            } else {
                p.clone()
            };
            let cams = read_cam_dict(&file)?;
            cams.into_iter()
                .next()
                .map(|(_, c)| c)
                .ok_or_else(|| anyhow!("{} holds no cameras", file.display()))?
        }
        None => Camera::look_at(
            DVec3::new(0.0, 0.0, 2.5),
            DVec3::ZERO,
            DVec3::new(0.0, -1.0, 0.0),
            40.0,
            512,
            512,
        ),
    };
    let loaded = load_run(&a.run)?;
    let intensity = loaded.model.light_intensity()?;
    eprintln!(
        "exporting {} (stage-2 iteration {}, light {intensity:.4}) into {}",
        loaded.checkpoint.display(),
        loaded.iteration,
        a.out.display()
    );
    let fields = NetworkFields { run: &loaded };
    let sdf = |p: &[DVec3]| fields.sdf(p);
    let materials = |p: &[DVec3], _n: &[DVec3]| fields.materials(p);
    let options = ExportOptions {
        extract: ExtractOptions {
            samples_shortest: a.resolution,
            ..ExtractOptions::default()
        },
        bake: BakeOptions {
            size: a.texture_size,
            ..BakeOptions::default()
        },
        force: a.force,
        ..ExportOptions::default()
    };
    let start = Instant::now();
    let report = export_asset(
        &sdf,
        &materials,
        &Light::Collocated {
            intensity: [intensity; 3],
        },
        Some(&camera),
        &a.out,
        &options,
    )?;
    let m = &report.manifest;
    println!(
        "asset: {} ({} vertices, {} triangles, {}watertight; grid {:?}; UV packing {:.2}; {}² maps)",
        report.folder.display(),
        m.vertices,
        m.triangles,
        if m.watertight { "" } else { "NOT " },
        report.grid_dims,
        m.unwrap.packing_efficiency,
        m.texture_size
    );
    println!(
        "  mesh.obj + mesh.mtl, model.glb, scene.xml, mesh.ply, *_albedo.png/exr, roughness; \
         {:.1} s (extract {:.1}, unwrap {:.1}, bake {:.1}, write {:.1}), peak RSS {:.0} MiB",
        start.elapsed().as_secs_f64(),
        report.seconds[0],
        report.seconds[1],
        report.seconds[2],
        report.seconds[3],
        peak_rss_mb()
    );
    Ok(())
}

/// The trained networks as the host-side batch functions `export_asset` samples (called from
/// several threads); a network error is returned through them and stops the export.
struct NetworkFields<'a> {
    run: &'a LoadedRun,
}

impl NetworkFields<'_> {
    fn sdf(&self, p: &[DVec3]) -> Result<Vec<f64>> {
        let pts: Vec<[f32; 3]> = p.iter().map(|v| v.as_vec3().to_array()).collect();
        let values = self
            .run
            .model
            .sdf_values(&pts, pts.len().max(1))
            .context("evaluating the trained SDF network")?;
        Ok(values.into_iter().map(f64::from).collect())
    }

    fn materials(&self, p: &[DVec3]) -> Result<Vec<Material>> {
        self.try_materials(p)
            .context("evaluating the trained material networks")
    }

    fn try_materials(&self, p: &[DVec3]) -> Result<Vec<Material>> {
        if p.is_empty() {
            return Ok(Vec::new());
        }
        let flat: Vec<f32> = p.iter().flat_map(|v| v.as_vec3().to_array()).collect();
        let light = self.run.model.light.intensity();
        let x = Tensor::from_vec(flat, (p.len(), 3), light.device())?.to_dtype(light.dtype())?;
        let params = self.run.model.params()?;
        let m = self.run.model.materials(&params, &x)?;
        let (albedo, specular, alpha) = (m.albedo, m.specular_albedo, m.roughness);
        let host = |t: &Tensor| -> Result<Vec<f32>> {
            Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
        };
        let (albedo, specular, alpha) = (host(&albedo)?, host(&specular)?, host(&alpha)?);
        ensure!(
            albedo.len() == 3 * p.len() && specular.len() == 3 * p.len() && alpha.len() == p.len(),
            "material networks returned unexpected shapes"
        );
        Ok((0..p.len())
            .map(|i| Material {
                diffuse: std::array::from_fn(|c| albedo[3 * i + c] as f64),
                specular: std::array::from_fn(|c| specular[3 * i + c] as f64),
                roughness: alpha[i] as f64,
            })
            .collect())
    }
}
