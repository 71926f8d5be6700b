//! Weight-normalized linear layers and the MLP used by every field, with a hand-written reverse
//! sweep for input gradients.
//!
//! An [`Mlp`] with `hidden_layers = H` has H + 1 linear layers `lin0 … linH`: `lin0 … lin{H-1}`
//! are followed by the activation, `linH` is the linear output layer. A skip index `s` means the
//! *input of `lin_s`* is the concatenation of the previous layer's activations with the MLP input
//! ([`SkipStyle`] says in which order, with which scaling and which widths).
//!
//! This type is the one interface to MLP evaluation in the crate, after tiny-cuda-nn's: the
//! backend (the fused CPU kernels of [`crate::fused`], or generic candle ops) is chosen when the
//! network is built; the parameter values of a step are built once ([`Mlp::params`], a
//! differentiable [`MlpParams`], or its detached snapshot for queries without gradient) and
//! passed explicitly to [`Mlp::eval`], which computes what an [`MlpRequest`] names. Nothing is
//! cached inside the network between calls.
//!
//! # The reverse sweep
//! [`Mlp::input_vjp`] computes ∂(c·y)/∂x for an output cotangent c from quantities kept by the
//! forward pass ([`MlpTape`]: the effective weights W_l and the activation derivatives φ'(z_l)):
//! g = c W_H; for l = H−1 … 0: split g at a skip concat, g = (g ⊙ φ'(z_l)) W_l. Each step is an
//! ordinary differentiable candle op, so first-order autodiff of any loss of the result gives the
//! exact gradient with respect to the parameters (weight-norm `v`, `g` and biases), which is how
//! the eikonal loss and every normal-dependent loss are trained without double backward.

use std::sync::Arc;

use candle_core::{DType, Device, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::fused::chain::{ChainLayout, FusedChainOp};
use crate::fused::{FusedMlpOp, FusedMode, FusedPlan, TransposedWeights};
use crate::params::{HostRng, NamedVar, ParamKind, Parameters, var_from_host};

/// Hidden-layer nonlinearity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Activation {
    /// max(z, 0); derivative 1[z ≥ 0].
    Relu,
    /// softplus(βz)/β, evaluated stably; derivative σ(βz) (σ the logistic function).
    Softplus {
        /// Sharpness β (100 for the IRON/NeuS SDF).
        beta: f64,
    },
}

impl Activation {
    /// φ(z), elementwise.
    pub fn apply(&self, z: &Tensor) -> Result<Tensor> {
        match *self {
            Self::Relu => z.relu(),
            Self::Softplus { beta } => softplus(z, beta),
        }
    }

    /// φ'(z), elementwise, differentiable where φ' is (the ReLU mask is a constant).
    pub fn derivative(&self, z: &Tensor) -> Result<Tensor> {
        match *self {
            Self::Relu => z.ge(0.0)?.to_dtype(z.dtype()),
            Self::Softplus { beta } => candle_nn::ops::sigmoid(&z.affine(beta, 0.0)?),
        }
    }
}

/// softplus(βx)/β = max(x, 0) + log(1 + exp(−β|x|))/β: no overflow for any x, and its autodiff
/// derivative is exactly σ(βx).
pub fn softplus(x: &Tensor, beta: f64) -> Result<Tensor> {
    if !(beta > 0.0 && beta.is_finite()) {
        candle_core::bail!("softplus beta must be positive and finite, got {beta}");
    }
    let tail = x
        .abs()?
        .affine(-beta, 0.0)?
        .exp()?
        .affine(1.0, 1.0)?
        .log()?
        .affine(1.0 / beta, 0.0)?;
    x.relu()? + tail
}

/// How the networks are evaluated: section `[nn]` of both stages' configs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NnConfig {
    /// Fused CPU kernels ([`crate::fused`]) for every MLP (true); `false` keeps the generic
    /// candle ops (same results to rounding; for debugging and for devices the kernels do not
    /// cover, where the candle ops are used anyway).
    pub fused: bool,
}

impl Default for NnConfig {
    fn default() -> Self {
        Self { fused: true }
    }
}

/// How a skip connection re-injects the MLP input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipStyle {
    /// IDR / NeuS SDF network: input of `lin_s` is [h, x]/√2 and `lin_{s-1}` outputs
    /// `width − d_in`, so the concatenation is `width` wide.
    Idr,
    /// IRON's rendering networks (IDR `RenderingNetwork`): input of `lin_s` is [h, x]/√2 with `h`
    /// of full `width`, so `lin_s` takes `width + d_in`.
    IdrWide,
    /// NeRF: input of `lin_s` is [x, h], unscaled, `width + d_in` wide. (NeRF's own `skips=[4]`
    /// counts the layer *after* which it concatenates: that is skip index 5 here.)
    Nerf,
}

/// Shape of an MLP. Every field is a config key (serde).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Input width.
    pub d_in: usize,
    /// Output width (of the linear output layer).
    pub d_out: usize,
    /// Number of hidden layers H (each linear + activation); H + 1 linear layers in all.
    pub hidden_layers: usize,
    /// Width of the hidden layers.
    pub width: usize,
    /// Indices of the linear layers whose input re-concatenates the MLP input (1 ..= H).
    pub skips: Vec<usize>,
    /// Order, scaling and widths of the skip concatenation.
    pub skip_style: SkipStyle,
    /// Hidden-layer nonlinearity.
    pub activation: Activation,
    /// Weight normalization (w = g · v/‖v‖ per output unit) on every linear layer.
    pub weight_norm: bool,
}

impl MlpConfig {
    /// Checks the shape for consistency; the error says what is wrong.
    pub fn validate(&self) -> Result<()> {
        if self.d_in == 0 || self.d_out == 0 {
            candle_core::bail!("MLP input and output widths must be positive ({self:?})");
        }
        if self.hidden_layers > 0 && self.width == 0 {
            candle_core::bail!("MLP hidden width must be positive ({self:?})");
        }
        for (i, &s) in self.skips.iter().enumerate() {
            if s == 0 || s > self.hidden_layers {
                candle_core::bail!("MLP skip index {s} outside 1..={}", self.hidden_layers);
            }
            if self.skips[..i].contains(&s) {
                candle_core::bail!("MLP skip index {s} listed twice");
            }
        }
        if self.skip_style == SkipStyle::Idr && !self.skips.is_empty() && self.width <= self.d_in {
            candle_core::bail!(
                "IDR-style skips need width > d_in (the layer before a skip outputs width - d_in), got width {} and d_in {}",
                self.width,
                self.d_in
            );
        }
        Ok(())
    }

    /// `(in, out)` of every linear layer `lin0 … linH`.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let h = self.hidden_layers;
        let mut dims = Vec::with_capacity(h + 1);
        let mut prev = self.d_in;
        for l in 0..=h {
            let out = if l == h {
                self.d_out
            } else if self.skip_style == SkipStyle::Idr && self.skips.contains(&(l + 1)) {
                self.width - self.d_in
            } else {
                self.width
            };
            let inp = if l > 0 && self.skips.contains(&l) {
                prev + self.d_in
            } else {
                prev
            };
            dims.push((inp, out));
            prev = out;
        }
        dims
    }

    /// Column offset of the MLP input inside the concatenated input of a skip layer whose
    /// previous activations are `h_width` wide.
    fn skip_input_offset(&self, h_width: usize) -> usize {
        match self.skip_style {
            SkipStyle::Idr | SkipStyle::IdrWide => h_width,
            SkipStyle::Nerf => 0,
        }
    }

    fn skip_scale(&self) -> f64 {
        match self.skip_style {
            SkipStyle::Idr | SkipStyle::IdrWide => std::f64::consts::FRAC_1_SQRT_2,
            SkipStyle::Nerf => 1.0,
        }
    }
}

/// Initial-value rule for the linear layers of an [`Mlp`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MlpInit {
    /// PyTorch's `nn.Linear` default: weights and biases ~ U(−1/√in, 1/√in).
    TorchDefault,
    /// IDR/NeuS geometric initialization, so that output 0 starts as the SDF of a sphere:
    /// output layer weights ~ N(√π/√in, 1e-4), bias −`radius`; first layer bias 0, weights on
    /// the first `xyz_dims` input columns ~ N(0, √2/√out), on the other (encoding) columns 0;
    /// skip layers ~ N(0, √2/√out) with the re-injected input's columns past `xyz_dims` set to
    /// 0; all other layers ~ N(0, √2/√out), bias 0. (As in NeuS, when the input is not encoded,
    /// i.e. `d_in == xyz_dims`, nothing is zeroed.)
    Geometric {
        /// Radius of the initial sphere (0.5 in IRON).
        radius: f64,
        /// Number of raw coordinates at the start of the input (3).
        xyz_dims: usize,
    },
}

/// A linear layer y = x Wᵀ + b, optionally weight-normalized (W = g · v/‖v‖ per output row).
pub struct Linear {
    name: String,
    in_dim: usize,
    out_dim: usize,
    /// `v` (weight norm) or `w`, shape `[out, in]`.
    weight: Var,
    /// Gain `g`, shape `[out]`, when weight-normalized.
    gain: Option<Var>,
    bias: Var,
}

impl Linear {
    /// A layer named `name` (its variables are `name.v`, `name.g`, `name.b`, or `name.w`,
    /// `name.b`) of shape `(in, out)` with host initial weights `w` (`[out, in]`, row-major) and
    /// bias `b`. With
    /// weight normalization `v = w` and `g = ‖w‖` per row, so the effective weight is `w`.
    pub fn from_host(
        name: &str,
        (in_dim, out_dim): (usize, usize),
        w: Vec<f64>,
        b: Vec<f64>,
        weight_norm: bool,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        if w.len() != in_dim * out_dim || b.len() != out_dim {
            candle_core::bail!(
                "layer {name}: {} weights / {} biases for a {in_dim}->{out_dim} layer",
                w.len(),
                b.len()
            );
        }
        let gain = if weight_norm {
            let g: Vec<f64> = w
                .chunks(in_dim.max(1))
                .map(|row| row.iter().map(|v| v * v).sum::<f64>().sqrt())
                .collect();
            Some(var_from_host(g, &[out_dim], dtype, device)?)
        } else {
            None
        };
        Ok(Self {
            name: name.to_owned(),
            in_dim,
            out_dim,
            weight: var_from_host(w, &[out_dim, in_dim], dtype, device)?,
            gain,
            bias: var_from_host(b, &[out_dim], dtype, device)?,
        })
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The effective weight W, `[out, in]` (g · v/‖v‖ with weight norm), differentiable with
    /// respect to the variables.
    pub fn effective_weight(&self) -> Result<Tensor> {
        let v = self.weight.as_tensor();
        match &self.gain {
            None => Ok(v.clone()),
            Some(g) => {
                let norm = v.sqr()?.sum_keepdim(1)?.sqrt()?;
                let scale = g.as_tensor().unsqueeze(1)?.div(&norm)?;
                v.broadcast_mul(&scale)
            }
        }
    }

    /// The bias b, `[out]`.
    pub fn bias(&self) -> &Tensor {
        self.bias.as_tensor()
    }
}

impl Parameters for Linear {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut out = Vec::with_capacity(3);
        let wname = if self.gain.is_some() { "v" } else { "w" };
        out.push(NamedVar {
            name: format!("{}.{wname}", self.name),
            var: self.weight.clone(),
            kind: ParamKind::Weight,
        });
        if let Some(g) = &self.gain {
            out.push(NamedVar {
                name: format!("{}.g", self.name),
                var: g.clone(),
                kind: ParamKind::Gain,
            });
        }
        out.push(NamedVar {
            name: format!("{}.b", self.name),
            var: self.bias.clone(),
            kind: ParamKind::Bias,
        });
        out
    }
}

/// What [`Mlp::forward_with_tape`] keeps for the reverse sweep.
pub struct MlpTape {
    n: usize,
    /// Effective weight of every linear layer, `[out_l, in_l]`.
    weights: Vec<Tensor>,
    /// φ'(z_l) of every hidden layer, `[N, out_l]`.
    act_derivs: Vec<Tensor>,
}

/// The output cotangent c of an input vector–Jacobian product.
pub enum OutputCotangent {
    /// c = e_i for every point: the gradient of output column `i` (e.g. the SDF, column 0).
    Unit(usize),
    /// A per-point cotangent `[N, d_out]`.
    Tensor(Tensor),
}

/// How an [`Mlp`] is evaluated, chosen once when it is built (config key `nn.fused`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MlpBackend {
    /// The fused CPU kernels of [`crate::fused`] (CPU f32/f64 tensors; other tensors fall back
    /// to the candle ops, which give the same values).
    Fused,
    /// Generic candle ops, one per layer (for debugging and for candle's own double backward).
    Candle,
}

impl MlpBackend {
    /// The backend of a stage's `[nn]` section.
    pub fn of(nn: &NnConfig) -> Self {
        if nn.fused { Self::Fused } else { Self::Candle }
    }
}

/// The values of an [`Mlp`]'s parameters for one step: the flat buffer `W_0, b_0, W_1, b_1, …`
/// of effective (weight-normalized) weights and biases, built once by [`Mlp::params`] and passed
/// to every evaluation of the step.
///
/// Parameters from [`Mlp::params`] are differentiable: evaluations with them build candle's
/// graph and keep what their backward needs. [`MlpParams::detached`] is a snapshot without
/// gradient (plus, on the fused backend, the weights transposed once, the layout of the forward's
/// fastest product): evaluations with it build no graph and keep nothing, and may compute only
/// the first outputs ([`MlpRequest::outputs`]). They are how sampling, ray marching and meshing
/// query a network.
#[derive(Clone)]
pub struct MlpParams {
    flat: Tensor,
    transposed: Option<TransposedWeights>,
}

impl MlpParams {
    /// The flat buffer (differentiable unless detached).
    pub fn flat(&self) -> &Tensor {
        &self.flat
    }

    /// Whether evaluations with these parameters carry gradients (not [`Self::detached`]).
    pub fn is_tracked(&self) -> bool {
        self.flat.track_op()
    }

    /// A snapshot of these values without gradient, for queries that need none.
    pub fn detached(&self, mlp: &Mlp) -> Result<Self> {
        let flat = self.flat.detach();
        let transposed = if mlp.fused_for(&flat) {
            Some(TransposedWeights::new(&mlp.plan, &flat)?)
        } else {
            None
        };
        Ok(Self { flat, transposed })
    }
}

/// What an evaluation of an [`Mlp`] computes ([`Mlp::eval`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MlpRequest {
    /// The first `outputs` outputs of y (at most `d_out`). With detached parameters only those
    /// are computed (the SDF alone is 1 of the paper's 257 outputs); with differentiable ones
    /// every output is computed and the first `outputs` returned.
    pub outputs: usize,
    /// Also ∂y_i/∂x `[N, d_in]` for this output column `i` (`i < outputs`), by the reverse sweep
    /// (module docs), differentiable with respect to the parameters.
    pub input_grad: Option<usize>,
}

impl MlpRequest {
    /// Every output of y, no input gradient.
    pub fn all(mlp: &Mlp) -> Self {
        Self {
            outputs: mlp.cfg.d_out,
            input_grad: None,
        }
    }

    /// Every output of y and ∂y_i/∂x.
    pub fn with_input_grad(mlp: &Mlp, i: usize) -> Self {
        Self {
            outputs: mlp.cfg.d_out,
            input_grad: Some(i),
        }
    }
}

/// What [`Mlp::eval`] returns.
#[derive(Debug, Clone)]
pub struct MlpOutput {
    /// The requested outputs of y, `[N, outputs]`.
    pub y: Tensor,
    /// ∂y_i/∂x `[N, d_in]`, when requested.
    pub input_grad: Option<Tensor>,
}

/// A multilayer perceptron (module docs): the single interface through which fields evaluate
/// their networks. Its parameters live in [`candle_core::Var`]s; an evaluation reads their values
/// from an [`MlpParams`] passed in explicitly, and the backend is fixed at construction.
pub struct Mlp {
    cfg: MlpConfig,
    layers: Vec<Linear>,
    /// Layout for the fused kernels ([`crate::fused`]).
    plan: Arc<FusedPlan>,
    backend: MlpBackend,
}

impl Mlp {
    /// Builds the MLP `name` (`name.lin0`, …) of shape `cfg` with initial values from `init`,
    /// drawn from the seeded per-parameter streams of [`HostRng`], evaluated by `backend`.
    pub fn new(
        name: &str,
        cfg: &MlpConfig,
        init: MlpInit,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let dims = cfg.layer_dims();
        let h = cfg.hidden_layers;
        let mut layers = Vec::with_capacity(dims.len());
        for (l, &(inp, out)) in dims.iter().enumerate() {
            let lname = format!("{name}.lin{l}");
            let mut wr = HostRng::for_param(seed, &format!("{lname}.w"));
            let mut br = HostRng::for_param(seed, &format!("{lname}.b"));
            let (w, b) = match init {
                MlpInit::TorchDefault => {
                    let k = 1.0 / (inp as f64).sqrt();
                    let w = (0..inp * out).map(|_| wr.uniform(-k, k)).collect();
                    let b = (0..out).map(|_| br.uniform(-k, k)).collect();
                    (w, b)
                }
                MlpInit::Geometric { radius, xyz_dims } => {
                    if l == h {
                        let mean = std::f64::consts::PI.sqrt() / (inp as f64).sqrt();
                        (
                            (0..inp * out).map(|_| wr.normal(mean, 1e-4)).collect(),
                            vec![-radius; out],
                        )
                    } else {
                        let std = 2f64.sqrt() / (out as f64).sqrt();
                        let mut w: Vec<f64> = (0..inp * out).map(|_| wr.normal(0.0, std)).collect();
                        // Columns of encoding terms (input columns past xyz) that start at zero.
                        let zero_cols = if l == 0 {
                            Some(xyz_dims..cfg.d_in)
                        } else if cfg.skips.contains(&l) {
                            let off = cfg.skip_input_offset(dims[l - 1].1);
                            Some(off + xyz_dims..off + cfg.d_in)
                        } else {
                            None
                        };
                        if let Some(cols) = zero_cols {
                            for row in w.chunks_mut(inp) {
                                for c in cols.clone() {
                                    row[c] = 0.0;
                                }
                            }
                        }
                        (w, vec![0.0; out])
                    }
                }
            };
            layers.push(Linear::from_host(
                &lname,
                (inp, out),
                w,
                b,
                cfg.weight_norm,
                dtype,
                device,
            )?);
        }
        Ok(Self {
            cfg: cfg.clone(),
            layers,
            plan: Arc::new(FusedPlan::new(cfg)),
            backend,
        })
    }

    /// The backend chosen at construction.
    pub fn backend(&self) -> MlpBackend {
        self.backend
    }

    /// The dtype and device of the parameters (and of the inputs the network takes).
    pub fn dtype_device(&self) -> (DType, Device) {
        let w = self.layers[0].weight.as_tensor();
        (w.dtype(), w.device().clone())
    }

    /// Whether evaluations with tensors like `t` run on the fused kernels: the fused backend on
    /// CPU f32/f64 tensors.
    fn fused_for(&self, t: &Tensor) -> bool {
        self.backend == MlpBackend::Fused
            && t.device().is_cpu()
            && matches!(t.dtype(), DType::F32 | DType::F64)
    }

    /// The flat parameter buffer of the fused kernels: `W_0, b_0, W_1, b_1, …` with the
    /// effective (weight-normalized) weights, differentiable with respect to the variables.
    pub fn flat_params(&self) -> Result<Tensor> {
        let mut parts = Vec::with_capacity(2 * self.layers.len());
        for layer in &self.layers {
            parts.push(layer.effective_weight()?.flatten_all()?);
            parts.push(layer.bias().clone());
        }
        Tensor::cat(&parts, 0)
    }

    /// The parameters' current values for one step, differentiable ([`MlpParams`]): the weight
    /// normalization is built (and later differentiated) once however often the step evaluates
    /// the network.
    pub fn params(&self) -> Result<MlpParams> {
        Ok(MlpParams {
            flat: self.flat_params()?,
            transposed: None,
        })
    }

    /// The parameters' current values without gradient: `self.params()?.detached(self)`.
    pub fn params_detached(&self) -> Result<MlpParams> {
        self.params()?.detached(self)
    }

    /// Evaluates the network at `x` `[N, d_in]` with the parameter values `params`, computing what
    /// `request` asks for (see [`MlpParams`] for what detached parameters change).
    pub fn eval(&self, params: &MlpParams, x: &Tensor, request: MlpRequest) -> Result<MlpOutput> {
        let k = request.outputs;
        self.check_input(x)?;
        if params.flat.elem_count() != self.plan.param_len() {
            candle_core::bail!(
                "MLP parameters of {} values for a network of {}",
                params.flat.elem_count(),
                self.plan.param_len()
            );
        }
        if k == 0 || k > self.cfg.d_out || request.input_grad.is_some_and(|i| i >= k) {
            candle_core::bail!(
                "MLP head of {k} of {} outputs (differentiated output {:?})",
                self.cfg.d_out,
                request.input_grad
            );
        }
        let no_grad = !params.is_tracked();
        if self.fused_for(x) {
            let outputs = if no_grad { k } else { self.cfg.d_out };
            let mode = match request.input_grad {
                Some(i) => FusedMode::WithInputGrad(i),
                None => FusedMode::Forward,
            };
            let out = self.fused_apply(params, x, mode, outputs)?;
            let y = out.narrow(1, 0, k)?;
            let input_grad = match request.input_grad {
                Some(_) => Some(out.narrow(1, outputs, self.cfg.d_in)?),
                None => None,
            };
            return Ok(MlpOutput { y, input_grad });
        }
        let x = if no_grad { x.detach() } else { x.clone() };
        let weights = self.layer_weights(&params.flat)?;
        let (y, input_grad) = match request.input_grad {
            Some(i) => {
                let (y, tape) = self.run(&x, &weights, true)?;
                let tape =
                    tape.ok_or_else(|| candle_core::Error::Msg("MLP tape missing".into()))?;
                (y, Some(self.input_vjp(&tape, OutputCotangent::Unit(i))?))
            }
            None => (self.run(&x, &weights, false)?.0, None),
        };
        let y = if k < self.cfg.d_out {
            y.narrow(1, 0, k)?
        } else {
            y
        };
        Ok(MlpOutput { y, input_grad })
    }

    /// The fused op on `x` with `params`, computing the first `outputs` outputs
    /// ([`FusedPlan::with_outputs`]). With detached parameters nothing is tracked and the forward
    /// keeps no tape (its per-thread buffers stay in cache).
    fn fused_apply(
        &self,
        params: &MlpParams,
        x: &Tensor,
        mode: FusedMode,
        outputs: usize,
    ) -> Result<Tensor> {
        let plan = if outputs == self.cfg.d_out {
            self.plan.clone()
        } else {
            Arc::new(self.plan.with_outputs(outputs)?)
        };
        let x = if params.is_tracked() {
            x.clone()
        } else {
            x.detach()
        };
        let p = &params.flat;
        // Keep the activations for the backward only where there will be one.
        let keep_tape = p.track_op() || x.track_op();
        let mut op = FusedMlpOp::new(plan, mode, keep_tape)?;
        if !x.track_op() {
            op = op.without_input_gradient();
        }
        if let Some(t) = &params.transposed {
            op = op.with_transposed_weights(t.clone());
        }
        x.contiguous()?.apply_op2(p, op)
    }

    /// This MLP (parameters `p1`) chained into `second` (parameters `p2`) in one fused op
    /// ([`crate::fused::chain`]): the output `[y₁[emit] | ∇ | y₂]` for constants `consts`
    /// `[N, C]` laid out by `layout`, differentiable with respect to both networks' parameters
    /// (not to `consts`). `None` when either network is not on the fused kernels for these
    /// tensors: the caller then evaluates the two networks one after the other.
    pub fn chain_into(
        &self,
        p1: &MlpParams,
        second: &Self,
        p2: &MlpParams,
        consts: &Tensor,
        layout: ChainLayout,
    ) -> Result<Option<Tensor>> {
        if !(self.fused_for(consts) && second.fused_for(consts)) {
            return Ok(None);
        }
        let keep_tape = p1.flat.track_op() || p2.flat.track_op();
        let op = FusedChainOp::new(self.plan.clone(), second.plan.clone(), layout, keep_tape)?;
        Ok(Some(
            consts
                .detach()
                .contiguous()?
                .apply_op3(&p1.flat, &p2.flat, op)?,
        ))
    }

    /// The shape this MLP was built with.
    pub fn config(&self) -> &MlpConfig {
        &self.cfg
    }

    /// The linear layers `lin0 … linH`.
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    fn check_input(&self, x: &Tensor) -> Result<usize> {
        match x.dims() {
            &[n, d] if d == self.cfg.d_in => Ok(n),
            dims => candle_core::bail!("MLP expects input [N, {}], got {dims:?}", self.cfg.d_in),
        }
    }

    /// `(W_l, b_l)` of every layer, sliced out of a flat buffer of [`Self::flat_params`]'s layout.
    fn layer_weights(&self, flat: &Tensor) -> Result<Vec<(Tensor, Tensor)>> {
        let mut out = Vec::with_capacity(self.layers.len());
        let mut off = 0;
        for layer in &self.layers {
            let (i, o) = (layer.in_dim(), layer.out_dim());
            let w = flat.narrow(0, off, o * i)?.reshape((o, i))?;
            off += o * i;
            let b = flat.narrow(0, off, o)?;
            off += o;
            out.push((w, b));
        }
        Ok(out)
    }

    fn run(
        &self,
        x: &Tensor,
        weights: &[(Tensor, Tensor)],
        keep_tape: bool,
    ) -> Result<(Tensor, Option<MlpTape>)> {
        let n = self.check_input(x)?;
        let h_count = self.cfg.hidden_layers;
        let mut tape_weights = Vec::with_capacity(h_count + 1);
        let mut act_derivs = Vec::with_capacity(h_count);
        let mut h = x.clone();
        for (l, (w, b)) in weights.iter().enumerate() {
            if l > 0 && self.cfg.skips.contains(&l) {
                h = match self.cfg.skip_style {
                    SkipStyle::Idr | SkipStyle::IdrWide => {
                        Tensor::cat(&[&h, x], 1)?.affine(self.cfg.skip_scale(), 0.0)?
                    }
                    SkipStyle::Nerf => Tensor::cat(&[x, &h], 1)?,
                };
            }
            let z = h.matmul(&w.t()?)?.broadcast_add(b)?;
            if l < h_count {
                if keep_tape {
                    act_derivs.push(self.cfg.activation.derivative(&z)?);
                }
                h = self.cfg.activation.apply(&z)?;
            } else {
                h = z;
            }
            if keep_tape {
                tape_weights.push(w.clone());
            }
        }
        let tape = keep_tape.then_some(MlpTape {
            n,
            weights: tape_weights,
            act_derivs,
        });
        Ok((h, tape))
    }

    /// y = MLP(x) with the generic candle ops and the tape for [`Self::input_vjp`], with the
    /// parameter values `params` (whatever the backend).
    pub fn forward_with_tape(&self, params: &MlpParams, x: &Tensor) -> Result<(Tensor, MlpTape)> {
        let weights = self.layer_weights(&params.flat)?;
        let (y, tape) = self.run(x, &weights, true)?;
        let tape = tape.ok_or_else(|| candle_core::Error::Msg("MLP tape missing".into()))?;
        Ok((y, tape))
    }

    /// ∂(c·y)/∂x, `[N, d_in]`, by the reverse sweep (module docs), for the forward pass recorded
    /// in `tape`. Differentiable with respect to the parameters.
    pub fn input_vjp(&self, tape: &MlpTape, cot: OutputCotangent) -> Result<Tensor> {
        let h_count = self.cfg.hidden_layers;
        if tape.weights.len() != h_count + 1 || tape.act_derivs.len() != h_count {
            candle_core::bail!("MLP tape does not belong to this network");
        }
        let n = tape.n;
        let w_out = &tape.weights[h_count];
        // g = ∂(c·y)/∂(input of lin_l), starting at the output layer.
        let mut g = match cot {
            OutputCotangent::Unit(i) => {
                if i >= self.cfg.d_out {
                    candle_core::bail!(
                        "MLP output index {i} out of range (d_out {})",
                        self.cfg.d_out
                    );
                }
                w_out.narrow(0, i, 1)?.broadcast_as((n, w_out.dim(1)?))?
            }
            OutputCotangent::Tensor(c) => {
                if c.dims() != [n, self.cfg.d_out] {
                    candle_core::bail!(
                        "MLP cotangent must be [{n}, {}], got {:?}",
                        self.cfg.d_out,
                        c.dims()
                    );
                }
                c.matmul(w_out)?
            }
        };
        let mut g_in: Option<Tensor> = None;
        for l in (1..=h_count).rev() {
            // Split a skip concatenation into the previous activations' part and the input's.
            if self.cfg.skips.contains(&l) {
                let h_width = self.layers[l - 1].out_dim();
                let off = self.cfg.skip_input_offset(h_width);
                let h_off = if off == 0 { self.cfg.d_in } else { 0 };
                let s = self.cfg.skip_scale();
                let gx = g.narrow(1, off, self.cfg.d_in)?.affine(s, 0.0)?;
                g_in = Some(match g_in {
                    None => gx,
                    Some(acc) => (acc + gx)?,
                });
                g = g.narrow(1, h_off, h_width)?.affine(s, 0.0)?;
            }
            // Through the activation of hidden layer l-1 and its linear map.
            g = (g * &tape.act_derivs[l - 1])?.matmul(&tape.weights[l - 1])?;
        }
        match g_in {
            None => Ok(g),
            Some(acc) => acc + g,
        }
    }
}

impl Parameters for Mlp {
    fn named_vars(&self) -> Vec<NamedVar> {
        self.layers.iter().flat_map(|l| l.named_vars()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(style: SkipStyle, act: Activation) -> MlpConfig {
        MlpConfig {
            d_in: 5,
            d_out: 3,
            hidden_layers: 4,
            width: 12,
            skips: vec![2],
            skip_style: style,
            activation: act,
            weight_norm: true,
        }
    }

    fn eval_y(mlp: &Mlp, p: &MlpParams, x: &Tensor) -> Result<Vec<f64>> {
        mlp.eval(p, x, MlpRequest::all(mlp))?
            .y
            .flatten_all()?
            .to_vec1::<f64>()
    }

    /// Detached parameters give the values of the differentiable ones (fused and candle
    /// backends), with outputs that carry no gradient; the differentiable ones do.
    #[test]
    fn detached_parameters_give_the_same_values_without_gradient() -> Result<()> {
        let c = cfg(SkipStyle::Idr, Activation::Softplus { beta: 10.0 });
        let dev = Device::Cpu;
        let x =
            HostRng::for_param(3, "x").uniform_tensor(&[400, 5], -1.0, 1.0, DType::F64, &dev)?;
        for backend in [MlpBackend::Fused, MlpBackend::Candle] {
            let mlp = Mlp::new("m", &c, MlpInit::TorchDefault, backend, 1, DType::F64, &dev)?;
            let p = mlp.params()?;
            let frozen = p.detached(&mlp)?;
            assert!(p.is_tracked() && !frozen.is_tracked());
            let tracked = mlp.eval(&p, &x, MlpRequest::with_input_grad(&mlp, 0))?;
            let plain = mlp.eval(&frozen, &x, MlpRequest::with_input_grad(&mlp, 0))?;
            let head = mlp.eval(
                &frozen,
                &x,
                MlpRequest {
                    outputs: 1,
                    input_grad: Some(0),
                },
            )?;
            assert!(tracked.y.track_op() && !plain.y.track_op() && !head.y.track_op());
            let v = |t: &Tensor| -> Result<Vec<f64>> { t.flatten_all()?.to_vec1::<f64>() };
            let close = |a: &[f64], b: &[f64]| {
                a.len() == b.len()
                    && a.iter()
                        .zip(b)
                        .all(|(a, b)| (a - b).abs() <= 1e-12 * (1.0 + a.abs()))
            };
            assert!(close(&v(&tracked.y)?, &v(&plain.y)?), "{backend:?}");
            let g = |o: &MlpOutput| v(o.input_grad.as_ref().unwrap());
            assert!(close(&g(&tracked)?, &g(&plain)?), "{backend:?}");
            assert!(close(&g(&tracked)?, &g(&head)?), "{backend:?}");
            assert!(
                close(&v(&tracked.y.narrow(1, 0, 1)?)?, &v(&head.y)?),
                "{backend:?}"
            );
        }
        Ok(())
    }

    /// A detached snapshot keeps the values it was taken with; parameters taken after a change
    /// of the variables see it.
    #[test]
    fn a_detached_snapshot_keeps_its_values() -> Result<()> {
        let c = cfg(SkipStyle::Idr, Activation::Softplus { beta: 10.0 });
        let dev = Device::Cpu;
        let mlp = Mlp::new(
            "m",
            &c,
            MlpInit::TorchDefault,
            MlpBackend::Fused,
            1,
            DType::F64,
            &dev,
        )?;
        let x =
            HostRng::for_param(2, "x").uniform_tensor(&[300, 5], -1.0, 1.0, DType::F64, &dev)?;
        let frozen = mlp.params_detached()?;
        let before = eval_y(&mlp, &frozen, &x)?;
        let bias = &mlp.layers[0].named_vars()[2].var;
        bias.set(&(bias.as_tensor() + 0.5)?)?;
        assert_eq!(eval_y(&mlp, &frozen, &x)?, before);
        assert_ne!(eval_y(&mlp, &mlp.params_detached()?, &x)?, before);
        assert_ne!(eval_y(&mlp, &mlp.params()?, &x)?, before);
        Ok(())
    }

    /// Parameters of another network's size are an error, not a wrong result.
    #[test]
    fn parameters_of_another_network_are_refused() -> Result<()> {
        let dev = Device::Cpu;
        let a = Mlp::new(
            "a",
            &cfg(SkipStyle::Idr, Activation::Relu),
            MlpInit::TorchDefault,
            MlpBackend::Fused,
            1,
            DType::F64,
            &dev,
        )?;
        let mut other = cfg(SkipStyle::Idr, Activation::Relu);
        other.width = 16;
        let b = Mlp::new(
            "b",
            &other,
            MlpInit::TorchDefault,
            MlpBackend::Fused,
            1,
            DType::F64,
            &dev,
        )?;
        let x = Tensor::zeros((4, 5), DType::F64, &dev)?;
        assert!(a.eval(&b.params()?, &x, MlpRequest::all(&a)).is_err());
        Ok(())
    }

    #[test]
    fn layer_dims_follow_skip_styles() {
        let relu = Activation::Relu;
        assert_eq!(
            cfg(SkipStyle::Idr, relu).layer_dims(),
            vec![(5, 12), (12, 7), (12, 12), (12, 12), (12, 3)]
        );
        assert_eq!(
            cfg(SkipStyle::IdrWide, relu).layer_dims(),
            vec![(5, 12), (12, 12), (17, 12), (12, 12), (12, 3)]
        );
        assert_eq!(
            cfg(SkipStyle::Nerf, relu).layer_dims(),
            vec![(5, 12), (12, 12), (17, 12), (12, 12), (12, 3)]
        );
        let mut bad = cfg(SkipStyle::Idr, relu);
        bad.skips = vec![0];
        assert!(bad.validate().is_err());
        bad.skips = vec![5];
        assert!(bad.validate().is_err());
        bad.skips = vec![2, 2];
        assert!(bad.validate().is_err());
    }

    #[test]
    fn weight_norm_starts_at_the_initial_weight() -> Result<()> {
        let l = Linear::from_host(
            "t",
            (2, 2),
            vec![3.0, 4.0, 1.0, 0.0],
            vec![0.0, 0.0],
            true,
            DType::F64,
            &Device::Cpu,
        )?;
        let w = l.effective_weight()?.to_vec2::<f64>()?;
        assert_eq!(w, vec![vec![3.0, 4.0], vec![1.0, 0.0]]);
        assert_eq!(
            l.named_vars()[1].var.as_tensor().to_vec1::<f64>()?,
            vec![5.0, 1.0]
        );
        Ok(())
    }

    #[test]
    fn softplus_is_stable_and_matches_the_formula() -> Result<()> {
        let x = Tensor::new(&[-1e4f64, -0.3, 0.0, 0.02, 1e4], &Device::Cpu)?;
        let y = softplus(&x, 100.0)?.to_vec1::<f64>()?;
        let xs = [-1e4f64, -0.3, 0.0, 0.02, 1e4];
        for (i, &v) in xs.iter().enumerate() {
            let reference = if v > 0.0 {
                v + (-100.0 * v).exp().ln_1p() / 100.0
            } else {
                (100.0 * v).exp().ln_1p() / 100.0
            };
            assert!((y[i] - reference).abs() < 1e-15, "{} vs {reference}", y[i]);
        }
        Ok(())
    }

    /// The sweep for every skip style and activation, against central differences.
    #[test]
    fn input_vjp_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        for style in [SkipStyle::Idr, SkipStyle::IdrWide, SkipStyle::Nerf] {
            for act in [Activation::Relu, Activation::Softplus { beta: 3.0 }] {
                let c = cfg(style, act);
                let mlp = Mlp::new(
                    "m",
                    &c,
                    MlpInit::TorchDefault,
                    MlpBackend::Candle,
                    7,
                    DType::F64,
                    &dev,
                )?;
                let p = mlp.params()?;
                let x = HostRng::for_param(3, "x").normal_tensor(
                    &[4, 5],
                    0.0,
                    1.0,
                    DType::F64,
                    &dev,
                )?;
                let cot = HostRng::for_param(4, "c").normal_tensor(
                    &[4, 3],
                    0.0,
                    1.0,
                    DType::F64,
                    &dev,
                )?;
                let (_, tape) = mlp.forward_with_tape(&p, &x)?;
                let g = mlp
                    .input_vjp(&tape, OutputCotangent::Tensor(cot.clone()))?
                    .to_vec2::<f64>()?;
                let g0 = mlp
                    .input_vjp(&tape, OutputCotangent::Unit(1))?
                    .to_vec2::<f64>()?;
                let h = 1e-6;
                for i in 0..4 {
                    for j in 0..5 {
                        let mut e = vec![0f64; 20];
                        e[i * 5 + j] = h;
                        let e = Tensor::from_vec(e, (4, 5), &dev)?;
                        let y = |x: &Tensor| -> Result<Tensor> {
                            Ok(mlp.eval(&p, x, MlpRequest::all(&mlp))?.y)
                        };
                        let yp = y(&(&x + &e)?)?;
                        let ym = y(&(&x - &e)?)?;
                        let dy = ((yp - ym)? / (2.0 * h))?;
                        let fd = (&dy * &cot)?.sum_all()?.to_scalar::<f64>()?;
                        let fd0 = dy.narrow(1, 1, 1)?.sum_all()?.to_scalar::<f64>()?;
                        assert!(
                            (fd - g[i][j]).abs() < 1e-6 * (1.0 + fd.abs()),
                            "{style:?} {act:?}: {fd} vs {}",
                            g[i][j]
                        );
                        assert!(
                            (fd0 - g0[i][j]).abs() < 1e-6 * (1.0 + fd0.abs()),
                            "{style:?} {act:?}: {fd0} vs {}",
                            g0[i][j]
                        );
                    }
                }
            }
        }
        Ok(())
    }
}
