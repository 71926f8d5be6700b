//! Capture calibration: what a real flash photo does that IRON's image model (a point light at
//! the camera centre, a dark room, one exposure) leaves out, modelled with a few learned
//! parameters so that the geometry and the materials do not absorb it (docs/method.md §9).
//!
//! - [`exposure`]: a gain per training image (auto exposure), both stages;
//! - [`flash`]: the flash's position in the camera frame and its angular falloff, stage 2;
//! - [`ambient`]: a constant ambient radiance shading the diffuse albedo, stage 2;
//! - [`pose`]: a correction of every training camera's pose, both stages.
//!
//! Each part is off by default and starts at the ideal value (gain 1, offset 0, no falloff, no
//! ambient, no pose correction), so a run with it switched on starts where a run without it does; with every part
//! off the renders are those of the uncalibrated model bit for bit.

pub mod ambient;
pub mod exposure;
pub mod flash;
pub mod pose;

use anyhow::{Result, ensure};
use candle_core::Var;

use crate::optim::Adam;
use crate::params::Parameters;
use serde::{Deserialize, Serialize};

pub use ambient::AmbientLight;
pub use exposure::ExposureGains;
pub use flash::FlashModel;
pub use pose::PoseCorrections;

/// A trainer's checkpoint pairs: its model's `pairs`, then the exposure gains' and the pose
/// corrections' when it learns them.
pub fn with_calibration(
    mut pairs: Vec<(String, Var)>,
    gains: Option<&ExposureGains>,
    poses: Option<&PoseCorrections>,
) -> Vec<(String, Var)> {
    if let Some(g) = gains {
        pairs.extend(g.named_pairs());
    }
    if let Some(p) = poses {
        pairs.extend(p.named_pairs());
    }
    pairs
}

/// Sets, for iteration `it`, the learning rates of a trainer's Adam groups that wait out a
/// warm-up: `exposure` with `exposure`'s config when the trainer learns gains, `pose` with
/// `pose`'s when it learns poses (each 0 until its `warmup`).
pub fn set_warmup_rates(
    adam: &mut Adam,
    it: u64,
    exposure: Option<&ExposureConfig>,
    pose: Option<&PoseConfig>,
) -> Result<()> {
    if let Some(e) = exposure {
        adam.set_group_lr("exposure", e.lr_at(it))?;
    }
    if let Some(p) = pose {
        adam.set_group_lr("pose", p.lr_at(it))?;
    }
    Ok(())
}

/// Largest learning rate a calibration group accepts: the parameters are stops, scene units and
/// radiances of order 1, which a larger Adam step would throw about.
pub const MAX_CALIBRATION_LR: f64 = 1.0;

fn ensure_lr(lr: f64, key: &str) -> Result<()> {
    ensure!(
        lr.is_finite() && lr > 0.0 && lr <= MAX_CALIBRATION_LR,
        "{key} must be in (0, {MAX_CALIBRATION_LR}], got {lr}"
    );
    Ok(())
}

/// The per-image exposure gains (`stage1.exposure`, `stage2.exposure`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExposureConfig {
    /// Learn a gain per training image (log2 scale, their mean fixed at 0 stops).
    pub enabled: bool,
    /// Adam learning rate of the log2 gains (stops per step).
    pub lr: f64,
    /// Iterations of the stage before the gains move (learning rate 0 until then), so that the
    /// surface forms before the gains can absorb what it does not yet explain (0 in configs
    /// written before the key existed).
    #[serde(default)]
    pub warmup: u64,
}

impl ExposureConfig {
    /// Checks the learning rate.
    pub fn validate(&self) -> Result<()> {
        ensure_lr(self.lr, "exposure.lr")
    }

    /// The learning rate at iteration `it` of the stage: 0 during the warm-up.
    pub fn lr_at(&self, it: u64) -> f64 {
        if it < self.warmup { 0.0 } else { self.lr }
    }
}

/// The flash's model (`stage2.flash`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlashConfig {
    /// Learn the flash's position as an offset `(x, y, 0)` from the camera centre in the
    /// camera's plane (OpenCV axes, scene units), shared by every view.
    pub offset: bool,
    /// Learn an angular falloff `cos(θ)^k` about the camera's axis (`k` from 0).
    pub cone: bool,
    /// Adam learning rate of the offset (scene units per step) and of `k`.
    pub lr: f64,
}

impl FlashConfig {
    /// Whether the flash differs from IRON's collocated point light.
    pub fn enabled(&self) -> bool {
        self.offset || self.cone
    }

    /// Checks the learning rate.
    pub fn validate(&self) -> Result<()> {
        ensure_lr(self.lr, "flash.lr")
    }
}

/// The ambient light (`stage2.ambient`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmbientConfig {
    /// Learn a constant RGB ambient radiance `A`, adding `β · A` to every shaded point.
    pub enabled: bool,
    /// Adam learning rate of `A`.
    pub lr: f64,
}

impl AmbientConfig {
    /// Checks the learning rate.
    pub fn validate(&self) -> Result<()> {
        ensure_lr(self.lr, "ambient.lr")
    }
}

/// Camera refinement (`stage1.pose`, `stage2.pose`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseConfig {
    /// Learn a rotation and a translation of every training camera, from 0.
    pub enabled: bool,
    /// Adam learning rate of the corrections (radians and scene units per step).
    pub lr: f64,
    /// Iterations of the stage before the corrections move (learning rate 0 until then), so
    /// that the materials first fit the images.
    pub warmup: u64,
}

impl PoseConfig {
    /// Stage 1's config when a run's config has none (written before the key existed):
    /// refinement off, with paper.toml's `stage1.pose` values (a test checks they agree), so that
    /// such a run's stage 1 still matches its config.
    pub fn stage1_default() -> Self {
        Self {
            enabled: false,
            lr: 1e-5,
            warmup: 1000,
        }
    }

    /// Stage 2's, as [`Self::stage1_default`] for `stage2.pose`.
    pub fn stage2_default() -> Self {
        Self {
            warmup: 300,
            ..Self::stage1_default()
        }
    }
}

impl PoseConfig {
    /// Checks the learning rate.
    pub fn validate(&self) -> Result<()> {
        ensure_lr(self.lr, "pose.lr")
    }

    /// The learning rate at iteration `it` of the stage: 0 during the warm-up.
    pub fn lr_at(&self, it: u64) -> f64 {
        if it < self.warmup { 0.0 } else { self.lr }
    }
}

#[cfg(test)]
mod tests {
    use crate::config::RunConfig;

    #[test]
    fn exposure_and_pose_learning_rates_are_0_during_their_warm_up() {
        let cfg = RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &[] as &[&str]).unwrap();
        let e = &cfg.stage1.exposure;
        assert!(e.warmup > 0);
        assert_eq!(e.lr_at(0), 0.0);
        assert_eq!(e.lr_at(e.warmup - 1), 0.0);
        assert_eq!(e.lr_at(e.warmup), e.lr);
        let p = &cfg.stage2.pose;
        assert_eq!(p.lr_at(p.warmup - 1), 0.0);
        assert_eq!(p.lr_at(p.warmup), p.lr);
        // A config written before the key existed learns the gains from the start.
        let old = super::ExposureConfig {
            warmup: 0,
            ..e.clone()
        };
        let text = toml::to_string(&old).unwrap().replace("warmup = 0\n", "");
        assert!(!text.contains("warmup"), "{text}");
        let read: super::ExposureConfig = toml::from_str(&text).unwrap();
        assert_eq!(read, old);
        assert_eq!(read.lr_at(0), read.lr);
    }

    #[test]
    fn learning_rates_out_of_bounds_are_refused_naming_the_key() {
        let cpu = || RunConfig::builtin("cpu").unwrap();
        for (key, name) in [
            ("stage1.exposure.lr=0", "exposure.lr"),
            ("stage2.exposure.lr=-1", "exposure.lr"),
            ("stage2.flash.lr=2", "flash.lr"),
            ("stage2.ambient.lr=nan", "ambient.lr"),
            ("stage2.pose.lr=0", "pose.lr"),
        ] {
            let e = RunConfig::resolve(cpu(), &[key]).unwrap_err();
            let msg = format!("{e:#}");
            assert!(msg.contains(name), "{key}: {msg}");
        }
        let ok = RunConfig::resolve(cpu(), &["stage2.flash.offset=true", "stage2.flash.lr=1e-2"]);
        assert!(ok.unwrap().stage2.flash.enabled());
    }

    /// A config without `stage1.pose` or `stage2.pose` (written before they existed) reads as
    /// paper.toml's, off.
    #[test]
    fn the_default_pose_configs_are_the_papers() {
        let paper = RunConfig::named("paper").unwrap();
        assert_eq!(paper.stage1.pose, super::PoseConfig::stage1_default());
        assert_eq!(paper.stage2.pose, super::PoseConfig::stage2_default());
    }

    /// A run config written before camera refinement existed (no pose tables) reads back as the
    /// same config with refinement off.
    #[test]
    fn a_config_without_pose_tables_reads_as_refinement_off() {
        let cpu = RunConfig::named("cpu").unwrap();
        let text = cpu.to_toml().unwrap();
        let mut kept = Vec::new();
        let mut skipping = false;
        for line in text.lines() {
            if line.starts_with('[') {
                skipping = line == "[stage1.pose]" || line == "[stage2.pose]";
            }
            if !skipping {
                kept.push(line);
            }
        }
        let old = kept.join("\n");
        assert!(
            !old.contains("pose") && text.contains("[stage1.pose]"),
            "{text}"
        );
        let back = RunConfig::from_toml("old", &old).unwrap();
        assert_eq!(back.stage1, cpu.stage1);
        assert_eq!(back.stage2, cpu.stage2);
    }
}
