//! Stage 2 as the engine drives it ([`crate::engine::Stage`]): one training step (a random patch,
//! intersection, edge-aware sampling, collocated shading, the losses, Adam), checkpoints,
//! validation grids, whole-view rendering and mesh extraction.

use std::fs;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use iron_core::camera::Camera;
use std::sync::Arc;

use iron_core::dataset::View;
use iron_core::dataset::training::TrainingViews;
use iron_core::geometry::TriMesh;
use iron_core::image::{PngDepth, decode_gamma, write_png};
use rand::Rng;
use rand_pcg::Pcg64;

use super::model::{FlashShader, Stage2Model, ViewLight};
use super::render::{DTYPE, RenderLight, Stage2Render, psnr_gamma, render_view, validation_grid};
use crate::PointLight;
use crate::brdf::{TensorRoughPlastic, gamma_encode};
use crate::calibration::exposure::EXPOSURE_PARAM;
use crate::calibration::pose::{CorrectedView, POSE_PARAM, PoseCorrection, pose_metrics};
use crate::calibration::{ExposureGains, PoseCorrections, set_warmup_rates, with_calibration};
use crate::checkpoint::Checkpoint;
use crate::config::RunConfig;
use crate::engine::run_folder::META_RUN_CONFIG;
use crate::engine::{RunFolder, Stage, StageSchedule, StepReport, Validation, model_checkpoint};
use crate::fields::{Field, Sdf, SdfField, SdfRequest};
use crate::losses::{
    curvature_loss, eikonal_loss, pyramid_l2_loss, roughness_range_loss, saturation_bound,
    ssim_loss,
};
use crate::occupancy::OccupancyGrid;
use crate::optim::Adam;
use crate::params::Parameters;
use crate::pixel_sampler::{PatchSampler, PatchSamplerState, TargetEncoding};
use crate::renderers::edges::{EdgeConfig, PixelWindow};
use crate::renderers::patch::{PatchOptions, render_patch};
use crate::renderers::surface::{IntersectQueries, points_tensor};
use crate::rng::{STREAM_EIKONAL, stream_rng};
use crate::stage1::trainer::{box_downscale, downscaled_camera};

/// Checkpoint metadata key of the patch sampler's state (JSON).
pub const META_SAMPLER: &str = "stage2.sampler";
/// Checkpoint metadata key of the accumulated stage-2 training seconds.
pub const META_SECONDS: &str = "stage2.seconds";
/// Checkpoint metadata key of the occupancy grid in use (JSON), when skipping is on.
pub const META_OCCUPANCY: &str = "stage2.occupancy";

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
    /// The SDF's learning rate of the step (0 during `train.sdf_warmup`), the schedule's
    /// factor included.
    pub lr_sdf: f64,
    /// The material networks' learning rate, the schedule's factor included.
    pub lr_materials: f64,
    /// The light's learning rate, the schedule's factor included.
    pub lr_light: f64,
    /// Gaussian-pyramid L2 (unweighted).
    pub pyramid: f64,
    /// `1 − SSIM` over the hit/edge pixels (unweighted).
    pub ssim: f64,
    /// Eikonal term on uniform + surface points (unweighted).
    pub eikonal: f64,
    /// Roughness range term (unweighted).
    pub roughness_range: f64,
    /// Curvature term (unweighted; 0 when `train.curvature_weight` is 0).
    pub curvature: f64,
    /// PSNR of the patch in dB (gamma space, every pixel).
    pub psnr: f64,
    /// Fraction of the patch's pixel-centre rays that hit the surface.
    pub hit_fraction: f64,
    /// Edge pixels of the patch (0 with edge sampling off).
    pub edge_pixels: usize,
    /// The light intensity L used by the step.
    pub light: f64,
    /// The learned calibration after the step (the parts stage 2 learns), as metrics:
    /// `flash_offset` `[x, y, z]`, `flash_cone` `k`, `ambient` `[r, g, b]`, and the size of the
    /// pose corrections ([`pose_metrics`]).
    pub calibration: Vec<(&'static str, serde_json::Value)>,
    /// Wall-clock seconds of the step.
    pub seconds: f64,
    /// Seconds of it spent reading the batch's target colours from the image store.
    pub store_seconds: f64,
    /// Seconds of its phases: intersection and edge sampling (no gradient), shading and loss
    /// (forward), backward pass, optimizer update.
    pub phases: [f64; 4],
    /// SDF evaluations of the intersection of the patch's pixel-centre rays.
    pub queries: IntersectQueries,
    /// SDF evaluations of the intersection of the edge pixels' inside/outside rays (empty
    /// without edge pixels). The edge walk's evaluations (S and ∇S) are not counted.
    pub edge_ray_queries: IntersectQueries,
}

/// The stage-2 trainer: model, exposure gains, BRDF tables, optimizer, patch sampler and the
/// training views.
pub struct Stage2Trainer {
    config: RunConfig,
    model: Stage2Model,
    exposure: Option<ExposureGains>,
    poses: Option<PoseCorrections>,
    brdf: TensorRoughPlastic,
    adam: Adam,
    sampler: PatchSampler,
    views: Arc<TrainingViews>,
    val_view: View,
    device: Device,
    /// The grid of the training intersections' empty-space skipping, when
    /// `stage2.occupancy.enabled` (rebuilt every `refresh_every` iterations).
    occupancy: Option<Arc<OccupancyGrid>>,
    iteration: u64,
    seconds: f64,
}

impl Stage2Trainer {
    /// A trainer at iteration 0 for the training views `views`, with the networks of the run's
    /// config (weights still at their initial values: [`Stage::start`] loads stage 1's, or
    /// [`Self::restore`] a stage-2 checkpoint). The light starts at
    /// `light.init_scale · median(‖camera centre‖)²` over the training cameras.
    pub fn new(config: RunConfig, views: Arc<TrainingViews>) -> Result<Self> {
        config.validate()?;
        let c = &config.stage2;
        let device = Device::Cpu;
        let val_view = views.validation_view(c.output.val_view, "stage2.output.val_view")?;
        let light = PointLight::initial_intensity(&views.cameras, c.light.init_scale)
            .context("no training cameras for the light's initial intensity")?;
        // Buffers pooled by the fused kernels for an earlier trainer are not needed any more.
        crate::fused::clear_pool();
        let model = Stage2Model::new(&config, light, DTYPE, &device)
            .context("building the stage-2 networks")?;
        let exposure = ExposureGains::of_config(&c.exposure, views.cameras.len(), DTYPE, &device)?;
        let poses =
            PoseCorrections::of_config(c.pose.enabled, views.cameras.len(), DTYPE, &device)?;
        let brdf = TensorRoughPlastic::iron(DTYPE, &device)?;
        let mut groups = model.param_groups(c);
        groups.extend(exposure.as_ref().map(|e| e.param_group(c.exposure.lr)));
        groups.extend(poses.as_ref().map(|p| p.param_group(c.pose.lr)));
        let adam = Adam::new(groups, c.train.adam)?;
        let sampler = PatchSampler::for_store(&views.store, c.train.patch_size, config.seed)
            .context("train.patch_size")?;
        Ok(Self {
            config,
            model,
            exposure,
            poses,
            brdf,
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

    /// Copies the SDF and radiance (→ diffuse albedo) networks of a stage-1 checkpoint, and its
    /// exposure gains and pose corrections when both stages learn them.
    pub fn init_from_stage1(&mut self, ck: &Checkpoint) -> Result<()> {
        self.model.load_stage1(ck)?;
        if let Some(e) = &self.exposure
            && ck.tensor(EXPOSURE_PARAM).is_some()
        {
            ck.restore_model_partial(&e.named_pairs())
                .context("the stage-1 exposure gains do not fit these training images")?;
        }
        if let Some(p) = &self.poses
            && ck.tensor(POSE_PARAM).is_some()
        {
            ck.restore_model_partial(&p.named_pairs())
                .context("the stage-1 pose corrections do not fit these training cameras")?;
        }
        Ok(())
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

    /// The learned pose corrections of the training cameras (`None` when they are not learned).
    pub fn pose_corrections(&self) -> Result<Option<Vec<PoseCorrection>>> {
        self.poses.as_ref().map(|p| p.corrections()).transpose()
    }

    /// The run's configuration.
    pub fn config(&self) -> &RunConfig {
        &self.config
    }

    /// The networks.
    pub fn model(&self) -> &Stage2Model {
        &self.model
    }

    /// The training cameras' pose corrections, when this stage learns them.
    pub fn poses(&self) -> Option<&PoseCorrections> {
        self.poses.as_ref()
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

    /// Keeps, rebuilds or drops the occupancy grid for this iteration
    /// ([`OccupancyConfig::refresh`]). A cell is occupied when |S| at its centre is within its
    /// half diagonal (the surface is a hard zero crossing here, so stage 1's inv_s term is 0);
    /// the dilation covers gradient norms above 1 and the surface's motion between rebuilds.
    ///
    /// [`OccupancyConfig::refresh`]: crate::occupancy::OccupancyConfig::refresh
    fn refresh_occupancy(&mut self) -> Result<()> {
        let c = &self.config.stage2;
        let model = &self.model;
        c.occupancy.refresh(
            self.iteration,
            &mut self.occupancy,
            |x| model.sdf_values(x, c.output.chunk_points),
            |res| Ok(OccupancyGrid::margin(res, f64::INFINITY)),
        )
    }

    /// One training iteration (docs/method.md §4): the next random patch; intersection of its pixel
    /// rays (no gradient); edge-aware sampling; differentiable surface points of every hit of
    /// the centre, inside and outside rays; collocated shading; edge pixels blended; gamma
    /// 1/2.2; pyramid L2 + SSIM (hit/edge pixels) + eikonal (uniform + surface points) +
    /// roughness range; one Adam step. A non-finite loss is an error naming the iteration and
    /// the terms; the parameters are then left as they were.
    pub fn step(&mut self) -> Result<Stage2StepStats> {
        let start = Instant::now();
        self.refresh_occupancy()?;
        let it = self.iteration;
        let dev = self.device.clone();
        let (patch, target) = self
            .sampler
            .next_batch(&self.views.store, TargetEncoding::Gamma)?;
        let store_seconds = start.elapsed().as_secs_f64();
        let corrected = CorrectedView::of(
            self.poses.as_ref(),
            patch.image,
            &self.views.cameras[patch.image],
        )?;
        let (camera, motion) = (&corrected.camera, corrected.motion.as_ref());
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
        let c = &self.config.stage2;
        let gain = match &self.exposure {
            Some(e) => Some(e.gain(patch.image, 1.0)?),
            None => None,
        };
        let shader = FlashShader {
            model: &self.model,
            params: &params,
            brdf: &self.brdf,
            view: ViewLight {
                camera: Some(camera),
                gain: gain.as_ref(),
                motion,
            },
        };
        let options = PatchOptions {
            intersect: &c.intersect,
            skip: self.occupancy.as_deref(),
            edges: &c.edges,
            blend_edges: true,
            chunk: None,
            pose: motion,
        };
        let render = render_patch(&sdf, &frozen, &shader, camera, &window, &options)
            .with_context(|| format!("rendering the patch of iteration {it}"))?;
        let t_forward = start + std::time::Duration::from_secs_f64(render.trace_seconds);
        let (shading, n_centre, e) = (&render.shading, render.centre_hits, render.edges.len());
        let mask: Vec<f32> = render
            .covered
            .iter()
            .map(|&c| f32::from(u8::from(c)))
            .collect();
        let pred_lin = render.color.reshape((size, size, 3))?;
        let gt = Tensor::from_vec(target.data, (size, size, 3), &dev)?.to_dtype(DTYPE)?;
        let pred = gamma_encode(&pred_lin)?;
        let pred = if c.train.saturation_bound {
            saturation_bound(&pred, &gt)?
        } else {
            pred
        };
        let mask_t = Tensor::from_vec(mask, (size, size), &dev)?.to_dtype(DTYPE)?;
        let pyramid = pyramid_l2_loss(&pred, &gt)?;
        let ssim = ssim_loss(&pred, &gt, Some(&mask_t), c.train.ssim_noise)?;
        let uniform = self.uniform_points(it)?;
        let g_uniform = sdf
            .eval(&uniform, SdfRequest::GRADIENT)?
            .gradient()?
            .clone();
        let grads = match shading {
            Some(s) => Tensor::cat(&[&g_uniform, &s.gradient], 0)?,
            None => g_uniform,
        };
        let eikonal = eikonal_loss(&grads)?;
        let curvature = if c.train.curvature_weight > 0.0 && n_centre > 0 {
            let hit_points: Vec<_> = render
                .centre_hit_pixels()
                .iter()
                .map(|&p| render.hits.points[p])
                .collect();
            let x = points_tensor(&hit_points, DTYPE, &dev)?;
            curvature_loss(sdf.eval(&x, SdfRequest::GRADIENT)?.laplacian()?)?
        } else {
            Tensor::zeros((), DTYPE, &dev)?
        };
        let rough = match shading {
            Some(s) if n_centre > 0 => roughness_range_loss(&s.roughness.narrow(0, 0, n_centre)?)?,
            _ => Tensor::zeros((), DTYPE, &dev)?,
        };
        let t = &c.train;
        let total = ((((pyramid.affine(t.pyramid_weight, 0.0)?
            + ssim.affine(t.ssim_weight, 0.0)?)?
            + eikonal.affine(t.eikonal_weight, 0.0)?)?
            + rough.affine(t.roughness_range_weight, 0.0)?)?
            + curvature.affine(t.curvature_weight, 0.0)?)?;
        let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar()?) };
        let (pyr_v, ssim_v, eik_v, rough_v, curv_v, total_v) = (
            scalar(&pyramid)?,
            scalar(&ssim)?,
            scalar(&eikonal)?,
            scalar(&rough)?,
            scalar(&curvature)?,
            scalar(&total)?,
        );
        if !total_v.is_finite() {
            bail!(
                "the stage-2 loss became {total_v} at iteration {it} (pyramid L2 {pyr_v}, 1 - SSIM \
                 {ssim_v}, eikonal {eik_v}, roughness range {rough_v}, curvature {curv_v}); training stopped, the \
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
        set_warmup_rates(
            &mut self.adam,
            it,
            self.exposure.as_ref().map(|_| &c.exposure),
            self.poses.as_ref().map(|_| &c.pose),
        )?;
        let lr_scale = t.schedule.factor(it);
        self.adam.step(&grads, lr_scale)?;
        drop(grads);
        let t_end = Instant::now();
        let phases = [
            (t_forward - start).as_secs_f64(),
            (t_backward - t_forward).as_secs_f64(),
            (t_optim - t_backward).as_secs_f64(),
            (t_end - t_optim).as_secs_f64(),
        ];
        self.iteration += 1;
        let calibration = self.calibration_metrics()?;
        let seconds = start.elapsed().as_secs_f64();
        self.seconds += seconds;
        Ok(Stage2StepStats {
            iteration: self.iteration,
            loss: total_v,
            lr_sdf: lr_sdf * lr_scale,
            lr_materials: t.lr_materials * lr_scale,
            lr_light: t.lr_light * lr_scale,
            pyramid: pyr_v,
            ssim: ssim_v,
            eikonal: eik_v,
            roughness_range: rough_v,
            curvature: curv_v,
            psnr: -10.0 * mse.max(1e-20).log10(),
            hit_fraction: n_centre as f64 / n_pix.max(1) as f64,
            edge_pixels: e,
            light,
            calibration,
            seconds,
            store_seconds,
            phases,
            queries: render.hits.queries.clone(),
            edge_ray_queries: render.edge_ray_queries.clone(),
        })
    }

    /// The learned flash and ambient light as metrics ([`Stage2StepStats::calibration`]).
    fn calibration_metrics(&self) -> Result<Vec<(&'static str, serde_json::Value)>> {
        let mut m = Vec::new();
        if let Some(f) = &self.model.flash {
            let o = f.offset()?;
            m.push(("flash_offset", serde_json::json!([o.x, o.y, o.z])));
            m.push(("flash_cone", f.cone_exponent()?.into()));
        }
        if let Some(a) = &self.model.ambient {
            m.push(("ambient", serde_json::json!(a.rgb()?)));
        }
        if let Some(c) = self.pose_corrections()? {
            m.extend(pose_metrics(&c));
        }
        Ok(m)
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
        let mut ck = model_checkpoint(self.iteration, &self.named_pairs(), &self.adam)?;
        ck.set_meta_json(META_SAMPLER, &self.sampler.state())?;
        if let Some(grid) = &self.occupancy {
            ck.set_meta_json(META_OCCUPANCY, grid.as_ref())?;
        }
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
        ck.restore_model(&self.named_pairs()).context(
            "the checkpoint's networks do not fit this config (were network sizes changed?)",
        )?;
        ck.restore_optimizer(&mut self.adam)?;
        self.occupancy = self
            .config
            .stage2
            .occupancy
            .saved_grid(ck, META_OCCUPANCY)?
            .map(Arc::new);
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
            RenderLight::Flash,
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
            ("curvature", self.curvature),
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
            ("intersect_points", (self.queries.total() as u64).into()),
            ("empty_rays", (self.queries.empty_rays as u64).into()),
            ("store_seconds", self.store_seconds.into()),
        ]
        .into_iter()
        .chain(self.calibration.iter().cloned())
        .collect()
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
        Self::step(self)
    }

    fn checkpoint(&self) -> Result<Checkpoint> {
        Self::checkpoint(self)
    }

    fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        Self::restore(self, ck)
    }

    fn validate(&self, dir: &Path) -> Result<Validation> {
        Ok(Validation {
            psnr: self.validate_images(dir)?,
            notes: Vec::new(),
        })
    }

    fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        Self::extract_mesh(self, resolution)
    }
}
