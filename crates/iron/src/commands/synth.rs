//! `iron synth`: render a flash-photo dataset with ground truth (`iron_pipeline::synth`).

use std::path::PathBuf;

use anyhow::Result;
use iron_core::synth::CaptureEffects;
use iron_core::synth::Layout;
use iron_pipeline::synth::{SynthOptions, synthesize};

use super::progress::Bars;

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
    /// Replace --out when it holds a dataset iron made (a folder iron did not make is never
    /// touched).
    #[arg(long)]
    pub force: bool,
    /// What a real capture does to the photos (default: none of it).
    #[command(flatten)]
    pub capture: CaptureArgs,
}

/// The simulated capture's effects (`iron_core::synth::capture`): each off by default.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct CaptureArgs {
    /// Flash position in the camera frame `x,y,z` (OpenCV axes: x right, y down, z forward;
    /// scene units), every view: a phone's LED beside its lens, e.g. 0.04,-0.05,0.
    #[arg(long, value_parser = parse_vec3, value_name = "X,Y,Z")]
    pub light_offset: Option<[f64; 3]>,
    /// The flash's beam: its intensity halves at DEG degrees from the camera's axis
    /// (cos(θ)^k falloff), every view.
    #[arg(long, value_name = "DEG", default_value_t = 0.0)]
    pub flash_cone: f64,
    /// A constant environment of radiance R lights the object besides the flash (a dim room;
    /// the background stays dark), every view.
    #[arg(long, value_name = "R", default_value_t = 0.0)]
    pub ambient: f64,
    /// Per-photo exposure of the training views: gain 2^(STOPS·z), z standard normal.
    #[arg(long, value_name = "STOPS", default_value_t = 0.0)]
    pub exposure_jitter: f64,
    /// Sensor noise on the training views' linear values: read noise SIGMA plus shot noise of
    /// variance SIGMA·value.
    #[arg(long, value_name = "SIGMA", default_value_t = 0.0)]
    pub noise: f64,
    /// Write the training photos as JPEG of this quality (1-100) instead of PNG.
    #[arg(long, value_name = "Q")]
    pub jpeg: Option<u8>,
    /// Errors of the written training cameras `DEG,T`: rotations of |N(0, DEG)| degrees and
    /// shifts of |N(0, T)| scene units; the true cameras go to train/cam_dict_true.json.
    #[arg(long, value_parser = parse_pair, value_name = "DEG,T")]
    pub pose_noise: Option<[f64; 2]>,
    /// Also write a no-flash photo of every view, `image_noflash/` (the room's light alone,
    /// with the view's exposure, JPEG and its own noise), which training subtracts.
    #[arg(long)]
    pub noflash: bool,
    /// Seed of the capture's random draws (exposures, noise, pose errors).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl CaptureArgs {
    /// The library's capture effects.
    pub fn effects(&self) -> CaptureEffects {
        let [pose_noise_deg, pose_noise_t] = self.pose_noise.unwrap_or([0.0; 2]);
        CaptureEffects {
            light_offset: self.light_offset.unwrap_or([0.0; 3]),
            flash_cone_deg: self.flash_cone,
            ambient: self.ambient,
            exposure_jitter: self.exposure_jitter,
            noise: self.noise,
            jpeg: self.jpeg,
            pose_noise_deg,
            pose_noise_t,
            noflash: self.noflash,
            seed: self.seed,
        }
    }
}

fn numbers(s: &str) -> Result<Vec<f64>, String> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|e| format!("'{x}' is not a number: {e}"))
        })
        .collect()
}

fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    match numbers(s)?.as_slice() {
        [x, y, z] => Ok([*x, *y, *z]),
        _ => Err(format!("expected x,y,z (three numbers), got '{s}'")),
    }
}

fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    match numbers(s)?.as_slice() {
        [a, b] => Ok([*a, *b]),
        _ => Err(format!("expected DEG,T (two numbers), got '{s}'")),
    }
}

fn parse_rgb(s: &str) -> Result<[f64; 3], String> {
    match numbers(s)?.as_slice() {
        [r, g, b] => Ok([*r, *g, *b]),
        [g] => Ok([*g; 3]),
        _ => Err(format!("expected r,g,b (three numbers), got '{s}'")),
    }
}

impl SynthArgs {
    /// The library's options.
    pub fn options(&self) -> SynthOptions {
        SynthOptions {
            scene: self.scene.clone(),
            mesh: self.mesh.clone(),
            diffuse: self.diffuse,
            specular: self.specular,
            roughness: self.roughness,
            cameras: self.cameras.clone(),
            out: self.out.clone(),
            train_views: self.train_views,
            test_views: self.test_views,
            width: self.width,
            height: self.height,
            fov: self.fov,
            distance: self.distance,
            layout: self.layout,
            light: self.light,
            supersample: self.supersample,
            force: self.force,
            capture: self.capture.effects(),
        }
    }
}

/// Runs `iron synth` and returns the output folder.
pub fn run(a: &SynthArgs) -> Result<PathBuf> {
    let report = synthesize(&a.options(), &Bars::default())?;
    eprintln!("{}", report.summary_line());
    Ok(report.out)
}
