//! Camera refinement (docs/method.md §9): a small correction of every training camera's pose,
//! learned with the scene, as nerfstudio's pose optimizer and BARF do. View `k`'s camera is
//! turned about its own centre by `exp([ω_k]×)` (a rotation of world directions, axis-angle `ω_k`
//! in radians, world frame) and its centre moved by `τ_k` (scene units, world frame):
//! `R' = R·exp([ω_k]×)ᵀ`, `C' = C + τ_k` ([`Camera::with_pose_change`]), so a pixel's ray leaves
//! `C + τ_k` along `exp([ω_k]×)·d`. Every correction starts at 0.
//!
//! The renderers trace the corrected cameras on the host (exactly), and see the corrections'
//! derivatives through [`PoseMotion`]: zero-valued tensors `ω − sg[ω]`, `τ − sg[τ]` from which a
//! ray's origin moves by `τ` and its direction by `ω × d`, the first-order motion of
//! `exp([ω]×)·d` (its error, relative, is below `|ω|/2`: under 1% for corrections up to 1°).
//!
//! Parameter: `pose.correction` `[views, 6]`, the rows `(ω_x, ω_y, ω_z, τ_x, τ_y, τ_z)`. A
//! stage that learned them and finished writes the corrected cameras to
//! `RUN/stage<N>/`[`CORRECTED_CAM_DICT`] ([`write_corrected_cameras`]), a `cam_dict_norm.json`
//! that `iron render` and other tools read.

use std::path::{Path, PathBuf};

use anyhow::{Result, ensure};
use candle_core::{D, DType, Device, Tensor, Var};
use iron_core::camera::Camera;
use iron_core::dataset::format_cam_dict;
use iron_core::{DMat3, DVec3};
use serde::{Deserialize, Serialize};

use crate::checkpoint::write_atomic;
use crate::optim::ParamGroup;
use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// Name of the corrections' tensor in checkpoints, `[views, 6]`.
pub const POSE_PARAM: &str = "pose.correction";

/// Largest correction applied, in radians and scene units: a camera that would need more than
/// this is not "a small error" and the correction is an error instead of a silent clamp.
pub const MAX_POSE_CORRECTION: f64 = 0.2;

/// The learned pose corrections of `views` training cameras (module docs).
pub struct PoseCorrections {
    correction: Var,
    views: usize,
}

/// One camera's correction, host values.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseCorrection {
    /// Axis-angle `ω` of the turn of world directions, radians.
    pub rotation: DVec3,
    /// Move `τ` of the centre, scene units.
    pub translation: DVec3,
}

impl PoseCorrection {
    /// The rotation's angle in degrees.
    pub fn angle_deg(&self) -> f64 {
        self.rotation.length().to_degrees()
    }

    /// `camera` corrected: turned by `exp([ω]×)` about its centre, moved by `τ`.
    pub fn apply(&self, camera: &Camera) -> Camera {
        let angle = self.rotation.length();
        let turn = if angle > 0.0 {
            DMat3::from_axis_angle(self.rotation / angle, angle)
        } else {
            DMat3::IDENTITY
        };
        camera.with_pose_change(turn, self.translation)
    }
}

/// The size of a set of corrections (or of pose errors): RMS and largest rotation angle and
/// translation length.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseSpread {
    /// RMS rotation angle, degrees.
    pub rotation_rms_deg: f64,
    /// Largest rotation angle, degrees.
    pub rotation_max_deg: f64,
    /// RMS translation, scene units.
    pub translation_rms: f64,
    /// Largest translation, scene units.
    pub translation_max: f64,
}

impl PoseSpread {
    /// The spread of `corrections` (zeros for none).
    pub fn of(corrections: &[PoseCorrection]) -> Self {
        let angles: Vec<f64> = corrections.iter().map(|c| c.angle_deg()).collect();
        let moves: Vec<f64> = corrections.iter().map(|c| c.translation.length()).collect();
        Self::of_sizes(&angles, &moves)
    }

    /// The spread of rotation angles `angles_deg` and translation lengths `moves`.
    pub fn of_sizes(angles_deg: &[f64], moves: &[f64]) -> Self {
        let rms = |v: &[f64]| {
            if v.is_empty() {
                0.0
            } else {
                (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
            }
        };
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        Self {
            rotation_rms_deg: rms(angles_deg),
            rotation_max_deg: max(angles_deg),
            translation_rms: rms(moves),
            translation_max: max(moves),
        }
    }
}

/// The size of `corrections` as step metrics: `pose_rotation_rms_deg`, `pose_translation_rms`.
pub fn pose_metrics(corrections: &[PoseCorrection]) -> Vec<(&'static str, serde_json::Value)> {
    let s = PoseSpread::of(corrections);
    vec![
        ("pose_rotation_rms_deg", s.rotation_rms_deg.into()),
        ("pose_translation_rms", s.translation_rms.into()),
    ]
}

/// The derivatives of one view's correction as zero-valued tensors `[1, 3]` (module docs): a
/// ray's origin moves by `translation`, its direction `d` by `rotation × d`.
#[derive(Debug)]
pub struct PoseMotion {
    /// `ω − sg[ω]` `[1, 3]`.
    pub rotation: Tensor,
    /// `τ − sg[τ]` `[1, 3]`.
    pub translation: Tensor,
    /// The corrected camera's centre `C + τ` (host value).
    pub centre: DVec3,
}

impl PoseMotion {
    /// The motion of unit directions `d` `[N, 3]`: `ω × d` (zero-valued).
    pub fn of_directions(&self, d: &Tensor) -> candle_core::Result<Tensor> {
        cross(&self.rotation, d)
    }

    /// The motion of points rigidly attached to the camera, given by their offsets `r` `[N, 3]`
    /// from its centre: `τ + ω × r` (zero-valued).
    pub fn of_attached_points(&self, r: &Tensor) -> candle_core::Result<Tensor> {
        cross(&self.rotation, r)?.broadcast_add(&self.translation)
    }

    /// The motion of points `x` `[N, 3]` at fixed depths along the camera's rays (the samples of
    /// a volume renderer): `τ + ω × (x − C)` (zero-valued).
    pub fn of_ray_points(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let c = Tensor::new(&[[self.centre.x, self.centre.y, self.centre.z]], x.device())?
            .to_dtype(x.dtype())?;
        self.of_attached_points(&x.broadcast_sub(&c)?)
    }
}

/// `a × b` for rows `a` `[1, 3]` (broadcast) or `[N, 3]` and `b` `[N, 3]`.
pub fn cross(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let c = |t: &Tensor, i: usize| t.narrow(D::Minus1, i, 1);
    let (ax, ay, az) = (c(a, 0)?, c(a, 1)?, c(a, 2)?);
    let (bx, by, bz) = (c(b, 0)?, c(b, 1)?, c(b, 2)?);
    let x = ay
        .broadcast_mul(&bz)?
        .broadcast_sub(&az.broadcast_mul(&by)?)?;
    let y = az
        .broadcast_mul(&bx)?
        .broadcast_sub(&ax.broadcast_mul(&bz)?)?;
    let z = ax
        .broadcast_mul(&by)?
        .broadcast_sub(&ay.broadcast_mul(&bx)?)?;
    Tensor::cat(&[x, y, z], D::Minus1)
}

impl PoseCorrections {
    /// Corrections of `views` cameras (at least 1), all 0.
    pub fn new(views: usize, dtype: DType, device: &Device) -> Result<Self> {
        ensure!(
            views > 0,
            "pose corrections need at least one training camera"
        );
        Ok(Self {
            correction: var_from_host(vec![0.0; views * 6], &[views, 6], dtype, device)?,
            views,
        })
    }

    /// The corrections of `enabled` for `views` cameras: `None` when they are not learned.
    pub fn of_config(
        enabled: bool,
        views: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Option<Self>> {
        enabled.then(|| Self::new(views, dtype, device)).transpose()
    }

    /// Adam's group `pose` of the corrections, at learning rate `lr`.
    pub fn param_group(&self, lr: f64) -> ParamGroup {
        ParamGroup::new("pose", lr, self.named_pairs())
    }

    /// The number of cameras.
    pub fn views(&self) -> usize {
        self.views
    }

    fn check_view(&self, view: usize) -> Result<()> {
        ensure!(
            view < self.views,
            "pose correction of camera {view} asked, but there are {} training cameras",
            self.views
        );
        Ok(())
    }

    /// Every camera's correction; an error naming the camera when one is not finite or exceeds
    /// [`MAX_POSE_CORRECTION`] (the capture's cameras are then wrong by more than refinement can
    /// mend, or the learning rate `pose.lr` is too large).
    pub fn corrections(&self) -> Result<Vec<PoseCorrection>> {
        let v = self
            .correction
            .as_tensor()
            .to_dtype(DType::F64)?
            .to_vec2::<f64>()?;
        v.iter()
            .enumerate()
            .map(|(k, r)| checked_correction(k, r))
            .collect()
    }

    /// Camera `view`'s correction (only its row is read), checked as [`Self::corrections`].
    pub fn correction(&self, view: usize) -> Result<PoseCorrection> {
        self.check_view(view)?;
        let r = self
            .correction
            .as_tensor()
            .get(view)?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        checked_correction(view, &r)
    }

    /// Sets every camera's correction.
    pub fn set(&self, corrections: &[PoseCorrection]) -> Result<()> {
        ensure!(
            corrections.len() == self.views,
            "{} pose corrections given for {} cameras",
            corrections.len(),
            self.views
        );
        let v: Vec<f64> = corrections
            .iter()
            .flat_map(|c| {
                c.rotation
                    .to_array()
                    .into_iter()
                    .chain(c.translation.to_array())
            })
            .collect();
        let t = self.correction.as_tensor();
        self.correction
            .set(&Tensor::from_vec(v, (self.views, 6), t.device())?.to_dtype(t.dtype())?)?;
        Ok(())
    }

    /// Camera `view` (the written `camera`) corrected, and the derivatives of its correction.
    pub fn view(&self, view: usize, camera: &Camera) -> Result<CorrectedView> {
        let correction = self.correction(view)?;
        let row = self.correction.as_tensor().narrow(0, view, 1)?;
        let zero = (&row - row.detach())?;
        let camera = correction.apply(camera);
        Ok(CorrectedView {
            motion: Some(PoseMotion {
                rotation: zero.narrow(1, 0, 3)?,
                translation: zero.narrow(1, 3, 3)?,
                centre: camera.center(),
            }),
            camera,
        })
    }
}

/// The correction of training camera `k` from its row `[ω, τ]`; an error naming the camera
/// when it is not finite or exceeds [`MAX_POSE_CORRECTION`].
fn checked_correction(k: usize, r: &[f64]) -> Result<PoseCorrection> {
    let c = PoseCorrection {
        rotation: DVec3::new(r[0], r[1], r[2]),
        translation: DVec3::new(r[3], r[4], r[5]),
    };
    let (a, t) = (c.rotation.length(), c.translation.length());
    ensure!(
        a.is_finite() && t.is_finite() && a <= MAX_POSE_CORRECTION && t <= MAX_POSE_CORRECTION,
        "the pose correction of training camera {k} grew to {:.3}° and {t:.4} scene units (at \
         most {MAX_POSE_CORRECTION} rad and units): the camera is wrong by more than refinement \
         mends; check the capture's poses or lower pose.lr",
        a.to_degrees()
    );
    Ok(c)
}

/// File name of a finished stage's corrected training cameras in `RUN/stage<N>/`.
pub const CORRECTED_CAM_DICT: &str = "cam_dict_corrected.json";

/// Writes the training cameras (`keys` and the written `cameras`, in training order) corrected
/// by `poses` to `dir/`[`CORRECTED_CAM_DICT`], atomically; returns its path.
pub fn write_corrected_cameras(
    dir: &Path,
    keys: &[String],
    cameras: &[Camera],
    poses: &PoseCorrections,
) -> Result<PathBuf> {
    let corrections = poses.corrections()?;
    ensure!(
        keys.len() == cameras.len() && cameras.len() == corrections.len(),
        "{} keys, {} cameras and {} pose corrections",
        keys.len(),
        cameras.len(),
        corrections.len()
    );
    let corrected: Vec<Camera> = cameras
        .iter()
        .zip(&corrections)
        .map(|(camera, c)| c.apply(camera))
        .collect();
    let path = dir.join(CORRECTED_CAM_DICT);
    let text = format_cam_dict(keys.iter().map(String::as_str).zip(&corrected))?;
    write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// The camera a training step traces for one photo ([`PoseCorrections::view`],
/// [`CorrectedView::of`]).
pub struct CorrectedView {
    /// The camera to trace (host values): corrected when poses are learned.
    pub camera: Camera,
    /// The derivatives of the correction; None when poses are not learned.
    pub motion: Option<PoseMotion>,
}

impl CorrectedView {
    /// Photo `view`'s camera for a training step: its written `camera` corrected by `poses`
    /// when they are learned, the written camera (no motion) otherwise.
    pub fn of(poses: Option<&PoseCorrections>, view: usize, camera: &Camera) -> Result<Self> {
        match poses {
            Some(p) => p.view(view, camera),
            None => Ok(Self {
                camera: camera.clone(),
                motion: None,
            }),
        }
    }
}

impl Parameters for PoseCorrections {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![NamedVar {
            name: POSE_PARAM.to_owned(),
            var: self.correction.clone(),
            kind: ParamKind::Scalar,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera::look_at(
            DVec3::new(0.3, -2.0, 1.5),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            64,
            48,
        )
    }

    /// The corrected camera's rays leave `C + τ` along `exp([ω]×)·d`, and the first-order
    /// motion `ω × d` matches the change of the direction to within `|ω|²`.
    #[test]
    fn a_correction_turns_the_rays_and_moves_their_origin() {
        let cam = camera();
        let c = PoseCorrection {
            rotation: DVec3::new(1e-3, -2e-3, 0.5e-3),
            translation: DVec3::new(0.01, 0.0, -0.02),
        };
        let moved = c.apply(&cam);
        let (a, b) = (cam.pixel_ray(10, 20), moved.pixel_ray(10, 20));
        assert!((b.origin - (a.origin + c.translation)).length() < 1e-12);
        let turned = DMat3::from_axis_angle(c.rotation.normalize(), c.rotation.length()) * a.dir;
        assert!((b.dir - turned).length() < 1e-12);
        let first_order = a.dir + c.rotation.cross(a.dir);
        assert!((b.dir - first_order).length() < c.rotation.length_squared());

        let dev = Device::Cpu;
        let poses = PoseCorrections::new(2, DType::F64, &dev).unwrap();
        poses.set(&[PoseCorrection::default(), c]).unwrap();
        let v = poses.view(1, &cam).unwrap();
        assert_eq!(v.camera.rotation, moved.rotation);
        let d = Tensor::new(&[[a.dir.x, a.dir.y, a.dir.z]], &dev).unwrap();
        let m = v.motion.as_ref().unwrap().of_directions(&d).unwrap();
        assert!(
            m.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                == 0.0
        );
        assert!(poses.correction(2).is_err());
    }

    /// The motions' derivatives with respect to the correction are `ω × d` and `τ + ω × r`.
    #[test]
    fn motions_differentiate_to_the_cross_product() {
        let dev = Device::Cpu;
        let poses = PoseCorrections::new(1, DType::F64, &dev).unwrap();
        let v = poses.view(0, &camera()).unwrap();
        let d = Tensor::new(&[[0.3, -0.4, 0.5]], &dev).unwrap();
        let w = Tensor::new(&[[2.0, 1.0, -3.0]], &dev).unwrap();
        let loss = (v.motion.as_ref().unwrap().of_directions(&d).unwrap() * &w)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        let g = g.get(&poses.correction).unwrap().to_vec2::<f64>().unwrap();
        // ∂(w·(ω × d))/∂ω = d × w.
        let expect = DVec3::new(0.3, -0.4, 0.5).cross(DVec3::new(2.0, 1.0, -3.0));
        for i in 0..3 {
            assert!((g[0][i] - expect[i]).abs() < 1e-12, "{g:?}");
            assert_eq!(g[0][3 + i], 0.0);
        }
        let r = Tensor::new(&[[0.1, 0.2, 0.3]], &dev).unwrap();
        let loss = v
            .motion
            .as_ref()
            .unwrap()
            .of_attached_points(&r)
            .unwrap()
            .sum_all()
            .unwrap();
        let g = loss.backward().unwrap();
        let g = g.get(&poses.correction).unwrap().to_vec2::<f64>().unwrap();
        let expect = DVec3::new(0.1, 0.2, 0.3).cross(DVec3::ONE);
        for i in 0..3 {
            assert!((g[0][i] - expect[i]).abs() < 1e-12, "{g:?}");
            assert_eq!(g[0][3 + i], 1.0);
        }
    }

    #[test]
    fn corrections_too_large_are_errors_naming_the_camera() {
        let poses = PoseCorrections::new(3, DType::F32, &Device::Cpu).unwrap();
        let big = PoseCorrection {
            rotation: DVec3::new(0.5, 0.0, 0.0),
            ..Default::default()
        };
        poses
            .set(&[PoseCorrection::default(), PoseCorrection::default(), big])
            .unwrap();
        let e = poses.corrections().unwrap_err().to_string();
        assert!(e.contains("camera 2"), "{e}");
    }
}
