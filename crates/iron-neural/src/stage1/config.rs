//! The stage-1 configuration: every knob of docs/method.md §2-§3 plus the trainer's own (intervals,
//! resolutions, chunk sizes): the `stage1` table of the run's config ([`crate::config::RunConfig`],
//! whose `paper` preset holds every value).

use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use crate::optim::AdamConfig;
use crate::renderers::neus::NeusConfig;
use crate::schedule::LrSchedule;
use crate::{BackgroundConfig, RadianceConfig, SdfConfig, VarianceConfig};

/// The stage-1 configuration (`[stage1]` of `RUN/config.toml`). Every field is a key of the
/// presets; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Config {
    /// The SDF network S (with its feature f).
    pub sdf: SdfConfig,
    /// The radiance network (stage 1's colour network; its feature input is the SDF's).
    pub radiance: RadianceConfig,
    /// The NeRF++ background field.
    pub background: BackgroundConfig,
    /// The NeuS variance `inv_s = exp(scale · v)`.
    pub variance: VarianceConfig,
    /// The NeuS volume renderer (samples, up-sampling, annealing).
    pub renderer: NeusConfig,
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
    /// Total training iterations (100k in the paper).
    pub iterations: u64,
    /// Random pixels (rays) of one image per iteration (512).
    pub rays_per_batch: usize,
    /// Adam base learning rate (5e-4), multiplied by the schedule's factor.
    pub lr: f64,
    /// Weight of the eikonal term in the loss (0.1).
    pub eikonal_weight: f64,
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
    /// The validation view is rendered at 1/`val_downscale` of its resolution.
    pub val_downscale: u32,
    /// Marching-cubes resolution (samples per axis over [-1, 1]³) of the validation meshes.
    pub val_mesh_resolution: usize,
    /// Marching-cubes resolution of the final `mesh.ply`.
    pub mesh_resolution: usize,
    /// Rays per chunk when rendering validation images.
    pub chunk_rays: usize,
    /// Points per chunk when sampling the SDF on a grid.
    pub chunk_points: usize,
}

impl Stage1Config {
    /// Checks the settings together; errors name the key to fix.
    pub fn validate(&self) -> Result<()> {
        self.sdf.mlp_config().validate().context("sdf")?;
        self.radiance
            .mlp_config(self.sdf.feature_size)
            .validate()
            .context("radiance")?;
        self.renderer.validate().context("renderer")?;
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
            t.eikonal_weight.is_finite() && t.eikonal_weight >= 0.0,
            "train.eikonal_weight must be non-negative, got {}",
            t.eikonal_weight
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
        ensure!(
            (2..=2048).contains(&o.mesh_resolution),
            "output.mesh_resolution must be in 2..=2048, got {}",
            o.mesh_resolution
        );
        ensure!(
            (2..=2048).contains(&o.val_mesh_resolution),
            "output.val_mesh_resolution must be in 2..=2048, got {}",
            o.val_mesh_resolution
        );
        ensure!(o.chunk_rays >= 1, "output.chunk_rays must be at least 1");
        ensure!(
            o.chunk_points >= 1,
            "output.chunk_points must be at least 1"
        );
        Ok(())
    }
}
