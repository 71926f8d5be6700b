//! `iron synth`: render a flash-photo dataset with ground truth (`iron_pipeline::synth`).

use std::path::PathBuf;

use anyhow::Result;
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
        }
    }
}

/// Runs `iron synth` and returns the output folder.
pub fn run(a: &SynthArgs) -> Result<PathBuf> {
    let report = synthesize(&a.options(), &Bars::default())?;
    eprintln!("{}", report.summary_line());
    Ok(report.out)
}
