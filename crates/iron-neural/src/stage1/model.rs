//! The four networks of stage 1, their parameter values for one step, and the fields the NeuS
//! renderer shades with ([`NeusFields`]).

use anyhow::Result;
use candle_core::{DType, Device, Tensor};

use crate::config::RunConfig;
use crate::fields::background::{BackgroundOutput, BackgroundParams};
use crate::fields::radiance::SdfShading;
use crate::fields::{AnySdf, AnySdfParams};
use crate::fields::{Field, SdfField, SdfRequest};
use crate::mlp::{MlpBackend, MlpParams};
use crate::optim::ParamGroup;
use crate::params::{NamedVar, ParamKind, Parameters};
use crate::renderers::neus::NeusFields;
use crate::{BackgroundNetwork, RadianceNetwork, VarianceNetwork};

/// Stage 1's model: the SDF (any [`SdfField`]; the config's is an [`AnySdf`]), the radiance
/// (colour) network, the NeRF++ background and the NeuS variance. Parameter names are `sdf.…`,
/// `radiance.…`, `background.…`, `variance.v`.
pub struct Stage1Model<S = AnySdf> {
    /// S with its feature f and exact ∇ₓS.
    pub sdf: S,
    /// Colour of the samples inside the unit sphere.
    pub radiance: RadianceNetwork,
    /// Density and colour outside the unit sphere.
    pub background: BackgroundNetwork,
    /// The learned NeuS `inv_s`.
    pub variance: VarianceNetwork,
}

/// The parameter values of one stage-1 step ([`Stage1Model::params`]); `P` the SDF's.
#[derive(Clone)]
pub struct Stage1Params<P = AnySdfParams> {
    /// The SDF's.
    pub sdf: P,
    /// The radiance network's.
    pub radiance: MlpParams,
    /// The background field's.
    pub background: BackgroundParams,
}

impl Stage1Model<AnySdf> {
    /// Builds every network of the run's `stage1` config, initialized from its seed (each
    /// parameter draws from its own named stream, so the networks do not depend on each other's
    /// construction), on the backend of `stage1.nn`.
    pub fn new(run: &RunConfig, dtype: DType, device: &Device) -> Result<Self> {
        let (cfg, seed) = (&run.stage1, run.seed);
        let backend = MlpBackend::of(&cfg.nn);
        let features = cfg.sdf.feature_size;
        Ok(Self {
            sdf: AnySdf::new("sdf", &cfg.sdf, backend, seed, dtype, device)?,
            radiance: RadianceNetwork::new(
                "radiance",
                &cfg.radiance,
                features,
                backend,
                seed,
                dtype,
                device,
            )?,
            background: BackgroundNetwork::new(
                "background",
                &cfg.background,
                backend,
                seed,
                dtype,
                device,
            )?,
            variance: VarianceNetwork::new("variance", &cfg.variance, dtype, device)?,
        })
    }
}

impl<S: SdfField> Stage1Model<S> {
    /// The optimizer's groups: `all` at `lr`, and the hash tables ([`ParamKind::Table`]) in
    /// `grid` at `lr_grid` when the SDF has any.
    pub fn param_groups(&self, lr: f64, lr_grid: f64) -> Vec<ParamGroup> {
        let (grid, rest): (Vec<NamedVar>, Vec<NamedVar>) = self
            .named_vars()
            .into_iter()
            .partition(|n| n.kind == ParamKind::Table);
        let mut groups = vec![ParamGroup::of_vars("all", lr, rest)];
        if !grid.is_empty() {
            groups.push(ParamGroup::of_vars("grid", lr_grid, grid));
        }
        groups
    }

    /// The networks' current parameter values, differentiable: built once per step.
    pub fn params(&self) -> Result<Stage1Params<S::Params>> {
        Ok(Stage1Params {
            sdf: self.sdf.params()?,
            radiance: self.radiance.params()?,
            background: self.background.params()?,
        })
    }

    /// The fields the NeuS renderer shades with, with the parameter values `params`.
    pub fn fields<'a>(&'a self, params: &'a Stage1Params<S::Params>) -> Stage1Fields<'a, S> {
        Stage1Fields {
            model: self,
            params,
        }
    }

    /// The SDF at points `x` `[N, 3]` as host values, evaluated in chunks of `chunk` points
    /// without gradient.
    pub fn sdf_values(&self, x: &[[f32; 3]], chunk: usize) -> Result<Vec<f32>> {
        let frozen = self.sdf.params_detached()?;
        Ok(self.sdf.sdf_values(&frozen, x, chunk)?)
    }
}

impl<S: SdfField> Parameters for Stage1Model<S> {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = self.sdf.named_vars();
        v.extend(self.radiance.named_vars());
        v.extend(self.background.named_vars());
        v.extend(self.variance.named_vars());
        v
    }
}

/// Stage 1's networks with the parameter values of one step: what the NeuS renderer shades
/// with ([`Stage1Model::fields`]).
pub struct Stage1Fields<'a, S: SdfField = AnySdf> {
    model: &'a Stage1Model<S>,
    params: &'a Stage1Params<S::Params>,
}

impl<S: SdfField> NeusFields for Stage1Fields<'_, S> {
    /// docs/method.md §2: the radiance network sees the unnormalized gradient as its normal
    /// input and the unit ray direction as n2.
    fn shade(&self, x: &Tensor, dirs: &Tensor) -> Result<SdfShading> {
        let (m, p) = (self.model, self.params);
        Ok(m.sdf
            .shade_radiance(&p.sdf, &m.radiance, &p.radiance, x, dirs)?)
    }

    fn sdf_gradient(&self, x: &Tensor) -> Result<Tensor> {
        let out = self
            .model
            .sdf
            .eval(&self.params.sdf, x, SdfRequest::GRADIENT)?;
        Ok(out.gradient()?.clone())
    }

    fn background(&self, x: &Tensor, dirs: &Tensor) -> Result<BackgroundOutput> {
        Ok(self
            .model
            .background
            .eval(&self.params.background, x, dirs)?)
    }

    fn inv_s(&self) -> Result<Tensor> {
        Ok(self.model.variance.inv_s()?)
    }
}
