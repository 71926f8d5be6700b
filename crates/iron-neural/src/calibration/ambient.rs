//! Ambient light (docs/method.md §9): a dim room lights the object besides the flash. Modelled
//! as a constant environment of RGB radiance `A` whose light the diffuse albedo reflects without
//! occlusion, adding `β · A` to the radiance of every surface point (a Lambertian surface under a
//! uniform environment reflects `β · A`). The background stays dark, as it is in the photos: the
//! environment is far and dim.
//!
//! Parameter: `ambient.radiance` `[3]`, starting at 0 (a dark room). It is not constrained to be
//! positive, so that its gradient is never cut off; a negative value means the model found no
//! ambient light (report it as such). The diffuse lobe with it is clamped at 0
//! (`Stage2Model::shade`): a negative `A` darkens a point down to black, never below.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};

use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// Name of the radiance's tensor in checkpoints.
pub const AMBIENT_PARAM: &str = "ambient.radiance";

/// The learned ambient radiance (module docs).
pub struct AmbientLight {
    radiance: Var,
}

impl AmbientLight {
    /// No ambient light yet.
    pub fn new(dtype: DType, device: &Device) -> Result<Self> {
        Ok(Self {
            radiance: var_from_host(vec![0.0; 3], &[3], dtype, device)?,
        })
    }

    /// `A` as RGB.
    pub fn rgb(&self) -> Result<[f64; 3]> {
        let v = self
            .radiance
            .as_tensor()
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        Ok([v[0], v[1], v[2]])
    }

    /// Sets `A`.
    pub fn set_rgb(&self, a: [f64; 3]) -> Result<()> {
        let t = self.radiance.as_tensor();
        self.radiance
            .set(&Tensor::new(&a, t.device())?.to_dtype(t.dtype())?)?;
        Ok(())
    }

    /// The reflected ambient radiance `β · A` `[N, 3]` of diffuse albedos `albedo` `[N, 3]`.
    pub fn reflected(&self, albedo: &Tensor) -> Result<Tensor> {
        Ok(albedo.broadcast_mul(&self.radiance.as_tensor().reshape((1, 3))?)?)
    }
}

impl Parameters for AmbientLight {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![NamedVar {
            name: AMBIENT_PARAM.to_owned(),
            var: self.radiance.clone(),
            kind: ParamKind::Scalar,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflects_the_albedo_times_the_radiance_with_its_gradient() {
        let dev = Device::Cpu;
        let a = AmbientLight::new(DType::F64, &dev).unwrap();
        a.radiance
            .set(&Tensor::new(&[0.1f64, 0.2, 0.3], &dev).unwrap())
            .unwrap();
        let beta = Tensor::new(&[[0.5f64, 0.5, 1.0], [1.0, 0.0, 0.2]], &dev).unwrap();
        let r = a.reflected(&beta).unwrap().to_vec2::<f64>().unwrap();
        let want = [[0.05, 0.1, 0.3], [0.1, 0.0, 0.06]];
        for (g, w) in r.iter().flatten().zip(want.iter().flatten()) {
            assert!((g - w).abs() < 1e-12, "{r:?}");
        }
        // d/dA of Σ β·A is Σ over points of β, per channel.
        let grads = a
            .reflected(&beta)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let d = grads
            .get(a.radiance.as_tensor())
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        assert_eq!(d, vec![1.5, 0.5, 1.2]);
        assert_eq!(a.rgb().unwrap(), [0.1, 0.2, 0.3]);
    }
}
