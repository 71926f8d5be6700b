//! The stage-2 configuration: every knob of docs/method.md §2 (material heads, light) and §4
//! (intersection, edge sampling, losses, optimizer) plus the trainer's own (intervals,
//! resolutions, chunk sizes): the `stage2` table of the run's config
//! ([`crate::config::RunConfig`], whose `paper` preset holds every value).
//!
//! The SDF and diffuse-albedo networks are **not** configured here: they are stage 1's SDF and
//! radiance networks (`stage1.sdf`, `stage1.radiance`), and the material heads take the SDF
//! feature of width `stage1.sdf.feature_size`.
//!
//! Every size has an upper bound ([`crate::config::bounds`], named next to each key below and
//! for the heads, the intersection and the edge search in [`Stage2Config`]'s fields), checked by
//! [`Stage2Config::validate`] when the config is resolved.

use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use crate::calibration::{AmbientConfig, ExposureConfig, FlashConfig, PoseConfig};
use crate::fields::texture::TextureConfig;
use crate::occupancy::OccupancyConfig;

use crate::config::bounds::{
    MAX_CHUNK_POINTS, MAX_CHUNK_RAYS, MAX_EIKONAL_POINTS, MAX_ITERATIONS, MAX_MESH_RESOLUTION,
    MAX_PATCH_SIZE, MAX_POINTS_PER_EVAL, MAX_SAMPLES, MAX_STEPS, MAX_VAL_DOWNSCALE, ensure_at_most,
    ensure_network_bounds, ensure_size_at_most,
};
use crate::optim::AdamConfig;
use crate::renderers::edges::EdgeConfig;
use crate::renderers::surface::IntersectConfig;
use crate::schedule::LrSchedule;
use crate::{MaterialHeadConfig, SpecularAlbedoConfig};

/// The stage-2 configuration (`[stage2]` of `RUN/config.toml`). Every field is a key of the
/// presets; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Config {
    /// The specular-albedo head κ (`metal = true` keeps 3 coloured channels). `width` at most
    /// [`crate::config::bounds::MAX_WIDTH`], `hidden_layers` at most
    /// [`crate::config::bounds::MAX_HIDDEN_LAYERS`], `pos_freqs` at most
    /// [`crate::config::bounds::MAX_FREQS`].
    pub specular: SpecularAlbedoConfig,
    /// The roughness head α (the bounds of the specular head).
    pub roughness: MaterialHeadConfig,
    /// The hash-grid texture of the materials (`enabled = false`: the paper's materials).
    pub texture: TextureConfig,
    /// The learned collocated point light.
    pub light: LightConfig,
    /// Per-image exposure gains ([`crate::calibration::exposure`]; they start from stage 1's
    /// when it learned them).
    pub exposure: ExposureConfig,
    /// The flash's offset from the camera centre and its falloff ([`crate::calibration::flash`]).
    pub flash: FlashConfig,
    /// A constant ambient light shading the diffuse albedo ([`crate::calibration::ambient`]).
    pub ambient: AmbientConfig,
    /// Camera refinement: a rotation and a translation of every training camera
    /// ([`crate::calibration::pose`]). A config written before the key existed (checkpoints
    /// of earlier runs) reads as refinement off.
    #[serde(default = "PoseConfig::stage2_default")]
    pub pose: PoseConfig,
    /// Empty-space skipping of the training intersections by an occupancy grid of the SDF
    /// ([`crate::occupancy`], [`crate::renderers::surface::intersect_skipping`]); a config
    /// written before the key existed reads as off.
    #[serde(default = "OccupancyConfig::stage2_default")]
    pub occupancy: OccupancyConfig,
    /// Ray–surface intersection (no gradient). `max_steps` at most [`MAX_STEPS`],
    /// `dense_samples` at most [`MAX_SAMPLES`], `max_points_per_eval` at most
    /// [`MAX_POINTS_PER_EVAL`].
    pub intersect: IntersectConfig,
    /// Edge-aware sampling (`enabled = false` is `--no-edge-sampling`). `max_steps` at most
    /// [`MAX_STEPS`], `max_points_per_eval` at most [`MAX_POINTS_PER_EVAL`].
    pub edges: EdgeConfig,
    /// Optimization.
    pub train: Stage2TrainConfig,
    /// Logging, checkpoints, validation and mesh extraction.
    pub output: Stage2OutputConfig,
    /// How the networks are evaluated (`nn.fused`).
    pub nn: crate::mlp::NnConfig,
}

/// The light's initialization.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// L starts at `init_scale · median(‖camera centre‖)²` over the training cameras (IRON: 8),
    /// so that the irradiance `L / d²` at the object is about `init_scale`.
    pub init_scale: f64,
}

/// Optimization settings of stage 2 (docs/method.md §4: constant learning rates, unless
/// `schedule` decays them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2TrainConfig {
    /// Total stage-2 iterations (50k in the paper; at most [`MAX_ITERATIONS`]).
    pub iterations: u64,
    /// Side of the square patch rendered per iteration, in pixels (128; 16 to
    /// [`MAX_PATCH_SIZE`], and at most the training images' width and height).
    pub patch_size: u32,
    /// Adam learning rate of the SDF network (1e-5).
    pub lr_sdf: f64,
    /// Iterations at the start during which the SDF is not updated (its learning rate is 0)
    /// while the materials and the light adapt to stage 1's surface (0: IRON has no such
    /// phase). Stage 1's colours start the diffuse albedo several times too bright under the
    /// initial light, and until the materials have absorbed that, the photometric loss pulls
    /// the silhouette inward.
    pub sdf_warmup: u64,
    /// Adam learning rate of the material networks: diffuse, specular, roughness (1e-4).
    pub lr_materials: f64,
    /// Adam learning rate of the light intensity (1e-2).
    pub lr_light: f64,
    /// Weight of the Gaussian-pyramid L2 (1).
    pub pyramid_weight: f64,
    /// Weight of `1 − SSIM` over the hit/edge pixels (1).
    pub ssim_weight: f64,
    /// The photos' noise deviation in gamma-encoded values (0–1), which the SSIM term removes
    /// from the photos' window variance ([`crate::losses::ssim_map_denoised`]; `iron check`
    /// prints it in 8-bit steps: divide by 255). Not in the paper: 0, none, also in configs
    /// written before the key existed.
    #[serde(default)]
    pub ssim_noise: f64,
    /// Weight of the eikonal term on uniform + surface points (0.1).
    pub eikonal_weight: f64,
    /// Uniform eikonal points in [-1, 1]³ per iteration (8192; at most
    /// [`MAX_EIKONAL_POINTS`]).
    pub eikonal_points: usize,
    /// Weight of the roughness range term `mean relu(α − 0.5)` (0.1).
    pub roughness_range_weight: f64,
    /// Weight of Neuralangelo's curvature term, mean |ΔS| at the patch's surface points
    /// ([`crate::losses::curvature_loss`]; not in the paper: 0, also in configs written before
    /// the key existed). Only the hash-grid SDF computes ΔS, so a positive weight needs
    /// `stage1.sdf.field = "hash"`.
    #[serde(default)]
    pub curvature_weight: f64,
    /// The photos' clipped pixels count as lower bounds in the pyramid and SSIM terms
    /// ([`crate::losses::saturation_bound`]; not in the paper, off by default and in configs
    /// written before the key existed).
    #[serde(default)]
    pub saturation_bound: bool,
    /// Adam's betas and epsilon (PyTorch defaults).
    pub adam: AdamConfig,
    /// The factor on every group's learning rate ([`LrSchedule`]; not in the paper, whose
    /// rates are constant: paper.toml holds a cosine with `alpha = 1`, a factor of exactly 1,
    /// and configs written before the key existed read [`LrSchedule::Constant`]). A decay to
    /// `alpha < 1` at `end`, after `hold` iterations at 1, settles the networks and the light,
    /// which at a constant rate keep moving with each patch drawn (`cpu`: hold 2000 of 3000).
    #[serde(default = "Stage2TrainConfig::constant_schedule")]
    pub schedule: LrSchedule,
}

impl Stage2TrainConfig {
    /// The schedule of configs written before `train.schedule` existed: IRON's constant rates.
    fn constant_schedule() -> LrSchedule {
        LrSchedule::Constant
    }
}

/// What the stage-2 trainer writes and how it evaluates the networks outside training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2OutputConfig {
    /// A line of `RUN/metrics.jsonl` every this many iterations (0: only the last one).
    pub log_every: u64,
    /// A checkpoint every this many iterations (0: only at the end and on Ctrl-C).
    pub checkpoint_every: u64,
    /// Checkpoints kept in `RUN/stage2/` (older ones are deleted; at least 1).
    pub checkpoints_kept: usize,
    /// A validation grid image every this many iterations and at the end (0: never).
    pub validate_every: u64,
    /// Index of the validation view in the test split (the train split when there is none).
    pub val_view: usize,
    /// The validation view is rendered at 1/`val_downscale` of its resolution (at most
    /// [`MAX_VAL_DOWNSCALE`]; at least one pixel remains).
    pub val_downscale: u32,
    /// Marching-cubes resolution (samples per axis over [-1, 1]³) of the final `mesh.ply` (2 to
    /// [`MAX_MESH_RESOLUTION`]).
    pub mesh_resolution: usize,
    /// Rays per chunk when rendering whole views (at most [`MAX_CHUNK_RAYS`]).
    pub chunk_rays: usize,
    /// Points per chunk when sampling the SDF on a grid (at most [`MAX_CHUNK_POINTS`]).
    pub chunk_points: usize,
}

impl Stage2Config {
    /// Checks the settings together, and every size against its upper bound
    /// ([`crate::config::bounds`]); errors name the key to fix.
    pub fn validate(&self) -> Result<()> {
        self.check_bounds()?;
        self.intersect.validate().context("intersect")?;
        self.occupancy.validate("occupancy")?;
        self.edges.validate().context("edges")?;
        self.texture.hash.validate("texture.hash")?;
        ensure!(
            self.texture.lr.is_finite() && self.texture.lr > 0.0,
            "texture.lr must be positive, got {}",
            self.texture.lr
        );
        self.exposure.validate()?;
        self.flash.validate()?;
        self.ambient.validate()?;
        self.pose.validate()?;
        let l = &self.light;
        ensure!(
            l.init_scale.is_finite() && l.init_scale > 0.0,
            "light.init_scale must be positive, got {}",
            l.init_scale
        );
        let t = &self.train;
        ensure!(t.iterations >= 1, "train.iterations must be at least 1");
        ensure!(
            t.patch_size >= 16,
            "train.patch_size must be at least 16 (the pyramid L2 has 5 levels), got {}",
            t.patch_size
        );
        for (k, v) in [
            ("train.lr_sdf", t.lr_sdf),
            ("train.lr_materials", t.lr_materials),
            ("train.lr_light", t.lr_light),
            ("train.pyramid_weight", t.pyramid_weight),
            ("train.ssim_weight", t.ssim_weight),
            ("train.ssim_noise", t.ssim_noise),
            ("train.eikonal_weight", t.eikonal_weight),
            ("train.roughness_range_weight", t.roughness_range_weight),
            ("train.curvature_weight", t.curvature_weight),
        ] {
            ensure!(
                v.is_finite() && v >= 0.0,
                "{k} must be finite and non-negative, got {v}"
            );
        }
        t.adam.validate().context("train.adam")?;
        t.schedule.validate().context("train.schedule")?;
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
            o.mesh_resolution >= 2,
            "output.mesh_resolution must be at least 2 (samples per axis), got {}",
            o.mesh_resolution
        );
        ensure!(o.chunk_rays >= 1, "output.chunk_rays must be at least 1");
        ensure!(
            o.chunk_points >= 1,
            "output.chunk_points must be at least 1"
        );
        Ok(())
    }

    /// Every size against its upper bound ([`crate::config::bounds`]).
    fn check_bounds(&self) -> Result<()> {
        for (name, h) in [
            ("specular.head", &self.specular.head),
            ("roughness", &self.roughness),
        ] {
            ensure_network_bounds(
                name,
                h.width,
                h.hidden_layers,
                &[("pos_freqs", h.pos_freqs)],
            )?;
        }
        let (i, e) = (&self.intersect, &self.edges);
        for (key, v, max) in [
            ("intersect.max_steps", i.max_steps, MAX_STEPS),
            ("intersect.dense_samples", i.dense_samples, MAX_SAMPLES),
            (
                "intersect.max_points_per_eval",
                i.max_points_per_eval,
                MAX_POINTS_PER_EVAL,
            ),
            ("edges.max_steps", e.max_steps, MAX_STEPS),
            (
                "edges.max_points_per_eval",
                e.max_points_per_eval,
                MAX_POINTS_PER_EVAL,
            ),
        ] {
            ensure_size_at_most(key, v, max)?;
        }
        let (t, o) = (&self.train, &self.output);
        ensure_at_most("train.iterations", t.iterations, MAX_ITERATIONS)?;
        ensure_at_most("train.patch_size", t.patch_size, MAX_PATCH_SIZE)?;
        ensure_size_at_most("train.eikonal_points", t.eikonal_points, MAX_EIKONAL_POINTS)?;
        ensure_at_most("output.val_downscale", o.val_downscale, MAX_VAL_DOWNSCALE)?;
        for (key, v, max) in [
            (
                "output.mesh_resolution",
                o.mesh_resolution,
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

#[cfg(test)]
mod tests {
    use crate::config::RunConfig;

    /// The paper preset is docs/method.md §4, number by number.
    #[test]
    fn paper_preset_is_method_section_4() {
        let c = RunConfig::paper().stage2;
        let t = &c.train;
        assert_eq!((t.iterations, t.patch_size), (50_000, 128));
        assert_eq!((t.lr_sdf, t.lr_materials, t.lr_light), (1e-5, 1e-4, 1e-2));
        assert_eq!(
            (t.pyramid_weight, t.ssim_weight, t.eikonal_weight),
            (1.0, 1.0, 0.1)
        );
        assert_eq!(t.roughness_range_weight, 0.1);
        assert_eq!(t.eikonal_points, 8192);
        assert_eq!(t.sdf_warmup, 0);
        let e = &c.edges;
        assert!(e.enabled);
        assert_eq!(
            (
                e.depth_threshold,
                e.max_steps,
                e.tangency,
                e.step,
                e.disk_radius
            ),
            (1e-2, 16, 5e-2, 1e-3, 0.707)
        );
        let i = &c.intersect;
        assert_eq!(
            (i.max_steps, i.converge_eps, i.dense_samples, i.bisect_tol),
            (16, 5e-5, 128, 1e-4)
        );
        assert!(!i.exit_search);
        let (k, a) = (&c.specular.head, &c.roughness);
        assert!(!c.specular.metal);
        for h in [k, a] {
            assert_eq!((h.pos_freqs, h.hidden_layers, h.width), (6, 4, 256));
            assert!(h.skips.is_empty() && h.weight_norm);
            assert_eq!(h.output_scale, 0.1);
        }
        assert_eq!((k.output_bias, k.output_offset), (0.4, 0.0));
        assert_eq!((a.output_bias, a.output_offset), (0.1, 0.01));
        assert_eq!(c.light.init_scale, 8.0);
        assert_eq!(t.adam, crate::optim::AdamConfig::default());
    }

    #[test]
    fn a_bad_value_is_refused_naming_the_key() {
        let bad = RunConfig::resolve(
            RunConfig::builtin("cpu").unwrap(),
            &["stage2.train.patch_size=8"],
        );
        assert!(format!("{:#}", bad.unwrap_err()).contains("patch_size"));
    }

    /// The paper's rates are constant: its schedule's factor is exactly 1 at every iteration,
    /// as is that of a config written before `train.schedule` and `train.curvature_weight`
    /// existed, which has no curvature term either.
    #[test]
    fn the_paper_schedule_is_constant_and_old_configs_read_it() {
        let t = RunConfig::paper().stage2.train;
        assert!(
            (0..60_000)
                .step_by(7)
                .all(|it| t.schedule.factor(it) == 1.0)
        );
        assert_eq!(t.curvature_weight, 0.0);
        let text = RunConfig::paper().to_toml().unwrap();
        let mut doc: toml::Table = toml::from_str(&text).unwrap();
        let mut train = doc["stage2"]["train"].as_table().unwrap().clone();
        assert!(train.remove("schedule").is_some());
        assert!(train.remove("curvature_weight").is_some());
        doc.get_mut("stage2").unwrap().as_table_mut().unwrap()["train"] = train.into();
        let old = RunConfig::from_toml("old", &toml::to_string(&doc).unwrap()).unwrap();
        assert_eq!(
            old.stage2.train.schedule,
            crate::schedule::LrSchedule::Constant
        );
        assert_eq!(old.stage2.train.curvature_weight, 0.0);
    }

    /// Only the hash-grid SDF computes the Laplacian of the curvature term: a positive weight
    /// with the MLP SDF is refused, naming the key.
    #[test]
    fn the_curvature_term_needs_the_hash_sdf() {
        for stage in [1, 2] {
            let key = [format!("stage{stage}.train.curvature_weight=1e-3")];
            let bad = RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &key);
            let e = format!("{:#}", bad.unwrap_err());
            assert!(
                e.contains(&format!("stage{stage}"))
                    && e.contains("train.curvature_weight")
                    && e.contains("hash"),
                "{e}"
            );
            let fast = RunConfig::resolve(RunConfig::builtin("fast").unwrap(), &key).unwrap();
            let weight = match stage {
                1 => fast.stage1.train.curvature_weight,
                _ => fast.stage2.train.curvature_weight,
            };
            assert_eq!(weight, 1e-3);
        }
        // Stage 1's keys read 0 and false in a config written before they existed.
        let fast = RunConfig::resolve(RunConfig::builtin("fast").unwrap(), &[] as &[&str]).unwrap();
        let text = fast.to_toml().unwrap();
        let mut doc: toml::Table = toml::from_str(&text).unwrap();
        let stage1 = doc.get_mut("stage1").unwrap().as_table_mut().unwrap();
        let train = stage1.get_mut("train").unwrap().as_table_mut().unwrap();
        assert!(train.remove("curvature_weight").is_some());
        assert!(train.remove("curvature_decay").is_some());
        let old = RunConfig::from_toml("old", &toml::to_string(&doc).unwrap()).unwrap();
        assert_eq!(old.stage1.train.curvature_weight, 0.0);
        assert!(!old.stage1.train.curvature_decay);
        let negative = ["stage1.train.curvature_weight=-1"];
        let e = RunConfig::resolve(RunConfig::builtin("fast").unwrap(), &negative).unwrap_err();
        assert!(format!("{e:#}").contains("non-negative"), "{e:#}");
    }
}
