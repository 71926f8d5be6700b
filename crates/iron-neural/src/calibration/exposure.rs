//! Per-image exposure gains (docs/method.md §9): training image `k` is modelled as the render
//! times `g_k = 2^{e_k}`, with `e_k` learned in stops and `e_0 = 0` fixed (the first image sets
//! the exposure every render is made at; with the learned light intensity free, only ratios of
//! gains can be known).
//!
//! Stage 2 multiplies the linear radiance by `g_k`; stage 1, whose colours are display values
//! `c^{1/2.2}`, multiplies them by `g_k^{1/2.2}` — the same model, as the display curve is a
//! power.

use candle_core::{DType, Device, Result, Tensor, Var};

use super::ExposureConfig;
use crate::brdf::GAMMA;
use crate::optim::ParamGroup;
use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// Name of the gains' tensor in checkpoints, `[views]` log2 gains.
pub const EXPOSURE_PARAM: &str = "exposure.log2_gain";

/// The log2 gains `e_k` of `views` training images, all starting at 0 (parameter
/// [`EXPOSURE_PARAM`], shape `[views]`).
pub struct ExposureGains {
    log2_gain: Var,
    views: usize,
}

impl ExposureGains {
    /// Gains of `views` images (at least 1), all 1.
    pub fn new(views: usize, dtype: DType, device: &Device) -> Result<Self> {
        if views == 0 {
            candle_core::bail!("exposure gains need at least one training image");
        }
        Ok(Self {
            log2_gain: var_from_host(vec![0.0; views], &[views], dtype, device)?,
            views,
        })
    }

    /// The gains of `cfg` for `views` training images: `None` when they are not learned.
    pub fn of_config(
        cfg: &ExposureConfig,
        views: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Option<Self>> {
        cfg.enabled
            .then(|| Self::new(views, dtype, device))
            .transpose()
    }

    /// Adam's group `exposure` of the gains, at learning rate `lr`.
    pub fn param_group(&self, lr: f64) -> ParamGroup {
        ParamGroup::new("exposure", lr, self.named_pairs())
    }

    /// The gains as `(name, var)` pairs (for checkpoints).
    pub fn named_pairs(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .map(|n| (n.name, n.var))
            .collect()
    }

    /// The number of images.
    pub fn views(&self) -> usize {
        self.views
    }

    /// `g_view^power` as a `[1]` tensor (differentiable in `e_view`; the constant 1 for view 0,
    /// whose gain is fixed): `power` 1 for linear radiance, [`GAMMA`] for display values.
    pub fn gain(&self, view: usize, power: f64) -> Result<Tensor> {
        if view >= self.views {
            candle_core::bail!(
                "exposure gain of image {view} asked, but there are {} training images",
                self.views
            );
        }
        let e = self.log2_gain.as_tensor().narrow(0, view, 1)?;
        if view == 0 {
            return Tensor::ones(1, e.dtype(), e.device());
        }
        e.affine(power * std::f64::consts::LN_2, 0.0)?.exp()
    }

    /// The gain of display values ([`Self::gain`] with the power [`GAMMA`]).
    pub fn display_gain(&self, view: usize) -> Result<Tensor> {
        self.gain(view, GAMMA)
    }

    /// Sets every `e_k` (`stops[0]` is ignored: the first image's gain stays 1).
    pub fn set_stops(&self, stops: &[f64]) -> Result<()> {
        if stops.len() != self.views {
            candle_core::bail!("{} exposures given for {} images", stops.len(), self.views);
        }
        let mut v = stops.to_vec();
        v[0] = 0.0;
        let t = self.log2_gain.as_tensor();
        self.log2_gain
            .set(&Tensor::new(v, t.device())?.to_dtype(t.dtype())?)
    }

    /// The current `e_k` in stops, one per image (`e_0 = 0`).
    pub fn stops(&self) -> Result<Vec<f64>> {
        let mut v = self
            .log2_gain
            .as_tensor()
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        v[0] = 0.0;
        Ok(v)
    }
}

impl Parameters for ExposureGains {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![NamedVar {
            name: EXPOSURE_PARAM.to_owned(),
            var: self.log2_gain.clone(),
            kind: ParamKind::Scalar,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gains_are_powers_of_two_and_the_first_is_fixed() {
        let dev = Device::Cpu;
        let g = ExposureGains::new(3, DType::F64, &dev).unwrap();
        g.log2_gain
            .set(&Tensor::new(&[0.7f64, 0.5, -0.25], &dev).unwrap())
            .unwrap();
        let v = |t: Tensor| t.to_vec1::<f64>().unwrap()[0];
        assert_eq!(v(g.gain(0, 1.0).unwrap()), 1.0);
        assert!((v(g.gain(1, 1.0).unwrap()) - 2f64.powf(0.5)).abs() < 1e-12);
        assert!((v(g.display_gain(2).unwrap()) - 2f64.powf(-0.25 / 2.2)).abs() < 1e-12);
        assert_eq!(g.stops().unwrap(), vec![0.0, 0.5, -0.25]);
        assert!(g.gain(3, 1.0).is_err());
        assert!(ExposureGains::new(0, DType::F64, &dev).is_err());
    }

    #[test]
    fn the_gain_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let g = ExposureGains::new(2, DType::F64, &dev).unwrap();
        let e = 0.3;
        g.log2_gain
            .set(&Tensor::new(&[0.0f64, e], &dev).unwrap())
            .unwrap();
        let grads = g
            .display_gain(1)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let d = grads
            .get(g.log2_gain.as_tensor())
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let f = |e: f64| 2f64.powf(e * GAMMA);
        let h = 1e-6;
        let fd = (f(e + h) - f(e - h)) / (2.0 * h);
        assert!((d[1] - fd).abs() < 1e-8, "{} vs {fd}", d[1]);
        assert_eq!(d[0], 0.0);
    }
}
