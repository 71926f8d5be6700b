//! The dataset generator behind `iron synth`: ground-truth meshes of the built-in scenes and
//! flash-photo datasets rendered from them with the reference renderer.

use super::cameras::CameraRig;
use super::capture::CaptureEffects;
use super::scenes::SyntheticScene;
use crate::brdf::Material;
use crate::camera::Camera;
use crate::dataset::{ImageFileFormat, SplitWriter, WriteOptions, write_cam_dict, write_light};
use crate::geometry::TriMesh;
use crate::geometry::components::largest_component;
use crate::geometry::marching_cubes::{marching_cubes, sample_grid};
use crate::geometry::ply::write_ply;
use crate::image::{ExrPrecision, Image, write_exr};
use crate::render::{MaterialSource, RenderSettings, Rendering, Scene};
use anyhow::{Context, Result, bail};
use glam::DVec3;
use rayon::prelude::*;
use std::path::Path;

/// Step of the central differences that give ground-truth normals from an SDF.
const NORMAL_STEP: f64 = 1e-5;

/// The ground-truth mesh of a built-in scene: marching cubes of its SDF over [-1, 1]^3 at the
/// scene's resolution, largest component, normals from the SDF gradient, per-vertex materials.
pub fn scene_mesh(scene: &dyn SyntheticScene) -> Result<TriMesh> {
    let res = scene.mesh_resolution();
    let grid = sample_grid(|p| scene.sdf(p), DVec3::splat(-1.0), DVec3::splat(1.0), res);
    let mesh = largest_component(&marching_cubes(&grid, 0.0));
    if mesh.triangles.is_empty() {
        bail!(
            "scene '{}' produced an empty mesh at resolution {res}",
            scene.name()
        );
    }
    let normals: Vec<DVec3> = mesh
        .positions
        .par_iter()
        .map(|&p| {
            let d = |e: DVec3| scene.sdf(p + e * NORMAL_STEP) - scene.sdf(p - e * NORMAL_STEP);
            DVec3::new(d(DVec3::X), d(DVec3::Y), d(DVec3::Z)).normalize_or(DVec3::Y)
        })
        .collect();
    let materials = mesh
        .positions
        .par_iter()
        .map(|&p| scene.material(p))
        .collect();
    Ok(TriMesh {
        normals: Some(normals),
        materials: Some(materials),
        ..mesh
    })
}

/// What a synthetic dataset is rendered from.
pub struct GroundTruth {
    /// The renderable mesh with its materials.
    pub scene: Scene,
    /// The materials, as given (for `gt_materials.json`).
    pub materials: MaterialSource,
    /// Where the ground truth came from (`builtin:blob`, a mesh path, ...).
    pub source: String,
    /// Human-readable description.
    pub description: String,
}

impl GroundTruth {
    /// Ground truth of a built-in scene (per-vertex materials on its marching-cubes mesh).
    pub fn builtin(scene: &dyn SyntheticScene) -> Result<Self> {
        let mesh = scene_mesh(scene)?;
        Ok(Self {
            scene: Scene::new(mesh, MaterialSource::PerVertex)?,
            materials: MaterialSource::PerVertex,
            source: format!("builtin:{}", scene.name()),
            description: scene.description().to_owned(),
        })
    }

    /// Ground truth from a user mesh: its per-vertex materials when it has them and no
    /// constant material is forced, else `constant`.
    pub fn from_mesh(mesh: TriMesh, constant: Option<Material>, source: &str) -> Result<Self> {
        let materials = match (constant, &mesh.materials) {
            (Some(m), _) => MaterialSource::Constant(m),
            (None, Some(_)) => MaterialSource::PerVertex,
            (None, None) => MaterialSource::Constant(Material::default()),
        };
        let description = match &materials {
            MaterialSource::Constant(m) => format!("mesh {source} with constant material {m:?}"),
            _ => format!("mesh {source} with its per-vertex materials"),
        };
        Ok(Self {
            scene: Scene::new(mesh, materials.clone())?,
            materials,
            source: source.to_owned(),
            description,
        })
    }
}

/// Settings of a synthetic dataset.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SynthSettings {
    pub rig: CameraRig,
    pub train_views: usize,
    pub test_views: usize,
    /// Flash intensity (`light.txt`).
    pub light: f64,
    /// Supersampling per axis of the colour images (AOVs use the pixel centre).
    pub samples_per_axis: u32,
    /// What the simulated capture does to the photos ([`super::capture`]); not written to
    /// `gt_materials.json` for the ideal capture.
    #[serde(skip_serializing_if = "CaptureEffects::is_ideal")]
    pub capture: CaptureEffects,
}

/// The true training cameras of a capture with pose noise, next to the written
/// `cam_dict_norm.json` ([`super::capture`]).
pub const TRUE_CAM_DICT: &str = "cam_dict_true.json";
/// The true exposure gains and flash offset of a simulated capture, in the training split.
pub const CAPTURE_TRUTH: &str = "capture_truth.json";

/// Renders a set of cameras with the collocated flash; calls `progress` after each view.
pub fn render_views(
    gt: &GroundTruth,
    cameras: &[(String, Camera)],
    light: f64,
    samples_per_axis: u32,
    progress: &(dyn Fn() + Sync),
) -> Vec<Rendering> {
    let ideal = CaptureEffects::default();
    render_captured(gt, cameras, (light, samples_per_axis), &ideal, progress)
}

/// Renders a set of cameras with the flash of `capture` (its light offset); calls `progress`
/// after each view.
fn render_captured(
    gt: &GroundTruth,
    cameras: &[(String, Camera)],
    (light, samples_per_axis): (f64, u32),
    capture: &CaptureEffects,
    progress: &(dyn Fn() + Sync),
) -> Vec<Rendering> {
    let settings = RenderSettings {
        samples_per_axis,
        ambient: capture.ambient,
        ..RenderSettings::default()
    };
    cameras
        .iter()
        .map(|(_, c)| {
            let r = gt.scene.render(c, &capture.flash(c, light), &settings);
            progress();
            r
        })
        .collect()
}

/// How many views the dataset generator holds in memory at once: one per thread.
pub fn views_in_flight() -> usize {
    rayon::current_num_threads().max(1)
}

/// How a split is rendered: flash intensity and supersampling, the simulated capture, and
/// whether it is the training split (the one the capture's sensor effects and pose errors
/// apply to).
#[derive(Clone, Copy)]
struct SplitRender<'a> {
    light: f64,
    samples_per_axis: u32,
    capture: &'a CaptureEffects,
    training: bool,
}

/// Renders `cameras` into the split folder `dir` (images, masks, cameras; the ground-truth AOVs
/// too when `aovs`), as many views at a time as there are threads: memory holds a few views'
/// renderings whatever the number and size of the views. The camera dictionary is written last,
/// so that a split whose rendering was interrupted is not a valid split. A training split of a
/// simulated capture gets its sensor effects, JPEG and written cameras ([`super::capture`]),
/// with the truth in `cam_dict_true.json` and `capture_truth.json`.
fn render_split(
    dir: &Path,
    gt: &GroundTruth,
    cameras: &[(String, Camera)],
    how: SplitRender<'_>,
    options: &WriteOptions,
    aovs: bool,
    progress: &(dyn Fn() + Sync),
) -> Result<()> {
    let capture = how.capture;
    let sensor = how.training && !capture.is_ideal();
    let written: Vec<(String, Camera)> = cameras
        .iter()
        .enumerate()
        .map(|(k, (name, c))| {
            let c = if sensor {
                capture.written_camera(c, k)
            } else {
                c.clone()
            };
            (name.clone(), c)
        })
        .collect();
    let mut options = *options;
    if let (true, Some(q)) = (sensor, capture.jpeg) {
        options.image = ImageFileFormat::Jpeg(q);
    }
    options.noflash = capture.noflash;
    let writer = SplitWriter::plan(dir, &written, true, &options)?;
    writer.create()?;
    let group = views_in_flight();
    for (g, cams) in cameras.chunks(group).enumerate() {
        let mut renders = render_captured(
            gt,
            cams,
            (how.light, how.samples_per_axis),
            capture,
            progress,
        );
        if sensor {
            for (i, r) in renders.iter_mut().enumerate() {
                capture.expose(&mut r.color, g * group + i);
            }
        }
        renders.par_iter().enumerate().try_for_each(|(i, r)| {
            writer.write_view(g * group + i, &r.color, Some(&r.aovs.mask))
        })?;
        if capture.noflash {
            // The same views with the flash off: the room's light alone.
            let dark = render_captured(gt, cams, (0.0, how.samples_per_axis), capture, &|| {});
            dark.into_par_iter()
                .enumerate()
                .try_for_each(|(i, mut r)| {
                    if sensor {
                        capture.expose_noflash(&mut r.color, g * group + i);
                    }
                    writer.write_noflash(g * group + i, &r.color)
                })?;
        }
        if aovs {
            write_aovs(dir, cams, &renders)?;
        }
    }
    if sensor {
        write_capture_truth(dir, cameras, capture)?;
    }
    writer.finish()
}

/// Writes the truth of a simulated capture's training split: `cam_dict_true.json` (the true
/// cameras, when the written ones have pose errors) and `capture_truth.json` (the flash offset
/// and each view's exposure gain).
fn write_capture_truth(
    dir: &Path,
    cameras: &[(String, Camera)],
    capture: &CaptureEffects,
) -> Result<()> {
    if capture.has_pose_noise() {
        write_cam_dict(
            dir.join(TRUE_CAM_DICT),
            cameras.iter().map(|(k, c)| (k.as_str(), c)),
        )?;
    }
    let gains: serde_json::Map<String, serde_json::Value> = cameras
        .iter()
        .enumerate()
        .map(|(k, (name, _))| (name.clone(), capture.exposure(k).into()))
        .collect();
    let json = serde_json::json!({
        "capture": capture,
        "exposure_gain": gains,
    });
    let path = dir.join(CAPTURE_TRUTH);
    std::fs::write(&path, serde_json::to_string_pretty(&json)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Writes the per-view ground-truth AOVs of a split as linear EXR files `aov/<stem>_<aov>.exr`.
pub fn write_aovs(dir: &Path, cameras: &[(String, Camera)], renders: &[Rendering]) -> Result<()> {
    let aov_dir = dir.join("aov");
    std::fs::create_dir_all(&aov_dir)
        .with_context(|| format!("cannot create {}", aov_dir.display()))?;
    cameras
        .par_iter()
        .zip(renders)
        .try_for_each(|((name, _), r)| {
            let stem = name.trim_end_matches(".png");
            let a = &r.aovs;
            let maps: [(&str, &Image); 8] = [
                ("mask", &a.mask),
                ("depth", &a.depth),
                ("normal", &a.normal),
                ("diffuse_albedo", &a.diffuse_albedo),
                ("specular_albedo", &a.specular_albedo),
                ("roughness", &a.roughness),
                ("diffuse", &a.diffuse),
                ("specular", &a.specular),
            ];
            for (aov, img) in maps {
                write_exr(
                    aov_dir.join(format!("{stem}_{aov}.exr")),
                    img,
                    ExrPrecision::F32,
                )?;
            }
            Ok(())
        })
}

fn named(cameras: Vec<Camera>) -> Vec<(String, Camera)> {
    cameras
        .into_iter()
        .enumerate()
        .map(|(i, c)| (format!("{i}.png"), c))
        .collect()
}

/// Writes a complete IRON dataset: `train/` and `test/` splits (images, masks, cameras),
/// linear EXR copies and ground-truth AOVs of the test views, `light.txt`, `gt_mesh.ply`
/// (with per-vertex materials when the ground truth has them) and `gt_materials.json`.
pub fn write_dataset(
    out: &Path,
    gt: &GroundTruth,
    settings: &SynthSettings,
    progress: &(dyn Fn() + Sync),
) -> Result<()> {
    let train = named(settings.rig.cameras(settings.train_views, 0.0));
    let test = named(settings.rig.cameras(settings.test_views, 0.5));
    let how = SplitRender {
        light: settings.light,
        samples_per_axis: settings.samples_per_axis,
        capture: &settings.capture,
        training: true,
    };
    render_split(
        &out.join("train"),
        gt,
        &train,
        how,
        &WriteOptions::default(),
        false,
        progress,
    )?;
    let test_options = WriteOptions {
        linear_copy: Some(ExrPrecision::F32),
        ..WriteOptions::default()
    };
    let test_how = SplitRender {
        training: false,
        ..how
    };
    render_split(
        &out.join("test"),
        gt,
        &test,
        test_how,
        &test_options,
        true,
        progress,
    )?;
    write_light(out, settings.light)?;
    let mut mesh = gt.scene.mesh().clone();
    if let MaterialSource::Constant(m) = &gt.materials {
        mesh.materials = Some(vec![*m; mesh.positions.len()]);
    }
    write_ply(&out.join("gt_mesh.ply"), &mesh)?;
    write_gt_json(out, gt, settings)
}

fn write_gt_json(out: &Path, gt: &GroundTruth, settings: &SynthSettings) -> Result<()> {
    let materials = match &gt.materials {
        MaterialSource::Constant(m) => serde_json::json!({ "type": "constant", "value": m }),
        MaterialSource::PerVertex => {
            serde_json::json!({ "type": "per_vertex", "file": "gt_mesh.ply" })
        }
        MaterialSource::Textured(_) => serde_json::json!({ "type": "textured" }),
    };
    let json = serde_json::json!({
        "source": gt.source,
        "description": gt.description,
        "bsdf": "mitsuba 0.6 roughplastic (iron)",
        "distribution": "ggx",
        "int_ior": 1.49,
        "ext_ior": 1.000277,
        "nonlinear": false,
        "diffuse_convention": "iron",
        "materials": materials,
        "light_intensity": settings.light,
        "light": "point light at each camera centre (collocated flash); no environment",
        "png_encoding": "uint8(clip(linear^(1/2.2)) * 255 + 0.5)",
        "aovs": "test/aov/<view>_<aov>.exr: mask, depth (camera z), normal (world, unit), diffuse_albedo, specular_albedo, roughness (GGX alpha), diffuse, specular (linear radiance); from the pixel-centre ray",
        "settings": settings,
    });
    let path = out.join("gt_materials.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Renders exactly the cameras of `cameras` into `out/image/` and `out/mask/` with
/// `out/cam_dict_norm.json` (and `out/light.txt`).
pub fn write_camera_split(
    out: &Path,
    gt: &GroundTruth,
    cameras: &[(String, Camera)],
    light: f64,
    samples_per_axis: u32,
    progress: &(dyn Fn() + Sync),
) -> Result<()> {
    let ideal = CaptureEffects::default();
    let how = SplitRender {
        light,
        samples_per_axis,
        capture: &ideal,
        training: false,
    };
    render_split(
        out,
        gt,
        cameras,
        how,
        &WriteOptions::default(),
        false,
        progress,
    )?;
    write_light(out, light)
}
