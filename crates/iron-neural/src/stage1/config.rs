//! The stage-1 configuration: every knob of docs/method.md §2-§3 plus the trainer's own (intervals,
//! resolutions, chunk sizes): the `stage1` table of the run's config ([`crate::config::RunConfig`],
//! whose `paper` preset holds every value).
//!
//! Every size has an upper bound ([`crate::config::bounds`], named next to each key below and
//! for the networks and the renderer in [`Stage1Config`]'s fields), checked by
//! [`Stage1Config::validate`] when the config is resolved.

use crate::calibration::{ExposureConfig, PoseConfig};
use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use crate::config::bounds::{
    MAX_CHUNK_POINTS, MAX_CHUNK_RAYS, MAX_ITERATIONS, MAX_MESH_RESOLUTION, MAX_RAYS_PER_BATCH,
    MAX_SAMPLES, MAX_VAL_DOWNSCALE, MAX_WIDTH, ensure_at_most, ensure_network_bounds,
    ensure_size_at_most,
};
use crate::occupancy::OccupancyConfig;
use crate::optim::AdamConfig;
use crate::renderers::neus::NeusConfig;
use crate::schedule::LrSchedule;
use crate::{BackgroundConfig, RadianceConfig, SdfConfig, VarianceConfig};

/// The stage-1 configuration (`[stage1]` of `RUN/config.toml`). Every field is a key of the
/// presets; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Config {
    /// The SDF network S (with its feature f). `width` and `feature_size` at most
    /// [`MAX_WIDTH`], `hidden_layers` at most [`crate::config::bounds::MAX_HIDDEN_LAYERS`],
    /// `n_freqs` at most [`crate::config::bounds::MAX_FREQS`].
    pub sdf: SdfConfig,
    /// The radiance network (stage 1's colour network; its feature input is the SDF's). Its
    /// shape has the SDF's bounds (`pos_freqs` and `dir_freqs` those of `n_freqs`).
    pub radiance: RadianceConfig,
    /// The NeRF++ background field. Its shape has the SDF's bounds (`view_width` that of
    /// `width`).
    pub background: BackgroundConfig,
    /// The NeuS variance `inv_s = exp(scale · v)`.
    pub variance: VarianceConfig,
    /// The NeuS volume renderer (samples, up-sampling, annealing). `n_samples`,
    /// `n_importance` and `n_outside` at most [`MAX_SAMPLES`] each.
    pub renderer: NeusConfig,
    /// Empty-space skipping by an occupancy grid of the SDF ([`crate::occupancy`]).
    pub occupancy: OccupancyConfig,
    /// Per-image exposure gains ([`crate::calibration::exposure`]).
    pub exposure: ExposureConfig,
    /// Camera refinement ([`crate::calibration::pose`]; stage 2 starts from stage 1's
    /// corrections when both learn them). A config written before the key existed reads as
    /// refinement off.
    #[serde(default = "PoseConfig::stage1_default")]
    pub pose: PoseConfig,
    /// Optimization.
    pub train: TrainConfig,
    /// Logging, checkpoints, validation and mesh extraction.
    pub output: OutputConfig,
    /// How the networks are evaluated (`nn.fused`).
    pub nn: crate::mlp::NnConfig,
}

/// Optimization settings of stage 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Total training iterations (100k in the paper; at most [`MAX_ITERATIONS`]).
    pub iterations: u64,
    /// Random pixels (rays) of one image per iteration (512; at most [`MAX_RAYS_PER_BATCH`]).
    pub rays_per_batch: usize,
    /// Adam base learning rate (5e-4), multiplied by the schedule's factor.
    pub lr: f64,
    /// The learning rate of a hash-grid SDF's table (instant-NGP's 1e-2), with the same
    /// schedule; the other parameters take `lr`. The paper's field has no table.
    pub lr_grid: f64,
    /// Weight of the eikonal term in the loss (0.1).
    pub eikonal_weight: f64,
    /// Weight of Neuralangelo's curvature term, mean |ΔS| over the samples in the unit sphere
    /// ([`crate::losses::curvature_loss`]; not in the paper: 0, also in configs written before
    /// the key existed). Only the hash-grid SDF computes ΔS, so a positive weight needs
    /// `sdf.field = "hash"`.
    #[serde(default)]
    pub curvature_weight: f64,
    /// Neuralangelo's decay of the curvature weight as levels open (§3.2 of its paper): the
    /// weight used is `curvature_weight / (N_a / N_0)`, N_a the resolution of the finest active
    /// level and N_0 the coarsest's, so that it shrinks with the finite-difference step that
    /// measures ΔS ([`crate::fields::SdfField::level_refinement`]). Needs a positive weight.
    /// Off (a constant weight) by default and in configs written before the key existed.
    #[serde(default)]
    pub curvature_decay: bool,
    /// The photos' clipped pixels count as lower bounds in the colour term
    /// ([`crate::losses::saturation_bound`]; not in the paper, off by default and in configs
    /// written before the key existed).
    #[serde(default)]
    pub saturation_bound: bool,
    /// Learning-rate schedule (NeuS: 5k warm-up, cosine to 0.05x at 100k).
    pub schedule: LrSchedule,
    /// Adam's betas and epsilon (PyTorch defaults).
    pub adam: AdamConfig,
}

/// What the trainer writes and how it evaluates the networks outside training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// A line of `RUN/metrics.jsonl` every this many iterations (0: only the last one).
    pub log_every: u64,
    /// A checkpoint every this many iterations (0: only at the end and on Ctrl-C).
    pub checkpoint_every: u64,
    /// Checkpoints kept in `RUN/stage1/` (older ones are deleted; at least 1).
    pub checkpoints_kept: usize,
    /// Validation images and a low-resolution mesh every this many iterations (0: never).
    pub validate_every: u64,
    /// Index of the validation view in the test split (the train split when there is none).
    pub val_view: usize,
    /// The validation view is rendered at 1/`val_downscale` of its resolution (at most
    /// [`MAX_VAL_DOWNSCALE`]; at least one pixel remains).
    pub val_downscale: u32,
    /// Marching-cubes resolution (samples per axis over [-1, 1]³) of the validation meshes
    /// (2 to [`MAX_MESH_RESOLUTION`]).
    pub val_mesh_resolution: usize,
    /// Marching-cubes resolution of the final `mesh.ply` (2 to [`MAX_MESH_RESOLUTION`]).
    pub mesh_resolution: usize,
    /// Rays per chunk when rendering validation images (at most [`MAX_CHUNK_RAYS`]).
    pub chunk_rays: usize,
    /// Points per chunk when sampling the SDF on a grid (at most [`MAX_CHUNK_POINTS`]).
    pub chunk_points: usize,
}

impl Stage1Config {
    /// Checks the settings together, and every size against its upper bound
    /// ([`crate::config::bounds`]); errors name the key to fix.
    pub fn validate(&self) -> Result<()> {
        self.check_bounds()?;
        self.sdf.hash.validate("sdf.hash")?;
        self.sdf.validate_gradient_step("sdf")?;
        self.sdf.mlp_config().validate().context("sdf")?;
        self.radiance
            .mlp_config(self.sdf.feature_size)
            .validate()
            .context("radiance")?;
        self.renderer.validate().context("renderer")?;
        self.occupancy.validate("occupancy")?;
        self.exposure.validate()?;
        self.pose.validate()?;
        let t = &self.train;
        ensure!(t.iterations >= 1, "train.iterations must be at least 1");
        ensure!(
            t.rays_per_batch >= 1,
            "train.rays_per_batch must be at least 1"
        );
        ensure!(
            t.lr.is_finite() && t.lr > 0.0,
            "train.lr must be positive, got {}",
            t.lr
        );
        ensure!(
            t.lr_grid.is_finite() && t.lr_grid > 0.0,
            "train.lr_grid must be positive, got {}",
            t.lr_grid
        );
        for (k, v) in [
            ("train.eikonal_weight", t.eikonal_weight),
            ("train.curvature_weight", t.curvature_weight),
        ] {
            ensure!(
                v.is_finite() && v >= 0.0,
                "{k} must be finite and non-negative, got {v}"
            );
        }
        self.sdf
            .check_curvature_weight("train.curvature_weight", t.curvature_weight)?;
        ensure!(
            !t.curvature_decay || t.curvature_weight > 0.0,
            "train.curvature_decay is true but train.curvature_weight is 0: set a positive \
             weight for it to decay, or curvature_decay = false"
        );
        t.schedule.validate().context("train.schedule")?;
        t.adam.validate().context("train.adam")?;
        let o = &self.output;
        ensure!(
            o.checkpoints_kept >= 1,
            "output.checkpoints_kept must be at least 1"
        );
        ensure!(
            o.val_downscale >= 1,
            "output.val_downscale must be at least 1"
        );
        for (key, r) in [
            ("output.mesh_resolution", o.mesh_resolution),
            ("output.val_mesh_resolution", o.val_mesh_resolution),
        ] {
            ensure!(
                r >= 2,
                "{key} must be at least 2 (samples per axis), got {r}"
            );
        }
        ensure!(o.chunk_rays >= 1, "output.chunk_rays must be at least 1");
        ensure!(
            o.chunk_points >= 1,
            "output.chunk_points must be at least 1"
        );
        Ok(())
    }

    /// Every size against its upper bound ([`crate::config::bounds`]).
    fn check_bounds(&self) -> Result<()> {
        let (s, r, b) = (&self.sdf, &self.radiance, &self.background);
        ensure_network_bounds("sdf", s.width, s.hidden_layers, &[("n_freqs", s.n_freqs)])?;
        ensure_size_at_most("sdf.feature_size", s.feature_size, MAX_WIDTH)?;
        ensure_network_bounds(
            "radiance",
            r.width,
            r.hidden_layers,
            &[("pos_freqs", r.pos_freqs), ("dir_freqs", r.dir_freqs)],
        )?;
        ensure_network_bounds(
            "background",
            b.width,
            b.hidden_layers,
            &[("pos_freqs", b.pos_freqs), ("dir_freqs", b.dir_freqs)],
        )?;
        ensure_size_at_most("background.view_width", b.view_width, MAX_WIDTH)?;
        let n = &self.renderer;
        for (key, v) in [
            ("renderer.n_samples", n.n_samples),
            ("renderer.n_importance", n.n_importance),
            ("renderer.n_outside", n.n_outside),
        ] {
            ensure_size_at_most(key, v, MAX_SAMPLES)?;
        }
        let (t, o) = (&self.train, &self.output);
        ensure_at_most("train.iterations", t.iterations, MAX_ITERATIONS)?;
        ensure_size_at_most("train.rays_per_batch", t.rays_per_batch, MAX_RAYS_PER_BATCH)?;
        ensure_at_most("output.val_downscale", o.val_downscale, MAX_VAL_DOWNSCALE)?;
        for (key, v, max) in [
            (
                "output.mesh_resolution",
                o.mesh_resolution,
                MAX_MESH_RESOLUTION,
            ),
            (
                "output.val_mesh_resolution",
                o.val_mesh_resolution,
                MAX_MESH_RESOLUTION,
            ),
            ("output.chunk_rays", o.chunk_rays, MAX_CHUNK_RAYS),
            ("output.chunk_points", o.chunk_points, MAX_CHUNK_POINTS),
        ] {
            ensure_size_at_most(key, v, max)?;
        }
        Ok(())
    }
}
