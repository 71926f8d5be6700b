//! The learned point-light intensity L (grey, one scalar), collocated with the camera.
//!
//! IRON initializes it to 8 · median(‖camera centre‖)² (docs/method.md §2), the scale factor being
//! a config key of the trainer ([`PointLight::initial_intensity`]).

use candle_core::{DType, Device, Result, Tensor, Var};
use iron_core::camera::Camera;

use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// The light intensity; one scalar parameter `<prefix>.intensity` of shape `[1]`.
pub struct PointLight {
    name: String,
    intensity: Var,
}

impl PointLight {
    /// `scale` · median(‖camera centre‖)² over `cameras` (IRON: scale 8); `None` when there
    /// are no cameras.
    pub fn initial_intensity(cameras: &[Camera], scale: f64) -> Option<f64> {
        let mut d: Vec<f64> = cameras.iter().map(|c| c.center().length()).collect();
        if d.is_empty() {
            return None;
        }
        d.sort_by(f64::total_cmp);
        let m = d.len() / 2;
        // numpy's median: the mean of the two middle values for an even count.
        let median = if d.len() % 2 == 1 {
            d[m]
        } else {
            0.5 * (d[m - 1] + d[m])
        };
        Some(scale * median * median)
    }

    /// A light named `<prefix>.intensity` starting at `intensity`.
    pub fn new(prefix: &str, intensity: f64, dtype: DType, device: &Device) -> Result<Self> {
        if !intensity.is_finite() {
            candle_core::bail!("light intensity must be finite, got {intensity}");
        }
        Ok(Self {
            name: format!("{prefix}.intensity"),
            intensity: var_from_host(vec![intensity], &[1], dtype, device)?,
        })
    }

    /// L, shape `[1]`.
    pub fn intensity(&self) -> &Tensor {
        self.intensity.as_tensor()
    }
}

impl Parameters for PointLight {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![NamedVar {
            name: self.name.clone(),
            var: self.intensity.clone(),
            kind: ParamKind::Scalar,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iron_core::DVec3;

    #[test]
    fn median_distance_squared() {
        let cams: Vec<Camera> = [2.0, 3.0, 5.0, 4.0]
            .iter()
            .map(|&r| Camera::look_at(DVec3::new(0.0, 0.0, r), DVec3::ZERO, DVec3::Y, 40.0, 8, 8))
            .collect();
        let l = PointLight::initial_intensity(&cams, 8.0).unwrap();
        assert!((l - 8.0 * 3.5 * 3.5).abs() < 1e-9, "{l}");
        assert!(PointLight::initial_intensity(&[], 8.0).is_none());
    }
}
