//! The flash as a phone has it (docs/method.md §9): a point light at `C + Rᵀ·o`, the camera
//! centre `C` plus an offset `o = (x, y, 0)` in the camera frame (OpenCV axes: x right, y down,
//! z forward; scene units) shared by every view, whose intensity towards a point falls off with
//! the angle θ from the camera's axis as `max(cos θ, 0)^k`. IRON's flash is `o = 0`, `k = 0`.
//!
//! The offset lies in the camera's plane: a phone's LED sits beside the lens in its back. Its
//! z is not learned because it is nearly degenerate with the light intensity L (moving the light
//! along the axis scales the irradiance `L / d²` much as L does): learned on the built-in blob,
//! it drifted to −0.078 against a true 0 while x and y came within 7% of the truth.
//!
//! Parameters: `flash.offset` `[2]` (x, y; with `stage2.flash.offset`) and `flash.cone` `[1]`,
//! the exponent `k` (with `stage2.flash.cone`), both starting at 0. What is not learned stays
//! at 0.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use iron_core::DVec3;
use iron_core::camera::Camera;

use super::FlashConfig;
use super::pose::PoseMotion;
use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// Name of the offset's tensor in checkpoints.
pub const FLASH_OFFSET_PARAM: &str = "flash.offset";
/// Name of the falloff exponent's tensor in checkpoints.
pub const FLASH_CONE_PARAM: &str = "flash.cone";
/// Floor of `cos θ` in the falloff, so that `k · ln cos θ` stays finite behind the camera plane.
const COS_FLOOR: f64 = 1e-6;

/// The learned flash (module docs).
pub struct FlashModel {
    offset: Option<Var>,
    cone: Option<Var>,
    dtype: DType,
    device: Device,
}

/// Where the flash of one view is and how it falls off, as tensors of the model's dtype
/// ([`FlashModel::of_camera`]).
pub struct ViewFlash {
    /// The light's position `[1, 3]`, world frame.
    pub position: Tensor,
    /// The camera's unit axis `[1, 3]` (the cone's axis).
    pub axis: Tensor,
    /// The exponent `k` `[1]`, when the falloff is learned.
    pub cone: Option<Tensor>,
}

impl FlashModel {
    /// The flash of `cfg`: the offset and / or the cone learned, starting at 0.
    pub fn new(cfg: &FlashConfig, dtype: DType, device: &Device) -> Result<Self> {
        let zero = |n: usize| var_from_host(vec![0.0; n], &[n], dtype, device);
        Ok(Self {
            offset: cfg.offset.then(|| zero(2)).transpose()?,
            cone: cfg.cone.then(|| zero(1)).transpose()?,
            dtype,
            device: device.clone(),
        })
    }

    /// The offset `o` in the camera frame (zero when it is not learned; z always 0).
    pub fn offset(&self) -> Result<DVec3> {
        Ok(match &self.offset {
            Some(v) => {
                let o = v.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
                DVec3::new(o[0], o[1], 0.0)
            }
            None => DVec3::ZERO,
        })
    }

    /// Sets the learned offset (an error when it is not learned, or when `o.z` is not 0).
    pub fn set_offset(&self, o: DVec3) -> Result<()> {
        anyhow::ensure!(
            o.z == 0.0,
            "the flash offset lies in the camera's plane (z = 0)"
        );
        let v = self.offset.as_ref().ok_or_else(|| {
            anyhow::anyhow!("the flash offset is not learned (stage2.flash.offset)")
        })?;
        v.set(&Tensor::new(&[o.x, o.y], &self.device)?.to_dtype(self.dtype)?)?;
        Ok(())
    }

    /// Sets the learned falloff exponent (an error when it is not learned).
    pub fn set_cone_exponent(&self, k: f64) -> Result<()> {
        let v = self.cone.as_ref().ok_or_else(|| {
            anyhow::anyhow!("the flash falloff is not learned (stage2.flash.cone)")
        })?;
        v.set(&Tensor::new(&[k], &self.device)?.to_dtype(self.dtype)?)?;
        Ok(())
    }

    /// The falloff exponent `k` (0 when it is not learned).
    pub fn cone_exponent(&self) -> Result<f64> {
        Ok(match &self.cone {
            Some(v) => v.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?[0],
            None => 0.0,
        })
    }

    /// The flash of the view seen by `camera`: `C + Rᵀ·o` (differentiable in `o`) and the axis.
    pub fn of_camera(&self, camera: &Camera) -> Result<ViewFlash> {
        let row = |v: DVec3| Tensor::new(&[[v.x, v.y, v.z]], &self.device)?.to_dtype(self.dtype);
        let centre = row(camera.center())?;
        let position = match &self.offset {
            Some(o) => {
                // (Rᵀ o)ᵀ = oᵀ R: the rows of R are the camera's axes in the world frame, and
                // the offset's (x, y) weigh the first two.
                let r = &camera.rotation;
                let m: Vec<f64> = (0..2)
                    .flat_map(|j| (0..3).map(move |i| r.col(i)[j]))
                    .collect();
                let r = Tensor::from_vec(m, (2, 3), &self.device)?.to_dtype(self.dtype)?;
                (centre + o.as_tensor().reshape((1, 2))?.matmul(&r)?)?
            }
            None => centre,
        };
        Ok(ViewFlash {
            position,
            axis: row(camera.forward())?,
            cone: self.cone.as_ref().map(|v| v.as_tensor().clone()),
        })
    }
}

/// The light's direction and squared distance from surface points ([`ViewFlash::towards`]).
pub struct ToLight {
    /// Unit vectors from the points to the light `[N, 3]`.
    pub dir: Tensor,
    /// Squared distances `[N, 1]`.
    pub dist2: Tensor,
}

impl ViewFlash {
    /// The flash carried along by the pose correction of its camera: its position moves by
    /// `τ + ω × (p − C)` (zero-valued, [`PoseMotion`]).
    pub fn moved(self, motion: &PoseMotion) -> Result<Self> {
        Ok(Self {
            position: (&self.position + motion.of_ray_points(&self.position)?)?,
            ..self
        })
    }

    /// The direction to the light and its squared distance from points `x` `[N, 3]`.
    pub fn towards(&self, x: &Tensor) -> Result<ToLight> {
        let d = self.position.broadcast_sub(x)?;
        let dist2 = d.sqr()?.sum_keepdim(1)?;
        let dir = d.broadcast_div(&dist2.sqrt()?.maximum(1e-12)?)?;
        Ok(ToLight { dir, dist2 })
    }

    /// The falloff `max(cos θ, 1e-6)^k` `[N, 1]` towards points whose unit directions to the
    /// light are `to_light` `[N, 3]` (`None` without a learned cone), θ between the axis and the
    /// direction from the light to the point.
    pub fn falloff(&self, to_light: &Tensor) -> Result<Option<Tensor>> {
        let Some(k) = &self.cone else {
            return Ok(None);
        };
        let cos = to_light.broadcast_mul(&self.axis)?.sum_keepdim(1)?.neg()?;
        let log = cos.maximum(COS_FLOOR)?.log()?;
        Ok(Some(log.broadcast_mul(k)?.exp()?))
    }
}

impl Parameters for FlashModel {
    fn named_vars(&self) -> Vec<NamedVar> {
        let named = |name: &str, v: &Option<Var>| {
            v.as_ref().map(|var| NamedVar {
                name: name.to_owned(),
                var: var.clone(),
                kind: ParamKind::Scalar,
            })
        };
        named(FLASH_OFFSET_PARAM, &self.offset)
            .into_iter()
            .chain(named(FLASH_CONE_PARAM, &self.cone))
            .collect()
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

    fn cfg(offset: bool, cone: bool) -> FlashConfig {
        FlashConfig {
            offset,
            cone,
            lr: 1e-3,
        }
    }

    fn row(t: &Tensor) -> Vec<f64> {
        t.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    #[test]
    fn the_light_sits_at_the_offset_in_the_camera_frame() {
        let dev = Device::Cpu;
        let f = FlashModel::new(&cfg(true, false), DType::F64, &dev).unwrap();
        let o = DVec3::new(0.04, -0.05, 0.0);
        f.set_offset(o).unwrap();
        assert!(f.set_offset(DVec3::new(0.0, 0.0, 0.01)).is_err());
        let cam = camera();
        let p = row(&f.of_camera(&cam).unwrap().position);
        let p = DVec3::new(p[0], p[1], p[2]);
        let local = cam.rotation * p + cam.translation;
        assert!((local - o).length() < 1e-12, "{local}");
        assert_eq!(f.offset().unwrap(), o);
        // Nothing learned: the camera centre, no falloff, no parameters.
        let none = FlashModel::new(&cfg(false, false), DType::F64, &dev).unwrap();
        let v = none.of_camera(&cam).unwrap();
        let c = row(&v.position);
        assert!((DVec3::new(c[0], c[1], c[2]) - cam.center()).length() < 1e-12);
        assert!(v.falloff(&v.axis).unwrap().is_none());
        assert!(none.named_vars().is_empty());
    }

    #[test]
    fn the_falloff_is_a_power_of_the_cosine_about_the_axis() {
        let dev = Device::Cpu;
        let f = FlashModel::new(&cfg(false, true), DType::F64, &dev).unwrap();
        let k = 4.0;
        f.cone
            .as_ref()
            .unwrap()
            .set(&Tensor::new(&[k], &dev).unwrap())
            .unwrap();
        let cam = camera();
        let v = f.of_camera(&cam).unwrap();
        // A point 30° off the axis, at distance 2.
        let axis = cam.forward();
        let side = axis.cross(DVec3::Z).normalize();
        let th = 30f64.to_radians();
        let x = cam.center() + 2.0 * (axis * th.cos() + side * th.sin());
        let xt = Tensor::new(&[[x.x, x.y, x.z]], &dev).unwrap();
        let to_light = v.towards(&xt).unwrap().dir;
        let got = row(&v.falloff(&to_light).unwrap().unwrap())[0];
        assert!((got - th.cos().powf(k)).abs() < 1e-12, "{got}");
    }

    #[test]
    fn gradients_match_finite_differences() {
        // A scalar of the position and the falloff: Σ w·p + falloff(x).
        let dev = Device::Cpu;
        let f = FlashModel::new(&cfg(true, true), DType::F64, &dev).unwrap();
        let cam = camera();
        let x = Tensor::new(&[[0.1f64, 0.2, -0.1], [-0.3, 0.1, 0.2]], &dev).unwrap();
        let w = Tensor::new(&[[0.3f64, -0.7, 0.5]], &dev).unwrap();
        let value = |f: &FlashModel| -> Tensor {
            let v = f.of_camera(&cam).unwrap();
            let a = v.position.mul(&w).unwrap().sum_all().unwrap();
            let to_light = v.towards(&x).unwrap().dir;
            let b = v.falloff(&to_light).unwrap().unwrap().sum_all().unwrap();
            (a + b).unwrap()
        };
        let start = [0.02f64, -0.03, 2.0];
        let set = |p: &[f64]| {
            f.offset
                .as_ref()
                .unwrap()
                .set(&Tensor::new(&p[..2], &dev).unwrap())
                .unwrap();
            f.cone
                .as_ref()
                .unwrap()
                .set(&Tensor::new(&p[2..], &dev).unwrap())
                .unwrap();
        };
        set(&start);
        let grads = value(&f).backward().unwrap();
        let mut analytic = row(grads.get(f.offset.as_ref().unwrap().as_tensor()).unwrap());
        analytic.extend(row(grads
            .get(f.cone.as_ref().unwrap().as_tensor())
            .unwrap()));
        let h = 1e-6;
        for i in 0..3 {
            let (mut p, mut m) = (start, start);
            p[i] += h;
            m[i] -= h;
            set(&p);
            let vp = value(&f).to_scalar::<f64>().unwrap();
            set(&m);
            let vm = value(&f).to_scalar::<f64>().unwrap();
            let fd = (vp - vm) / (2.0 * h);
            assert!(
                (analytic[i] - fd).abs() < 1e-7 * (1.0 + fd.abs()),
                "parameter {i}: {} vs {fd}",
                analytic[i]
            );
        }
    }
}
