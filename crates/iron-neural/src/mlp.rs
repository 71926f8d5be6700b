//! Weight-normalized linear layers and the MLP used by every field, with a hand-written reverse
//! sweep for input gradients.
//!
//! An [`Mlp`] with `hidden_layers = H` has H + 1 linear layers `lin0 … linH`: `lin0 … lin{H-1}`
//! are followed by the activation, `linH` is the linear output layer. A skip index `s` means the
//! *input of `lin_s`* is the concatenation of the previous layer's activations with the MLP input
//! ([`SkipStyle`] says in which order, with which scaling and which widths).
//!
//! This type is the one interface to MLP evaluation in the crate: [`Mlp::forward`],
//! [`Mlp::forward_with_tape`] and [`Mlp::input_vjp`]. A fused kernel (one custom op running the
//! whole network block by block from a flat parameter buffer) can replace their bodies later
//! without touching the fields.
//!
//! # The reverse sweep
//! [`Mlp::input_vjp`] computes ∂(c·y)/∂x for an output cotangent c from quantities kept by the
//! forward pass ([`MlpTape`]: the effective weights W_l and the activation derivatives φ'(z_l)):
//! g = c W_H; for l = H−1 … 0: split g at a skip concat, g = (g ⊙ φ'(z_l)) W_l. Each step is an
//! ordinary differentiable candle op, so first-order autodiff of any loss of the result gives the
//! exact gradient with respect to the parameters (weight-norm `v`, `g` and biases), which is how
//! the eikonal loss and every normal-dependent loss are trained without double backward.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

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
            Activation::Relu => z.relu(),
            Activation::Softplus { beta } => softplus(z, beta),
        }
    }

    /// φ'(z), elementwise, differentiable where φ' is (the ReLU mask is a constant).
    pub fn derivative(&self, z: &Tensor) -> Result<Tensor> {
        match *self {
            Activation::Relu => z.ge(0.0)?.to_dtype(z.dtype()),
            Activation::Softplus { beta } => candle_nn::ops::sigmoid(&z.affine(beta, 0.0)?),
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
    /// `name.b`) with host initial weights `w` (`[out, in]`, row-major) and bias `b`. With
    /// weight normalization `v = w` and `g = ‖w‖` per row, so the effective weight is `w`.
    pub fn from_host(
        name: &str,
        in_dim: usize,
        out_dim: usize,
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
            name: name.to_string(),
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

    /// x Wᵀ + b for `x` `[N, in]` and an effective weight `w` from [`Self::effective_weight`].
    pub fn forward_with_weight(&self, x: &Tensor, w: &Tensor) -> Result<Tensor> {
        x.matmul(&w.t()?)?.broadcast_add(self.bias.as_tensor())
    }

    /// x Wᵀ + b for `x` `[N, in]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with_weight(x, &self.effective_weight()?)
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

/// A frozen snapshot of an [`Mlp`]'s parameters ([`Mlp::with_frozen_params`]).
#[derive(Clone)]
struct Frozen {
    /// The detached flat parameters.
    p: Tensor,
    /// Their transposed weights, on the fused path.
    transposed: Option<TransposedWeights>,
}

/// Ends a parameter snapshot of an [`Mlp`] when dropped ([`Mlp::freeze_params`],
/// [`Mlp::share_params`]); a nested guard ends nothing.
pub struct ParamsGuard<'a>(Option<Box<dyn FnOnce() + 'a>>);

impl Drop for ParamsGuard<'_> {
    fn drop(&mut self) {
        if let Some(end) = self.0.take() {
            end();
        }
    }
}

/// A multilayer perceptron (module docs): the single interface through which fields evaluate
/// their networks.
pub struct Mlp {
    cfg: MlpConfig,
    layers: Vec<Linear>,
    /// Layout for the fused kernels ([`crate::fused`]).
    plan: Arc<FusedPlan>,
    /// Evaluate through the fused kernels (CPU tensors only); otherwise with generic candle ops.
    fused: AtomicBool,
    /// The detached flat parameters (and their transposed weights, on the fused path) while
    /// [`Self::with_frozen_params`] runs.
    frozen: Mutex<Option<Frozen>>,
    /// The differentiable flat parameters while a [`Self::share_params`] guard lives.
    shared: Mutex<Option<Tensor>>,
}

impl Mlp {
    /// Builds the MLP `name` (`name.lin0`, …) of shape `cfg` with initial values from `init`,
    /// drawn from the seeded per-parameter streams of [`HostRng`].
    pub fn new(
        name: &str,
        cfg: &MlpConfig,
        init: MlpInit,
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
                inp,
                out,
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
            fused: AtomicBool::new(true),
            frozen: Mutex::new(None),
            shared: Mutex::new(None),
        })
    }

    /// Chooses the fused kernels (`true`, the default) or the generic candle ops (`false`) for
    /// [`Self::forward`] and [`Self::forward_with_input_grad`]. Both give the same results (to
    /// rounding); [`Self::forward_with_tape`] and [`Self::input_vjp`] always use candle ops.
    pub fn set_fused(&self, on: bool) {
        self.fused.store(on, Ordering::Relaxed);
    }

    /// Whether the fused kernels are chosen ([`Self::set_fused`]).
    pub fn is_fused(&self) -> bool {
        self.fused.load(Ordering::Relaxed)
    }

    fn use_fused(&self, x: &Tensor) -> bool {
        self.is_fused() && x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64)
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

    /// The fused op's `[y | ∂y_i/∂x]` (with `k` columns of y) as (y, ∂y_i/∂x).
    fn split_input_grad(&self, out: &Tensor, k: usize) -> Result<(Tensor, Tensor)> {
        Ok((out.narrow(1, 0, k)?, out.narrow(1, k, self.cfg.d_in)?))
    }

    fn fused_apply(&self, x: &Tensor, mode: FusedMode) -> Result<Tensor> {
        self.fused_apply_with(x, mode, false, self.cfg.d_out)
    }

    /// Runs `f` with the parameters frozen: the no-gradient evaluations inside it
    /// ([`Self::forward_no_grad`], [`Self::forward_with_input_grad_no_grad`]) share one detached
    /// flat parameter buffer instead of building it per call (3.5 ms for the paper's SDF,
    /// against ~1 ms of kernel time for a sphere-tracing step of a thousand rays). The
    /// parameters must not change while `f` runs. Nested calls keep the outer snapshot. On the
    /// fused path the snapshot also holds the weights transposed once
    /// ([`crate::fused::transposed_weights`]), the layout of the forward's fastest product.
    pub fn with_frozen_params<R>(&self, f: impl FnOnce() -> R) -> Result<R> {
        let _frozen = self.freeze_params()?;
        Ok(f())
    }

    /// [`Self::with_frozen_params`] as a guard: the snapshot holds until the guard is dropped.
    /// Taken from the shared parameters when a [`Self::share_params`] guard lives.
    pub fn freeze_params(&self) -> Result<ParamsGuard<'_>> {
        let mut slot = self.frozen.lock().unwrap_or_else(|e| e.into_inner());
        if slot.is_some() {
            return Ok(ParamsGuard(None));
        }
        let p = self.params_with_grad()?.detach();
        let transposed = if self.use_fused(&p) {
            Some(TransposedWeights::new(&self.plan, &p)?)
        } else {
            None
        };
        *slot = Some(Frozen { p, transposed });
        Ok(ParamsGuard(Some(Box::new(|| {
            *self.frozen.lock().unwrap_or_else(|e| e.into_inner()) = None;
        }))))
    }

    /// While the guard lives, every fused evaluation with gradient shares one differentiable
    /// flat parameter tensor instead of building its own: a training step that evaluates a
    /// network several times (stage 2's SDF: at the hits, at the moving surface points, at the
    /// eikonal points, plus the no-gradient snapshots) builds and differentiates the weight
    /// normalization once (~3.5 ms forward for the paper's SDF, on one thread). The parameters
    /// must not change while it lives; nested guards keep the outer tensor.
    pub fn share_params(&self) -> Result<ParamsGuard<'_>> {
        let mut slot = self.shared.lock().unwrap_or_else(|e| e.into_inner());
        if slot.is_some() {
            return Ok(ParamsGuard(None));
        }
        *slot = Some(self.flat_params()?);
        Ok(ParamsGuard(Some(Box::new(|| {
            *self.shared.lock().unwrap_or_else(|e| e.into_inner()) = None;
        }))))
    }

    /// The flat parameters for an evaluation with gradient: the shared ones when there are.
    fn params_with_grad(&self) -> Result<Tensor> {
        let shared = self
            .shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        match shared {
            Some(p) => Ok(p),
            None => self.flat_params(),
        }
    }

    /// The fused op on `x`, computing the first `outputs` outputs ([`FusedPlan::with_outputs`]);
    /// with `no_grad` on detached parameters (the frozen snapshot when there is one), so that
    /// nothing is tracked and the forward keeps no tape (its per-thread buffers stay in cache).
    fn fused_apply_with(
        &self,
        x: &Tensor,
        mode: FusedMode,
        no_grad: bool,
        outputs: usize,
    ) -> Result<Tensor> {
        self.check_input(x)?;
        let plan = if outputs == self.cfg.d_out {
            self.plan.clone()
        } else {
            Arc::new(self.plan.with_outputs(outputs)?)
        };
        let frozen = if no_grad {
            self.frozen
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone()
        } else {
            None
        };
        let (p, transposed) = match frozen {
            Some(f) => (f.p, f.transposed),
            None if no_grad => (self.params_with_grad()?.detach(), None),
            None => (self.params_with_grad()?, None),
        };
        let x = if no_grad { x.detach() } else { x.clone() };
        // Keep the activations for the backward only where there will be one.
        let keep_tape = p.track_op() || x.track_op();
        let mut op = FusedMlpOp::new(plan, mode, keep_tape)?;
        if !x.track_op() {
            op = op.without_input_gradient();
        }
        if let Some(t) = transposed {
            op = op.with_transposed_weights(t);
        }
        x.contiguous()?.apply_op2(&p, op)
    }

    /// This MLP chained into `second` in one fused op ([`crate::fused::chain`]): the output
    /// `[y₁[emit] | ∇ | y₂]` for constants `consts` `[N, C]` laid out by `layout`,
    /// differentiable with respect to both networks' parameters (not to `consts`). `None` when
    /// either network is on the unfused path (or the tensors are not f32/f64 on the CPU): the
    /// caller then evaluates the two networks one after the other.
    pub fn chain_into(
        &self,
        second: &Mlp,
        consts: &Tensor,
        layout: ChainLayout,
    ) -> Result<Option<Tensor>> {
        if !(self.use_fused(consts) && second.use_fused(consts)) {
            return Ok(None);
        }
        let (p1, p2) = (self.params_with_grad()?, second.params_with_grad()?);
        let keep_tape = p1.track_op() || p2.track_op();
        let op = FusedChainOp::new(self.plan.clone(), second.plan.clone(), layout, keep_tape)?;
        Ok(Some(consts.detach().contiguous()?.apply_op3(&p1, &p2, op)?))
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

    fn run(&self, x: &Tensor, keep_tape: bool) -> Result<(Tensor, Option<MlpTape>)> {
        let n = self.check_input(x)?;
        let h_count = self.cfg.hidden_layers;
        let mut weights = Vec::with_capacity(h_count + 1);
        let mut act_derivs = Vec::with_capacity(h_count);
        let mut h = x.clone();
        for (l, layer) in self.layers.iter().enumerate() {
            if l > 0 && self.cfg.skips.contains(&l) {
                h = match self.cfg.skip_style {
                    SkipStyle::Idr | SkipStyle::IdrWide => {
                        Tensor::cat(&[&h, x], 1)?.affine(self.cfg.skip_scale(), 0.0)?
                    }
                    SkipStyle::Nerf => Tensor::cat(&[x, &h], 1)?,
                };
            }
            let w = layer.effective_weight()?;
            let z = layer.forward_with_weight(&h, &w)?;
            if l < h_count {
                if keep_tape {
                    act_derivs.push(self.cfg.activation.derivative(&z)?);
                }
                h = self.cfg.activation.apply(&z)?;
            } else {
                h = z;
            }
            if keep_tape {
                weights.push(w);
            }
        }
        let tape = keep_tape.then_some(MlpTape {
            n,
            weights,
            act_derivs,
        });
        Ok((h, tape))
    }

    /// y = MLP(x) without gradient (a detached result; the fused path builds no graph and keeps
    /// no activations): for sampling, ray marching and meshing. Same values as [`Self::forward`].
    pub fn forward_no_grad(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_no_grad_head(x, self.cfg.d_out)
    }

    /// The first `k` columns of [`Self::forward_no_grad`], `[N, k]`: the fused path computes
    /// only those (the SDF alone is 1 of the paper's 257 outputs), equal to the full
    /// evaluation up to rounding.
    pub fn forward_no_grad_head(&self, x: &Tensor, k: usize) -> Result<Tensor> {
        self.check_head(k, None)?;
        if self.use_fused(x) {
            return self.fused_apply_with(x, FusedMode::Forward, true, k);
        }
        self.run(&x.detach(), false)?
            .0
            .narrow(1, 0, k)
            .map(|y| y.detach())
    }

    /// [`Self::forward_with_input_grad`] without gradient (detached results).
    pub fn forward_with_input_grad_no_grad(
        &self,
        x: &Tensor,
        i: usize,
    ) -> Result<(Tensor, Tensor)> {
        self.forward_with_input_grad_no_grad_head(x, i, self.cfg.d_out)
    }

    /// [`Self::forward_with_input_grad_no_grad`] with only the first `k` outputs of y (`i < k`),
    /// as [`Self::forward_no_grad_head`].
    pub fn forward_with_input_grad_no_grad_head(
        &self,
        x: &Tensor,
        i: usize,
        k: usize,
    ) -> Result<(Tensor, Tensor)> {
        self.check_head(k, Some(i))?;
        if self.use_fused(x) {
            let out = self.fused_apply_with(x, FusedMode::WithInputGrad(i), true, k)?;
            return self.split_input_grad(&out, k);
        }
        let (y, g) = self.forward_with_input_grad(&x.detach(), i)?;
        Ok((y.narrow(1, 0, k)?.detach(), g.detach()))
    }

    fn check_head(&self, k: usize, unit: Option<usize>) -> Result<()> {
        if k == 0 || k > self.cfg.d_out || unit.is_some_and(|i| i >= k) {
            candle_core::bail!(
                "MLP head of {k} of {} outputs (differentiated output {unit:?})",
                self.cfg.d_out
            );
        }
        Ok(())
    }

    /// y = MLP(x) for `x` `[N, d_in]`; returns `[N, d_out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.use_fused(x) {
            return self.fused_apply(x, FusedMode::Forward);
        }
        Ok(self.run(x, false)?.0)
    }

    /// y = MLP(x) `[N, d_out]` and ∂y_i/∂x `[N, d_in]` (the sweep of [`Self::input_vjp`] with
    /// the cotangent [`OutputCotangent::Unit`]`(i)`), both differentiable with respect to the
    /// parameters and to `x`.
    pub fn forward_with_input_grad(&self, x: &Tensor, i: usize) -> Result<(Tensor, Tensor)> {
        if self.use_fused(x) {
            let out = self.fused_apply(x, FusedMode::WithInputGrad(i))?;
            return self.split_input_grad(&out, self.cfg.d_out);
        }
        let (y, tape) = self.forward_with_tape(x)?;
        let g = self.input_vjp(&tape, OutputCotangent::Unit(i))?;
        Ok((y, g))
    }

    /// y = MLP(x) and the tape for [`Self::input_vjp`].
    pub fn forward_with_tape(&self, x: &Tensor) -> Result<(Tensor, MlpTape)> {
        let (y, tape) = self.run(x, true)?;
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

    /// Under a `share_params` guard the evaluations with gradient share one parameter tensor:
    /// the same values and (to rounding) the same gradients as without; a frozen snapshot taken
    /// under it has its values; the guard's end lets later evaluations see new parameters.
    #[test]
    fn shared_parameters_give_the_same_values_and_gradients() -> Result<()> {
        let c = cfg(SkipStyle::Idr, Activation::Softplus { beta: 10.0 });
        let dev = Device::Cpu;
        let mlp = Mlp::new("m", &c, MlpInit::TorchDefault, 1, DType::F64, &dev)?;
        let rng = |name: &str| {
            HostRng::for_param(3, name).uniform_tensor(&[400, 5], -1.0, 1.0, DType::F64, &dev)
        };
        let (x1, x2) = (rng("x1")?, rng("x2")?);
        let run = || -> Result<(Vec<f64>, Vec<f64>)> {
            let (y1, g1) = mlp.forward_with_input_grad(&x1, 0)?;
            let y2 = mlp.forward(&x2)?;
            let loss = ((y1.sqr()?.sum_all()? + g1.sqr()?.sum_all()?)? + y2.sum_all()?)?;
            let grads = loss.backward()?;
            let mut all = Vec::new();
            for nv in mlp.named_vars() {
                all.extend(
                    grads
                        .get(nv.var.as_tensor())
                        .unwrap()
                        .flatten_all()?
                        .to_vec1::<f64>()?,
                );
            }
            Ok((y2.flatten_all()?.to_vec1()?, all))
        };
        let (y_alone, g_alone) = run()?;
        let (y_shared, g_shared, frozen_y) = {
            assert_ne!(mlp.params_with_grad()?.id(), mlp.params_with_grad()?.id());
            let _shared = mlp.share_params()?;
            let _nested = mlp.share_params()?;
            assert_eq!(mlp.params_with_grad()?.id(), mlp.params_with_grad()?.id());
            let (y, g) = run()?;
            let _frozen = mlp.freeze_params()?;
            (
                y,
                g,
                mlp.forward_no_grad(&x2)?.flatten_all()?.to_vec1::<f64>()?,
            )
        };
        assert_eq!(y_shared, y_alone);
        let scale = g_alone.iter().fold(0f64, |m, v| m.max(v.abs()));
        let worst = g_alone
            .iter()
            .zip(&g_shared)
            .fold(0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            worst <= 1e-12 * scale,
            "gradients differ by {worst} (scale {scale})"
        );
        let near = y_alone
            .iter()
            .zip(&frozen_y)
            .all(|(a, b)| (a - b).abs() <= 1e-12 * (1.0 + a.abs()));
        assert!(
            near,
            "the frozen snapshot under the shared parameters differs"
        );
        // After the guard: a change of the parameters is seen.
        let bias = &mlp.layers[0].named_vars()[2].var;
        bias.set(&(bias.as_tensor() + 0.5)?)?;
        assert_ne!(mlp.forward(&x2)?.flatten_all()?.to_vec1::<f64>()?, y_alone);
        Ok(())
    }

    #[test]
    fn frozen_parameters_are_one_snapshot_until_the_closure_returns() -> Result<()> {
        let c = cfg(SkipStyle::Idr, Activation::Softplus { beta: 10.0 });
        let dev = Device::Cpu;
        let mlp = Mlp::new("m", &c, MlpInit::TorchDefault, 1, DType::F64, &dev)?;
        let x =
            HostRng::for_param(2, "x").uniform_tensor(&[300, 5], -1.0, 1.0, DType::F64, &dev)?;
        let y = |m: &Mlp| -> Result<Vec<f64>> { m.forward_no_grad(&x)?.flatten_all()?.to_vec1() };
        let bias = &mlp.layers[0].named_vars()[2].var;
        let before = y(&mlp)?;
        let (inside, changed_inside) = mlp.with_frozen_params(|| -> Result<_> {
            let inside = y(&mlp)?;
            bias.set(&(bias.as_tensor() + 0.5)?)?;
            Ok((inside, y(&mlp)?))
        })??;
        let after = y(&mlp)?;
        assert_eq!(inside, before);
        // The snapshot is kept while the closure runs, and dropped when it returns.
        assert_eq!(changed_inside, before);
        assert_ne!(after, before);
        // Nested snapshots keep the outer one; an unfrozen evaluation sees the change.
        mlp.with_frozen_params(|| mlp.with_frozen_params(|| assert_eq!(y(&mlp).unwrap(), after)))??;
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
            2,
            2,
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
                let mlp = Mlp::new("m", &c, MlpInit::TorchDefault, 7, DType::F64, &dev)?;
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
                let (_, tape) = mlp.forward_with_tape(&x)?;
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
                        let yp = mlp.forward(&(&x + &e)?)?;
                        let ym = mlp.forward(&(&x - &e)?)?;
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
