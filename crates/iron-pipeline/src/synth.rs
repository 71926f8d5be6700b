//! What `iron synth` does, as [`synthesize`]: a flash-photo dataset with ground truth
//! (`iron_core::synth`) of a built-in scene or of a mesh with materials from the options, or
//! the renders of given cameras as one split. The options are checked with messages that name
//! the command's flags.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use iron_core::brdf::Material;
use iron_core::dataset::read_cam_dict;
use iron_core::geometry::read_mesh;
use iron_core::paths::{Made, NamedPath, ensure_disjoint, prepare_output_folder};
use iron_core::synth::{
    CameraRig, CaptureEffects, GroundTruth, Layout, SynthSettings, scene_by_name,
    write_camera_split, write_dataset,
};

use crate::progress::Progress;
use crate::render::camera_file;

/// What [`synthesize`] renders.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    /// Built-in scene (`sphere`, `blob`, `frame`), unless `mesh` is given.
    pub scene: String,
    /// Render this mesh (OBJ or PLY; PLY vertex colours become the diffuse albedo) instead.
    pub mesh: Option<PathBuf>,
    /// Constant linear diffuse albedo for `mesh` (default: the mesh's vertex colours, else
    /// 0.5 grey).
    pub diffuse: Option<[f64; 3]>,
    /// Constant specular albedo for `mesh` (grey).
    pub specular: Option<f64>,
    /// Constant GGX roughness (alpha) for `mesh`.
    pub roughness: Option<f64>,
    /// Render exactly the cameras of this split folder (or camera file) into `out/image/`.
    pub cameras: Option<PathBuf>,
    /// Output dataset folder.
    pub out: PathBuf,
    /// Number of training views.
    pub train_views: usize,
    /// Number of test views.
    pub test_views: usize,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels (`None`: the width).
    pub height: Option<u32>,
    /// Horizontal field of view in degrees.
    pub fov: f64,
    /// Camera distance from the origin.
    pub distance: f64,
    /// Camera layout.
    pub layout: Layout,
    /// Flash intensity.
    pub light: f64,
    /// Supersampling: N x N rays per pixel for the colour images.
    pub supersample: u32,
    /// Replace the output folder when it holds a dataset iron made (never another folder).
    pub force: bool,
    /// What the simulated capture does to the photos (default: IRON's ideal capture).
    pub capture: CaptureEffects,
}

/// What [`synthesize`] wrote.
#[derive(Clone, Debug)]
pub struct SynthReport {
    /// The output folder.
    pub out: PathBuf,
    /// A whole dataset or the renders of given cameras.
    pub written: Written,
    /// Seconds from the start (meshing included).
    pub seconds: f64,
}

/// What a [`SynthReport`] holds.
#[derive(Clone, Debug)]
pub enum Written {
    /// A dataset: `train` and `test` views of `width` x `height` pixels of `source`.
    Dataset {
        /// Training views.
        train: usize,
        /// Test views.
        test: usize,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
        /// What was rendered (the scene's name or the mesh file).
        source: String,
    },
    /// `views` cameras of the camera file `cameras`, as one split.
    Cameras {
        /// Cameras rendered.
        views: usize,
        /// The camera file.
        cameras: PathBuf,
    },
}

impl SynthReport {
    /// The line `iron synth` prints when it is done.
    pub fn summary_line(&self) -> String {
        match &self.written {
            Written::Cameras { views, cameras } => format!(
                "rendered {views} views of {} in {:.1} s into {}",
                cameras.display(),
                self.seconds,
                self.out.display()
            ),
            Written::Dataset {
                train,
                test,
                width,
                height,
                source,
            } => format!(
                "wrote {train} train + {test} test views ({width}x{height}) of {source} in {:.1} s \
                 into {}",
                self.seconds,
                self.out.display()
            ),
        }
    }
}

fn check_unit(name: &str, v: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&v) {
        bail!("--{name} {v} is outside [0, 1]");
    }
    Ok(())
}

/// Validates numeric options with messages that say what to fix.
/// Most views of one split `iron synth` writes.
pub const MAX_VIEWS: usize = 10_000;
/// Memory a synthesized view holds per pixel until its files are written (colour and the test
/// views' AOVs as f32, masks, the linear copy): an upper estimate.
const BYTES_PER_RENDERED_PIXEL: u64 = 96;

fn validate(a: &SynthOptions) -> Result<()> {
    iron_core::limits::check_image_size(
        u64::from(a.width),
        u64::from(a.height.unwrap_or(a.width)),
        "--width/--height",
    )?;
    for (option, n) in [
        ("--train-views", a.train_views),
        ("--test-views", a.test_views),
    ] {
        iron_core::limits::check_range(option, n, 0, MAX_VIEWS)?;
    }
    // A split is rendered one view per thread at a time, each held until its files are
    // written: colour, AOVs, supersampling.
    let pixels = u64::from(a.width) * u64::from(a.height.unwrap_or(a.width));
    let views = (a.train_views + a.test_views)
        .clamp(1, iron_core::synth::generate::views_in_flight()) as u64;
    iron_core::limits::check_memory(
        views * pixels * BYTES_PER_RENDERED_PIXEL,
        "rendering the dataset",
        "--width or the number of views",
    )?;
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
    validate_capture(a)
}

/// Bounds of the simulated capture's effects: beyond them a capture is not a flash capture any
/// more (a flash half a scene unit from the lens, exposures 4x apart, noise above the signal).
fn validate_capture(a: &SynthOptions) -> Result<()> {
    let c = &a.capture;
    if a.cameras.is_some() && !c.is_ideal() {
        bail!(
            "--cameras renders given cameras as they are: the capture effects (--light-offset, \
             --flash-cone, --ambient, --exposure-jitter, --noise, --jpeg, --pose-noise) apply \
             to a whole dataset only"
        );
    }
    if !c
        .light_offset
        .iter()
        .all(|v| v.is_finite() && v.abs() <= 0.5)
    {
        bail!(
            "--light-offset {:?}: each component must be within ±0.5 scene units (the object's \
             bound has radius 1; a phone's flash sits about 0.01-0.05 from the lens)",
            c.light_offset
        );
    }
    for (option, v, max) in [
        ("--flash-cone", c.flash_cone_deg, 89.0),
        ("--ambient", c.ambient, 100.0),
        ("--exposure-jitter", c.exposure_jitter, 2.0),
        ("--noise", c.noise, 0.5),
        ("--pose-noise (degrees)", c.pose_noise_deg, 10.0),
        ("--pose-noise (translation)", c.pose_noise_t, 0.5),
    ] {
        if !(v.is_finite() && (0.0..=max).contains(&v)) {
            bail!("{option} {v} must be between 0 and {max}");
        }
    }
    if let Some(q) = c.jpeg
        && !(1..=100).contains(&q)
    {
        bail!("--jpeg {q} must be a quality between 1 and 100");
    }
    Ok(())
}

/// The ground truth the options describe. For `mesh`: a mesh without materials gets one
/// constant material from the options (defaults: diffuse 0.5, specular 1, roughness 0.3); a
/// mesh with per-vertex materials (PLY vertex colours) keeps them, `specular` and `roughness`
/// override those channels, and `diffuse` replaces them with a constant material.
fn ground_truth(a: &SynthOptions, progress: &dyn Progress) -> Result<GroundTruth> {
    let Some(path) = &a.mesh else {
        let scene = scene_by_name(&a.scene)?;
        progress.note(&format!(
            "meshing scene '{}' (marching cubes at {}^3)...",
            scene.name(),
            scene.mesh_resolution()
        ));
        return GroundTruth::builtin(scene.as_ref());
    };
    let mut mesh = read_mesh(path)?;
    let source = path.display().to_string();
    let defaults = Material::default();
    let constant = Material {
        diffuse: a.diffuse.unwrap_or([0.5; 3]),
        specular: a.specular.map_or(defaults.specular, |s| [s; 3]),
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

/// Renders the dataset (or the camera split) the options describe (module docs); one step per
/// view through `progress`.
pub fn synthesize(a: &SynthOptions, progress: &dyn Progress) -> Result<SynthReport> {
    validate(a)?;
    let start = Instant::now();
    let gt = ground_truth(a, progress)?;
    let mut inputs = Vec::new();
    if let Some(m) = &a.mesh {
        inputs.push(NamedPath::new("--mesh", m));
    }
    if let Some(c) = &a.cameras {
        inputs.push(NamedPath::new("--cameras", c));
    }
    ensure_disjoint(NamedPath::new("--out", &a.out), &inputs)?;
    prepare_output_folder(&a.out, Made::Dataset, a.force)?;
    let tick = || progress.advance();
    if let Some(dir) = &a.cameras {
        let file = camera_file(dir);
        let cams = read_cam_dict(&file)?;
        progress.start("rendering", cams.len());
        write_camera_split(&a.out, &gt, &cams, a.light, a.supersample, &tick)?;
        progress.finish();
        return Ok(SynthReport {
            out: a.out.clone(),
            written: Written::Cameras {
                views: cams.len(),
                cameras: file,
            },
            seconds: start.elapsed().as_secs_f64(),
        });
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
        capture: a.capture,
    };
    progress.start("rendering", a.train_views + a.test_views);
    write_dataset(&a.out, &gt, &settings, &tick)
        .with_context(|| format!("cannot write dataset {}", a.out.display()))?;
    progress.finish();
    Ok(SynthReport {
        out: a.out.clone(),
        written: Written::Dataset {
            train: a.train_views,
            test: a.test_views,
            width: settings.rig.width,
            height: settings.rig.height,
            source: gt.source,
        },
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// True when `dir` holds a finished synthetic dataset (its last file is written).
pub fn is_complete(dir: &Path) -> bool {
    dir.join("gt_materials.json").is_file()
}
