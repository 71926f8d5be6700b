//! The learned fields of IRON (docs/method.md §2), one file per role.
//!
//! | field | file | output |
//! |---|---|---|
//! | SDF S with feature f and exact ∇ₓS | [`sdf`] | `[N,1]`, `[N,F]`, `[N,3]` |
//! | hash-grid SDF, ∇ₓS by central differences | [`hash_sdf`] | as [`sdf`] |
//! | the SDF a config names (either of the two) | [`any_sdf`] | as [`sdf`] |
//! | radiance (stage 1) / diffuse albedo β (stage 2) | [`radiance`] | `[N,3]` in (0, 1) |
//! | specular albedo κ, roughness α | [`materials`] | `[N,3]`, `[N,1]` |
//! | NeRF++ background (outside the unit sphere) | [`background`] | density `[N,1]`, colour `[N,3]` |
//! | stage 2's hash-grid offsets of the materials | [`texture`] | `[N,3]`, `[N,1]`, `[N,1]` |
//! | NeuS variance inv_s | [`variance`] | `[1]` |
//! | point-light intensity L | [`light`] | `[1]` |
//!
//! Every network implements [`Field`]: its trainable variables ([`Parameters`]) and the values of
//! its parameters for one step ([`Field::params`], built once and passed to every evaluation of
//! the step; [`Field::detached`] for the queries that need no gradient). An SDF also implements
//! [`SdfField`], whose one evaluation entry point returns the outputs an [`SdfRequest`] names;
//! the renderers see an SDF only through [`Sdf`], a field with its parameter values bound
//! ([`BoundSdf`]) or an analytic SDF of the tests. A new SDF (say, on a hash grid) is added by
//! implementing [`Field`] and [`SdfField`] for it (docs/architecture.md).

pub mod any_sdf;
pub mod background;
pub mod hash_sdf;
pub mod light;
pub mod materials;
pub mod radiance;
pub mod sdf;
pub mod texture;
pub mod variance;

use candle_core::{DType, Device, Result, Tensor};

use crate::mlp::MlpParams;
use crate::params::Parameters;
use radiance::{RadianceNetwork, SdfShading};

pub use any_sdf::{AnySdf, AnySdfParams};
pub use hash_sdf::{HashSdf, HashSdfParams};
pub use sdf::{SdfFieldKind, SdfGradient};

/// A learned field: trainable variables, and the values of its parameters for one step.
pub trait Field: Parameters {
    /// The parameter values of one step (e.g. [`crate::mlp::MlpParams`] of each network).
    type Params: Clone;

    /// The current values, differentiable with respect to the variables: evaluations with them
    /// build candle's graph.
    fn params(&self) -> Result<Self::Params>;

    /// A snapshot of `params` without gradient: evaluations with it build no graph and keep
    /// nothing for a backward (sampling, ray marching, meshing, rendering).
    fn detached(&self, params: &Self::Params) -> Result<Self::Params>;

    /// `self.detached(&self.params()?)`.
    fn params_detached(&self) -> Result<Self::Params> {
        self.detached(&self.params()?)
    }
}

/// What an SDF evaluation computes besides S.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SdfRequest {
    /// The geometry feature f `[N, F]`.
    pub feature: bool,
    /// The unnormalized spatial gradient ∇ₓS `[N, 3]`.
    pub gradient: bool,
}

impl SdfRequest {
    /// S alone.
    pub const VALUE: Self = Self {
        feature: false,
        gradient: false,
    };
    /// S and ∇ₓS.
    pub const GRADIENT: Self = Self {
        feature: false,
        gradient: true,
    };
    /// S, f and ∇ₓS.
    pub const ALL: Self = Self {
        feature: true,
        gradient: true,
    };
}

/// What an SDF evaluation returns: S, and what its [`SdfRequest`] asked for.
#[derive(Clone, Debug)]
pub struct SdfOutput {
    /// S `[N, 1]`.
    pub sdf: Tensor,
    /// f `[N, F]`, when requested.
    pub feature: Option<Tensor>,
    /// ∇ₓS `[N, 3]` (unnormalized), when requested.
    pub gradient: Option<Tensor>,
    /// The Laplacian ΔS `[N, 1]` from the same finite-difference stencil as ∇ₓS, when the
    /// gradient was requested of a field that differences S (the hash SDF,
    /// [`hash_sdf::HashSdf`]); `None` for fields with an exact gradient and no second
    /// derivatives.
    pub laplacian: Option<Tensor>,
}

impl SdfOutput {
    /// The output of an SDF whose network returns the rows `[S | f]` (`y` `[N, 1]` or
    /// `[N, 1 + feature_size]`): S, f when `request.feature`, and `gradient`.
    pub fn from_head(
        y: &Tensor,
        feature_size: usize,
        request: SdfRequest,
        gradient: Option<Tensor>,
    ) -> Result<Self> {
        Ok(Self {
            sdf: y.narrow(1, 0, 1)?,
            feature: request
                .feature
                .then(|| y.narrow(1, 1, feature_size))
                .transpose()?,
            gradient,
            laplacian: None,
        })
    }

    /// ∇ₓS; an error when it was not requested.
    pub fn gradient(&self) -> anyhow::Result<&Tensor> {
        self.gradient
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("the SDF gradient was not requested"))
    }

    /// ΔS; an error when the field does not compute it.
    pub fn laplacian(&self) -> anyhow::Result<&Tensor> {
        self.laplacian.as_ref().ok_or_else(|| {
            anyhow::anyhow!(
                "the SDF's Laplacian is only computed by the hash-grid SDF (stage1.sdf.field = \"hash\")"
            )
        })
    }

    /// f; an error when it was not requested.
    pub fn feature(&self) -> anyhow::Result<&Tensor> {
        self.feature
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("the SDF feature was not requested"))
    }
}

/// A learned signed distance field S(x) with a geometry feature f(x) and its exact spatial
/// gradient ∇ₓS, differentiable with respect to the parameters.
pub trait SdfField: Field {
    /// Width F of the feature f.
    fn feature_size(&self) -> usize;

    /// The dtype and device of the field's tensors (and of the points it takes).
    fn dtype_device(&self) -> (DType, Device);

    /// Tells the field the training iteration it is at (a field whose shape follows training,
    /// as the hash SDF's coarse-to-fine levels); the default does nothing. Fields are built
    /// fully opened, so what loads a finished run sees the whole field.
    fn set_iteration(&mut self, _iteration: u64) {}

    /// How many times finer the finest level in use is than the coarsest, N_a / N_0, for a
    /// field whose levels open as training goes (the hash SDF); 1 for a field without levels.
    /// Neuralangelo divides the curvature weight by it (`stage1.train.curvature_decay`).
    fn level_refinement(&self) -> f64 {
        1.0
    }

    /// S, and the feature and gradient `request` asks for, at points `x` `[N, 3]` with the
    /// parameter values `params`: differentiable ones ([`Field::params`]) give outputs that are
    /// differentiable with respect to the parameters (∇ₓS included, so losses of it train them),
    /// detached ones outputs without gradient.
    fn eval(&self, params: &Self::Params, x: &Tensor, request: SdfRequest) -> Result<SdfOutput>;

    /// Stage 1's shading of points `x` `[N, 3]` seen along unit `dirs` `[N, 3]`: S, ∇ₓS and the
    /// colour of `radiance` (parameter values `radiance_params`) fed with this field's feature
    /// and gradient, differentiable with respect to both fields' parameters (not to `x` or
    /// `dirs`). The default evaluates the two one after the other; a field may fuse them.
    fn shade_radiance(
        &self,
        params: &Self::Params,
        radiance: &RadianceNetwork,
        radiance_params: &MlpParams,
        x: &Tensor,
        dirs: &Tensor,
    ) -> Result<SdfShading> {
        let (x, dirs) = (x.detach(), dirs.detach());
        let out = self.eval(params, &x, SdfRequest::ALL)?;
        let (Some(feature), Some(gradient)) = (out.feature, out.gradient) else {
            candle_core::bail!("the SDF did not return its feature and gradient")
        };
        let rgb = radiance.eval(radiance_params, &x, &gradient, &dirs, &feature)?;
        Ok(SdfShading {
            sdf: out.sdf,
            gradient,
            rgb,
            laplacian: out.laplacian,
        })
    }

    /// S at host points `x` with the (detached) parameter values `params`, evaluated in chunks
    /// of `chunk` points (meshing).
    fn sdf_values(&self, params: &Self::Params, x: &[[f32; 3]], chunk: usize) -> Result<Vec<f32>> {
        let (dtype, device) = self.dtype_device();
        let mut out = Vec::with_capacity(x.len());
        for part in x.chunks(chunk.max(1)) {
            let flat: Vec<f32> = part.iter().flatten().copied().collect();
            let t = Tensor::from_vec(flat, (part.len(), 3), &device)?.to_dtype(dtype)?;
            let s = self.eval(params, &t, SdfRequest::VALUE)?.sdf;
            out.extend(s.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// The field with the parameter values `params` bound, as the renderers query it.
    fn bind<'a>(&'a self, params: &'a Self::Params) -> BoundSdf<'a, Self>
    where
        Self: Sized,
    {
        BoundSdf {
            field: self,
            params,
        }
    }
}

/// An SDF as the renderers query it: points `[N, 3]` in world (normalized scene) coordinates,
/// of [`Sdf::dtype`] on [`Sdf::device`]. Whether the outputs carry gradients is the binding's
/// (a field bound to differentiable parameter values, or to a detached snapshot).
pub trait Sdf {
    /// S, and the feature and gradient `request` asks for.
    fn eval(&self, x: &Tensor, request: SdfRequest) -> anyhow::Result<SdfOutput>;

    /// The dtype of the points the SDF takes.
    fn dtype(&self) -> DType;

    /// The device of the points the SDF takes.
    fn device(&self) -> Device;
}

/// A [`SdfField`] with the parameter values of one step bound ([`SdfField::bind`]).
pub struct BoundSdf<'a, F: SdfField> {
    /// The field.
    pub field: &'a F,
    /// Its parameter values.
    pub params: &'a F::Params,
}

impl<F: SdfField> Sdf for BoundSdf<'_, F> {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> anyhow::Result<SdfOutput> {
        Ok(self.field.eval(self.params, x, request)?)
    }

    fn dtype(&self) -> DType {
        self.field.dtype_device().0
    }

    fn device(&self) -> Device {
        self.field.dtype_device().1
    }
}

/// Checks that `t` is `[n, width]` (or `[_, width]` when `n` is `None`) and returns N.
pub(crate) fn check_rows(what: &str, t: &Tensor, n: Option<usize>, width: usize) -> Result<usize> {
    match t.dims() {
        &[rows, w] if w == width && n.is_none_or(|n| n == rows) => Ok(rows),
        dims => match n {
            Some(n) => candle_core::bail!("{what}: expected [{n}, {width}], got {dims:?}"),
            None => candle_core::bail!("{what}: expected [N, {width}], got {dims:?}"),
        },
    }
}
