//! The learned NeuS variance: inv_s = exp(scale · v), v initialized to 0.3, scale 10
//! (docs/method.md §2), i.e. inv_s starts at e³ ≈ 20.1.

use candle_core::{DType, Device, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::params::{NamedVar, ParamKind, Parameters, var_from_host};

/// Initial value and scale of the variance parameter; config keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VarianceConfig {
    /// Initial v (0.3).
    pub init: f64,
    /// Scale in inv_s = exp(scale · v) (10).
    pub scale: f64,
}

/// The NeuS variance (module docs); one scalar parameter `<prefix>.v` of shape `[1]`.
pub struct VarianceNetwork {
    name: String,
    cfg: VarianceConfig,
    v: Var,
}

impl VarianceNetwork {
    /// A variance parameter named `<prefix>.v`, initialized to `cfg.init`.
    pub fn new(prefix: &str, cfg: &VarianceConfig, dtype: DType, device: &Device) -> Result<Self> {
        if !(cfg.init.is_finite() && cfg.scale.is_finite()) {
            candle_core::bail!("variance config must be finite, got {cfg:?}");
        }
        Ok(Self {
            name: format!("{prefix}.v"),
            cfg: cfg.clone(),
            v: var_from_host(vec![cfg.init], &[1], dtype, device)?,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &VarianceConfig {
        &self.cfg
    }

    /// inv_s = exp(scale · v), shape `[1]` (broadcast it against per-sample tensors).
    pub fn inv_s(&self) -> Result<Tensor> {
        self.v.as_tensor().affine(self.cfg.scale, 0.0)?.exp()
    }
}

impl Parameters for VarianceNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![NamedVar {
            name: self.name.clone(),
            var: self.v.clone(),
            kind: ParamKind::Scalar,
        }]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;

    #[test]
    fn starts_at_exp_3() -> Result<()> {
        let v = VarianceNetwork::new(
            "variance",
            &RunConfig::paper().stage1.variance,
            DType::F64,
            &Device::Cpu,
        )?;
        let s = v.inv_s()?.to_vec1::<f64>()?[0];
        assert!((s - 3f64.exp()).abs() < 1e-12);
        assert_eq!(v.named_vars()[0].name, "variance.v");
        Ok(())
    }
}
