//! The stage-2 configuration: every knob of docs/method.md §2 (material heads, light) and §4
//! (intersection, edge sampling, losses, optimizer) plus the trainer's own (intervals,
//! resolutions, chunk sizes), with the `paper` and `cpu` presets as embedded TOML files.
//!
//! The SDF and diffuse-albedo networks are **not** configured here: they are stage 1's SDF and
//! radiance networks, so their shapes are those of the stage-1 run (read from the stage-1
//! checkpoint's resolved config). The material heads' `feature_size` is likewise set to the
//! stage-1 SDF's feature width when the model is built.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use serde::{Deserialize, Serialize};

use crate::config::Preset;
use crate::optim::AdamConfig;
use crate::renderers::edges::EdgeConfig;
use crate::renderers::surface::IntersectConfig;
use crate::{MaterialHeadConfig, SpecularAlbedoConfig};

/// The `paper` preset: every value of docs/method.md (IRON's stage 2).
pub const PAPER_PRESET: &str = include_str!("../../presets/stage2_paper.toml");
/// The `cpu` preset: sized for a 2-core machine (the file says what was reduced and why).
pub const CPU_PRESET: &str = include_str!("../../presets/stage2_cpu.toml");
/// Names of the built-in presets, for help texts and errors.
pub const PRESET_NAMES: [&str; 2] = ["paper", "cpu"];

/// The whole stage-2 configuration (`RUN/stage2/config.toml`). Every field is a key of the
/// presets; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Config {
    /// Seed of everything random in stage 2: material-head weights, patches, eikonal points.
    pub seed: u64,
    /// The specular-albedo head κ (`metal = true` keeps 3 coloured channels).
    pub specular: SpecularAlbedoConfig,
    /// The roughness head α.
    pub roughness: MaterialHeadConfig,
    /// The learned collocated point light.
    pub light: LightConfig,
    /// Ray–surface intersection (no gradient).
    pub intersect: IntersectConfig,
    /// Edge-aware sampling (`enabled = false` is `--no-edge-sampling`).
    pub edges: EdgeConfig,
    /// Optimization.
    pub train: Stage2TrainConfig,
    /// Logging, checkpoints, validation and mesh extraction.
    pub output: Stage2OutputConfig,
    /// How the networks are evaluated (`nn.fused`; absent in configs written before it: on).
    #[serde(default)]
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

/// Optimization settings of stage 2 (constant learning rates, docs/method.md §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2TrainConfig {
    /// Total stage-2 iterations (50k in the paper).
    pub iterations: u64,
    /// Side of the square patch rendered per iteration, in pixels (128).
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
    /// Weight of the eikonal term on uniform + surface points (0.1).
    pub eikonal_weight: f64,
    /// Uniform eikonal points in [-1, 1]³ per iteration (8192).
    pub eikonal_points: usize,
    /// Weight of the roughness range term `mean relu(α − 0.5)` (0.1).
    pub roughness_range_weight: f64,
    /// Adam's betas and epsilon (PyTorch defaults).
    pub adam: AdamConfig,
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
    /// The validation view is rendered at 1/`val_downscale` of its resolution.
    pub val_downscale: u32,
    /// Marching-cubes resolution (samples per axis over [-1, 1]³) of the final `mesh.ply`.
    pub mesh_resolution: usize,
    /// Rays per chunk when rendering whole views.
    pub chunk_rays: usize,
    /// Points per chunk when sampling the SDF on a grid.
    pub chunk_points: usize,
}

impl Stage2Config {
    /// The built-in preset `name` (`paper` or `cpu`) as a TOML document.
    pub fn builtin_preset(name: &str) -> Option<Preset> {
        let text = match name {
            "paper" => PAPER_PRESET,
            "cpu" => CPU_PRESET,
            _ => return None,
        };
        Some(Preset::parse(name, text).expect("built-in presets are valid TOML"))
    }

    /// `--preset` resolution: a built-in name, or a path to a TOML file spelling out every key
    /// (like `RUN/stage2/config.toml`).
    pub fn preset(name_or_file: &str) -> Result<Preset> {
        if let Some(p) = Self::builtin_preset(name_or_file) {
            return Ok(p);
        }
        let path = Path::new(name_or_file);
        ensure!(
            path.is_file(),
            "stage-2 preset `{name_or_file}` is neither a built-in preset ({}) nor an existing TOML file",
            PRESET_NAMES.join(", ")
        );
        Preset::from_file(path)
    }

    /// A built-in preset deserialized, e.g. `Stage2Config::named("paper")`.
    pub fn named(name: &str) -> Result<Self> {
        let p = Self::builtin_preset(name).with_context(|| {
            format!(
                "no built-in stage-2 preset `{name}` (built-in: {})",
                PRESET_NAMES.join(", ")
            )
        })?;
        let cfg: Self = p.deserialize()?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Preset + `--set` overrides (keys relative to this config, without a `stage2.` prefix)
    /// → a validated config.
    pub fn resolve<S: AsRef<str>>(mut preset: Preset, overrides: &[S]) -> Result<Self> {
        preset.apply_overrides(overrides)?;
        let cfg: Self = preset.deserialize()?;
        cfg.validate()
            .with_context(|| format!("stage-2 config `{}`", preset.name))?;
        Ok(cfg)
    }

    /// Checks the settings together; errors name the key to fix.
    pub fn validate(&self) -> Result<()> {
        self.intersect.validate().context("intersect")?;
        self.edges.validate().context("edges")?;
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
            ("train.eikonal_weight", t.eikonal_weight),
            ("train.roughness_range_weight", t.roughness_range_weight),
        ] {
            ensure!(
                v.is_finite() && v >= 0.0,
                "{k} must be finite and non-negative, got {v}"
            );
        }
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
        ensure!(o.chunk_rays >= 1, "output.chunk_rays must be at least 1");
        ensure!(
            o.chunk_points >= 1,
            "output.chunk_points must be at least 1"
        );
        Ok(())
    }

    /// The resolved config as TOML text (what `RUN/stage2/config.toml` holds).
    pub fn to_toml(&self) -> Result<String> {
        crate::config::config_to_string(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_preset_is_method_section_4() {
        let c = Stage2Config::named("paper").unwrap();
        let t = &c.train;
        assert_eq!((t.iterations, t.patch_size), (50_000, 128));
        assert_eq!((t.lr_sdf, t.lr_materials, t.lr_light), (1e-5, 1e-4, 1e-2));
        assert_eq!(
            (t.pyramid_weight, t.ssim_weight, t.eikonal_weight),
            (
                1.0,
                crate::losses::SSIM_WEIGHT,
                crate::losses::EIKONAL_WEIGHT
            )
        );
        assert_eq!(
            t.roughness_range_weight,
            crate::losses::ROUGHNESS_RANGE_WEIGHT
        );
        assert_eq!(t.eikonal_points, 8192);
        assert_eq!(t.sdf_warmup, 0);
        assert_eq!(c.edges, EdgeConfig::paper());
        assert_eq!(
            c.intersect,
            IntersectConfig {
                exit_search: false,
                ..IntersectConfig::paper()
            }
        );
        assert_eq!(c.specular, SpecularAlbedoConfig::paper());
        assert_eq!(c.roughness, MaterialHeadConfig::paper_roughness());
        assert_eq!(c.light.init_scale, 8.0);
        assert_eq!(t.adam, AdamConfig::default());
    }

    #[test]
    fn cpu_preset_is_valid_and_round_trips() {
        let c = Stage2Config::named("cpu").unwrap();
        assert!(c.edges.enabled && !c.specular.metal);
        let back: Stage2Config = Preset::parse("rt", &c.to_toml().unwrap())
            .unwrap()
            .deserialize()
            .unwrap();
        assert_eq!(back, c);
        let bad = Stage2Config::resolve(
            Stage2Config::builtin_preset("cpu").unwrap(),
            &["train.patch_size=8"],
        );
        assert!(format!("{:#}", bad.unwrap_err()).contains("patch_size"));
    }
}
