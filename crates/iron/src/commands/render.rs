//! `iron render`: render cameras with a trained stage-2 model: gamma-encoded PNG images and
//! linear EXR AOVs, under the learned flash or a point light with shadows (relighting).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail, ensure};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_core::dataset::read_cam_dict;
use iron_core::export::{FILE_MANIFEST, read_asset};
use iron_core::image::{ExrPrecision, Image, PngDepth, write_exr, write_png};
use iron_core::render::{Light, MaterialSource, RenderSettings, Scene};
use iron_neural::renderers::edges::EdgeConfig;
use iron_neural::stage2::{LoadedRun, RenderLight, Stage2Render, load_run, render_view};

use super::compare::{Truth, compare_view, summarize};
use super::progress::bar;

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
}

/// Parses `--light`.
pub fn parse_light(s: &str) -> Result<RenderLight> {
    if s == "collocated" {
        return Ok(RenderLight::Collocated);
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

/// The AOV kinds written per camera, in order.
pub const AOV_KINDS: [&str; 6] = [
    "normal",
    "depth",
    "mask",
    "diffuse_albedo",
    "specular_albedo",
    "roughness",
];

/// Runs `iron render`.
pub fn run(a: &RenderArgs) -> Result<()> {
    ensure!(a.downscale >= 1, "--downscale must be at least 1");
    let light = parse_light(&a.light)?;
    let file = if a.cameras.is_dir() {
        a.cameras.join("cam_dict_norm.json")
    } else {
        a.cameras.clone()
    };
    let cams = read_cam_dict(&file)?;
    ensure!(!cams.is_empty(), "{} holds no cameras", file.display());
    let source = Source::open(&a.run)?;
    eprintln!(
        "rendering {} cameras of {} with {}, light {}",
        cams.len(),
        file.display(),
        source.describe(),
        match light {
            RenderLight::Collocated => format!("collocated flash L = {:.4}", source.flash()?),
            RenderLight::Point {
                position,
                intensity,
            } => format!(
                "point at ({}, {}, {}), intensity {intensity}",
                position.x, position.y, position.z
            ),
        }
    );
    let (img_dir, aov_dir) = (a.out.join("image"), a.out.join("aov"));
    for d in [&img_dir, &aov_dir] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let split_dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let mut views = Vec::new();
    let start = Instant::now();
    let pb = bar(cams.len() as u64, "rendering");
    for (name, cam) in &cams {
        let cam = iron_neural::stage1::trainer::downscaled_camera(cam, a.downscale);
        let r = source
            .render(&cam, light)
            .with_context(|| format!("rendering camera `{name}`"))?;
        let stem = Path::new(name)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or(name)
            .to_string();
        write_png(
            img_dir.join(format!("{stem}.png")),
            &r.color.map(|v| v.clamp(0.0, 1.0)),
            PngDepth::Eight,
        )?;
        for (kind, img) in AOV_KINDS.iter().zip([
            &r.normal,
            &r.depth,
            &r.mask,
            &r.albedo,
            &r.specular_albedo,
            &r.roughness,
        ]) {
            write_exr(
                aov_dir.join(format!("{stem}_{kind}.exr")),
                img,
                ExrPrecision::F32,
            )?;
        }
        if a.downscale == 1 {
            let truth = Truth::load(&split_dir, name, &stem)?;
            views.push(compare_view(
                name,
                &r,
                &truth,
                light == RenderLight::Collocated,
            )?);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    summarize(&mut views).print_short();
    println!(
        "rendered {} views in {:.1} s into {} (image/*.png gamma-encoded, aov/*_{{{}}}.exr linear)",
        cams.len(),
        start.elapsed().as_secs_f64(),
        a.out.display(),
        AOV_KINDS.join(",")
    );
    Ok(())
}

/// What `iron render` renders: the trained networks of a run, or an exported ASSET through the
/// reference renderer of `iron-core` (so network and asset renders can be compared).
pub(crate) enum Source {
    Network(Box<LoadedRun>),
    Asset {
        scene: Box<Scene>,
        intensity: f64,
        folder: PathBuf,
    },
}

impl Source {
    /// An ASSET folder when it holds `asset.json`, otherwise a run folder.
    pub(crate) fn open(path: &Path) -> Result<Self> {
        if path.join(FILE_MANIFEST).is_file() {
            let asset = read_asset(path)?;
            let intensity = asset.manifest.light_intensity[0];
            let scene = Scene::new(asset.mesh, MaterialSource::Textured(asset.textures))
                .with_context(|| format!("preparing the asset {}", path.display()))?;
            return Ok(Self::Asset {
                scene: Box::new(scene),
                intensity,
                folder: path.to_path_buf(),
            });
        }
        Ok(Self::Network(Box::new(load_run(path)?)))
    }

    pub(crate) fn describe(&self) -> String {
        match self {
            Self::Network(r) => format!(
                "{} (stage-2 iteration {})",
                r.checkpoint.display(),
                r.iteration
            ),
            Self::Asset { folder, .. } => {
                format!("the asset {} (reference renderer)", folder.display())
            }
        }
    }

    /// The learned flash intensity.
    pub(crate) fn flash(&self) -> Result<f64> {
        match self {
            Self::Network(r) => r.model.light_intensity(),
            Self::Asset { intensity, .. } => Ok(*intensity),
        }
    }

    pub(crate) fn render(&self, cam: &Camera, light: RenderLight) -> Result<Stage2Render> {
        match self {
            Self::Network(r) => render_view(
                &r.model,
                &r.brdf,
                cam,
                &r.config.stage2.intersect,
                &EdgeConfig {
                    enabled: false,
                    ..r.config.stage2.edges.clone()
                },
                r.config.stage2.output.chunk_rays,
                light,
            ),
            Self::Asset {
                scene, intensity, ..
            } => {
                let light = match light {
                    RenderLight::Collocated => Light::flash(*intensity),
                    RenderLight::Point {
                        position,
                        intensity,
                    } => Light::Point {
                        position,
                        intensity: [intensity; 3],
                    },
                };
                let out = scene.render(cam, &light, &RenderSettings::default());
                let (w, h) = (out.color.width, out.color.height);
                let blank = |c: usize| Image::new(w, h, c);
                Ok(Stage2Render {
                    color: out.color,
                    diffuse: blank(3),
                    specular: blank(3),
                    albedo: out.aovs.diffuse_albedo,
                    specular_albedo: out.aovs.specular_albedo,
                    roughness: out.aovs.roughness,
                    normal: out.aovs.normal,
                    depth: out.aovs.depth,
                    mask: out.aovs.mask,
                    edges: blank(1),
                })
            }
        }
    }
}
