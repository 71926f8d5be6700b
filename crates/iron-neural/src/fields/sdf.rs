//! The SDF network S(x) with its geometry feature f(x) and the exact spatial gradient ∇ₓS.
//!
//! Paper shape (docs/method.md §2, IDR/NeuS `SDFNetwork`): γ6(x) (39 dims) → 8 hidden layers of 256
//! with Softplus β = 100 → 1 + 256 outputs (SDF, feature); the encoding is re-concatenated at the
//! input of layer 4 as [h, γ(x)]/√2, layer 3 outputting 256 − 39. Weight normalization on every
//! layer; geometric initialization makes S start as ‖x‖ − 0.5.
//!
//! [`SdfField::eval`] returns ∇ₓS from the hand-written reverse sweep
//! ([`crate::mlp`]): the sweep of the MLP gives ∂S/∂γ, contracted with the encoding's diagonal
//! Jacobian ([`crate::encodings`]). It is built from ordinary candle ops, so a first-order
//! backward of a loss of ∇ₓS (eikonal, shading) yields exact parameter gradients.

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::encodings::{HashGridConfig, PositionalEncoding};
use crate::fields::radiance::{RadianceNetwork, SdfShading};
use crate::fields::{Field, SdfField, SdfOutput, SdfRequest, check_rows};
use crate::fused::chain::{ChainGradient, ChainInput, ChainLayout};
use crate::mlp::{
    Activation, Mlp, MlpBackend, MlpConfig, MlpInit, MlpParams, MlpRequest, SkipStyle,
};
use crate::params::{NamedVar, Parameters};

/// Which SDF field a run trains (`stage1.sdf.field`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SdfFieldKind {
    /// IRON's [`SdfNetwork`]: an MLP on the positional encoding γ(x).
    Mlp,
    /// [`crate::fields::hash_sdf::HashSdf`]: a small MLP on [x, hash encoding of x].
    Hash,
}

/// How the hash-grid SDF computes ∇ₓS (`stage1.sdf.gradient`; the MLP SDF's is always exact).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SdfGradient {
    /// Neuralangelo's finite differences with a step tied to the finest active level
    /// (`gradient_step`), which also give ΔS for the curvature term.
    #[default]
    Numerical,
    /// The exact gradient, through the decoder's reverse sweep and the encoding's Jacobian
    /// (NeuS2's analytic second-order path); no ΔS.
    Analytic,
}

/// Shape and initialization of the SDF network; every field is a config key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SdfConfig {
    /// The field: `"mlp"` (the paper's) or `"hash"` (the `fast` preset's). The MLP keys below
    /// shape the network of either; `n_freqs` is the `mlp` field's, `hash` the `hash` field's.
    pub field: SdfFieldKind,
    /// The hash encoding of the `hash` field.
    pub hash: HashGridConfig,
    /// Frequencies L of the positional encoding γ_L(x) (6).
    pub n_freqs: usize,
    /// Hidden layers (8).
    pub hidden_layers: usize,
    /// Hidden width (256).
    pub width: usize,
    /// Layers whose input re-concatenates γ(x), IDR style (`[4]`).
    pub skips: Vec<usize>,
    /// Width F of the geometry feature f fed to the colour/material networks (256).
    pub feature_size: usize,
    /// Softplus sharpness β (100).
    pub softplus_beta: f64,
    /// Weight normalization on every layer (true).
    pub weight_norm: bool,
    /// Geometric initialization to a sphere (true); otherwise PyTorch's default init.
    pub geometric_init: bool,
    /// Radius of the initial sphere (0.5).
    pub init_radius: f64,
    /// Step h of the `hash` field's finite-difference ∇ₓS, in cells of the finest active level
    /// (0.5: half a cell; Neuralangelo uses a whole one). Configs written before the key read 0.5.
    #[serde(default = "default_gradient_step")]
    pub gradient_step: f64,
    /// How the `hash` field computes ∇ₓS: `"numerical"` (finite differences with
    /// `gradient_step`, the default, also in configs written before the key existed) or
    /// `"analytic"`.
    #[serde(default)]
    pub gradient: SdfGradient,
}

/// The `hash` field's finite-difference step of configs written before the key existed.
fn default_gradient_step() -> f64 {
    0.5
}

impl SdfConfig {
    /// Whether the field computes the Laplacian ΔS ([`crate::fields::SdfOutput::laplacian`]):
    /// only the hash-grid SDF with numerical gradients does.
    pub fn computes_laplacian(&self) -> bool {
        self.field == SdfFieldKind::Hash && self.gradient == SdfGradient::Numerical
    }

    /// Refuses a positive weight `weight` of the curvature term (config key `key`) for a field
    /// that does not compute the Laplacian ΔS it needs ([`Self::computes_laplacian`]).
    pub fn check_curvature_weight(&self, key: &str, weight: f64) -> anyhow::Result<()> {
        anyhow::ensure!(
            weight == 0.0 || self.computes_laplacian(),
            "{key} is {weight}, but only the hash-grid SDF with numerical gradients computes the \
             Laplacian it needs: set stage1.sdf.field = \"hash\" (the `fast` preset) and \
             stage1.sdf.gradient = \"numerical\", or the weight to 0"
        );
        Ok(())
    }

    /// Checks `gradient_step` (a positive number of cells); the error names the key under
    /// `prefix` (e.g. `stage1.sdf`).
    pub fn validate_gradient_step(&self, prefix: &str) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.gradient_step.is_finite() && self.gradient_step > 0.0,
            "{prefix}.gradient_step must be a positive number of cells, got {}",
            self.gradient_step
        );
        Ok(())
    }

    /// The positional encoding of the input points.
    pub fn encoding(&self) -> PositionalEncoding {
        PositionalEncoding::new(3, self.n_freqs)
    }

    /// The MLP of either field (`<prefix>.lin<l>.…`, initialized from `seed`, evaluated by
    /// `backend`): the shape of [`SdfConfig::mlp_config`], geometric initialization on the x
    /// columns (the first three inputs of both fields) when `geometric_init`.
    pub fn build_mlp(
        &self,
        prefix: &str,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Mlp> {
        if !(self.softplus_beta > 0.0 && self.softplus_beta.is_finite()) {
            candle_core::bail!(
                "SDF softplus beta must be positive, got {}",
                self.softplus_beta
            );
        }
        let init = if self.geometric_init {
            MlpInit::Geometric {
                radius: self.init_radius,
                xyz_dims: 3,
            }
        } else {
            MlpInit::TorchDefault
        };
        Mlp::new(
            prefix,
            &self.mlp_config(),
            init,
            backend,
            seed,
            dtype,
            device,
        )
    }

    /// The network outputs an evaluation for `request` reads: S, and f when asked for.
    pub fn head_outputs(&self, request: SdfRequest) -> usize {
        if request.feature {
            1 + self.feature_size
        } else {
            1
        }
    }

    /// The MLP shape: γ(x) (the `mlp` field) or [x, h(x)] (the `hash` field) → 1 + F outputs.
    pub fn mlp_config(&self) -> MlpConfig {
        let d_in = match self.field {
            SdfFieldKind::Mlp => self.encoding().out_dim(),
            SdfFieldKind::Hash => 3 + self.hash.levels * self.hash.features,
        };
        MlpConfig {
            d_in,
            d_out: 1 + self.feature_size,
            hidden_layers: self.hidden_layers,
            width: self.width,
            skips: self.skips.clone(),
            skip_style: SkipStyle::Idr,
            activation: Activation::Softplus {
                beta: self.softplus_beta,
            },
            weight_norm: self.weight_norm,
        }
    }
}

/// The SDF network (module docs).
pub struct SdfNetwork {
    cfg: SdfConfig,
    encoding: PositionalEncoding,
    mlp: Mlp,
}

impl SdfNetwork {
    /// Builds the network with parameters `<prefix>.lin<l>.{v,g,b}` initialized from `seed`,
    /// evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &SdfConfig,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let mlp = cfg.build_mlp(prefix, backend, seed, dtype, device)?;
        Ok(Self {
            cfg: cfg.clone(),
            encoding: cfg.encoding(),
            mlp,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &SdfConfig {
        &self.cfg
    }

    /// The underlying MLP (γ(x) → [S, f]).
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }
}

impl Field for SdfNetwork {
    type Params = MlpParams;

    fn params(&self) -> Result<MlpParams> {
        self.mlp.params()
    }

    fn detached(&self, params: &MlpParams) -> Result<MlpParams> {
        params.detached(&self.mlp)
    }
}

impl SdfField for SdfNetwork {
    fn feature_size(&self) -> usize {
        self.cfg.feature_size
    }

    fn dtype_device(&self) -> (DType, Device) {
        self.mlp.dtype_device()
    }

    /// ∇ₓS comes from the reverse sweep of the MLP contracted with the encoding's Jacobian; with
    /// detached parameters only the outputs asked for are computed (S alone: 1 of 1 + F).
    fn eval(&self, params: &MlpParams, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        check_rows("SDF input", x, None, 3)?;
        let x = if params.is_tracked() {
            x.clone()
        } else {
            x.detach()
        };
        let mlp_request = MlpRequest {
            outputs: self.cfg.head_outputs(request),
            input_grad: request.gradient.then_some(0),
        };
        let (out, gradient) = if request.gradient {
            let (enc, d_enc) = self.encoding.forward_with_derivative(&x)?;
            let out = self.mlp.eval(params, &enc, mlp_request)?;
            let g_enc = out
                .input_grad
                .as_ref()
                .ok_or_else(|| candle_core::Error::Msg("MLP input gradient missing".into()))?;
            let gradient = self.encoding.vjp(&d_enc, g_enc)?;
            (out.y, Some(gradient))
        } else {
            let out = self
                .mlp
                .eval(params, &self.encoding.forward(&x)?, mlp_request)?;
            (out.y, None)
        };
        SdfOutput::from_head(&out, self.cfg.feature_size, request, gradient)
    }

    /// With both networks on the fused kernels this is one op ([`crate::fused::chain`]): the
    /// feature and the colour network's input never become tensors; otherwise the default's
    /// two evaluations.
    fn shade_radiance(
        &self,
        params: &MlpParams,
        radiance: &RadianceNetwork,
        radiance_params: &MlpParams,
        x: &Tensor,
        dirs: &Tensor,
    ) -> Result<SdfShading> {
        let n = check_rows("shading points", x, None, 3)?;
        check_rows("shading directions", dirs, Some(n), 3)?;
        let f = self.cfg.feature_size;
        if f != radiance.feature_size() {
            candle_core::bail!(
                "SDF feature of {f} for a radiance network that takes {}",
                radiance.feature_size()
            );
        }
        let (x, dirs) = (x.detach(), dirs.detach());
        let (enc, jac) = self.encoding.forward_with_derivative(&x)?;
        let pos = radiance.pos_encoding().forward(&x)?;
        let dir = radiance.dir_encoding().forward(&dirs)?;
        let d1 = enc.dim(1)?;
        let layout = ChainLayout {
            consts: 2 * d1 + pos.dim(1)? + dir.dim(1)?,
            first_input_off: 0,
            gradient: Some(ChainGradient {
                unit: 0,
                jacobian_off: d1,
                coords: 3,
            }),
            // The column order of RadianceNetwork::eval.
            second_input: vec![
                ChainInput::Const {
                    off: 2 * d1,
                    len: pos.dim(1)?,
                },
                ChainInput::Const {
                    off: 2 * d1 + pos.dim(1)?,
                    len: dir.dim(1)?,
                },
                ChainInput::Gradient,
                ChainInput::First { off: 1, len: f },
            ],
            emit_first: (0, 1),
        };
        let consts = Tensor::cat(&[&enc, &jac, &pos, &dir], 1)?;
        if let Some(out) =
            self.mlp
                .chain_into(params, radiance.mlp(), radiance_params, &consts, layout)?
        {
            Ok(SdfShading {
                sdf: out.narrow(1, 0, 1)?,
                gradient: out.narrow(1, 1, 3)?,
                rgb: candle_nn::ops::sigmoid(&out.narrow(1, 4, 3)?)?,
                laplacian: None,
            })
        } else {
            let out = self.eval(params, &x, SdfRequest::ALL)?;
            let (Some(feature), Some(gradient)) = (out.feature, out.gradient) else {
                candle_core::bail!("the SDF did not return its feature and gradient")
            };
            let rgb = radiance.eval(radiance_params, &x, &gradient, &dirs, &feature)?;
            Ok(SdfShading {
                sdf: out.sdf,
                gradient,
                rgb,
                laplacian: None,
            })
        }
    }
}

impl Parameters for SdfNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        self.mlp.named_vars()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;
    use crate::params::{HostRng, ParamCount};

    fn build(cfg: &SdfConfig, backend: MlpBackend, seed: u64, dtype: DType) -> Result<SdfNetwork> {
        SdfNetwork::new("sdf", cfg, backend, seed, dtype, &Device::Cpu)
    }

    /// S at `x` with the network's current, differentiable parameter values.
    fn sdf(net: &SdfNetwork, x: &Tensor) -> Result<Tensor> {
        Ok(net.eval(&net.params()?, x, SdfRequest::VALUE)?.sdf)
    }

    /// The no-gradient evaluations give the values of the differentiable ones (to f32
    /// rounding: they compute the SDF output alone), fused and unfused, untracked.
    #[test]
    fn no_grad_evaluations_match() -> Result<()> {
        let x = HostRng::for_param(4, "x").uniform_tensor(
            &[700, 3],
            -0.9,
            0.9,
            DType::F32,
            &Device::Cpu,
        )?;
        for backend in [MlpBackend::Fused, MlpBackend::Candle] {
            let fused = backend == MlpBackend::Fused;
            let net = build(&RunConfig::paper().stage1.sdf, backend, 2, DType::F32)?;
            let (p, frozen) = (net.params()?, net.params_detached()?);
            let s = net.eval(&p, &x, SdfRequest::VALUE)?.sdf;
            let all = net.eval(&p, &x, SdfRequest::ALL)?;
            let (s2, g) = (all.sdf, all.gradient.unwrap());
            let s_ng = net.eval(&frozen, &x, SdfRequest::VALUE)?.sdf;
            let with_g = net.eval(&frozen, &x, SdfRequest::GRADIENT)?;
            let (s2_ng, g_ng) = (with_g.sdf, with_g.gradient.unwrap());
            assert!(s.track_op() && g.track_op());
            assert!(!s_ng.track_op() && !s2_ng.track_op() && !g_ng.track_op());
            let same = |a: &Tensor, b: &Tensor| -> Result<bool> {
                let (a, b) = (
                    a.flatten_all()?.to_vec1::<f32>()?,
                    b.flatten_all()?.to_vec1::<f32>()?,
                );
                let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
                Ok(a.len() == b.len()
                    && a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-6 * scale))
            };
            assert!(same(&s, &s_ng)?, "fused {fused}");
            assert!(same(&s2, &s2_ng)? && same(&g, &g_ng)?, "fused {fused}");
        }
        Ok(())
    }

    #[test]
    fn paper_parameter_counts() -> Result<()> {
        let net = build(
            &RunConfig::paper().stage1.sdf,
            MlpBackend::Fused,
            0,
            DType::F32,
        )?;
        let c = net.param_count();
        assert_eq!(
            c,
            ParamCount {
                weights_and_biases: 526_810,
                gains: 7 * 256 + 217 + 257,
                other: 0
            }
        );
        let names: Vec<String> = net.named_vars().into_iter().map(|p| p.name).collect();
        assert_eq!(names.len(), 27);
        assert_eq!(&names[9..12], ["sdf.lin3.v", "sdf.lin3.g", "sdf.lin3.b"]);
        assert_eq!(net.mlp().layers()[3].out_dim(), 256 - 39);
        assert_eq!(net.mlp().layers()[4].in_dim(), 256);
        Ok(())
    }

    /// Deviation of S from ‖x‖ − 0.5 over seeded points of [-1, 1]³ inside the unit ball:
    /// (rms of S − (‖x‖ − 0.5), mean of (S + 0.5)/‖x‖, max S for ‖x‖ < 0.3, min S for ‖x‖ > 0.8).
    fn sphere_stats(net: &SdfNetwork) -> Result<(f64, f64, f64, f64)> {
        let x = HostRng::for_param(9, "points").uniform_tensor(
            &[1024, 3],
            -1.0,
            1.0,
            DType::F64,
            &Device::Cpu,
        )?;
        let s = sdf(net, &x)?.flatten_all()?.to_vec1::<f64>()?;
        let (mut se, mut ratio, mut n, mut inner_max, mut outer_min) =
            (0.0, 0.0, 0usize, f64::MIN, f64::MAX);
        for (si, pi) in s.iter().zip(x.to_vec2::<f64>()?) {
            let r = (pi[0] * pi[0] + pi[1] * pi[1] + pi[2] * pi[2]).sqrt();
            if r > 1.0 {
                continue;
            }
            n += 1;
            se += (si - (r - 0.5)).powi(2);
            ratio += (si + 0.5) / r;
            if r < 0.3 {
                inner_max = inner_max.max(*si);
            }
            if r > 0.8 {
                outer_min = outer_min.min(*si);
            }
        }
        Ok((
            (se / n as f64).sqrt(),
            ratio / n as f64,
            inner_max,
            outer_min,
        ))
    }

    /// Geometric initialization: the paper-size network starts as a sphere of radius ~0.5.
    ///
    /// At width 256 the match is statistical, not tight: a random ReLU-like layer preserves ‖h‖
    /// only in expectation (relative fluctuation ~√5/(2√width) per layer), so the radius varies by
    /// ~±20% with direction, and softplus(0)/β = ln2/100 per unit lifts S(0) from −0.5 to about
    /// −0.2. This is the IDR/NeuS initialization as specified; the second test shows the
    /// fluctuation shrinking as 1/√width in the ReLU limit, which is what makes it a sphere.
    #[test]
    fn geometric_init_is_a_sphere() -> Result<()> {
        let net = build(
            &RunConfig::paper().stage1.sdf,
            MlpBackend::Fused,
            1,
            DType::F64,
        )?;
        let (rms, ratio, inner_max, outer_min) = sphere_stats(&net)?;
        eprintln!(
            "paper init: rms |S - (|x| - 0.5)| {rms:.3}, mean (S + 0.5)/|x| {ratio:.3}, max S(|x| < 0.3) {inner_max:.3}, min S(|x| > 0.8) {outer_min:.3}"
        );
        assert!(rms < 0.2, "rms deviation {rms}");
        assert!((0.85..1.3).contains(&ratio), "mean ratio {ratio}");
        assert!(
            inner_max < 0.0 && outer_min > 0.0,
            "inside {inner_max}, outside {outer_min}"
        );
        Ok(())
    }

    #[test]
    fn geometric_init_tends_to_the_sphere_with_width() -> Result<()> {
        let cfg = SdfConfig {
            width: 1024,
            softplus_beta: 1e5,
            ..RunConfig::paper().stage1.sdf
        };
        let net = build(&cfg, MlpBackend::Fused, 1, DType::F64)?;
        let (rms, ratio, _, _) = sphere_stats(&net)?;
        eprintln!("width 1024, beta 1e5 init: rms {rms:.3}, mean ratio {ratio:.3}");
        assert!(rms < 0.07, "rms deviation {rms}");
        assert!((0.93..1.07).contains(&ratio), "mean ratio {ratio}");
        Ok(())
    }

    #[test]
    fn same_seed_same_network() -> Result<()> {
        let cfg = SdfConfig {
            hidden_layers: 3,
            width: 48,
            skips: vec![2],
            feature_size: 8,
            ..RunConfig::paper().stage1.sdf
        };
        let a = build(&cfg, MlpBackend::Fused, 5, DType::F64)?;
        let b = build(&cfg, MlpBackend::Candle, 5, DType::F64)?;
        let c = build(&cfg, MlpBackend::Fused, 6, DType::F64)?;
        let av = a.named_vars()[0]
            .var
            .as_tensor()
            .flatten_all()?
            .to_vec1::<f64>()?;
        let bv = b.named_vars()[0]
            .var
            .as_tensor()
            .flatten_all()?
            .to_vec1::<f64>()?;
        let cv = c.named_vars()[0]
            .var
            .as_tensor()
            .flatten_all()?
            .to_vec1::<f64>()?;
        assert_eq!(av, bv);
        assert_ne!(av, cv);
        Ok(())
    }

    #[test]
    fn bad_input_is_an_error() -> Result<()> {
        let cfg = SdfConfig {
            hidden_layers: 2,
            width: 48,
            skips: vec![1],
            feature_size: 4,
            ..RunConfig::paper().stage1.sdf
        };
        let net = build(&cfg, MlpBackend::Fused, 0, DType::F64)?;
        let p = net.params()?;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F64, &Device::Cpu);
        assert!(net.eval(&p, &zeros(&[4, 2])?, SdfRequest::ALL).is_err());
        assert!(net.eval(&p, &zeros(&[4])?, SdfRequest::ALL).is_err());
        // An empty batch is fine.
        let out = net.eval(&p, &zeros(&[0, 3])?, SdfRequest::ALL)?;
        let (s, f, g) = (out.sdf, out.feature.unwrap(), out.gradient.unwrap());
        assert_eq!(
            (s.dims(), f.dims(), g.dims()),
            (&[0, 1][..], &[0, 4][..], &[0, 3][..])
        );
        let bad = SdfConfig { width: 30, ..cfg };
        assert!(build(&bad, MlpBackend::Fused, 0, DType::F64).is_err());
        Ok(())
    }
}
