//! Rendering with a trained result: [`Source`] (the networks of a run, or an exported ASSET
//! through the reference renderer of `iron-core`), one camera at a time ([`Source::render`]),
//! and what `iron render` does ([`render_cameras`]): gamma-encoded PNG images and linear EXR
//! AOVs of every camera of a file, under the learned flash or a point light with shadows
//! (relighting), compared with the split's ground truth where it has one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, ensure};
use iron_core::camera::Camera;
use iron_core::dataset::{NoFlash, output_stems, read_cam_dict};
use iron_core::export::{FILE_MANIFEST, read_asset};
use iron_core::image::{ExrPrecision, Image, PngDepth, write_exr, write_png};
use iron_core::limits::{check_memory, check_range};
use iron_core::paths::{Made, NamedPath, ensure_disjoint, prepare_output_folder};
use iron_core::render::{Light, MaterialSource, RenderSettings, Scene};
use iron_neural::renderers::edges::EdgeConfig;
use iron_neural::stage2::{LoadedRun, RenderLight, Stage2Render, load_run, render_view};

use crate::compare::{Summary, Truth, compare_view, summarize};
use crate::progress::Progress;

/// The AOV kinds written per camera, in order.
pub const AOV_KINDS: [&str; 6] = [
    "normal",
    "depth",
    "mask",
    "diffuse_albedo",
    "specular_albedo",
    "roughness",
];

/// What is rendered: the trained networks of a run, or an exported ASSET through the reference
/// renderer of `iron-core` (so network and asset renders can be compared).
pub enum Source {
    /// A run folder's latest stage-2 checkpoint.
    Network(Box<LoadedRun>),
    /// An ASSET folder written by `iron export`.
    Asset {
        /// The textured mesh, ready for the reference renderer.
        scene: Box<Scene>,
        /// The learned flash intensity of the manifest.
        intensity: f64,
        /// The ASSET folder.
        folder: PathBuf,
    },
}

impl Source {
    /// What opening the source warned about (damaged newer checkpoints that were skipped), for
    /// the caller to show.
    pub fn warnings(&self) -> &[String] {
        match self {
            Self::Network(run) => &run.warnings,
            Self::Asset { .. } => &[],
        }
    }

    /// What the comparisons do with the split's no-flash photos: what the run trained with (an
    /// ASSET subtracts them, the default).
    pub fn noflash(&self) -> NoFlash {
        match self {
            Self::Network(run) => run.config.noflash,
            Self::Asset { .. } => NoFlash::default(),
        }
    }

    /// Shows [`Self::warnings`] through `progress`.
    pub fn note_warnings(&self, progress: &dyn Progress) {
        for w in self.warnings() {
            progress.note(&format!("warning: {w}"));
        }
    }

    /// An ASSET folder when it holds `asset.json`, otherwise a run folder.
    pub fn open(path: &Path) -> Result<Self> {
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

    /// What is rendered, for messages and reports (checkpoint and iteration, or the asset).
    pub fn describe(&self) -> String {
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
    pub fn flash(&self) -> Result<f64> {
        match self {
            Self::Network(r) => r.model.light_intensity(),
            Self::Asset { intensity, .. } => Ok(*intensity),
        }
    }

    /// Renders `cam` under `light`: the stage-2 renderer without edge sampling for a run, the
    /// reference renderer for an asset (its shading buffers and edges left black).
    pub fn render(&self, cam: &Camera, light: RenderLight) -> Result<Stage2Render> {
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
                    RenderLight::Flash => Light::flash(*intensity),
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

/// The camera file of a `--cameras` argument: a split folder's `cam_dict_norm.json`, or the
/// file itself.
pub fn camera_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("cam_dict_norm.json")
    } else {
        path.to_path_buf()
    }
}

/// Largest `--downscale` of [`render_cameras`].
pub const MAX_DOWNSCALE: u32 = 64;

/// What [`render_cameras`] renders.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// A run folder with a trained stage 2, or an ASSET folder ([`Source::open`]).
    pub source: PathBuf,
    /// A split folder holding `cam_dict_norm.json`, or the file itself.
    pub cameras: PathBuf,
    /// Output folder: `image/<stem>.png` and `aov/<stem>_<kind>.exr`.
    pub out: PathBuf,
    /// The light: the learned flash, or a point light (relighting).
    pub light: RenderLight,
    /// Render at 1/N of the cameras' resolution (no comparison with the truth unless 1).
    pub downscale: u32,
    /// Replace `out` when it holds renders iron made (never another folder).
    pub force: bool,
}

/// Memory one rendered pixel takes until its files are written: colour and six AOVs as f32,
/// plus the per-pixel state of the surface renderer (an upper estimate).
const BYTES_PER_RENDERED_PIXEL: u64 = 512;

/// What [`render_cameras`] did.
#[derive(Clone, Debug)]
pub struct RenderReport {
    /// Cameras rendered.
    pub views: usize,
    /// The comparison with the split's ground truth (`views` is 0 when nothing was compared).
    pub summary: Summary,
    /// Seconds spent rendering and writing.
    pub seconds: f64,
    /// The output folder.
    pub out: PathBuf,
}

/// Renders every camera of `options.cameras` into `options.out` (module docs): reports
/// `rendering N cameras of … with …, light …` and one step per camera through `progress`.
pub fn render_cameras(options: &RenderOptions, progress: &dyn Progress) -> Result<RenderReport> {
    check_range("--downscale", options.downscale, 1, MAX_DOWNSCALE)?;
    let file = camera_file(&options.cameras);
    let cams = read_cam_dict(&file)?;
    ensure!(!cams.is_empty(), "{} holds no cameras", file.display());
    let stems = output_stems(cams.iter().map(|(k, _)| k.as_str()))
        .with_context(|| format!("{}: camera names name the output files", file.display()))?;
    let largest = cams
        .iter()
        .map(|(_, c)| u64::from(c.width) * u64::from(c.height))
        .max()
        .unwrap_or(0);
    check_memory(
        largest * BYTES_PER_RENDERED_PIXEL / u64::from(options.downscale).pow(2),
        "rendering the largest camera",
        "--downscale",
    )?;
    let split_dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    ensure_disjoint(
        NamedPath::new("--out", &options.out),
        &[
            NamedPath::new("RUN", &options.source),
            NamedPath::new("--cameras", &split_dir),
        ],
    )?;
    let source = Source::open(&options.source)?;
    source.note_warnings(progress);
    let light = options.light;
    progress.note(&format!(
        "rendering {} cameras of {} with {}, light {}",
        cams.len(),
        file.display(),
        source.describe(),
        match light {
            RenderLight::Flash => format!("collocated flash L = {:.4}", source.flash()?),
            RenderLight::Point {
                position,
                intensity,
            } => format!(
                "point at ({}, {}, {}), intensity {intensity}",
                position.x, position.y, position.z
            ),
        }
    ));
    prepare_output_folder(&options.out, Made::Renders, options.force)?;
    let (img_dir, aov_dir) = (options.out.join("image"), options.out.join("aov"));
    for d in [&img_dir, &aov_dir] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let mut views = Vec::new();
    let start = Instant::now();
    progress.start("rendering", cams.len());
    for ((name, cam), stem) in cams.iter().zip(&stems) {
        let cam = iron_neural::stage1::trainer::downscaled_camera(cam, options.downscale);
        let r = source
            .render(&cam, light)
            .with_context(|| format!("rendering camera `{name}`"))?;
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
        if options.downscale == 1 {
            let truth = Truth::load(&split_dir, name, stem, source.noflash())?;
            views.push(compare_view(name, &r, &truth, light == RenderLight::Flash)?);
        }
        progress.advance();
    }
    progress.finish();
    let summary = summarize(&mut views);
    Ok(RenderReport {
        views: cams.len(),
        summary,
        seconds: start.elapsed().as_secs_f64(),
        out: options.out.clone(),
    })
}
