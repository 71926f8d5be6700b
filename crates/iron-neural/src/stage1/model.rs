//! The four networks of stage 1 and their [`NeusFields`] implementation.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};

use super::config::Stage1Config;
use crate::params::{NamedVar, Parameters};
use crate::renderers::neus::NeusFields;
use crate::{BackgroundNetwork, RadianceNetwork, SdfNetwork, VarianceNetwork};

/// Stage 1's model: the SDF network, the radiance (colour) network, the NeRF++ background and
/// the NeuS variance. Parameter names are `sdf.…`, `radiance.…`, `background.…`, `variance.v`.
pub struct Stage1Model {
    /// S with its feature f and exact ∇ₓS.
    pub sdf: SdfNetwork,
    /// Colour of the samples inside the unit sphere.
    pub radiance: RadianceNetwork,
    /// Density and colour outside the unit sphere.
    pub background: BackgroundNetwork,
    /// The learned NeuS `inv_s`.
    pub variance: VarianceNetwork,
}

impl Stage1Model {
    /// Fused kernels (`true`) or generic candle ops for every MLP (config key `nn.fused`).
    pub fn set_fused(&self, on: bool) {
        self.sdf.set_fused(on);
        self.radiance.set_fused(on);
        self.background.set_fused(on);
    }

    /// Builds every network of `cfg`, initialized from `cfg.seed` (each parameter draws from its
    /// own named stream, so the networks do not depend on each other's construction).
    pub fn new(cfg: &Stage1Config, dtype: DType, device: &Device) -> Result<Self> {
        Ok(Self {
            sdf: SdfNetwork::new("sdf", &cfg.sdf, cfg.seed, dtype, device)?,
            radiance: RadianceNetwork::new("radiance", &cfg.radiance, cfg.seed, dtype, device)?,
            background: BackgroundNetwork::new(
                "background",
                &cfg.background,
                cfg.seed,
                dtype,
                device,
            )?,
            variance: VarianceNetwork::new("variance", &cfg.variance, dtype, device)?,
        })
    }

    /// The named parameters as `(name, var)` pairs (for the optimizer and checkpoints).
    pub fn named_pairs(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .map(|n| (n.name, n.var))
            .collect()
    }

    /// The SDF at points `x` `[N, 3]` as host values, evaluated in chunks of `chunk` points
    /// (forward pass only; the graph of a chunk is dropped before the next one).
    pub fn sdf_values(&self, x: &[[f32; 3]], chunk: usize) -> Result<Vec<f32>> {
        let inv_s = self.variance.inv_s()?;
        Ok(self
            .sdf
            .sdf_values(x, chunk, inv_s.dtype(), inv_s.device())?)
    }
}

impl Parameters for Stage1Model {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = self.sdf.named_vars();
        v.extend(self.radiance.named_vars());
        v.extend(self.background.named_vars());
        v.extend(self.variance.named_vars());
        v
    }
}

impl NeusFields for Stage1Model {
    fn sdf(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.sdf.sdf_no_grad(x)?)
    }

    fn sdf_with_gradient(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        Ok(self.sdf.forward_with_gradient(x)?)
    }

    /// docs/method.md §2: the network sees the unnormalized gradient as its normal input and the
    /// unit ray direction as n2.
    fn radiance(
        &self,
        x: &Tensor,
        gradient: &Tensor,
        dirs: &Tensor,
        feature: &Tensor,
    ) -> Result<Tensor> {
        Ok(self.radiance.forward(x, gradient, dirs, feature)?)
    }

    fn shade(&self, x: &Tensor, dirs: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        Ok(self.radiance.shade_sdf(&self.sdf, x, dirs)?)
    }

    fn background(&self, x: &Tensor, dirs: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok(self.background.forward(x, dirs)?)
    }

    fn inv_s(&self) -> Result<Tensor> {
        Ok(self.variance.inv_s()?)
    }
}
