//! Stage 1 as the engine drives it ([`crate::engine::Stage`]): one training step (random pixels,
//! NeuS rendering, L1 colour + eikonal loss, Adam), checkpoints, validation renders and meshes.

use std::fs;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use iron_core::camera::{Camera, Ray};
use std::sync::Arc;

use iron_core::dataset::View;
use iron_core::dataset::training::TrainingViews;
use iron_core::geometry::{TriMesh, write_ply};
use iron_core::image::{Image, PngDepth, decode_gamma, encode_gamma, write_png};
use iron_core::{DMat3, DVec3};
use rand_pcg::Pcg64;

use super::model::Stage1Model;
use crate::calibration::pose::{CorrectedView, pose_metrics};
use crate::calibration::{ExposureGains, PoseCorrections, set_warmup_rates, with_calibration};
use crate::checkpoint::Checkpoint;
use crate::config::RunConfig;
use crate::engine::run_folder::META_RUN_CONFIG;
use crate::engine::{RunFolder, Stage, StageSchedule, StepReport, Validation, model_checkpoint};
use crate::fields::{Field, SdfField};
use crate::losses::{curvature_loss, saturation_bound};
use crate::occupancy::OccupancyGrid;
use crate::optim::Adam;
use crate::params::Parameters;
use crate::pixel_sampler::{PixelSampler, PixelSamplerState, TargetEncoding};
use crate::renderers::neus::{NeusRenderer, ShadedSamples};
use crate::rng::{STREAM_JITTER, stream_rng};

/// Checkpoint metadata key of the pixel sampler's state (JSON).
pub const META_SAMPLER: &str = "stage1.sampler";
/// Checkpoint metadata key of the occupancy grid in use (JSON), when skipping is on.
pub const META_OCCUPANCY: &str = "stage1.occupancy";
/// Checkpoint metadata key of the accumulated training seconds.
pub const META_SECONDS: &str = "stage1.seconds";

/// What one training iteration measured.
#[derive(Clone, Debug, PartialEq)]
pub struct StepStats {
    /// Completed iterations after this step (the step trained iteration `iteration - 1`).
    pub iteration: u64,
    /// Total loss: colour + eikonal_weight · eikonal + curvature_weight · curvature (the step's
    /// curvature weight, [`Self::curvature_weight`]).
    pub loss: f64,
    /// L1 colour term (mean over rays of the sum over channels, gamma space).
    pub color: f64,
    /// Eikonal term (unweighted).
    pub eikonal: f64,
    /// Curvature term (unweighted; 0 when its weight is 0).
    pub curvature: f64,
    /// The curvature term's weight in this step (`train.curvature_weight`, divided by the
    /// level refinement with `train.curvature_decay`).
    pub curvature_weight: f64,
    /// PSNR of the batch in dB (gamma space).
    pub psnr: f64,
    /// Learning rate of the step (base × schedule factor).
    pub lr: f64,
    /// The NeuS `inv_s` used by the step.
    pub inv_s: f64,
    /// Wall-clock seconds of the step.
    pub seconds: f64,
    /// Seconds of it spent reading the batch's target colours from the image store.
    pub store_seconds: f64,
    /// Seconds of its phases: sample placement (up-sampling SDF queries, no gradient),
    /// shading and loss (forward), backward pass, optimizer update.
    pub phases: [f64; 4],
    /// How many samples of the batch each field shaded.
    pub shaded: ShadedSamples,
    /// Rays of the batch.
    pub rays: usize,
    /// The size of the pose corrections after the step, when they are learned
    /// ([`pose_metrics`]).
    pub calibration: Vec<(&'static str, serde_json::Value)>,
}

/// One rendered view: gamma-space colour, world normals mapped to [0, 1], normalized depth.
#[derive(Clone, Debug)]
pub struct ViewRender {
    /// Rendered colour in gamma space (what the PNGs store), RGB.
    pub color: Image,
    /// Normals `(n + 1) / 2` (weighted, renormalized; 0 where the ray misses), RGB.
    pub normal: Image,
    /// Depth along the ray divided by the weight sum (0 where the ray misses), grey.
    pub depth: Image,
    /// Foreground opacity (weight sum), grey.
    pub opacity: Image,
}

/// The stage-1 trainer: model, renderer, optimizer, pixel sampler and the training views.
pub struct Stage1Trainer {
    config: RunConfig,
    model: Stage1Model,
    /// The per-image exposure gains, when `stage1.exposure.enabled`.
    exposure: Option<ExposureGains>,
    poses: Option<PoseCorrections>,
    renderer: NeusRenderer,
    adam: Adam,
    sampler: PixelSampler,
    views: Arc<TrainingViews>,
    val_view: View,
    device: Device,
    /// The grid of empty-space skipping, when `stage1.occupancy.enabled` (rebuilt every
    /// `refresh_every` iterations).
    occupancy: Option<Arc<OccupancyGrid>>,
    iteration: u64,
    seconds: f64,
}

const DTYPE: DType = DType::F32;

/// The renderer's jitter generator of iteration `iteration`: a function of `(seed, iteration)`
/// only, so a resumed run jitters exactly as the uninterrupted one.
pub fn jitter_rng(seed: u64, iteration: u64) -> Pcg64 {
    stream_rng(seed, STREAM_JITTER, iteration)
}

impl Stage1Trainer {
    /// A trainer at iteration 0 for the training views `views` (validation on the test split's
    /// view `stage1.output.val_view`, or the training split's when there is no test split).
    pub fn new(config: RunConfig, views: Arc<TrainingViews>) -> Result<Self> {
        config.validate()?;
        let c = &config.stage1;
        let device = Device::Cpu;
        // Buffers pooled by the fused kernels for an earlier trainer are not needed any more.
        crate::fused::clear_pool();
        let mut model =
            Stage1Model::new(&config, DTYPE, &device).context("building the networks")?;
        model.sdf.set_iteration(0);
        let renderer = NeusRenderer::new(c.renderer.clone())?;
        let exposure = ExposureGains::of_config(&c.exposure, views.cameras.len(), DTYPE, &device)?;
        let poses =
            PoseCorrections::of_config(c.pose.enabled, views.cameras.len(), DTYPE, &device)?;
        let mut groups = model.param_groups(c.train.lr, c.train.lr_grid);
        groups.extend(exposure.as_ref().map(|e| e.param_group(c.exposure.lr)));
        groups.extend(poses.as_ref().map(|p| p.param_group(c.pose.lr)));
        let adam = Adam::new(groups, c.train.adam)?;
        let val_view = views.validation_view(c.output.val_view, "stage1.output.val_view")?;
        let sampler = PixelSampler::for_store(&views.store, c.train.rays_per_batch, config.seed)?;
        Ok(Self {
            config,
            model,
            exposure,
            poses,
            renderer,
            adam,
            sampler,
            views,
            val_view,
            device,
            occupancy: None,
            iteration: 0,
            seconds: 0.0,
        })
    }

    /// The run's configuration.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    /// The networks.
    pub fn model(&self) -> &Stage1Model {
        &self.model
    }

    /// The training cameras' pose corrections, when this stage learns them.
    pub fn poses(&self) -> Option<&PoseCorrections> {
        self.poses.as_ref()
    }

    /// Every trained variable with its checkpoint name: the model's, the exposure gains' and
    /// the pose corrections'.
    fn named_pairs(&self) -> Vec<(String, candle_core::Var)> {
        with_calibration(
            self.model.named_pairs(),
            self.exposure.as_ref(),
            self.poses.as_ref(),
        )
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

    /// One training iteration: a batch of random pixels of one image, NeuS rendering with the
    /// jitter of `(seed, iteration)`, L1 colour + weighted eikonal (and curvature) loss, one
    /// Adam step with the scheduled learning rate. A non-finite loss is an error naming the
    /// iteration and the term; the parameters are then left as they were before the step.
    pub fn step(&mut self) -> Result<StepStats> {
        let start = Instant::now();
        let it = self.iteration;
        self.refresh_occupancy()?;
        let batch = self
            .sampler
            .next_batch(&self.views.store, TargetEncoding::Gamma)?;
        let store_seconds = start.elapsed().as_secs_f64();
        let corrected = CorrectedView::of(
            self.poses.as_ref(),
            batch.image,
            &self.views.cameras[batch.image],
        )?;
        let rays = batch.rays(&corrected.camera);
        let mut rng = jitter_rng(self.config.seed, it);
        let train = &self.config.stage1.train;
        let t_sample = Instant::now();
        // The parameter values of the step, built once: differentiable for the shading (the SDF
        // is evaluated with gradient twice, at the shaded samples and in the eikonal shell), and
        // the SDF's detached snapshot for the up-sampling rounds.
        let params = self.model.params()?;
        let frozen = self.model.sdf.detached(&params.sdf)?;
        let mut samples = self
            .renderer
            .sample(&self.model.sdf.bind(&frozen), &rays, Some(&mut rng))
            .with_context(|| format!("placing the samples of iteration {it}"))?;
        samples.skip = self.occupancy.clone();
        let t_render = Instant::now();
        let out = self
            .renderer
            .render_samples(
                &self.model.fields(&params),
                samples,
                it,
                corrected.motion.as_ref(),
            )
            .with_context(|| format!("rendering the batch of iteration {it}"))?;
        let target = batch.target_tensor(&self.device, DTYPE)?;
        // The image's exposure on the display colours (calibration/exposure.rs).
        let color = match &self.exposure {
            Some(e) => out.color.broadcast_mul(&e.display_gain(batch.image)?)?,
            None => out.color.clone(),
        };
        let color = if train.saturation_bound {
            saturation_bound(&color, &target)?
        } else {
            color
        };
        let diff = (&color - &target)?;
        let color = diff.abs()?.sum_keepdim(1)?.mean_all()?;
        let mut total = (&color + out.eikonal.affine(train.eikonal_weight, 0.0)?)?;
        let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar()?) };
        // Only with a positive weight: a zero weight leaves the step exactly as without it.
        let mut curv_v = 0.0;
        let curvature_weight = if train.curvature_decay {
            train.curvature_weight / self.model.sdf.level_refinement()
        } else {
            train.curvature_weight
        };
        if curvature_weight > 0.0
            && let Some(laplacian) = &out.laplacian
        {
            let curvature = curvature_loss(laplacian)?;
            total = (total + curvature.affine(curvature_weight, 0.0)?)?;
            curv_v = scalar(&curvature)?;
        }
        let (color_v, eik_v, total_v) = (scalar(&color)?, scalar(&out.eikonal)?, scalar(&total)?);
        if !total_v.is_finite() {
            let term = if !color_v.is_finite() {
                "the colour (L1) term"
            } else if !eik_v.is_finite() {
                "the eikonal term"
            } else {
                "the curvature term"
            };
            bail!(
                "the loss became {total_v} at iteration {it} ({term}: colour {color_v}, eikonal \
                 {eik_v}, curvature {curv_v}); \
                 training stopped, the parameters were not updated. Lower train.lr or resume from \
                 the last checkpoint"
            );
        }
        let mse = scalar(&diff.sqr()?.mean_all()?)?;
        let inv_s = out
            .inv_s
            .flatten_all()?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?[0];
        let t_backward = Instant::now();
        let grads = total.backward()?;
        let t_optim = Instant::now();
        let factor = train.schedule.factor(it);
        let s1 = &self.config.stage1;
        set_warmup_rates(
            &mut self.adam,
            it,
            self.exposure.as_ref().map(|_| &s1.exposure),
            self.poses.as_ref().map(|_| &s1.pose),
        )?;
        self.adam.step(&grads, factor)?;
        drop(grads);
        let t_end = Instant::now();
        let phases = [
            (t_render - t_sample).as_secs_f64(),
            (t_backward - t_render).as_secs_f64(),
            (t_optim - t_backward).as_secs_f64(),
            (t_end - t_optim).as_secs_f64(),
        ];
        self.iteration += 1;
        self.model.sdf.set_iteration(self.iteration);
        let calibration = match &self.poses {
            Some(p) => pose_metrics(&p.corrections()?),
            None => Vec::new(),
        };
        let seconds = start.elapsed().as_secs_f64();
        self.seconds += seconds;
        Ok(StepStats {
            iteration: self.iteration,
            loss: total_v,
            color: color_v,
            eikonal: eik_v,
            curvature: curv_v,
            curvature_weight,
            psnr: -10.0 * mse.max(1e-20).log10(),
            lr: train.lr * factor,
            inv_s,
            seconds,
            store_seconds,
            phases,
            shaded: out.shaded,
            rays: rays.len(),
            calibration,
        })
    }

    /// Rebuilds the occupancy grid from the current SDF and inv_s when skipping is on, the
    /// iteration is at least `start`, and it is a multiple of `refresh_every` or there is no
    /// grid yet.
    fn refresh_occupancy(&mut self) -> Result<()> {
        let c = &self.config.stage1;
        let model = &self.model;
        c.occupancy.refresh(
            self.iteration,
            &mut self.occupancy,
            |x| model.sdf_values(x, c.output.chunk_points),
            |res| {
                let inv_s = model
                    .variance
                    .inv_s()?
                    .flatten_all()?
                    .to_dtype(DType::F64)?
                    .to_vec1::<f64>()?[0];
                Ok(OccupancyGrid::margin(res, inv_s))
            },
        )
    }

    /// The occupancy grid in use, when skipping is on.
    pub fn occupancy(&self) -> Option<&OccupancyGrid> {
        self.occupancy.as_deref()
    }

    /// The trainer's whole state: weights, Adam moments, sampler state, seconds and config.
    /// Fails when a parameter is not finite (a checkpoint is never written from a diverged
    /// model).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        let mut ck = model_checkpoint(self.iteration, &self.named_pairs(), &self.adam)?;
        ck.set_meta_json(META_SAMPLER, &self.sampler.state())?;
        if let Some(grid) = &self.occupancy {
            ck.set_meta_json(META_OCCUPANCY, grid.as_ref())?;
        }
        ck.set_meta(META_SECONDS, format!("{:?}", self.seconds))?;
        ck.set_meta(META_RUN_CONFIG, self.config.to_toml()?)?;
        Ok(ck)
    }

    /// Continues from a checkpoint written by [`Stage1Trainer::checkpoint`]: weights, optimizer,
    /// sampler, iteration and seconds. Fails (changing nothing of the model) when the checkpoint
    /// does not fit this configuration.
    pub fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        let state: PixelSamplerState = ck.meta_json(META_SAMPLER)?;
        self.sampler
            .restore(&state)
            .context("the checkpoint's pixel sampler does not fit this dataset and config")?;
        ck.restore_model(&self.named_pairs()).context(
            "the checkpoint's networks do not fit this config (were network sizes changed?)",
        )?;
        ck.restore_optimizer(&mut self.adam)?;
        // A grid saved with the checkpoint is the one the uninterrupted run was using; without
        // one (skipping off then) the next step builds it.
        self.occupancy = self
            .config
            .stage1
            .occupancy
            .saved_grid(ck, META_OCCUPANCY)?
            .map(Arc::new);
        self.iteration = ck.iteration;
        self.model.sdf.set_iteration(self.iteration);
        self.seconds = ck
            .meta(META_SECONDS)
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0);
        Ok(())
    }

    /// Renders `camera`'s every pixel with the current networks (deterministic samples), in
    /// chunks of `output.chunk_rays` rays.
    pub fn render_view(&self, camera: &Camera) -> Result<ViewRender> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let rays: Vec<Ray> = (0..h)
            .flat_map(|j| (0..w).map(move |i| (i, j)))
            .map(|(i, j)| camera.pixel_ray(i as u32, j as u32))
            .collect();
        let mut color = Vec::with_capacity(3 * w * h);
        let mut normal = Vec::with_capacity(3 * w * h);
        let mut depth = Vec::with_capacity(w * h);
        let mut opacity = Vec::with_capacity(w * h);
        let params = self.model.params()?;
        let frozen = self.model.sdf.detached(&params.sdf)?;
        let (sdf, fields) = (self.model.sdf.bind(&frozen), self.model.fields(&params));
        for chunk in rays.chunks(self.config.stage1.output.chunk_rays) {
            let out = self
                .renderer
                .render(&sdf, &fields, chunk, self.iteration, None)?;
            let host = |t: &Tensor| -> Result<Vec<f32>> {
                Ok(t.detach().flatten_all()?.to_dtype(DType::F32)?.to_vec1()?)
            };
            let (c, n, d, s) = (
                host(&out.color)?,
                host(&out.normal)?,
                host(&out.depth)?,
                host(&out.weight_sum)?,
            );
            color.extend(c.iter().map(|v| v.clamp(0.0, 1.0)));
            for r in 0..chunk.len() {
                let v = DVec3::new(n[3 * r] as f64, n[3 * r + 1] as f64, n[3 * r + 2] as f64);
                let hit = s[r] > 1e-3;
                let u = if hit {
                    v.normalize_or_zero()
                } else {
                    DVec3::ZERO
                };
                let u = if hit { (u + 1.0) * 0.5 } else { DVec3::ZERO };
                normal.extend([u.x as f32, u.y as f32, u.z as f32]);
                depth.push(if hit { d[r] / s[r] } else { 0.0 });
                opacity.push(s[r].clamp(0.0, 1.0));
            }
        }
        Ok(ViewRender {
            color: Image::from_data(w, h, 3, color)?,
            normal: Image::from_data(w, h, 3, normal)?,
            depth: Image::from_data(w, h, 1, depth)?,
            opacity: Image::from_data(w, h, 1, opacity)?,
        })
    }

    /// Renders the validation view at 1/`output.val_downscale` resolution, writes
    /// `<dir>/<iter>_{color,normal,depth}.png` and returns the PSNR (gamma space) against the
    /// box-downscaled ground truth.
    pub fn validate_images(&self, dir: &Path) -> Result<f64> {
        let ds = self.config.stage1.output.val_downscale;
        let cam = downscaled_camera(&self.val_view.camera, ds);
        let r = self.render_view(&cam)?;
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let it = self.iteration;
        // write_png gamma-encodes linear values: pass decoded values so the files store what
        // the images hold (gamma-space colour, normal and depth maps as they are).
        write_png(
            dir.join(format!("{it:06}_color.png")),
            &r.color.map(decode_gamma),
            PngDepth::Eight,
        )?;
        write_png(
            dir.join(format!("{it:06}_normal.png")),
            &r.normal.map(decode_gamma),
            PngDepth::Eight,
        )?;
        let (lo, hi) = r
            .depth
            .data
            .iter()
            .filter(|&&d| d > 0.0)
            .fold((f32::MAX, f32::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
        let span = if hi > lo { hi - lo } else { 1.0 };
        let depth_vis = r.depth.map(|d| {
            if d > 0.0 {
                decode_gamma(1.0 - 0.8 * (d - lo) / span)
            } else {
                0.0
            }
        });
        write_png(
            dir.join(format!("{it:06}_depth.png")),
            &depth_vis,
            PngDepth::Eight,
        )?;
        let gt = box_downscale(&self.val_view.image, ds as usize).map(encode_gamma);
        let mse = r
            .color
            .data
            .iter()
            .zip(&gt.data)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / r.color.data.len().max(1) as f64;
        Ok(-10.0 * mse.max(1e-20).log10())
    }

    /// Marching cubes of the SDF at level 0 on a `resolution`³ grid over [-1, 1]³, largest
    /// connected component. Fails when the SDF has no zero crossing there.
    pub fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        crate::meshing::extract_mesh(
            &self.model.sdf,
            resolution,
            self.config.stage1.output.chunk_points,
            &format!("iteration {}", self.iteration),
        )
    }
}

impl StepReport for StepStats {
    fn iteration(&self) -> u64 {
        self.iteration
    }

    fn seconds(&self) -> f64 {
        self.seconds
    }

    fn lr(&self) -> f64 {
        self.lr
    }

    fn losses(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("total", self.loss),
            ("color", self.color),
            ("eikonal", self.eikonal),
            ("curvature", self.curvature),
        ]
    }

    fn psnr(&self) -> f64 {
        self.psnr
    }

    fn metrics(&self) -> Vec<(&'static str, serde_json::Value)> {
        vec![
            ("inv_s", self.inv_s.into()),
            ("curvature_weight", self.curvature_weight.into()),
            ("store_seconds", self.store_seconds.into()),
            // Samples per ray in the unit sphere shaded, and skipped in empty cells.
            (
                "shaded_per_ray",
                (self.shaded.foreground as f64 / self.rays.max(1) as f64).into(),
            ),
            (
                "skipped_per_ray",
                (self.shaded.skipped as f64 / self.rays.max(1) as f64).into(),
            ),
        ]
        .into_iter()
        .chain(self.calibration.iter().cloned())
        .collect()
    }

    fn summary(&self) -> String {
        format!(
            "loss {:.4} psnr {:.2} inv_s {:.0}",
            self.loss, self.psnr, self.inv_s
        )
    }
}

impl Stage for Stage1Trainer {
    type Stats = StepStats;

    fn number(&self) -> u32 {
        1
    }

    fn iteration(&self) -> u64 {
        self.iteration
    }

    fn seconds(&self) -> f64 {
        self.seconds
    }

    fn schedule(&self) -> StageSchedule {
        let c = &self.config.stage1;
        StageSchedule {
            iterations: c.train.iterations,
            log_every: c.output.log_every,
            checkpoint_every: c.output.checkpoint_every,
            checkpoints_kept: c.output.checkpoints_kept,
            validate_every: c.output.validate_every,
            mesh_resolution: c.output.mesh_resolution,
        }
    }

    fn start(&mut self, _run: &RunFolder) -> Result<Option<String>> {
        Ok(None)
    }

    fn step(&mut self) -> Result<StepStats> {
        Self::step(self)
    }

    fn checkpoint(&self) -> Result<Checkpoint> {
        Self::checkpoint(self)
    }

    fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        Self::restore(self, ck)
    }

    /// The validation images, and a validation mesh at `output.val_mesh_resolution`
    /// (`<iter>_mesh.ply`; skipped with a note when the SDF has no surface yet).
    fn validate(&self, dir: &Path) -> Result<Validation> {
        let psnr = self.validate_images(dir)?;
        let mut notes = Vec::new();
        match self.extract_mesh(self.config.stage1.output.val_mesh_resolution) {
            Ok(mesh) => write_ply(&dir.join(format!("{:06}_mesh.ply", self.iteration)), &mesh)?,
            Err(e) => notes.push(format!("validation mesh skipped: {e}")),
        }
        Ok(Validation { psnr, notes })
    }

    fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        Self::extract_mesh(self, resolution)
    }
}

/// `camera` with its image 1/`factor` as wide and high (pixel centres map to the same rays
/// as the centres of the corresponding `factor` x `factor` blocks).
pub fn downscaled_camera(camera: &Camera, factor: u32) -> Camera {
    let f = f64::from(factor.max(1));
    let mut c = camera.clone();
    c.width = (camera.width / factor.max(1)).max(1);
    c.height = (camera.height / factor.max(1)).max(1);
    c.k = DMat3::from_diagonal(DVec3::new(1.0 / f, 1.0 / f, 1.0)) * camera.k;
    c
}

/// Box-filter downscale by an integer factor (partial blocks at the edges are dropped).
pub(crate) fn box_downscale(img: &Image, factor: usize) -> Image {
    let f = factor.max(1);
    let (w, h) = ((img.width / f).max(1), (img.height / f).max(1));
    let ch = img.channels;
    let mut out = Image::new(w, h, ch);
    for y in 0..h {
        for x in 0..w {
            let mut acc = vec![0.0f32; ch];
            let mut n = 0.0f32;
            for yy in y * f..((y + 1) * f).min(img.height) {
                for xx in x * f..((x + 1) * f).min(img.width) {
                    for (a, v) in acc.iter_mut().zip(img.pixel(xx, yy)) {
                        *a += v;
                    }
                    n += 1.0;
                }
            }
            for (o, a) in out.pixel_mut(x, y).iter_mut().zip(&acc) {
                *o = a / n.max(1.0);
            }
        }
    }
    out
}
