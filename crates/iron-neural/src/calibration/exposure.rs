//! Per-image exposure gains (docs/method.md §9): training image `k` is modelled as the render
//! times `g_k = 2^{e_k}`, `e_k = u_k − mean(u)` in stops with `u` learned. With the light
//! intensity learned too, only ratios of gains can be known, so their level is fixed: the
//! exposures average 0 and renders are made at the photos' mean exposure. Exposures are
//! reported relative to the first photo's (`u_k − u_0`).
//!
//! Fixing the first photo's gain at 1 instead leaves the level of the other gains to that one
//! photo: on the built-in blob (64 views, 0.2 stops of jitter) the other 63 drifted together by
//! about 0.14 stops, which one photo in 64 pulled back too slowly.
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

/// The exposures `u_k` of `views` training images in stops, all starting at 0 (parameter
/// [`EXPOSURE_PARAM`], shape `[views]`; module docs).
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

    /// The number of images.
    pub fn views(&self) -> usize {
        self.views
    }

    /// `g_view^power = 2^{power · (u_view − mean(u))}` as a `[1]` tensor, differentiable in
    /// `u`: `power` 1 for linear radiance, [`GAMMA`] for display values.
    pub fn gain(&self, view: usize, power: f64) -> Result<Tensor> {
        if view >= self.views {
            candle_core::bail!(
                "exposure gain of image {view} asked, but there are {} training images",
                self.views
            );
        }
        let u = self.log2_gain.as_tensor();
        let e = u.narrow(0, view, 1)?.broadcast_sub(&u.mean_keepdim(0)?)?;
        e.affine(power * std::f64::consts::LN_2, 0.0)?.exp()
    }

    /// The gain of display values ([`Self::gain`] with the power [`GAMMA`]).
    pub fn display_gain(&self, view: usize) -> Result<Tensor> {
        self.gain(view, GAMMA)
    }

    /// Sets the exposures from stops relative to any level (only differences matter).
    pub fn set_stops(&self, stops: &[f64]) -> Result<()> {
        if stops.len() != self.views {
            candle_core::bail!("{} exposures given for {} images", stops.len(), self.views);
        }
        let t = self.log2_gain.as_tensor();
        self.log2_gain
            .set(&Tensor::new(stops, t.device())?.to_dtype(t.dtype())?)
    }

    /// The current exposures in stops relative to the first image's (`u_k − u_0`).
    pub fn stops(&self) -> Result<Vec<f64>> {
        let v = self
            .log2_gain
            .as_tensor()
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?;
        Ok(stops_from_first(&v))
    }
}

/// Exposures `u` (stops, any level) relative to the first: `u_k − u_0`.
pub fn stops_from_first(u: &[f64]) -> Vec<f64> {
    let first = u.first().copied().unwrap_or(0.0);
    u.iter().map(|x| x - first).collect()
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
    fn gains_are_powers_of_two_about_the_mean_exposure() {
        let dev = Device::Cpu;
        let g = ExposureGains::new(3, DType::F64, &dev).unwrap();
        g.set_stops(&[0.7, 0.5, -0.3]).unwrap();
        let mean = 0.3;
        let v = |t: Tensor| t.to_vec1::<f64>().unwrap()[0];
        assert!((v(g.gain(0, 1.0).unwrap()) - 2f64.powf(0.7 - mean)).abs() < 1e-12);
        assert!((v(g.gain(1, 1.0).unwrap()) - 2f64.powf(0.5 - mean)).abs() < 1e-12);
        assert!((v(g.display_gain(2).unwrap()) - 2f64.powf((-0.3 - mean) / 2.2)).abs() < 1e-12);
        let s = g.stops().unwrap();
        assert!(s[0] == 0.0 && (s[1] + 0.2).abs() < 1e-12 && (s[2] + 1.0).abs() < 1e-12);
        assert!(g.gain(3, 1.0).is_err());
        assert!(g.set_stops(&[0.0; 2]).is_err());
        assert!(ExposureGains::new(0, DType::F64, &dev).is_err());
    }

    #[test]
    fn the_gain_gradient_matches_finite_differences() {
        let dev = Device::Cpu;
        let g = ExposureGains::new(3, DType::F64, &dev).unwrap();
        let u = [0.1, 0.3, -0.2];
        g.set_stops(&u).unwrap();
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
        let f = |u: [f64; 3]| 2f64.powf((u[1] - (u[0] + u[1] + u[2]) / 3.0) * GAMMA);
        let h = 1e-6;
        for i in 0..3 {
            let (mut a, mut b) = (u, u);
            a[i] += h;
            b[i] -= h;
            let fd = (f(a) - f(b)) / (2.0 * h);
            assert!((d[i] - fd).abs() < 1e-8, "{i}: {} vs {fd}", d[i]);
        }
    }
}
