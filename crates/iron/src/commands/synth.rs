//! `iron synth`: render a flash-photo dataset with ground truth.

use super::progress::bar;
use anyhow::{Context, Result, bail};
use iron_core::brdf::Material;
use iron_core::dataset::read_cam_dict;
use iron_core::geometry::read_mesh;
use iron_core::synth::{
    CameraRig, GroundTruth, Layout, SynthSettings, scene_by_name, write_camera_split, write_dataset,
};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `iron synth`.
#[derive(clap::Args, Clone, Debug)]
pub struct SynthArgs {
    /// Built-in scene: sphere (constant material), blob (concavities, textured albedo), frame
    /// (thin parts, sharp edges, spatially-varying specular and roughness).
    #[arg(long, default_value = "blob", conflicts_with = "mesh")]
    pub scene: String,
    /// Render this mesh (OBJ or PLY; PLY vertex colours become the diffuse albedo) instead.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Constant linear diffuse albedo `r,g,b` for --mesh (default: the mesh's vertex colours,
    /// else 0.5,0.5,0.5).
    #[arg(long, value_parser = parse_rgb)]
    pub diffuse: Option<[f64; 3]>,
    /// Constant specular albedo for --mesh (grey).
    #[arg(long)]
    pub specular: Option<f64>,
    /// Constant GGX roughness (alpha) for --mesh.
    #[arg(long)]
    pub roughness: Option<f64>,
    /// Render exactly the cameras of DIR/cam_dict_norm.json into OUT/image/ (one split).
    #[arg(long, value_name = "DIR")]
    pub cameras: Option<PathBuf>,
    /// Output dataset folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of training views.
    #[arg(long, default_value_t = 64)]
    pub train_views: usize,
    /// Number of test views.
    #[arg(long, default_value_t = 8)]
    pub test_views: usize,
    /// Image width in pixels.
    #[arg(long, default_value_t = 256)]
    pub width: u32,
    /// Image height in pixels (default: the width).
    #[arg(long)]
    pub height: Option<u32>,
    /// Horizontal field of view in degrees.
    #[arg(long, default_value_t = 40.0)]
    pub fov: f64,
    /// Camera distance from the origin.
    #[arg(long, default_value_t = 2.5)]
    pub distance: f64,
    /// Camera layout: sphere or hemisphere (upper, +y).
    #[arg(long, default_value = "sphere")]
    pub layout: Layout,
    /// Flash intensity (IRON's synthetic data use 20).
    #[arg(long, default_value_t = 20.0)]
    pub light: f64,
    /// Supersampling: N x N rays per pixel for the colour images.
    #[arg(long, default_value_t = 2)]
    pub supersample: u32,
    /// Overwrite a non-empty output folder.
    #[arg(long)]
    pub force: bool,
}

fn parse_rgb(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|e| format!("'{x}' is not a number: {e}"))
        })
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [r, g, b] => Ok([*r, *g, *b]),
        [g] => Ok([*g; 3]),
        _ => Err(format!("expected r,g,b (three numbers), got '{s}'")),
    }
}

fn check_unit(name: &str, v: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        bail!("--{name} {v} is outside [0, 1]");
    }
    Ok(())
}

/// Validates numeric arguments with messages that say what to fix.
fn validate(a: &SynthArgs) -> Result<()> {
    if a.width == 0 || a.height == Some(0) {
        bail!("--width and --height must be positive");
    }
    if !(a.fov > 0.0 && a.fov < 180.0) {
        bail!("--fov {} must be between 0 and 180 degrees", a.fov);
    }
    if a.distance.is_nan() || a.distance <= 1.0 {
        bail!(
            "--distance {} must exceed 1 (cameras outside the unit sphere)",
            a.distance
        );
    }
    if !(a.light > 0.0 && a.light.is_finite()) {
        bail!("--light {} must be a positive intensity", a.light);
    }
    if a.train_views == 0 && a.cameras.is_none() {
        bail!("--train-views must be at least 1");
    }
    if a.supersample == 0 || a.supersample > 16 {
        bail!("--supersample must be between 1 and 16");
    }
    if let Some(d) = a.diffuse {
        d.iter().try_for_each(|&v| check_unit("diffuse", v))?;
    }
    if let Some(s) = a.specular {
        check_unit("specular", s)?;
    }
    if let Some(r) = a.roughness
        && !(r > 0.0 && r <= 4.0)
    {
        bail!("--roughness {r} must be in (0, 4] (GGX alpha)");
    }
    Ok(())
}

/// The ground truth the arguments describe. For `--mesh`: a mesh without materials gets one
/// constant material from the flags (defaults: diffuse 0.5, specular 1, roughness 0.3); a mesh
/// with per-vertex materials (PLY vertex colours) keeps them, `--specular` and `--roughness`
/// override those channels, and `--diffuse` replaces them with a constant material.
fn ground_truth(a: &SynthArgs) -> Result<GroundTruth> {
    let Some(path) = &a.mesh else {
        let scene = scene_by_name(&a.scene)?;
        eprintln!(
            "meshing scene '{}' (marching cubes at {}^3)...",
            scene.name(),
            scene.mesh_resolution()
        );
        return GroundTruth::builtin(scene.as_ref());
    };
    let mut mesh = read_mesh(path)?;
    let source = path.display().to_string();
    let defaults = Material::default();
    let constant = Material {
        diffuse: a.diffuse.unwrap_or([0.5; 3]),
        specular: a.specular.map(|s| [s; 3]).unwrap_or(defaults.specular),
        roughness: a.roughness.unwrap_or(defaults.roughness),
    };
    match mesh.materials.as_mut() {
        Some(mats) if a.diffuse.is_none() => {
            for m in mats.iter_mut() {
                if let Some(s) = a.specular {
                    m.specular = [s; 3];
                }
                if let Some(r) = a.roughness {
                    m.roughness = r;
                }
            }
            GroundTruth::from_mesh(mesh, None, &source)
        }
        _ => GroundTruth::from_mesh(mesh, Some(constant), &source),
    }
}

/// Runs `iron synth` and returns the output folder.
pub fn run(a: &SynthArgs) -> Result<PathBuf> {
    validate(a)?;
    let start = Instant::now();
    let gt = ground_truth(a)?;
    iron_core::synth::generate::prepare_output(&a.out, a.force)?;
    if let Some(dir) = &a.cameras {
        let file = if dir.is_dir() {
            dir.join("cam_dict_norm.json")
        } else {
            dir.clone()
        };
        let cams = read_cam_dict(&file)?;
        let pb = bar(cams.len() as u64, "rendering");
        write_camera_split(&a.out, &gt, &cams, a.light, a.supersample, &|| pb.inc(1))?;
        pb.finish_and_clear();
        eprintln!(
            "rendered {} views of {} in {:.1} s into {}",
            cams.len(),
            file.display(),
            start.elapsed().as_secs_f64(),
            a.out.display()
        );
        return Ok(a.out.clone());
    }
    let settings = SynthSettings {
        rig: CameraRig {
            layout: a.layout,
            distance: a.distance,
            fov_x_deg: a.fov,
            width: a.width,
            height: a.height.unwrap_or(a.width),
        },
        train_views: a.train_views,
        test_views: a.test_views,
        light: a.light,
        samples_per_axis: a.supersample,
    };
    let pb = bar((a.train_views + a.test_views) as u64, "rendering");
    write_dataset(&a.out, &gt, &settings, &|| pb.inc(1))
        .with_context(|| format!("cannot write dataset {}", a.out.display()))?;
    pb.finish_and_clear();
    eprintln!(
        "wrote {} train + {} test views ({}x{}) of {} in {:.1} s into {}",
        a.train_views,
        a.test_views,
        settings.rig.width,
        settings.rig.height,
        gt.source,
        start.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(a.out.clone())
}

/// True when `dir` holds a finished synthetic dataset (its last file is written).
pub fn is_complete(dir: &Path) -> bool {
    dir.join("gt_materials.json").is_file()
}
