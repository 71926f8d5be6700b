//! Rendering a stage-2 model: whole views under the learned flash or a point light (for
//! validation, `iron render` and `iron eval`), through the stage-2 renderer
//! ([`crate::renderers::patch`]), and loading a trained run.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::{Camera, Ray};
use iron_core::image::{Image, encode_gamma};

use super::model::{FlashShader, Stage2Model, Stage2Params, SurfaceMaterials, ViewLight};
use crate::brdf::{ShadingDirections, TensorRoughPlastic};
use crate::calibration::PoseCorrections;
use crate::calibration::exposure::{EXPOSURE_PARAM, stops_from_first};
use crate::calibration::pose::{POSE_PARAM, PoseCorrection};
use crate::checkpoint::latest_valid_checkpoint;
use crate::config::RunConfig;
use crate::engine::RunFolder;
use crate::engine::run_folder::checkpoint_config;
use crate::fields::AnySdf;
use crate::fields::{Field, Sdf, SdfField};
use crate::params::Parameters;
use crate::renderers::edges::{EdgeConfig, PixelWindow};
use crate::renderers::patch::{PatchOptions, SurfaceShader, SurfaceShading, render_patch};
use crate::renderers::surface::{IntersectConfig, intersect, points_tensor};

/// The dtype stage 2 is trained and rendered in.
pub(crate) const DTYPE: DType = DType::F32;

/// One view rendered by the stage-2 model (collocated flash, pixel-centre rays). Every image is
/// `width x height`; colour-like images are **linear**, 0 where the ray misses.
#[derive(Clone, Debug)]
pub struct Stage2Render {
    /// Linear radiance, diffuse + specular, RGB.
    pub color: Image,
    /// Diffuse lobe, RGB.
    pub diffuse: Image,
    /// Specular lobe, RGB.
    pub specular: Image,
    /// Diffuse albedo β, RGB.
    pub albedo: Image,
    /// Specular albedo κ, RGB.
    pub specular_albedo: Image,
    /// Roughness α, grey.
    pub roughness: Image,
    /// World unit normals n̂ (components in [-1, 1]), RGB.
    pub normal: Image,
    /// Camera-space z of the hit (scene units), grey.
    pub depth: Image,
    /// 1 where the pixel-centre ray hits the surface, grey.
    pub mask: Image,
    /// 1 at the edge pixels found by edge-aware sampling on the whole view, grey.
    pub edges: Image,
}

/// The light of a render.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RenderLight {
    /// The learned flash (what training sees): at the camera centre, or at its learned offset
    /// with its falloff, plus the learned ambient light; at the reference exposure, without
    /// shadows.
    Flash,
    /// A point light at `position` (scene units) of intensity `intensity` (the same units as
    /// the learned L: radiance scales as `intensity / d²`), with shadow rays traced through the
    /// SDF.
    Point {
        /// Position in the normalized scene frame.
        position: DVec3,
        /// Intensity L.
        intensity: f64,
    },
}

/// Offset of shadow-ray origins along the unit normal (scene units): clears the surface the ray
/// starts on (the SDF there is ~0, and sphere tracing would stop at once).
pub const SHADOW_OFFSET: f64 = 2e-3;

/// Renders every pixel of `camera` with `model` lit by `light` (pixel-centre rays, no edge
/// blending), shading `chunk` points at a time without gradient (module type
/// [`Stage2Render`]); edge pixels of the whole view are marked with the `edges` settings (pass a
/// disabled config to skip that work).
pub fn render_view(
    model: &Stage2Model,
    brdf: &TensorRoughPlastic,
    camera: &Camera,
    intersect_cfg: &IntersectConfig,
    edges: &EdgeConfig,
    chunk: usize,
    light: RenderLight,
) -> Result<Stage2Render> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let window = PixelWindow {
        x0: 0,
        y0: 0,
        width: camera.width,
        height: camera.height,
    };
    let params = model.params()?;
    let frozen_sdf = model.sdf.detached(&params.sdf)?;
    let (sdf, frozen) = (model.sdf.bind(&params.sdf), model.sdf.bind(&frozen_sdf));
    let flash = FlashShader {
        model,
        params: &params,
        brdf,
        view: ViewLight {
            camera: Some(camera),
            gain: None,
            motion: None,
        },
    };
    let point;
    let shader: &dyn SurfaceShader = match light {
        RenderLight::Flash => &flash,
        RenderLight::Point {
            position,
            intensity,
        } => {
            point = PointLightShader {
                model,
                params: &params,
                frozen: &frozen,
                brdf,
                intersect: intersect_cfg,
                position,
                intensity,
            };
            &point
        }
    };
    let options = PatchOptions {
        intersect: intersect_cfg,
        skip: None,
        edges,
        blend_edges: false,
        chunk: Some(chunk),
        pose: None,
    };
    let r = render_patch(&sdf, &frozen, shader, camera, &window, &options)?;
    let mut out = Stage2Render {
        color: Image::new(w, h, 3),
        diffuse: Image::new(w, h, 3),
        specular: Image::new(w, h, 3),
        albedo: Image::new(w, h, 3),
        specular_albedo: Image::new(w, h, 3),
        roughness: Image::new(w, h, 1),
        normal: Image::new(w, h, 3),
        depth: Image::new(w, h, 1),
        mask: Image::new(w, h, 1),
        edges: Image::new(w, h, 1),
    };
    let pixels = r.centre_hit_pixels();
    if let Some(s) = &r.shading {
        let put = |img: &mut Image, t: &Tensor| -> Result<()> {
            let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
            let c = img.channels;
            for (j, &k) in pixels.iter().enumerate() {
                img.pixel_mut(k % w, k / w)
                    .copy_from_slice(&v[c * j..c * (j + 1)]);
            }
            Ok(())
        };
        put(&mut out.color, &s.rgb)?;
        put(&mut out.diffuse, &s.diffuse)?;
        put(&mut out.specular, &s.specular)?;
        put(&mut out.albedo, &s.albedo)?;
        put(&mut out.specular_albedo, &s.specular_albedo)?;
        put(&mut out.roughness, &s.roughness)?;
        put(&mut out.normal, &s.normal)?;
    }
    for &k in &pixels {
        let (px, py) = (k % w, k / w);
        out.mask.pixel_mut(px, py)[0] = 1.0;
        out.depth.pixel_mut(px, py)[0] = camera.depth(r.hits.points[k]) as f32;
    }
    for p in &r.edges.pixels {
        out.edges
            .pixel_mut(p.pixel[0] as usize, p.pixel[1] as usize)[0] = 1.0;
    }
    Ok(out)
}

/// Shading under a point light at `position` of intensity `intensity`, with shadow rays: a point
/// is lit when the ray from `x + SHADOW_OFFSET n̂` towards the light meets no surface (of
/// `frozen`, the SDF with detached parameters) before the light.
pub struct PointLightShader<'a, S: SdfField = AnySdf> {
    /// The networks.
    pub model: &'a Stage2Model<S>,
    /// Their parameter values.
    pub params: &'a Stage2Params<S::Params>,
    /// The SDF the shadow rays are traced through.
    pub frozen: &'a dyn Sdf,
    /// The BRDF tables.
    pub brdf: &'a TensorRoughPlastic,
    /// The intersection of the shadow rays.
    pub intersect: &'a IntersectConfig,
    /// The light's position in the normalized scene frame.
    pub position: DVec3,
    /// The light's intensity.
    pub intensity: f64,
}

impl<S: SdfField> SurfaceShader for PointLightShader<'_, S> {
    fn shade(
        &self,
        x: &Tensor,
        pts: &[DVec3],
        dirs: &Tensor,
        _origins: &Tensor,
    ) -> Result<SurfaceShading> {
        let (dtype, dev) = (x.dtype(), x.device().clone());
        let SurfaceMaterials {
            normal,
            gradient,
            albedo,
            specular_albedo,
            roughness,
        } = self.model.materials(self.params, x)?;
        let normals = crate::renderers::surface::tensor_points(&normal)?;
        let mut shadow_rays = Vec::with_capacity(pts.len());
        let mut dist = Vec::with_capacity(pts.len());
        let mut to_light = Vec::with_capacity(pts.len());
        for (p, n) in pts.iter().zip(&normals) {
            let origin = *p + SHADOW_OFFSET * *n;
            let d = self.position - origin;
            let len = d.length().max(1e-12);
            shadow_rays.push(Ray {
                origin,
                dir: d / len,
            });
            dist.push(len);
            to_light.push((self.position - *p).normalize_or_zero());
        }
        let blockers = intersect(self.frozen, &shadow_rays, self.intersect)?;
        let visible: Vec<f64> = (0..pts.len())
            .map(|k| f64::from(u8::from(!blockers.is_hit(k) || blockers.t[k] >= dist[k])))
            .collect();
        let visible = Tensor::from_vec(visible, (pts.len(), 1), &dev)?.to_dtype(dtype)?;
        let wo = points_tensor(&to_light, dtype, &dev)?;
        let lp = points_tensor(&[self.position], dtype, &dev)?;
        let dist2 = x.broadcast_sub(&lp)?.sqr()?.sum_keepdim(1)?;
        let l = Tensor::new(&[self.intensity], &dev)?.to_dtype(dtype)?;
        let to_camera = dirs.neg()?;
        let directions = ShadingDirections {
            n: &normal,
            wi: &to_camera,
            wo: &wo,
        };
        let lobes = self.brdf.shade(
            &directions,
            &albedo,
            &specular_albedo,
            &roughness,
            &l,
            &dist2,
        )?;
        let diffuse = lobes.diffuse.broadcast_mul(&visible)?;
        let specular = lobes.specular.broadcast_mul(&visible)?;
        Ok(SurfaceShading {
            rgb: (&diffuse + &specular)?,
            diffuse,
            specular,
            albedo,
            specular_albedo,
            roughness,
            normal,
            gradient,
        })
    }
}

/// A trained stage-2 model loaded from a run folder.
pub struct LoadedRun {
    /// The networks, with the checkpoint's weights.
    pub model: Stage2Model,
    /// The run's config the checkpoint was written with.
    pub config: RunConfig,
    /// The checkpoint's iteration.
    pub iteration: u64,
    /// The checkpoint file.
    pub checkpoint: PathBuf,
    /// The BRDF tables, in the model's dtype.
    pub brdf: TensorRoughPlastic,
    /// The learned exposure of each training image in stops relative to the first (whose entry
    /// is 0), when stage 2 learned them.
    pub exposure_stops: Option<Vec<f64>>,
    /// The learned pose correction of each training camera, when stage 2 learned them.
    pub pose_corrections: Option<Vec<PoseCorrection>>,
    /// Damaged newer checkpoints that were skipped (one message each, naming the file, why it
    /// does not load and which checkpoint is used instead), for the caller to show as warnings.
    pub warnings: Vec<String>,
}

/// Loads the newest stage-2 checkpoint of `run_dir` that loads (networks shaped by the config
/// stored in it); damaged newer ones are skipped and listed in [`LoadedRun::warnings`]. Fails
/// with a message saying what to run when there is none.
pub fn load_run(run_dir: &Path) -> Result<LoadedRun> {
    let dir = RunFolder::new(run_dir).stage_dir(2);
    let search = latest_valid_checkpoint(&dir, &Device::Cpu).unwrap_or_default();
    let warnings = search.warnings();
    let found = search.valid.ok_or_else(|| {
        let damaged = if search.skipped.is_empty() {
            String::new()
        } else {
            format!(
                " (skipped as damaged: {})",
                search
                    .skipped
                    .iter()
                    .map(|s| s.reason.as_str())
                    .collect::<Vec<_>>()
                    .join("; ")
            )
        };
        anyhow!(
            "no stage-2 checkpoint that loads in {}{damaged}: train stage 2 first (`iron train \
             DATA --out {}`, with --resume to continue it)",
            dir.display(),
            run_dir.display()
        )
    })?;
    let (ck, path) = (found.checkpoint, found.path);
    let config = checkpoint_config(&ck)?;
    let model = Stage2Model::new(&config, 1.0, DTYPE, &Device::Cpu)?;
    ck.restore_model_except(&model.named_pairs(), &[EXPOSURE_PARAM, POSE_PARAM])
        .with_context(|| format!("loading {}", path.display()))?;
    let exposure_stops = match ck.tensor(EXPOSURE_PARAM) {
        Some(t) => Some(stops_from_first(
            &t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?,
        )),
        None => None,
    };
    let pose_corrections = match ck.tensor(POSE_PARAM) {
        Some(t) => {
            let views = t.dim(0)?;
            let poses = PoseCorrections::new(views, DTYPE, &Device::Cpu)?;
            ck.restore_model_partial(&poses.named_pairs())
                .with_context(|| format!("the pose corrections of {}", path.display()))?;
            Some(poses.corrections()?)
        }
        None => None,
    };
    Ok(LoadedRun {
        model,
        config,
        iteration: found.iteration,
        checkpoint: path,
        brdf: TensorRoughPlastic::iron(DTYPE, &Device::Cpu)?,
        exposure_stops,
        pose_corrections,
        warnings,
    })
}

/// PSNR in dB of the gamma-encoded, clamped linear `pred` against the gamma-encoded `gt`
/// (same size, RGB), over every pixel.
pub fn psnr_gamma(pred: &Image, gt: &Image) -> f64 {
    let mse = pred
        .data
        .iter()
        .zip(&gt.data)
        .map(|(a, b)| {
            f64::from(encode_gamma(a.clamp(0.0, 1.0)) - encode_gamma(b.clamp(0.0, 1.0))).powi(2)
        })
        .sum::<f64>()
        / pred.data.len().max(1) as f64;
    -10.0 * mse.max(1e-20).log10()
}

/// The 3 x 3 validation grid in display values (gamma-encoded colours, normals as
/// `(n + 1)/2`, masks and roughness as grey): GT, colour, normal / edge mask (edges white, other
/// hits dark grey), diffuse, specular / albedo, specular albedo, roughness.
pub fn validation_grid(gt: &Image, r: &Stage2Render) -> Result<Image> {
    let (w, h) = (r.color.width, r.color.height);
    ensure!(
        gt.width == w && gt.height == h,
        "ground truth {}x{} vs render {w}x{h}",
        gt.width,
        gt.height
    );
    let gamma = |img: &Image| img.to_rgb().map(|v| encode_gamma(v.clamp(0.0, 1.0)));
    let normal = Image::from_fn(w, h, 3, |x, y, c| {
        if r.mask.get(x, y, 0) > 0.5 {
            0.5 * (r.normal.get(x, y, c) + 1.0)
        } else {
            0.0
        }
    });
    let edges = Image::from_fn(w, h, 3, |x, y, _| {
        if r.edges.get(x, y, 0) > 0.5 {
            1.0
        } else if r.mask.get(x, y, 0) > 0.5 {
            0.25
        } else {
            0.0
        }
    });
    let tiles = [
        gamma(gt),
        gamma(&r.color),
        normal,
        edges,
        gamma(&r.diffuse),
        gamma(&r.specular),
        gamma(&r.albedo),
        gamma(&r.specular_albedo),
        r.roughness.to_rgb().map(|v| v.clamp(0.0, 1.0)),
    ];
    let mut grid = Image::new(3 * w, 3 * h, 3);
    for (t, tile) in tiles.iter().enumerate() {
        let (ox, oy) = ((t % 3) * w, (t / 3) * h);
        for y in 0..h {
            for x in 0..w {
                grid.pixel_mut(ox + x, oy + y)
                    .copy_from_slice(tile.pixel(x, y));
            }
        }
    }
    Ok(grid)
}
