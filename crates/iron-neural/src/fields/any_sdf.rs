//! [`AnySdf`]: the SDF field a run's config names (`stage1.sdf.field`), picked at construction
//! as tiny-cuda-nn picks a network's implementation; the stage models hold it, and each call is
//! passed on to the field it holds.

use candle_core::{DType, Device, Result, Tensor};

use crate::fields::hash_sdf::{HashSdf, HashSdfParams};
use crate::fields::radiance::{RadianceNetwork, SdfShading};
use crate::fields::sdf::{SdfConfig, SdfFieldKind, SdfNetwork};
use crate::fields::{Field, SdfField, SdfOutput, SdfRequest};
use crate::mlp::{MlpBackend, MlpParams};
use crate::params::{NamedVar, Parameters};

/// The SDF of a run: IRON's MLP or the hash-grid field.
pub enum AnySdf {
    /// [`SdfNetwork`] (`field = "mlp"`).
    Mlp(SdfNetwork),
    /// [`HashSdf`] (`field = "hash"`).
    Hash(HashSdf),
}

/// The parameter values of one step of an [`AnySdf`].
#[derive(Clone)]
pub enum AnySdfParams {
    /// Those of an [`SdfNetwork`].
    Mlp(MlpParams),
    /// Those of a [`HashSdf`].
    Hash(HashSdfParams),
}

impl AnySdf {
    /// The field `cfg.field` names, with parameters `<prefix>.…` initialized from `seed`.
    pub fn new(
        prefix: &str,
        cfg: &SdfConfig,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        Ok(match cfg.field {
            SdfFieldKind::Mlp => {
                Self::Mlp(SdfNetwork::new(prefix, cfg, backend, seed, dtype, device)?)
            }
            SdfFieldKind::Hash => {
                Self::Hash(HashSdf::new(prefix, cfg, backend, seed, dtype, device)?)
            }
        })
    }
}

/// The error of parameter values of one field passed to the other.
fn mismatch() -> candle_core::Error {
    candle_core::Error::Msg("SDF parameters of another kind of field".into())
}

impl Field for AnySdf {
    type Params = AnySdfParams;

    fn params(&self) -> Result<AnySdfParams> {
        Ok(match self {
            Self::Mlp(f) => AnySdfParams::Mlp(f.params()?),
            Self::Hash(f) => AnySdfParams::Hash(f.params()?),
        })
    }

    fn detached(&self, params: &AnySdfParams) -> Result<AnySdfParams> {
        Ok(match (self, params) {
            (Self::Mlp(f), AnySdfParams::Mlp(p)) => AnySdfParams::Mlp(f.detached(p)?),
            (Self::Hash(f), AnySdfParams::Hash(p)) => AnySdfParams::Hash(f.detached(p)?),
            _ => return Err(mismatch()),
        })
    }
}

impl SdfField for AnySdf {
    fn feature_size(&self) -> usize {
        match self {
            Self::Mlp(f) => f.feature_size(),
            Self::Hash(f) => f.feature_size(),
        }
    }

    fn dtype_device(&self) -> (DType, Device) {
        match self {
            Self::Mlp(f) => f.dtype_device(),
            Self::Hash(f) => f.dtype_device(),
        }
    }

    fn eval(&self, params: &AnySdfParams, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        match (self, params) {
            (Self::Mlp(f), AnySdfParams::Mlp(p)) => f.eval(p, x, request),
            (Self::Hash(f), AnySdfParams::Hash(p)) => f.eval(p, x, request),
            _ => Err(mismatch()),
        }
    }

    fn shade_radiance(
        &self,
        params: &AnySdfParams,
        radiance: &RadianceNetwork,
        radiance_params: &MlpParams,
        x: &Tensor,
        dirs: &Tensor,
    ) -> Result<SdfShading> {
        match (self, params) {
            (Self::Mlp(f), AnySdfParams::Mlp(p)) => {
                f.shade_radiance(p, radiance, radiance_params, x, dirs)
            }
            (Self::Hash(f), AnySdfParams::Hash(p)) => {
                f.shade_radiance(p, radiance, radiance_params, x, dirs)
            }
            _ => Err(mismatch()),
        }
    }

    fn set_iteration(&mut self, iteration: u64) {
        match self {
            Self::Mlp(f) => f.set_iteration(iteration),
            Self::Hash(f) => f.set_iteration(iteration),
        }
    }

    fn level_refinement(&self) -> f64 {
        match self {
            Self::Mlp(f) => f.level_refinement(),
            Self::Hash(f) => f.level_refinement(),
        }
    }
}

impl Parameters for AnySdf {
    fn named_vars(&self) -> Vec<NamedVar> {
        match self {
            Self::Mlp(f) => f.named_vars(),
            Self::Hash(f) => f.named_vars(),
        }
    }
}
