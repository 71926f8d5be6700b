//! `iron render`: render cameras with a trained stage-2 model or an exported asset
//! (`iron_pipeline::render`): gamma-encoded PNG images and linear EXR AOVs, under the learned
//! flash or a point light with shadows (relighting).

use std::path::PathBuf;

use anyhow::{Context, Result, bail, ensure};
use iron_core::DVec3;
use iron_neural::stage2::RenderLight;
use iron_pipeline::render::{AOV_KINDS, RenderOptions, render_cameras};

use super::progress::Bars;

/// Arguments of `iron render`.
#[derive(clap::Args, Clone, Debug)]
pub struct RenderArgs {
    /// Run folder with a trained stage 2 (its latest `stage2/ckpt_<iter>.safetensors` is used),
    /// or an ASSET folder written by `iron export` (rendered by the reference mesh renderer).
    pub run: PathBuf,
    /// Cameras: a split folder holding `cam_dict_norm.json` (e.g. DATA/test) or the file itself.
    #[arg(long)]
    pub cameras: PathBuf,
    /// Output folder: `image/<name>.png` and `aov/<name>_<kind>.exr`.
    #[arg(long)]
    pub out: PathBuf,
    /// `collocated` (the learned flash at each camera) or `point:x,y,z:intensity` (a point light
    /// in the normalized scene frame, with shadow rays; intensity in the units of the learned
    /// light, printed by `iron train`).
    #[arg(long, default_value = "collocated")]
    pub light: String,
    /// Render at 1/N of the cameras' resolution.
    #[arg(long, default_value_t = 1)]
    pub downscale: u32,
    /// Replace --out when it holds renders iron made (a folder iron did not make is never
    /// touched).
    #[arg(long)]
    pub force: bool,
}

/// Parses `--light`.
pub fn parse_light(s: &str) -> Result<RenderLight> {
    if s == "collocated" {
        return Ok(RenderLight::Flash);
    }
    let Some(rest) = s.strip_prefix("point:") else {
        bail!("--light `{s}`: expected `collocated` or `point:x,y,z:intensity`");
    };
    let (pos, intensity) = rest
        .split_once(':')
        .with_context(|| format!("--light `{s}`: expected `point:x,y,z:intensity`"))?;
    let xyz: Vec<f64> = pos
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--light `{s}`: position `{pos}` is not three numbers"))?;
    ensure!(
        xyz.len() == 3 && xyz.iter().all(|v| v.is_finite()),
        "--light `{s}`: position `{pos}` is not three finite numbers"
    );
    let intensity: f64 = intensity
        .trim()
        .parse()
        .with_context(|| format!("--light `{s}`: intensity `{intensity}` is not a number"))?;
    ensure!(
        intensity.is_finite() && intensity >= 0.0,
        "--light `{s}`: intensity must be finite and non-negative"
    );
    Ok(RenderLight::Point {
        position: DVec3::new(xyz[0], xyz[1], xyz[2]),
        intensity,
    })
}

/// Runs `iron render`.
pub fn run(a: &RenderArgs) -> Result<()> {
    ensure!(a.downscale >= 1, "--downscale must be at least 1");
    let report = render_cameras(
        &RenderOptions {
            source: a.run.clone(),
            cameras: a.cameras.clone(),
            out: a.out.clone(),
            force: a.force,
            light: parse_light(&a.light)?,
            downscale: a.downscale,
        },
        &Bars::default(),
    )?;
    for line in report.summary.short_lines() {
        println!("{line}");
    }
    println!(
        "rendered {} views in {:.1} s into {} (image/*.png gamma-encoded, aov/*_{{{}}}.exr linear)",
        report.views,
        report.seconds,
        report.out.display(),
        AOV_KINDS.join(",")
    );
    Ok(())
}
