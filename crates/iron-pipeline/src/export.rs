//! What `iron export` does, as [`export_run`]: a trained run (stage 2) to an ASSET folder of
//! files Blender, glTF viewers and Mitsuba open: a watertight principal-axis marching-cubes
//! mesh, UV atlas, baked diffuse albedo / specular albedo / roughness maps, OBJ+MTL, GLB,
//! Mitsuba 3 XML and PLY (`iron_core::export`). [`NetworkFields`] is the bridge from the
//! networks to the host-side field callbacks of `iron_core::export::export_asset`; a network
//! error is returned through them and stops the export.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, ensure};
use candle_core::{DType, Tensor};
use iron_core::DVec3;
use iron_core::brdf::Material;
use iron_core::camera::Camera;
use iron_core::dataset::read_cam_dict;
use iron_core::export::{BakeOptions, ExportOptions, ExtractOptions, export_asset};
use iron_core::limits::{MAX_GRID_RESOLUTION, MAX_TEXTURE_SIZE, check_memory, check_range};
use iron_core::paths::{NamedPath, ensure_disjoint};
use iron_core::render::Light;
use iron_neural::stage2::{LoadedRun, load_run};

use crate::memory::peak_rss_mb;
use crate::progress::Progress;
use crate::render::camera_file;

/// What [`export_run`] exports.
#[derive(Clone, Debug)]
pub struct ExportRunOptions {
    /// Run folder with a trained stage 2 (its latest `stage2/ckpt_<iter>.safetensors`).
    pub run: PathBuf,
    /// Output ASSET folder (refused if it exists, unless `force` and it is one of ours).
    pub out: PathBuf,
    /// Marching-cubes samples along the object's shortest principal axis (at least 16).
    pub resolution: usize,
    /// Texture width and height in texels (at least 64).
    pub texture_size: usize,
    /// Cameras for the Mitsuba sensor: a split folder or its `cam_dict_norm.json`; its first
    /// camera is used. `None`: a 512x512 camera at distance 2.5 on +z looking at the origin.
    pub cameras: Option<PathBuf>,
    /// Replace an existing ASSET folder written by iron.
    pub force: bool,
}

/// What [`export_run`] did.
#[derive(Clone, Debug)]
pub struct ExportReport {
    /// What `iron_core::export::export_asset` reports (folder, manifest, grid, timings).
    pub asset: iron_core::export::ExportReport,
    /// Seconds of the whole export (after the run was loaded).
    pub seconds: f64,
    /// Peak resident memory of the process at the end, MiB.
    pub peak_rss_mb: f64,
}

/// The camera that places the Mitsuba sensor (see [`ExportRunOptions::cameras`]).
fn sensor_camera(cameras: Option<&Path>) -> Result<Camera> {
    Ok(match cameras {
        Some(p) => {
            let file = camera_file(p);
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
    })
}

/// Memory of the mesh extraction per sample of a grid slice (`resolution²`): the slab of field
/// values and the mesh of a surface crossing the grid (an upper estimate).
const BYTES_PER_GRID_SLICE_SAMPLE: u64 = 400;
/// Memory of the bake per texel: the maps, their coverage and chart indices (an upper estimate).
const BYTES_PER_TEXEL: u64 = 64;

/// Exports the run's latest stage-2 checkpoint into `options.out` (module docs); reports
/// `exporting … into …` through `progress`.
pub fn export_run(options: &ExportRunOptions, progress: &dyn Progress) -> Result<ExportReport> {
    check_range("--resolution", options.resolution, 16, MAX_GRID_RESOLUTION)?;
    check_range("--texture-size", options.texture_size, 64, MAX_TEXTURE_SIZE)?;
    let (res, tex) = (options.resolution as u64, options.texture_size as u64);
    check_memory(
        res * res * BYTES_PER_GRID_SLICE_SAMPLE,
        "extracting the mesh",
        "--resolution",
    )?;
    check_memory(
        tex * tex * BYTES_PER_TEXEL,
        "baking the textures",
        "--texture-size",
    )?;
    ensure_disjoint(
        NamedPath::new("--out", &options.out),
        &[NamedPath::new("RUN", &options.run)],
    )?;
    let camera = sensor_camera(options.cameras.as_deref())?;
    let loaded = load_run(&options.run)?;
    for w in &loaded.warnings {
        progress.note(&format!("warning: {w}"));
    }
    let intensity = loaded.model.light_intensity()?;
    progress.note(&format!(
        "exporting {} (stage-2 iteration {}, light {intensity:.4}) into {}",
        loaded.checkpoint.display(),
        loaded.iteration,
        options.out.display()
    ));
    let fields = NetworkFields { run: &loaded };
    let sdf = |p: &[DVec3]| fields.sdf(p);
    let materials = |p: &[DVec3], _n: &[DVec3]| fields.materials(p);
    let export_options = ExportOptions {
        extract: ExtractOptions {
            samples_shortest: options.resolution,
            ..ExtractOptions::default()
        },
        bake: BakeOptions {
            size: options.texture_size,
            ..BakeOptions::default()
        },
        force: options.force,
        ..ExportOptions::default()
    };
    let start = Instant::now();
    let asset = export_asset(
        &sdf,
        &materials,
        &Light::Collocated {
            intensity: [intensity; 3],
        },
        Some(&camera),
        &options.out,
        &export_options,
    )?;
    Ok(ExportReport {
        asset,
        seconds: start.elapsed().as_secs_f64(),
        peak_rss_mb: peak_rss_mb(),
    })
}

/// The trained networks of a run as the host-side batch functions `export_asset` samples
/// (called from several threads): the SDF at points, and the materials at points.
pub struct NetworkFields<'a> {
    /// The loaded run.
    pub run: &'a LoadedRun,
}

impl NetworkFields<'_> {
    /// The SDF at `p` (world units).
    pub fn sdf(&self, p: &[DVec3]) -> Result<Vec<f64>> {
        let pts: Vec<[f32; 3]> = p.iter().map(|v| v.as_vec3().to_array()).collect();
        let values = self
            .run
            .model
            .sdf_values(&pts, pts.len().max(1))
            .context("evaluating the trained SDF network")?;
        Ok(values.into_iter().map(f64::from).collect())
    }

    /// Diffuse albedo, specular albedo and GGX alpha at `p`.
    pub fn materials(&self, p: &[DVec3]) -> Result<Vec<Material>> {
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
