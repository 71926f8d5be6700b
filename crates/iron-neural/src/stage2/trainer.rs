//! Stage 2 as the engine drives it ([`crate::engine::Stage`]): one training step (a random patch,
//! intersection, edge-aware sampling, collocated shading, the losses, Adam), checkpoints,
//! validation grids, whole-view rendering and mesh extraction.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::{Camera, Ray};
use iron_core::dataset::{IronDataset, View};
use iron_core::geometry::TriMesh;
use iron_core::image::{Image, PngDepth, decode_gamma, encode_gamma, write_png};
use rand::Rng;
use rand_pcg::Pcg64;

use super::model::{Stage2Model, Stage2Params, SurfaceMaterials, SurfaceShading};
use crate::PointLight;
use crate::brdf::{TensorRoughPlastic, gamma_encode};
use crate::checkpoint::{Checkpoint, latest_checkpoint};
use crate::config::RunConfig;
use crate::engine::run_folder::{META_RUN_CONFIG, checkpoint_config};
use crate::engine::{
    RunFolder, Stage, StageSchedule, StepReport, Validation, model_checkpoint, training_views,
};
use crate::fields::{Field, Sdf, SdfField, SdfRequest};
use crate::losses::{eikonal_loss, pyramid_l2_loss, roughness_range_loss, ssim_loss};
use crate::optim::Adam;
use crate::pixel_sampler::{PatchSampler, PatchSamplerState, TargetEncoding};
use crate::renderers::edges::{EdgeConfig, PixelWindow, blend, sample_edges};
use crate::renderers::surface::{
    IntersectQueries, SurfaceHits, differentiable_surface_points, intersect, points_tensor,
};
use crate::rng::{STREAM_EIKONAL, stream_rng};
use crate::stage1::trainer::{box_downscale, downscaled_camera};

/// Checkpoint metadata key of the patch sampler's state (JSON).
pub const META_SAMPLER: &str = "stage2.sampler";
/// Checkpoint metadata key of the accumulated stage-2 training seconds.
pub const META_SECONDS: &str = "stage2.seconds";

const DTYPE: DType = DType::F32;
/// The generator of iteration `iteration`'s uniform eikonal points: a function of
/// `(seed, iteration)` only, so a resumed run draws exactly the points of the uninterrupted one.
pub fn eikonal_rng(seed: u64, iteration: u64) -> Pcg64 {
    stream_rng(seed, STREAM_EIKONAL, iteration)
}

/// What one stage-2 iteration measured.
#[derive(Clone, Debug, PartialEq)]
pub struct Stage2StepStats {
    /// Completed stage-2 iterations after this step.
    pub iteration: u64,
    /// Total weighted loss.
    pub loss: f64,
    /// The SDF's learning rate of the step (0 during `train.sdf_warmup`).
    pub lr_sdf: f64,
    /// The material networks' learning rate.
    pub lr_materials: f64,
    /// The light's learning rate.
    pub lr_light: f64,
    /// Gaussian-pyramid L2 (unweighted).
    pub pyramid: f64,
    /// `1 − SSIM` over the hit/edge pixels (unweighted).
    pub ssim: f64,
    /// Eikonal term on uniform + surface points (unweighted).
    pub eikonal: f64,
    /// Roughness range term (unweighted).
    pub roughness_range: f64,
    /// PSNR of the patch in dB (gamma space, every pixel).
    pub psnr: f64,
    /// Fraction of the patch's pixel-centre rays that hit the surface.
    pub hit_fraction: f64,
    /// Edge pixels of the patch (0 with edge sampling off).
    pub edge_pixels: usize,
    /// The light intensity L used by the step.
    pub light: f64,
    /// Wall-clock seconds of the step.
    pub seconds: f64,
    /// Seconds of its phases: intersection and edge sampling (no gradient), shading and loss
    /// (forward), backward pass, optimizer update.
    pub phases: [f64; 4],
    /// SDF evaluations of the intersection of the patch's pixel-centre rays.
    pub queries: IntersectQueries,
    /// SDF evaluations of the intersection of the edge pixels' inside/outside rays (empty
    /// without edge pixels). The edge walk's evaluations (S and ∇S) are not counted.
    pub edge_ray_queries: IntersectQueries,
}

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

/// The stage-2 trainer: model, BRDF tables, optimizer, patch sampler and the training views.
pub struct Stage2Trainer {
    config: RunConfig,
    model: Stage2Model,
    brdf: TensorRoughPlastic,
    adam: Adam,
    sampler: PatchSampler,
    views: Vec<View>,
    val_view: View,
    device: Device,
    iteration: u64,
    seconds: f64,
}

impl Stage2Trainer {
    /// A trainer at iteration 0 for `dataset`'s training views, with the networks of the run's
    /// config (weights still at their initial values: [`Stage::start`] loads stage 1's, or
    /// [`Self::restore`] a stage-2 checkpoint). The light starts at
    /// `light.init_scale · median(‖camera centre‖)²` over the training cameras.
    pub fn new(config: RunConfig, dataset: IronDataset) -> Result<Self> {
        config.validate()?;
        let c = &config.stage2;
        let device = Device::Cpu;
        let (views, val_view) = training_views(dataset, c.output.val_view)?;
        let cams: Vec<Camera> = views.iter().map(|v| v.camera.clone()).collect();
        let light = PointLight::initial_intensity(&cams, c.light.init_scale)
            .context("no training cameras for the light's initial intensity")?;
        // Buffers pooled by the fused kernels for an earlier trainer are not needed any more.
        crate::fused::clear_pool();
        let model = Stage2Model::new(&config, light, DTYPE, &device)
            .context("building the stage-2 networks")?;
        let brdf = TensorRoughPlastic::iron(DTYPE, &device)?;
        let adam = Adam::new(model.param_groups(c), c.train.adam)?;
        let sampler = PatchSampler::for_views(&views, c.train.patch_size, config.seed)
            .context("train.patch_size")?;
        Ok(Self {
            config,
            model,
            brdf,
            adam,
            sampler,
            views,
            val_view,
            device,
            iteration: 0,
            seconds: 0.0,
        })
    }

    /// Copies the SDF and radiance (→ diffuse albedo) networks of a stage-1 checkpoint.
    pub fn init_from_stage1(&mut self, ck: &Checkpoint) -> Result<()> {
        self.model.load_stage1(ck)
    }

    /// The run's configuration.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    /// The networks.
    pub fn model(&self) -> &Stage2Model {
        &self.model
    }

    /// Completed iterations.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Accumulated training seconds (carried across resumes).
    pub fn seconds(&self) -> f64 {
        self.seconds
    }

    /// The validation view.
    pub fn val_view(&self) -> &View {
        &self.val_view
    }

    /// One training iteration (docs/method.md §4): the next random patch; intersection of its pixel
    /// rays (no gradient); edge-aware sampling; differentiable surface points of every hit of
    /// the centre, inside and outside rays; collocated shading; edge pixels blended; gamma
    /// 1/2.2; pyramid L2 + SSIM (hit/edge pixels) + eikonal (uniform + surface points) +
    /// roughness range; one Adam step. A non-finite loss is an error naming the iteration and
    /// the terms; the parameters are then left as they were.
    pub fn step(&mut self) -> Result<Stage2StepStats> {
        let start = Instant::now();
        let it = self.iteration;
        let dev = self.device.clone();
        let (patch, target) = self
            .sampler
            .next_batch(&self.views, TargetEncoding::Gamma)?;
        let camera = self.views[patch.image].camera.clone();
        let window = PixelWindow::from(&patch);
        let size = patch.size as usize;
        let n_pix = window.len();

        // The parameter values of the step, built once: differentiable for every evaluation with
        // gradient, and the SDF's detached snapshot for the no-gradient phase.
        let params = self.model.params()?;
        let frozen_sdf = self.model.sdf.detached(&params.sdf)?;
        let (sdf, frozen) = (
            self.model.sdf.bind(&params.sdf),
            self.model.sdf.bind(&frozen_sdf),
        );

        // No-gradient phase: intersections and edge sampling.
        let rays = window.rays(&camera);
        let c = &self.config.stage2;
        let hits = intersect(&frozen, &rays, &c.intersect)
            .with_context(|| format!("intersecting the patch of iteration {it}"))?;
        let edges = sample_edges(&sdf, &frozen, &camera, &window, &hits, &c.edges)
            .with_context(|| format!("edge sampling at iteration {it}"))?;
        let extra_rays: Vec<Ray> = edges
            .inside_rays
            .iter()
            .chain(&edges.outside_rays)
            .copied()
            .collect();
        let extra_hits = if extra_rays.is_empty() {
            None
        } else {
            Some(intersect(&frozen, &extra_rays, &c.intersect)?)
        };
        // Shaded points: the centre hits, then the hits of the inside/outside rays. Bank row 0
        // is black (misses); row 1 + k is shaded point k.
        let mut shade_rays: Vec<Ray> = Vec::new();
        let mut shade_x0: Vec<DVec3> = Vec::new();
        let mut bank_row = |ray: &Ray, h: &SurfaceHits, r: usize| -> u32 {
            if h.is_hit(r) {
                shade_rays.push(*ray);
                shade_x0.push(h.points[r]);
                shade_rays.len() as u32
            } else {
                0
            }
        };
        let centre_rows: Vec<u32> = (0..n_pix).map(|p| bank_row(&rays[p], &hits, p)).collect();
        let e = edges.len();
        let (in_rows, out_rows): (Vec<u32>, Vec<u32>) = match &extra_hits {
            Some(h) => (
                (0..e).map(|k| bank_row(&extra_rays[k], h, k)).collect(),
                (0..e)
                    .map(|k| bank_row(&extra_rays[e + k], h, e + k))
                    .collect(),
            ),
            None => (Vec::new(), Vec::new()),
        };
        let n_centre = centre_rows.iter().filter(|&&r| r > 0).count();
        let t_forward = Instant::now();

        // Differentiable phase.
        let zero = Tensor::zeros((1, 3), DTYPE, &dev)?;
        let shading = if shade_x0.is_empty() {
            None
        } else {
            Some(self.shade_points(&params, &shade_rays, &shade_x0)?)
        };
        let bank = match &shading {
            Some(s) => Tensor::cat(&[&zero, &s.rgb], 0)?,
            None => zero.clone(),
        };
        let bank_len = bank.dim(0)? as u32;
        let mut pixel_rows = centre_rows.clone();
        let full = if e > 0 {
            let idx = |v: &[u32]| Tensor::from_vec(v.to_vec(), v.len(), &dev);
            let c_in = bank.index_select(&idx(&in_rows)?, 0)?;
            let c_out = bank.index_select(&idx(&out_rows)?, 0)?;
            let blended = blend(&edges.weights, &c_in, &c_out)?;
            for (k, p) in edges.pixels.iter().enumerate() {
                pixel_rows[p.index] = bank_len + k as u32;
            }
            Tensor::cat(&[&bank, &blended], 0)?
        } else {
            bank
        };
        let mut mask = vec![0f32; n_pix];
        for (m, &r) in mask.iter_mut().zip(&pixel_rows) {
            *m = if r > 0 { 1.0 } else { 0.0 };
        }
        let rows = Tensor::from_vec(pixel_rows, n_pix, &dev)?;
        let pred_lin = full.index_select(&rows, 0)?.reshape((size, size, 3))?;
        let pred = gamma_encode(&pred_lin)?;
        let gt = Tensor::from_vec(target.data.clone(), (size, size, 3), &dev)?.to_dtype(DTYPE)?;
        let mask_t = Tensor::from_vec(mask, (size, size), &dev)?.to_dtype(DTYPE)?;
        let pyramid = pyramid_l2_loss(&pred, &gt)?;
        let ssim = ssim_loss(&pred, &gt, Some(&mask_t))?;
        let uniform = self.uniform_points(it)?;
        let g_uniform = sdf
            .eval(&uniform, SdfRequest::GRADIENT)?
            .gradient()?
            .clone();
        let grads = match &shading {
            Some(s) => Tensor::cat(&[&g_uniform, &s.gradient], 0)?,
            None => g_uniform,
        };
        let eikonal = eikonal_loss(&grads)?;
        let rough = match &shading {
            Some(s) if n_centre > 0 => roughness_range_loss(&s.roughness.narrow(0, 0, n_centre)?)?,
            _ => Tensor::zeros((), DTYPE, &dev)?,
        };
        let t = &c.train;
        let total = (((pyramid.affine(t.pyramid_weight, 0.0)?
            + ssim.affine(t.ssim_weight, 0.0)?)?
            + eikonal.affine(t.eikonal_weight, 0.0)?)?
            + rough.affine(t.roughness_range_weight, 0.0)?)?;
        let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar()?) };
        let (pyr_v, ssim_v, eik_v, rough_v, total_v) = (
            scalar(&pyramid)?,
            scalar(&ssim)?,
            scalar(&eikonal)?,
            scalar(&rough)?,
            scalar(&total)?,
        );
        if !total_v.is_finite() {
            bail!(
                "the stage-2 loss became {total_v} at iteration {it} (pyramid L2 {pyr_v}, 1 - SSIM \
                 {ssim_v}, eikonal {eik_v}, roughness range {rough_v}); training stopped, the \
                 parameters were not updated. Lower the learning rates (stage2.train.lr_*) or \
                 resume from the last checkpoint"
            );
        }
        let mse = scalar(&(&pred - &gt)?.sqr()?.mean_all()?)?;
        let light = self.model.light_intensity()?;
        let t_backward = Instant::now();
        let grads = total.backward()?;
        let t_optim = Instant::now();
        let lr_sdf = if it < t.sdf_warmup { 0.0 } else { t.lr_sdf };
        self.adam.set_group_lr("sdf", lr_sdf)?;
        self.adam.step(&grads, 1.0)?;
        drop(grads);
        let t_end = Instant::now();
        let phases = [
            (t_forward - start).as_secs_f64(),
            (t_backward - t_forward).as_secs_f64(),
            (t_optim - t_backward).as_secs_f64(),
            (t_end - t_optim).as_secs_f64(),
        ];
        self.iteration += 1;
        let seconds = start.elapsed().as_secs_f64();
        self.seconds += seconds;
        Ok(Stage2StepStats {
            iteration: self.iteration,
            loss: total_v,
            lr_sdf,
            lr_materials: t.lr_materials,
            lr_light: t.lr_light,
            pyramid: pyr_v,
            ssim: ssim_v,
            eikonal: eik_v,
            roughness_range: rough_v,
            psnr: -10.0 * mse.max(1e-20).log10(),
            hit_fraction: n_centre as f64 / n_pix.max(1) as f64,
            edge_pixels: e,
            light,
            seconds,
            phases,
            queries: hits.queries,
            edge_ray_queries: extra_hits.map(|h| h.queries).unwrap_or_default(),
        })
    }

    /// Differentiable shading of hits `x0` of `rays`: the differentiable intersection, then the
    /// collocated BRDF at those points.
    fn shade_points(
        &self,
        params: &Stage2Params,
        rays: &[Ray],
        x0: &[DVec3],
    ) -> Result<SurfaceShading> {
        let dev = &self.device;
        let x0 = points_tensor(x0, DTYPE, dev)?;
        let dirs = points_tensor(&rays.iter().map(|r| r.dir).collect::<Vec<_>>(), DTYPE, dev)?;
        let origins = points_tensor(
            &rays.iter().map(|r| r.origin).collect::<Vec<_>>(),
            DTYPE,
            dev,
        )?;
        let x = differentiable_surface_points(&self.model.sdf.bind(&params.sdf), &x0, &dirs)?;
        self.model
            .shade_collocated(params, &self.brdf, &x, &dirs, &origins)
    }

    /// `train.eikonal_points` points uniform in [-1, 1]³ for iteration `it`, `[N, 3]`.
    fn uniform_points(&self, it: u64) -> Result<Tensor> {
        let n = self.config.stage2.train.eikonal_points;
        let mut rng = eikonal_rng(self.config.seed, it);
        let v: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Ok(Tensor::from_vec(v, (n, 3), &self.device)?.to_dtype(DTYPE)?)
    }

    /// The trainer's whole state: weights, Adam moments, sampler state, seconds and config.
    /// Fails when a parameter is not finite (a checkpoint is never written from a diverged
    /// model).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        let mut ck = model_checkpoint(self.iteration, &self.model.named_pairs(), &self.adam)?;
        ck.set_meta_json(META_SAMPLER, &self.sampler.state())?;
        ck.set_meta(META_SECONDS, format!("{:?}", self.seconds))?;
        ck.set_meta(META_RUN_CONFIG, self.config.to_toml()?)?;
        Ok(ck)
    }

    /// Continues from a checkpoint written by [`Self::checkpoint`]: weights, optimizer,
    /// sampler, iteration and seconds.
    pub fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        let state: PatchSamplerState = ck.meta_json(META_SAMPLER)?;
        self.sampler
            .restore(&state)
            .context("the checkpoint's patch sampler does not fit this dataset and config")?;
        ck.restore_model(&self.model.named_pairs()).context(
            "the checkpoint's networks do not fit this config (were network sizes changed?)",
        )?;
        ck.restore_optimizer(&mut self.adam)?;
        self.iteration = ck.iteration;
        self.seconds = ck
            .meta(META_SECONDS)
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0);
        Ok(())
    }

    /// Renders every pixel of `camera` with the collocated flash (pixel-centre rays, no edge
    /// blending), in chunks of `output.chunk_rays`, and marks the edge pixels that edge-aware
    /// sampling finds on the whole view (with `edges` settings; disabled: none).
    pub fn render_view(&self, camera: &Camera, edges: &EdgeConfig) -> Result<Stage2Render> {
        let c = &self.config.stage2;
        render_view(
            &self.model,
            &self.brdf,
            camera,
            &c.intersect,
            edges,
            c.output.chunk_rays,
            RenderLight::Collocated,
        )
    }

    /// Renders the validation view at 1/`output.val_downscale`, writes
    /// `<dir>/<iter>_grid.png` (3 x 3 tiles: GT, colour, normal / edge mask, diffuse, specular /
    /// albedo, specular albedo, roughness; colours gamma-encoded) and returns the PSNR (gamma
    /// space, every pixel) against the box-downscaled ground truth.
    pub fn validate_images(&self, dir: &Path) -> Result<f64> {
        let c = &self.config.stage2;
        let ds = c.output.val_downscale;
        let cam = downscaled_camera(&self.val_view.camera, ds);
        let r = self.render_view(&cam, &c.edges)?;
        let gt = box_downscale(&self.val_view.image, ds as usize);
        let grid = validation_grid(&gt, &r)?;
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        // write_png gamma-encodes linear values: pass decoded values so the file stores the
        // display values of the grid.
        write_png(
            dir.join(format!("{:06}_grid.png", self.iteration)),
            &grid.map(decode_gamma),
            PngDepth::Eight,
        )?;
        Ok(psnr_gamma(&r.color, &gt))
    }

    /// Marching cubes of the SDF at level 0 on a `resolution`³ grid over [-1, 1]³, largest
    /// connected component. Fails when the SDF has no zero crossing there.
    pub fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        crate::meshing::extract_mesh(
            &self.model.sdf,
            resolution,
            self.config.stage2.output.chunk_points,
            &format!("stage-2 iteration {}", self.iteration),
        )
    }
}

impl StepReport for Stage2StepStats {
    fn iteration(&self) -> u64 {
        self.iteration
    }

    fn seconds(&self) -> f64 {
        self.seconds
    }

    /// The SDF's rate (0 during the warm-up); the other groups' are in [`Self::metrics`].
    fn lr(&self) -> f64 {
        self.lr_sdf
    }

    fn losses(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("total", self.loss),
            ("pyramid", self.pyramid),
            ("ssim", self.ssim),
            ("eikonal", self.eikonal),
            ("roughness_range", self.roughness_range),
        ]
    }

    fn psnr(&self) -> f64 {
        self.psnr
    }

    fn metrics(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            ("lr_materials", self.lr_materials.into()),
            ("lr_light", self.lr_light.into()),
            ("light", self.light.into()),
            ("hit_fraction", self.hit_fraction.into()),
            ("edge_pixels", (self.edge_pixels as u64).into()),
        ]
    }

    fn summary(&self) -> String {
        format!(
            "loss {:.4} psnr {:.2} hit {:.0}% edges {} L {:.2}",
            self.loss,
            self.psnr,
            100.0 * self.hit_fraction,
            self.edge_pixels,
            self.light
        )
    }
}

impl Stage for Stage2Trainer {
    type Stats = Stage2StepStats;

    fn number(&self) -> u32 {
        2
    }

    fn iteration(&self) -> u64 {
        self.iteration
    }

    fn seconds(&self) -> f64 {
        self.seconds
    }

    fn schedule(&self) -> StageSchedule {
        let c = &self.config.stage2;
        StageSchedule {
            iterations: c.train.iterations,
            log_every: c.output.log_every,
            checkpoint_every: c.output.checkpoint_every,
            checkpoints_kept: c.output.checkpoints_kept,
            validate_every: c.output.validate_every,
            mesh_resolution: c.output.mesh_resolution,
        }
    }

    /// Loads the SDF and diffuse networks from the final checkpoint of the finished stage 1 in
    /// `run`.
    fn start(&mut self, run: &RunFolder) -> Result<Option<String>> {
        let path = run.finished_stage1()?;
        let ck = Checkpoint::load(&path, &self.device)?;
        self.init_from_stage1(&ck)
            .with_context(|| format!("initializing from {}", path.display()))?;
        Ok(Some(format!(
            "stage 2 starts from {} (light {:.3})",
            path.display(),
            self.model.light_intensity()?
        )))
    }

    fn step(&mut self) -> Result<Stage2StepStats> {
        Stage2Trainer::step(self)
    }

    fn checkpoint(&self) -> Result<Checkpoint> {
        Stage2Trainer::checkpoint(self)
    }

    fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        Stage2Trainer::restore(self, ck)
    }

    fn validate(&self, dir: &Path) -> Result<Validation> {
        Ok(Validation {
            psnr: self.validate_images(dir)?,
            notes: Vec::new(),
        })
    }

    fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        Stage2Trainer::extract_mesh(self, resolution)
    }
}

/// The light of a render.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RenderLight {
    /// The learned flash at the camera centre (what training sees); no shadows are possible.
    Collocated,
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

/// Renders every pixel of `camera` with `model` lit by `light` (pixel-centre rays), in chunks of
/// `chunk` rays (module type [`Stage2Render`]); edge pixels of the whole view are marked with
/// the `edges` settings (pass a disabled config to skip that work).
pub fn render_view(
    model: &Stage2Model,
    brdf: &TensorRoughPlastic,
    camera: &Camera,
    intersect_cfg: &crate::renderers::surface::IntersectConfig,
    edges: &EdgeConfig,
    chunk: usize,
    light: RenderLight,
) -> Result<Stage2Render> {
    let dev = model.light.intensity().device().clone();
    let dtype = model.light.intensity().dtype();
    let (w, h) = (camera.width as usize, camera.height as usize);
    let window = PixelWindow {
        x0: 0,
        y0: 0,
        width: camera.width,
        height: camera.height,
    };
    let rays = window.rays(camera);
    let params = model.params()?;
    let frozen_sdf = model.sdf.detached(&params.sdf)?;
    let (sdf, frozen) = (model.sdf.bind(&params.sdf), model.sdf.bind(&frozen_sdf));
    let hits = intersect(&frozen, &rays, intersect_cfg)?;
    let idx = hits.hit_indices();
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
    for part in idx.chunks(chunk.max(1)) {
        let pts: Vec<DVec3> = part.iter().map(|&k| hits.points[k]).collect();
        let x = points_tensor(&pts, dtype, &dev)?;
        let dirs = points_tensor(
            &part.iter().map(|&k| rays[k].dir).collect::<Vec<_>>(),
            dtype,
            &dev,
        )?;
        let origins = points_tensor(
            &part.iter().map(|&k| rays[k].origin).collect::<Vec<_>>(),
            dtype,
            &dev,
        )?;
        let s = match light {
            RenderLight::Collocated => {
                model.shade_collocated(&params, brdf, &x, &dirs, &origins)?
            }
            RenderLight::Point {
                position,
                intensity,
            } => shade_point_light(
                model,
                &params,
                &frozen,
                brdf,
                intersect_cfg,
                &x,
                &pts,
                &dirs,
                position,
                intensity,
            )?,
        };
        let host = |t: &Tensor| -> Result<Vec<f32>> {
            Ok(t.detach().flatten_all()?.to_dtype(DType::F32)?.to_vec1()?)
        };
        let put = |img: &mut Image, t: &Tensor| -> Result<()> {
            let v = host(t)?;
            let c = img.channels;
            for (j, &k) in part.iter().enumerate() {
                let (px, py) = (k % w, k / w);
                img.pixel_mut(px, py)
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
        for &k in part {
            let (px, py) = (k % w, k / w);
            out.mask.pixel_mut(px, py)[0] = 1.0;
            out.depth.pixel_mut(px, py)[0] = camera.depth(hits.points[k]) as f32;
        }
    }
    let e = sample_edges(&sdf, &frozen, camera, &window, &hits, edges)?;
    for p in &e.pixels {
        out.edges
            .pixel_mut(p.pixel[0] as usize, p.pixel[1] as usize)[0] = 1.0;
    }
    Ok(out)
}

/// Shading of surface points `x` (host copy `pts`) seen along `dirs` under a point light at
/// `position` of intensity `intensity`, with shadow rays: a point is lit when the ray from
/// `x + SHADOW_OFFSET n̂` towards the light meets no surface before the light.
#[allow(clippy::too_many_arguments)]
fn shade_point_light(
    model: &Stage2Model,
    params: &Stage2Params,
    frozen: &dyn Sdf,
    brdf: &TensorRoughPlastic,
    intersect_cfg: &crate::renderers::surface::IntersectConfig,
    x: &Tensor,
    pts: &[DVec3],
    dirs: &Tensor,
    position: DVec3,
    intensity: f64,
) -> Result<SurfaceShading> {
    let (dtype, dev) = (x.dtype(), x.device().clone());
    let SurfaceMaterials {
        normal,
        gradient,
        albedo,
        specular_albedo,
        roughness,
    } = model.materials(params, x)?;
    let normals = crate::renderers::surface::tensor_points(&normal)?;
    let mut shadow_rays = Vec::with_capacity(pts.len());
    let mut dist = Vec::with_capacity(pts.len());
    let mut to_light = Vec::with_capacity(pts.len());
    for (p, n) in pts.iter().zip(&normals) {
        let origin = *p + SHADOW_OFFSET * *n;
        let d = position - origin;
        let len = d.length().max(1e-12);
        shadow_rays.push(Ray {
            origin,
            dir: d / len,
        });
        dist.push(len);
        to_light.push((position - *p).normalize_or_zero());
    }
    let blockers = intersect(frozen, &shadow_rays, intersect_cfg)?;
    let visible: Vec<f64> = (0..pts.len())
        .map(|k| f64::from(u8::from(!blockers.is_hit(k) || blockers.t[k] >= dist[k])))
        .collect();
    let visible = Tensor::from_vec(visible, (pts.len(), 1), &dev)?.to_dtype(dtype)?;
    let wo = points_tensor(&to_light, dtype, &dev)?;
    let lp = points_tensor(&[position], dtype, &dev)?;
    let dist2 = x.broadcast_sub(&lp)?.sqr()?.sum_keepdim(1)?;
    let l = Tensor::new(&[intensity], &dev)?.to_dtype(dtype)?;
    let lobes = brdf.shade(
        &normal,
        &dirs.neg()?,
        &wo,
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
}

/// Loads the newest stage-2 checkpoint of `run_dir` (networks shaped by the config stored in
/// it). Fails with a message saying what to run when there is none.
pub fn load_run(run_dir: &Path) -> Result<LoadedRun> {
    let dir = RunFolder::new(run_dir).stage_dir(2);
    let (iteration, path) = latest_checkpoint(&dir).unwrap_or(None).ok_or_else(|| {
        anyhow!(
            "no stage-2 checkpoint in {}: train stage 2 first (`iron train DATA --out {}`)",
            dir.display(),
            run_dir.display()
        )
    })?;
    let ck = Checkpoint::load(&path, &Device::Cpu)?;
    let config = checkpoint_config(&ck)?;
    let model = Stage2Model::new(&config, 1.0, DTYPE, &Device::Cpu)?;
    ck.restore_model(&model.named_pairs())
        .with_context(|| format!("loading {}", path.display()))?;
    Ok(LoadedRun {
        model,
        config,
        iteration,
        checkpoint: path,
        brdf: TensorRoughPlastic::iron(DTYPE, &Device::Cpu)?,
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
