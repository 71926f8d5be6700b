//! Fused CPU kernels for [`crate::mlp::Mlp`]: one candle custom op evaluates a whole MLP (and,
//! optionally, the reverse sweep giving ∂y_i/∂x) block by block from one flat parameter buffer,
//! and its hand-written backward gives the gradients of the parameters and of the input,
//! including the second-order terms of losses on the sweep's output.
//!
//! [`chain`] runs two such networks as one op when the second is fed by the first (stage 1's
//! SDF and radiance networks, the background's trunk and view head), so that the wide
//! intermediate never becomes a candle tensor.
//!
//! # What the op computes
//! [`FusedMlpOp`] is a [`CustomOp2`] of `x` `[N, d_in]` and `p`, the flat buffer of the
//! *effective* weights and biases (`W_0, b_0, W_1, b_1, …`, each `W_l` `[out, in]` row-major; the
//! weight-norm reparametrization stays outside, as ordinary candle ops, so its gradient is
//! candle's). In [`FusedMode::Forward`] it returns y `[N, d_out]`; in
//! [`FusedMode::WithInputGrad`]`(i)` it returns `[y | ∂y_i/∂x]`, `[N, d_out + d_in]`.
//!
//! Forward, for a block of points: a_0 = x; z_l = a_l W_lᵀ + b_l; h_{l+1} = φ(z_l) (l < H), with
//! a_{l+1} = h_{l+1} or the skip concatenation; y = z_H. The sweep (module docs of
//! [`crate::mlp`]): q_H = e_i W_H; r_{l} = the h-part of q_l (scaled at a skip);
//! u_{l-1} = r_l ⊙ φ'(z_{l-1}); q_{l-1} = u_{l-1} W_{l-1}; ∂y_i/∂x = q_0 + the skip x-parts.
//!
//! Backward, given ȳ and ḡ (the cotangent of the sweep's output): an upward adjoint sweep
//! (q̄_0 = ḡ; W̄_l += u_lᵀ q̄_l; ū_l = q̄_l W_lᵀ; r̄_{l+1} = ū_l ⊙ φ'(z_l); the adjoint of φ'(z_l),
//! ū_l ⊙ r_{l+1}, becomes a cotangent ū_l ⊙ r_{l+1} ⊙ φ''(z_l) on z_l), then the ordinary
//! backward of the forward network with those cotangents added layer by layer
//! (W̄_l += z̄_lᵀ a_l, b̄_l += Σ z̄_l, ā_l = z̄_l W_l, z̄_{l-1} = h̄_l ⊙ φ'(z_{l-1}) + injected).
//! When the result will be differentiated the forward keeps every block's activations, φ' and
//! sweep values (the tape, ~16 bytes per hidden unit and point with the sweep) for the backward;
//! otherwise, or when the tape is gone, the backward recomputes them block by block.
//!
//! The backward returns plain tensors: it is not differentiable again, so candle's own double
//! backward through this op is not available (the sweep makes it unnecessary; a test that
//! compares against candle's double backward switches the fused path off).
//!
//! # Numerics and determinism
//! Matrix products go through the `gemm` crate (the kernel candle's CPU matmul uses, with runtime
//! SIMD dispatch). In f32 the softplus and logistic functions use a vectorizable exp (Cody–Waite
//! reduction by ln 2 and a degree-6 minimax polynomial; 1.2e-7 relative measured) and log1p on
//! [0, 1] as t times a degree-8 minimax polynomial (no division, no range reduction; 2.3e-7
//! relative measured); both are within a few ulp of libm. f64 uses the standard library. Points
//! are split into blocks of [`BLOCK`] rows (a forward without tape: into an even number of equal
//! blocks of at most [`BLOCK`] rows), and for the backward into at most [`MAX_CHUNKS`] chunks
//! whose count depends only on N; each chunk accumulates its own parameter gradient and the
//! chunks are summed in chunk order, so results do not depend on the number of threads.
//!
//! # Speed
//! - The products `a Wᵀ` (forward) and `q̄ Wᵀ` (adjoint sweep) read each layer's weight
//!   transposed ([`transposed_weights`]): the `gemm` crate packs that contiguous layout faster
//!   than the transposed view of `W`, with the same arithmetic. Frozen snapshots build it once
//!   ([`TransposedWeights`]); calls of at least 2048 points build their own.
//! - A forward without tape keeps two layer inputs in turn and no φ' unless the sweep needs it,
//!   so a block's buffers stay in cache; hidden layers' biases are added by the activation.
//! - A block whose sweep output has no cotangent skips the adjoint sweep (it adds only zeros).

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::mlp::{Activation, MlpConfig, SkipStyle};

pub mod chain;

/// Rows (points) per block: the unit of work (about 9 MiB of tape for the paper's 8 x 256
/// network with the sweep; each product is 256 x 256 x 256, large enough for the gemm kernel).
pub const BLOCK: usize = 256;
/// The backward's parameter gradients are accumulated in at most this many chunks.
pub const MAX_CHUNKS: usize = 32;
/// The smallest chunk of the backward, in points.
pub const MIN_CHUNK: usize = 512;
/// Calls over at least this many points transpose the weights for themselves
/// ([`transposed_weights`]); smaller ones use transposed weights only when handed a copy
/// ([`FusedMlpOp::with_transposed_weights`]).
const TRANSPOSE_MIN_ROWS: usize = 8 * BLOCK;
/// Layers narrower than this keep the row-major weight (the SDF head alone: a thin product
/// that the transposed layout does not speed up).
const TRANSPOSE_MIN_OUT: usize = 16;

/// How a skip layer's input is laid out.
#[derive(Clone, Debug)]
struct SkipPlan {
    /// Column of the MLP input inside the concatenation.
    x_off: usize,
    /// Column of the previous activations.
    h_off: usize,
    /// Scale of the whole concatenation.
    scale: f64,
}

#[derive(Clone, Debug)]
struct LayerPlan {
    inp: usize,
    out: usize,
    w_off: usize,
    b_off: usize,
    /// Rows of the stored weight: `out`, unless [`FusedPlan::with_outputs`] uses only the first
    /// rows (the row stride of the transposed weight, [`transposed_weights`]).
    w_rows: usize,
    /// Set when the input of this layer is a skip concatenation.
    skip: Option<SkipPlan>,
}

/// The layout of an MLP for the fused kernels: layer widths, skips and parameter offsets.
#[derive(Clone, Debug)]
pub struct FusedPlan {
    d_in: usize,
    d_out: usize,
    layers: Vec<LayerPlan>,
    activation: Activation,
    param_len: usize,
}

impl FusedPlan {
    /// The plan of an MLP of shape `cfg`.
    pub fn new(cfg: &MlpConfig) -> Self {
        let dims = cfg.layer_dims();
        let mut layers = Vec::with_capacity(dims.len());
        let mut off = 0;
        for (l, &(inp, out)) in dims.iter().enumerate() {
            let skip = (l > 0 && cfg.skips.contains(&l)).then(|| {
                let hw = inp - cfg.d_in;
                let (x_off, h_off, scale) = match cfg.skip_style {
                    SkipStyle::Idr | SkipStyle::IdrWide => (hw, 0, std::f64::consts::FRAC_1_SQRT_2),
                    SkipStyle::Nerf => (0, cfg.d_in, 1.0),
                };
                SkipPlan {
                    x_off,
                    h_off,
                    scale,
                }
            });
            layers.push(LayerPlan {
                inp,
                out,
                w_off: off,
                b_off: off + inp * out,
                w_rows: out,
                skip,
            });
            off += inp * out + out;
        }
        Self {
            d_in: cfg.d_in,
            d_out: cfg.d_out,
            layers,
            activation: cfg.activation,
            param_len: off,
        }
    }

    /// The same network computing only its first `k` outputs (`1 ≤ k ≤ d_out`): the last layer
    /// uses the first `k` rows of its weight, the parameter buffer is unchanged. For
    /// no-gradient queries that need the SDF alone (1 of the paper's 257 outputs, an eighth of
    /// the work). The outputs are those of the full network up to rounding (the last product
    /// has another shape).
    pub fn with_outputs(&self, k: usize) -> Result<Self> {
        if k == 0 || k > self.d_out {
            candle_core::bail!("fused MLP: {k} of {} outputs", self.d_out);
        }
        let mut plan = self.clone();
        plan.d_out = k;
        if let Some(last) = plan.layers.last_mut() {
            last.out = k;
        }
        Ok(plan)
    }

    /// Length of the flat parameter buffer.
    pub fn param_len(&self) -> usize {
        self.param_len
    }

    fn hidden(&self) -> usize {
        self.layers.len() - 1
    }

    fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.inp.max(l.out))
            .max()
            .unwrap_or(1)
    }

    /// Width of the h-part of layer `l`'s input (l ≥ 1).
    fn h_width(&self, l: usize) -> usize {
        self.layers[l - 1].out
    }

    fn h_off(&self, l: usize) -> usize {
        self.layers[l].skip.as_ref().map_or(0, |s| s.h_off)
    }

    fn skip_scale(&self, l: usize) -> f64 {
        self.layers[l].skip.as_ref().map_or(1.0, |s| s.scale)
    }
}

/// `p` with every layer's weight `W_l` (`[out, in]` row-major) stored as `W_lᵀ` (`[in, out]`
/// row-major) at the same offset, biases copied. The products `a Wᵀ` of the forward and `q̄ Wᵀ`
/// of the backward read `Wᵀ` from it: the `gemm` crate packs a contiguous operand faster than a
/// transposed one (256 x 256 x 256 blocks: 10-15% less time) with the same arithmetic, so the
/// results are bit-identical.
pub fn transposed_weights<T: Copy>(plan: &FusedPlan, p: &[T]) -> Vec<T> {
    const TILE: usize = 32;
    let mut t = p.to_vec();
    for lp in &plan.layers {
        let (rows, inp) = (lp.w_rows, lp.inp);
        let (src, dst) = (&p[lp.w_off..], &mut t[lp.w_off..]);
        for o0 in (0..rows).step_by(TILE) {
            for i0 in (0..inp).step_by(TILE) {
                for o in o0..(o0 + TILE).min(rows) {
                    for i in i0..(i0 + TILE).min(inp) {
                        dst[i * rows + o] = src[o * inp + i];
                    }
                }
            }
        }
    }
    t
}

/// [`transposed_weights`] of one flat parameter tensor, built once and handed to many ops
/// ([`FusedMlpOp::with_transposed_weights`]): the frozen snapshot of
/// [`crate::mlp::Mlp::with_frozen_params`] keeps one for its dozens of small calls.
#[derive(Clone)]
pub struct TransposedWeights(std::sync::Arc<dyn std::any::Any + Send + Sync>);

impl TransposedWeights {
    /// The transposed weights of `p`, a CPU f32 or f64 parameter tensor laid out by `plan`.
    pub fn new(plan: &FusedPlan, p: &Tensor) -> Result<Self> {
        if p.elem_count() != plan.param_len {
            candle_core::bail!(
                "fused MLP: {} parameters for a network of {}",
                p.elem_count(),
                plan.param_len
            );
        }
        let any: std::sync::Arc<dyn std::any::Any + Send + Sync> = match p.dtype() {
            DType::F32 => std::sync::Arc::new(with_host_slice::<f32, _>(p, |s| {
                Ok(transposed_weights(plan, s))
            })?),
            DType::F64 => std::sync::Arc::new(with_host_slice::<f64, _>(p, |s| {
                Ok(transposed_weights(plan, s))
            })?),
            dt => candle_core::bail!("fused MLP: unsupported dtype {dt:?}"),
        };
        Ok(Self(any))
    }

    fn get<T: 'static>(&self, len: usize) -> Option<&[T]> {
        self.0
            .downcast_ref::<Vec<T>>()
            .filter(|v| v.len() == len)
            .map(|v| &v[..])
    }
}

/// A network's parameters as the block kernels read them: the op's flat buffer `p` and, when
/// built, the same buffer with transposed weights (`t`, [`transposed_weights`]).
#[derive(Clone, Copy)]
struct Weights<'a, T> {
    p: &'a [T],
    t: Option<&'a [T]>,
}

/// Whether a call over `n` points that reads transposed weights (`reads`) should build them.
fn worth_transposing(n: usize, reads: bool) -> bool {
    reads && n >= TRANSPOSE_MIN_ROWS
}

impl<'a, T: Copy + 'static> Weights<'a, T> {
    /// The weights for a call: the `cached` transposed copy when there is one, else one built
    /// into `owned` when `build` ([`worth_transposing`]).
    fn for_call(
        plan: &FusedPlan,
        p: &'a [T],
        cached: Option<&'a TransposedWeights>,
        build: bool,
        owned: &'a mut Vec<T>,
    ) -> Self {
        let t = match cached.and_then(|c| c.get::<T>(p.len())) {
            Some(t) => Some(t),
            None if build => {
                *owned = transposed_weights(plan, p);
                Some(&owned[..])
            }
            None => None,
        };
        Self { p, t }
    }

    /// Layer `lp`'s row-major weight `W` (`[out, in]`).
    fn w(&self, lp: &LayerPlan) -> &'a [T] {
        &self.p[lp.w_off..lp.w_off + lp.inp * lp.out]
    }

    /// `Wᵀ` of layer `lp` as an `[in, out]` operand (slice, row stride, column stride), from
    /// the transposed copy when there is one.
    fn wt(&self, lp: &LayerPlan) -> (&'a [T], usize, usize) {
        match self.t {
            Some(t) if lp.out >= TRANSPOSE_MIN_OUT => {
                (&t[lp.w_off..lp.w_off + lp.inp * lp.w_rows], lp.w_rows, 1)
            }
            _ => (self.w(lp), 1, lp.inp),
        }
    }
}

/// What the op returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FusedMode {
    /// y `[N, d_out]`.
    Forward,
    /// `[y | ∂y_i/∂x]`, `[N, d_out + d_in]`.
    WithInputGrad(usize),
}

/// The forward's per-block buffers, kept for the backward.
enum Tape {
    F32(Vec<Workspace<f32>>),
    F64(Vec<Workspace<f64>>),
}

/// Element types whose tapes the op can keep.
trait TapeElem: Real {
    fn wrap(blocks: Vec<Workspace<Self>>) -> Tape;
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<Self>>>;
}

impl TapeElem for f32 {
    fn wrap(blocks: Vec<Workspace<f32>>) -> Tape {
        Tape::F32(blocks)
    }
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<f32>>> {
        match tape {
            Tape::F32(b) => Some(b),
            Tape::F64(_) => None,
        }
    }
}

impl TapeElem for f64 {
    fn wrap(blocks: Vec<Workspace<f64>>) -> Tape {
        Tape::F64(blocks)
    }
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<f64>>> {
        match tape {
            Tape::F64(b) => Some(b),
            Tape::F32(_) => None,
        }
    }
}

/// The fused MLP op (module docs).
#[derive(Clone)]
pub struct FusedMlpOp {
    plan: std::sync::Arc<FusedPlan>,
    mode: FusedMode,
    /// Keep the forward's activations (and sweep) for the backward instead of recomputing them.
    keep_tape: bool,
    /// Compute x̄ in the backward (off when nothing upstream of x needs a gradient: the
    /// first layer's input product is then skipped and no x̄ tensor is returned).
    input_gradient: bool,
    /// The transposed weights of the `p` this op will be applied to, when the caller has them.
    transposed: Option<TransposedWeights>,
    /// Whether the kernels may read transposed weights at all.
    transpose: bool,
    tape: std::sync::Arc<std::sync::Mutex<Option<Tape>>>,
}

impl std::fmt::Debug for FusedMlpOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusedMlpOp")
            .field("mode", &self.mode)
            .field("keep_tape", &self.keep_tape)
            .field("input_gradient", &self.input_gradient)
            .finish()
    }
}

impl FusedMlpOp {
    /// The op for `plan` in `mode`. With `keep_tape` the forward keeps every block's
    /// activations (about 4 bytes x Σ widths x 4 per point with the sweep) for the backward,
    /// which otherwise recomputes them (no memory, ~1/3 more arithmetic).
    pub fn new(plan: std::sync::Arc<FusedPlan>, mode: FusedMode, keep_tape: bool) -> Result<Self> {
        if let FusedMode::WithInputGrad(i) = mode
            && i >= plan.d_out
        {
            candle_core::bail!("fused MLP: output index {i} out of range");
        }
        Ok(Self {
            plan,
            mode,
            keep_tape,
            input_gradient: true,
            transposed: None,
            transpose: true,
            tape: Default::default(),
        })
    }

    /// The same op reading transposed weights from `t`, which must have been built from the
    /// very parameters the op is applied to (a frozen snapshot): calls of any size then use
    /// them, where otherwise only calls of at least 2048 points build their
    /// own.
    pub fn with_transposed_weights(mut self, t: TransposedWeights) -> Self {
        self.transposed = Some(t);
        self
    }

    /// The same op reading only the row-major weights (for comparisons: the results are the
    /// same bits).
    pub fn without_transposed_weights(mut self) -> Self {
        self.transpose = false;
        self
    }

    /// [`Weights::for_call`] under this op's settings.
    fn weights<'a, T: Copy + 'static>(
        &'a self,
        p: &'a [T],
        build: bool,
        owned: &'a mut Vec<T>,
    ) -> Weights<'a, T> {
        if self.transpose {
            Weights::for_call(&self.plan, p, self.transposed.as_ref(), build, owned)
        } else {
            Weights { p, t: None }
        }
    }

    /// The same op without x̄: its backward returns no input gradient (for inputs that need
    /// none, such as encodings of constant sample points), which saves the first layer's
    /// input product and candle's accumulation of an unused `[N, d_in]` tensor.
    pub fn without_input_gradient(mut self) -> Self {
        self.input_gradient = false;
        self
    }

    /// Output columns per point: d_out, plus d_in with the sweep.
    pub fn out_cols(&self) -> usize {
        match self.mode {
            FusedMode::Forward => self.plan.d_out,
            FusedMode::WithInputGrad(_) => self.plan.d_out + self.plan.d_in,
        }
    }

    fn unit(&self) -> Option<usize> {
        match self.mode {
            FusedMode::Forward => None,
            FusedMode::WithInputGrad(i) => Some(i),
        }
    }

    fn check(&self, x_len: usize, p_len: usize) -> Result<usize> {
        if p_len != self.plan.param_len {
            candle_core::bail!(
                "fused MLP: {p_len} parameters for a network of {}",
                self.plan.param_len
            );
        }
        if !x_len.is_multiple_of(self.plan.d_in) {
            candle_core::bail!("fused MLP: input is not [N, {}]", self.plan.d_in);
        }
        Ok(x_len / self.plan.d_in)
    }

    /// Evaluates the op on host slices (the kernel behind `cpu_fwd`).
    #[allow(private_bounds)]
    pub fn forward_host<T: TapeElem>(&self, x: &[T], p: &[T]) -> Result<Vec<T>> {
        let n = self.check(x.len(), p.len())?;
        let plan = &*self.plan;
        let oc = self.out_cols();
        let mut out = vec![T::ZERO; n * oc];
        let unit = self.unit();
        let mut owned = Vec::new();
        let w = self.weights(p, worth_transposing(n, true), &mut owned);
        let copy_out = |ws: &Workspace<T>, o: &mut [T], rows: usize| {
            let ylen = plan.d_out;
            let d = plan.d_in;
            for r in 0..rows {
                o[r * oc..r * oc + ylen].copy_from_slice(&ws.y[r * ylen..(r + 1) * ylen]);
                if unit.is_some() {
                    o[r * oc + ylen..(r + 1) * oc].copy_from_slice(&ws.gx[r * d..(r + 1) * d]);
                }
            }
        };
        if self.keep_tape {
            let blocks: Vec<Workspace<T>> = out
                .par_chunks_mut(BLOCK * oc)
                .zip(x.par_chunks(BLOCK * plan.d_in))
                .map(|(o, xb)| {
                    let rows = xb.len() / plan.d_in;
                    let mut ws = Workspace::take(plan, unit.is_some(), false);
                    ws.forward(plan, w, xb, rows, unit, true);
                    copy_out(&ws, o, rows);
                    ws
                })
                .collect();
            *self.tape.lock().unwrap_or_else(|e| e.into_inner()) = Some(T::wrap(blocks));
        } else {
            let rows = lean_block_rows(n);
            out.par_chunks_mut(rows * oc)
                .zip(x.par_chunks(rows * plan.d_in))
                .for_each_init(
                    || Workspace::take(plan, unit.is_some(), false),
                    |ws, (o, xb)| {
                        let rows = xb.len() / plan.d_in;
                        ws.forward(plan, w, xb, rows, unit, false);
                        copy_out(ws, o, rows);
                    },
                );
        }
        Ok(out)
    }

    /// The backward on host slices: (x̄ `[N, d_in]`, p̄) for the output cotangent `grad`
    /// (`[N, out_cols]`). Uses the tape of the last forward when there is one (and drops it).
    /// Without the input gradient ([`Self::without_input_gradient`]) x̄ is empty.
    #[allow(private_bounds)]
    pub fn backward_host<T: TapeElem>(
        &self,
        x: &[T],
        p: &[T],
        grad: &[T],
    ) -> Result<(Vec<T>, Vec<T>)> {
        let n = self.check(x.len(), p.len())?;
        let plan = &*self.plan;
        let oc = self.out_cols();
        if grad.len() != n * oc {
            candle_core::bail!("fused MLP: output cotangent of the wrong size");
        }
        let unit = self.unit();
        let d_in = plan.d_in;
        let want_x = self.input_gradient;
        let mut xbar = vec![T::ZERO; if want_x { n * d_in } else { 0 }];
        if n == 0 {
            return Ok((xbar, vec![T::ZERO; plan.param_len]));
        }
        let tape = self
            .tape
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .and_then(T::unwrap)
            .filter(|b| b.len() == n.div_ceil(BLOCK));
        // Transposed weights are read by a recomputed forward and by the adjoint sweep.
        let mut owned = Vec::new();
        let reads = tape.is_none() || unit.is_some();
        let w = self.weights(p, worth_transposing(n, reads), &mut owned);
        let chunk = chunk_rows(n);
        let chunk_count = n.div_ceil(chunk);
        let mut xbar_parts: Vec<&mut [T]> = if want_x {
            xbar.chunks_mut(chunk * d_in).collect()
        } else {
            (0..chunk_count).map(|_| <&mut [T]>::default()).collect()
        };
        let grads: Vec<Workspace<T>> = xbar_parts
            .par_iter_mut()
            .enumerate()
            .map(|(c, xb_out)| {
                let start = c * chunk;
                let rows_c = chunk.min(n - start);
                let mut ws = Workspace::take(plan, unit.is_some(), true);
                let mut fw = if tape.is_none() {
                    Some(Workspace::take(plan, unit.is_some(), false))
                } else {
                    None
                };
                // This chunk's parameter gradient (a pooled buffer, zeroed here).
                let mut pg = std::mem::take(&mut ws.pg);
                pg.iter_mut().for_each(|v| *v = T::ZERO);
                let mut r0 = 0;
                while r0 < rows_c {
                    let rows = BLOCK.min(rows_c - r0);
                    let g0 = start + r0;
                    let gb = &grad[g0 * oc..(g0 + rows) * oc];
                    let t = match (&tape, &mut fw) {
                        (Some(blocks), _) => &blocks[g0 / BLOCK],
                        (None, Some(f)) => {
                            f.forward(plan, w, &x[g0 * d_in..(g0 + rows) * d_in], rows, unit, true);
                            &*f
                        }
                        (None, None) => unreachable!("a chunk without tape recomputes"),
                    };
                    ws.backward(t, plan, w, gb, oc, rows, unit, want_x, &mut pg);
                    if want_x {
                        xb_out[r0 * d_in..(r0 + rows) * d_in]
                            .copy_from_slice(&ws.xbar[..rows * d_in]);
                    }
                    r0 += rows;
                }
                ws.pg = pg;
                ws
            })
            .collect();
        drop(tape);
        let parts: Vec<&[T]> = grads.iter().map(|g| &g.pg[..]).collect();
        Ok((xbar, sum_in_order(&parts, plan.param_len)))
    }
}

/// Rows per block of a forward without tape over `n` points: [`BLOCK`], or fewer so that the
/// blocks come in an even number of equal size (the two cores of a small machine get equal
/// shares of the small calls of sphere tracing and bisection). It depends on `n` alone, so
/// results do not depend on the thread count.
fn lean_block_rows(n: usize) -> usize {
    let blocks = n.div_ceil(BLOCK).max(1);
    n.div_ceil(blocks + blocks % 2).max(1)
}

/// Rows per chunk of a backward over `n` points: a multiple of [`BLOCK`], with at most
/// [`MAX_CHUNKS`] chunks whose count depends only on `n`, so the reduction order is fixed.
fn chunk_rows(n: usize) -> usize {
    let n_chunks = n.div_ceil(MIN_CHUNK).clamp(1, MAX_CHUNKS);
    n.div_ceil(n_chunks).div_ceil(BLOCK).max(1) * BLOCK
}

/// Σ of the chunks' parameter gradients `parts` (each at least `len` long), added in chunk
/// order (deterministic whatever the thread count).
fn sum_in_order<T: Real>(parts: &[&[T]], len: usize) -> Vec<T> {
    let mut sum = vec![T::ZERO; len];
    sum.par_chunks_mut(4096).enumerate().for_each(|(k, dst)| {
        let (o, n) = (k * 4096, dst.len());
        for g in parts {
            for (d, s) in dst.iter_mut().zip(&g[o..o + n]) {
                *d += *s;
            }
        }
    });
    sum
}

impl FusedMlpOp {
    /// The backward on the tensors' own host buffers (no copies of x, p or the cotangent).
    fn bwd_typed<T: TapeElem>(
        &self,
        x: &Tensor,
        p: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dev = x.device();
        let (xb, pb) = with_host_slice::<T, _>(x, |xs| {
            with_host_slice::<T, _>(p, |ps| {
                with_host_slice::<T, _>(grad, |gs| self.backward_host::<T>(xs, ps, gs))
            })
        })?;
        let xbar = if self.input_gradient {
            Some(Tensor::from_vec(xb, x.dims(), dev)?)
        } else {
            None
        };
        Ok((xbar, Some(Tensor::from_vec(pb, p.shape(), dev)?)))
    }
}

/// Runs `f` on a CPU tensor's contiguous elements in place, or on a copy when the tensor is
/// strided.
fn with_host_slice<T: Real, R>(t: &Tensor, f: impl FnOnce(&[T]) -> Result<R>) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let candle_core::Storage::Cpu(cpu) = &*storage
            && layout.is_contiguous()
        {
            return f(host_slice::<T>(cpu, layout)?);
        }
    }
    f(&t.flatten_all()?.to_vec1::<T>()?)
}

fn host_slice<'a, T: candle_core::WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let v = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fused MLP: inputs must be contiguous"),
    }
}

/// A forward kernel on host slices, generic over the element type (for [`cpu_forward`]).
trait HostForward {
    fn forward_slices<T: TapeElem>(&self, inputs: &[&[T]]) -> Result<Vec<T>>;
}

impl HostForward for FusedMlpOp {
    fn forward_slices<T: TapeElem>(&self, inputs: &[&[T]]) -> Result<Vec<T>> {
        self.forward_host(inputs[0], inputs[1])
    }
}

/// A custom op's `cpu_fwd`: runs `op` on the inputs' host slices, all f32 or all f64, and
/// returns rows of `cols` columns.
fn cpu_forward(
    op: &impl HostForward,
    inputs: &[(&CpuStorage, &Layout)],
    cols: usize,
    what: &str,
) -> Result<(CpuStorage, Shape)> {
    fn slices<'a, T: candle_core::WithDType>(
        inputs: &[(&'a CpuStorage, &Layout)],
    ) -> Result<Vec<&'a [T]>> {
        inputs.iter().map(|(s, l)| host_slice::<T>(s, l)).collect()
    }
    let all = |f: fn(&CpuStorage) -> bool| inputs.iter().all(|(s, _)| f(s));
    let (storage, len) = if all(|s| matches!(s, CpuStorage::F32(_))) {
        let y = op.forward_slices::<f32>(&slices(inputs)?)?;
        let len = y.len();
        (CpuStorage::F32(y), len)
    } else if all(|s| matches!(s, CpuStorage::F64(_))) {
        let y = op.forward_slices::<f64>(&slices(inputs)?)?;
        let len = y.len();
        (CpuStorage::F64(y), len)
    } else {
        candle_core::bail!("{what}: f32 or f64 inputs of one dtype")
    };
    Ok((storage, Shape::from((len / cols.max(1), cols))))
}

impl CustomOp2 for FusedMlpOp {
    fn name(&self) -> &'static str {
        "fused-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        cpu_forward(self, &[(s1, l1), (s2, l2)], self.out_cols(), "fused MLP")
    }

    fn bwd(
        &self,
        x: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        match x.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, p, grad),
            DType::F64 => self.bwd_typed::<f64>(x, p, grad),
            dt => candle_core::bail!("fused MLP: unsupported dtype {dt:?}"),
        }
    }
}

/// Which buffers a workspace has (pooled workspaces are reused only for the same key).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
struct WsKey {
    dims: Vec<(usize, usize)>,
    d_in: usize,
    d_out: usize,
    sweep: bool,
    backward: bool,
}

/// Workspaces of finished ops, reused instead of allocated (and zeroed) again: a stage-1
/// iteration of the paper preset keeps ~3 GiB of tape alive at once, every iteration.
/// The pool never holds more than this; [`clear_pool`] empties it (each trainer does on
/// creation, so one stage's buffers do not outlive it).
const POOL_MAX_BYTES: usize = 8 << 30;
static POOL_BYTES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static POOL_HITS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
static POOL_MISSES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Frees every pooled workspace (their memory goes back to the allocator).
pub fn clear_pool() {
    let drained_f32: Vec<Workspace<f32>> = POOL_F32
        .lock()
        .map(|mut p| std::mem::take(&mut *p))
        .unwrap_or_default();
    let drained_f64: Vec<Workspace<f64>> = POOL_F64
        .lock()
        .map(|mut p| std::mem::take(&mut *p))
        .unwrap_or_default();
    let freed: usize = drained_f32.iter().map(|w| w.bytes).sum::<usize>()
        + drained_f64.iter().map(|w| w.bytes).sum::<usize>();
    POOL_BYTES.fetch_sub(freed, std::sync::atomic::Ordering::Relaxed);
    // Dropping them must not put them back: mark them empty first.
    for mut w in drained_f32 {
        w.a.clear();
    }
    for mut w in drained_f64 {
        w.a.clear();
    }
}

/// (workspaces reused from the pool, workspaces allocated, bytes pooled now).
pub fn pool_stats() -> (usize, usize, usize) {
    use std::sync::atomic::Ordering::Relaxed;
    (
        POOL_HITS.load(Relaxed),
        POOL_MISSES.load(Relaxed),
        POOL_BYTES.load(Relaxed),
    )
}

static POOL_F32: std::sync::Mutex<Vec<Workspace<f32>>> = std::sync::Mutex::new(Vec::new());
static POOL_F64: std::sync::Mutex<Vec<Workspace<f64>>> = std::sync::Mutex::new(Vec::new());

/// Per-block buffers (row-major, `rows` × width packed).
struct Workspace<T: Real> {
    key: WsKey,
    /// Bytes held (for the pool's cap).
    bytes: usize,
    /// Input of every layer.
    a: Vec<Vec<T>>,
    /// φ'(z_l) of every hidden layer.
    d: Vec<Vec<T>>,
    /// Sweep: q_l (input-side gradient of every layer) and u_l (pre-activation side).
    q: Vec<Vec<T>>,
    u: Vec<Vec<T>>,
    /// Output of the block and the sweep's result.
    y: Vec<T>,
    gx: Vec<T>,
    /// Scratch (pre-activations).
    z: Vec<T>,
    // Backward.
    dinj: Vec<Vec<T>>,
    qbar: Vec<T>,
    qbar_next: Vec<T>,
    ubar: Vec<T>,
    zbar: Vec<T>,
    zbar_next: Vec<T>,
    abar: Vec<T>,
    xbar: Vec<T>,
    /// A chunk's parameter gradient.
    pg: Vec<T>,
    /// Two layer inputs used in turn by a forward that keeps no tape (allocated on first use).
    lean: Vec<Vec<T>>,
}

impl<T: Real> Drop for Workspace<T> {
    /// Returns the buffers to the pool (up to its cap).
    fn drop(&mut self) {
        use std::sync::atomic::Ordering;
        if self.a.is_empty() {
            return;
        }
        let Ok(mut pool) = T::pool().lock() else {
            return;
        };
        if POOL_BYTES.load(Ordering::Relaxed) + self.bytes > POOL_MAX_BYTES {
            return;
        }
        POOL_BYTES.fetch_add(self.bytes, Ordering::Relaxed);
        let take = std::mem::take::<Vec<T>>;
        let take2 = std::mem::take::<Vec<Vec<T>>>;
        let ws = Workspace {
            key: std::mem::take(&mut self.key),
            bytes: self.bytes,
            a: take2(&mut self.a),
            d: take2(&mut self.d),
            q: take2(&mut self.q),
            u: take2(&mut self.u),
            y: take(&mut self.y),
            gx: take(&mut self.gx),
            z: take(&mut self.z),
            dinj: take2(&mut self.dinj),
            qbar: take(&mut self.qbar),
            qbar_next: take(&mut self.qbar_next),
            ubar: take(&mut self.ubar),
            zbar: take(&mut self.zbar),
            zbar_next: take(&mut self.zbar_next),
            abar: take(&mut self.abar),
            xbar: take(&mut self.xbar),
            pg: take(&mut self.pg),
            lean: take2(&mut self.lean),
        };
        pool.push(ws);
    }
}

impl<T: Real> Workspace<T> {
    /// A workspace from the pool, or a new one. Its buffers hold stale values: every kernel
    /// writes what it later reads.
    fn take(plan: &FusedPlan, sweep: bool, backward: bool) -> Self {
        let key = WsKey {
            dims: plan.layers.iter().map(|l| (l.inp, l.out)).collect(),
            d_in: plan.d_in,
            d_out: plan.d_out,
            sweep,
            backward,
        };
        if let Ok(mut pool) = T::pool().lock()
            && let Some(i) = pool.iter().position(|w| w.key == key)
        {
            let ws = pool.swap_remove(i);
            POOL_BYTES.fetch_sub(ws.bytes, std::sync::atomic::Ordering::Relaxed);
            POOL_HITS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return ws;
        }
        POOL_MISSES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut ws = Self::new(plan, sweep, backward);
        ws.key = key;
        ws
    }

    fn new(plan: &FusedPlan, sweep: bool, backward: bool) -> Self {
        let b = BLOCK;
        let h = plan.hidden();
        let mw = plan.max_width();
        let per_layer = |f: &dyn Fn(&LayerPlan) -> usize, count: usize, on: bool| -> Vec<Vec<T>> {
            if on {
                plan.layers[..count]
                    .iter()
                    .map(|l| vec![T::ZERO; b * f(l)])
                    .collect()
            } else {
                Vec::new()
            }
        };
        let bw = |on: bool| {
            if on {
                vec![T::ZERO; b * mw]
            } else {
                Vec::new()
            }
        };
        let mut ws = Self {
            key: WsKey::default(),
            bytes: 0,
            a: per_layer(&|l| l.inp, h + 1, true),
            d: per_layer(&|l| l.out, h, true),
            q: per_layer(&|l| l.inp, h + 1, sweep),
            u: per_layer(&|l| l.out, h, sweep),
            y: vec![T::ZERO; b * plan.d_out],
            gx: vec![T::ZERO; b * plan.d_in],
            z: vec![T::ZERO; b * mw],
            dinj: per_layer(&|l| l.out, h, backward && sweep),
            qbar: bw(backward && sweep),
            qbar_next: bw(backward && sweep),
            ubar: bw(backward && sweep),
            zbar: bw(backward),
            zbar_next: bw(backward),
            abar: bw(backward),
            xbar: if backward {
                vec![T::ZERO; b * plan.d_in]
            } else {
                Vec::new()
            },
            pg: if backward {
                vec![T::ZERO; plan.param_len]
            } else {
                Vec::new()
            },
            lean: Vec::new(),
        };
        let len = |v: &Vec<Vec<T>>| v.iter().map(Vec::len).sum::<usize>();
        ws.bytes = std::mem::size_of::<T>()
            * (len(&ws.a)
                + len(&ws.d)
                + len(&ws.q)
                + len(&ws.u)
                + len(&ws.dinj)
                + ws.y.len()
                + ws.gx.len()
                + ws.z.len()
                + ws.qbar.len()
                + ws.qbar_next.len()
                + ws.ubar.len()
                + ws.zbar.len()
                + ws.zbar_next.len()
                + ws.abar.len()
                + ws.xbar.len()
                + ws.pg.len());
        ws
    }

    /// Forward (and the sweep when `unit` is set) of `rows` points `x`. With `tape` every
    /// layer's input and φ' stay in the workspace for a backward; without, the layer inputs
    /// take turns in two buffers and φ' is kept only for the sweep, so that a block's working
    /// set stays in cache (no-gradient queries).
    fn forward(
        &mut self,
        plan: &FusedPlan,
        wts: Weights<'_, T>,
        x: &[T],
        rows: usize,
        unit: Option<usize>,
        tape: bool,
    ) {
        let p = wts.p;
        let hc = plan.hidden();
        let d_in = plan.d_in;
        let keep_d = tape || unit.is_some();
        if tape {
            self.a[0][..rows * d_in].copy_from_slice(&x[..rows * d_in]);
        } else if self.lean.is_empty() {
            let len = BLOCK * plan.max_width();
            self.lean = vec![vec![T::ZERO; len]; 2];
            self.bytes += 2 * len * std::mem::size_of::<T>();
        }
        for (l, lp) in plan.layers.iter().enumerate() {
            let (inp, out) = (lp.inp, lp.out);
            let (wt, wt_rs, wt_cs) = wts.wt(lp);
            let b = &p[lp.b_off..lp.b_off + out];
            // y = a Wᵀ + b for the last layer; z = a Wᵀ for a hidden one, whose bias the
            // activation adds (one pass less over the block).
            let last = l == hc;
            let dst: &mut [T] = if last { &mut self.y } else { &mut self.z };
            if last {
                for r in 0..rows {
                    dst[r * out..(r + 1) * out].copy_from_slice(b);
                }
            }
            mm(
                rows,
                out,
                inp,
                &mut dst[..rows * out],
                out,
                last,
                &(if l == 0 {
                    x
                } else if tape {
                    &self.a[l]
                } else {
                    &self.lean[l % 2]
                })[..rows * inp],
                inp,
                1,
                wt,
                wt_rs,
                wt_cs,
            );
            if l == hc {
                break;
            }
            // h_{l+1} = φ(z_l + b_l) into the next layer's input (with the skip concatenation).
            let next = &plan.layers[l + 1];
            let s = <T as Real>::from_f64(plan.skip_scale(l + 1));
            let h_off = plan.h_off(l + 1);
            let ninp = next.inp;
            let an = if tape {
                &mut self.a[l + 1]
            } else {
                &mut self.lean[(l + 1) % 2]
            };
            let dl = &mut self.d[l];
            for r in 0..rows {
                let zr = &self.z[r * out..(r + 1) * out];
                let hr = &mut an[r * ninp + h_off..r * ninp + h_off + out];
                if keep_d {
                    let dr = &mut dl[r * out..(r + 1) * out];
                    T::activation_row(plan.activation, zr, b, s, hr, dr);
                } else {
                    T::activation_value_row(plan.activation, zr, b, s, hr);
                }
            }
            if let Some(sk) = &next.skip {
                for r in 0..rows {
                    let xr = &x[r * d_in..(r + 1) * d_in];
                    let dstx = &mut an[r * ninp + sk.x_off..r * ninp + sk.x_off + d_in];
                    for (dv, xv) in dstx.iter_mut().zip(xr) {
                        *dv = s * *xv;
                    }
                }
            }
        }
        let Some(i) = unit else { return };
        // The sweep: q_H = e_i W_H.
        let lh = &plan.layers[hc];
        let wrow = &p[lh.w_off + i * lh.inp..lh.w_off + (i + 1) * lh.inp];
        for r in 0..rows {
            self.q[hc][r * lh.inp..(r + 1) * lh.inp].copy_from_slice(wrow);
        }
        let gx = &mut self.gx[..rows * d_in];
        gx.iter_mut().for_each(|v| *v = T::ZERO);
        for l in (1..=hc).rev() {
            let inp = plan.layers[l].inp;
            let hw = plan.h_width(l);
            let h_off = plan.h_off(l);
            let s = <T as Real>::from_f64(plan.skip_scale(l));
            let (q_lo, q_hi) = self.q.split_at_mut(l);
            let ql = &q_hi[0];
            if let Some(sk) = &plan.layers[l].skip {
                for r in 0..rows {
                    let src = &ql[r * inp + sk.x_off..r * inp + sk.x_off + d_in];
                    for (g, v) in gx[r * d_in..(r + 1) * d_in].iter_mut().zip(src) {
                        *g += s * *v;
                    }
                }
            }
            // u_{l-1} = r_l ⊙ φ'(z_{l-1}), r_l = s · (h-part of q_l).
            let ul = &mut self.u[l - 1];
            let dl = &self.d[l - 1];
            for r in 0..rows {
                let src = &ql[r * inp + h_off..r * inp + h_off + hw];
                let dr = &dl[r * hw..(r + 1) * hw];
                for ((uv, qv), dv) in ul[r * hw..(r + 1) * hw].iter_mut().zip(src).zip(dr) {
                    *uv = s * *qv * *dv;
                }
            }
            // q_{l-1} = u_{l-1} W_{l-1}.
            let lp = &plan.layers[l - 1];
            let w = wts.w(lp);
            mm(
                rows,
                lp.inp,
                lp.out,
                &mut q_lo[l - 1][..rows * lp.inp],
                lp.inp,
                false,
                &ul[..rows * lp.out],
                lp.out,
                1,
                w,
                lp.inp,
                1,
            );
        }
        for (g, v) in gx.iter_mut().zip(&self.q[0][..rows * d_in]) {
            *g += *v;
        }
    }

    /// Backward of the block whose forward (and sweep) `t` holds, with `self` as scratch:
    /// cotangent `grad` (`rows` × `oc`), parameter gradients accumulated into `pg`, x̄ into
    /// `self.xbar`.
    fn backward(
        &mut self,
        t: &Workspace<T>,
        plan: &FusedPlan,
        wts: Weights<'_, T>,
        grad: &[T],
        oc: usize,
        rows: usize,
        unit: Option<usize>,
        want_x: bool,
        pg: &mut [T],
    ) {
        let hc = plan.hidden();
        let d_in = plan.d_in;
        let d_out = plan.d_out;
        let xbar = &mut self.xbar[..rows * d_in];
        xbar.iter_mut().for_each(|v| *v = T::ZERO);
        // Without a cotangent on the sweep's output (∇ₓS used detached, as by the
        // differentiable intersection) the adjoint sweep would only add zeros: skip it.
        let unit = unit.filter(|_| {
            (0..rows).any(|r| {
                grad[r * oc + d_out..(r + 1) * oc]
                    .iter()
                    .any(|v| *v != T::ZERO)
            })
        });
        if let Some(i) = unit {
            // Upward adjoint sweep, q̄_0 = ḡ.
            for r in 0..rows {
                self.qbar[r * d_in..(r + 1) * d_in]
                    .copy_from_slice(&grad[r * oc + d_out..(r + 1) * oc]);
            }
            for l in 0..hc {
                let lp = &plan.layers[l];
                let (inp, out) = (lp.inp, lp.out);
                let (wt, wt_rs, wt_cs) = wts.wt(lp);
                // W̄_l += u_lᵀ q̄_l.
                mm(
                    out,
                    inp,
                    rows,
                    &mut pg[lp.w_off..lp.w_off + inp * out],
                    inp,
                    true,
                    &t.u[l][..rows * out],
                    1,
                    out,
                    &self.qbar[..rows * inp],
                    inp,
                    1,
                );
                // ū_l = q̄_l W_lᵀ.
                mm(
                    rows,
                    out,
                    inp,
                    &mut self.ubar[..rows * out],
                    out,
                    false,
                    &self.qbar[..rows * inp],
                    inp,
                    1,
                    wt,
                    wt_rs,
                    wt_cs,
                );
                // r_{l+1} = s · h-part of q_{l+1}; r̄ = ū ⊙ φ'(z_l); injected z̄_l = ū ⊙ r ⊙ φ''.
                let nl = &plan.layers[l + 1];
                let ninp = nl.inp;
                let h_off = plan.h_off(l + 1);
                let s = <T as Real>::from_f64(plan.skip_scale(l + 1));
                let qn = &t.q[l + 1];
                let dl = &t.d[l];
                let inj = &mut self.dinj[l];
                let act = plan.activation;
                for r in 0..rows {
                    let ub = &self.ubar[r * out..(r + 1) * out];
                    let dr = &dl[r * out..(r + 1) * out];
                    let qr = &qn[r * ninp + h_off..r * ninp + h_off + out];
                    let qbn = &mut self.qbar_next[r * ninp + h_off..r * ninp + h_off + out];
                    let ir = &mut inj[r * out..(r + 1) * out];
                    for j in 0..out {
                        let rv = s * qr[j];
                        qbn[j] = s * ub[j] * dr[j];
                        ir[j] = ub[j] * rv * T::second_derivative(act, dr[j]);
                    }
                }
                if let Some(sk) = &nl.skip {
                    for r in 0..rows {
                        let gr = &grad[r * oc + d_out..(r + 1) * oc];
                        let dst =
                            &mut self.qbar_next[r * ninp + sk.x_off..r * ninp + sk.x_off + d_in];
                        for (dv, gv) in dst.iter_mut().zip(gr) {
                            *dv = s * *gv;
                        }
                    }
                }
                std::mem::swap(&mut self.qbar, &mut self.qbar_next);
            }
            // W̄_H[i] += Σ_rows q̄_H.
            let lh = &plan.layers[hc];
            let dst = &mut pg[lh.w_off + i * lh.inp..lh.w_off + (i + 1) * lh.inp];
            for r in 0..rows {
                for (dv, qv) in dst.iter_mut().zip(&self.qbar[r * lh.inp..(r + 1) * lh.inp]) {
                    *dv += *qv;
                }
            }
        }
        // Downward: backward of the forward network, z̄_H = ȳ.
        for r in 0..rows {
            self.zbar[r * d_out..(r + 1) * d_out].copy_from_slice(&grad[r * oc..r * oc + d_out]);
        }
        for l in (0..=hc).rev() {
            let lp = &plan.layers[l];
            let (inp, out) = (lp.inp, lp.out);
            let w = wts.w(lp);
            // W̄_l += z̄_lᵀ a_l; b̄_l += Σ z̄_l.
            mm(
                out,
                inp,
                rows,
                &mut pg[lp.w_off..lp.w_off + inp * out],
                inp,
                true,
                &self.zbar[..rows * out],
                1,
                out,
                &t.a[l][..rows * inp],
                inp,
                1,
            );
            {
                let bd = &mut pg[lp.b_off..lp.b_off + out];
                for r in 0..rows {
                    for (dv, zv) in bd.iter_mut().zip(&self.zbar[r * out..(r + 1) * out]) {
                        *dv += *zv;
                    }
                }
            }
            if l == 0 && !want_x {
                break;
            }
            // ā_l = z̄_l W_l.
            mm(
                rows,
                inp,
                out,
                &mut self.abar[..rows * inp],
                inp,
                false,
                &self.zbar[..rows * out],
                out,
                1,
                w,
                inp,
                1,
            );
            if l == 0 {
                for (xv, av) in xbar.iter_mut().zip(&self.abar[..rows * d_in]) {
                    *xv += *av;
                }
                break;
            }
            let s = <T as Real>::from_f64(plan.skip_scale(l));
            if let Some(sk) = lp.skip.as_ref().filter(|_| want_x) {
                for r in 0..rows {
                    let src = &self.abar[r * inp + sk.x_off..r * inp + sk.x_off + d_in];
                    for (xv, av) in xbar[r * d_in..(r + 1) * d_in].iter_mut().zip(src) {
                        *xv += s * *av;
                    }
                }
            }
            // z̄_{l-1} = s · h-part(ā_l) ⊙ φ'(z_{l-1}) + injected.
            let hw = plan.h_width(l);
            let h_off = plan.h_off(l);
            let dl = &t.d[l - 1];
            let with_inj = unit.is_some();
            for r in 0..rows {
                let src = &self.abar[r * inp + h_off..r * inp + h_off + hw];
                let dr = &dl[r * hw..(r + 1) * hw];
                let zn = &mut self.zbar_next[r * hw..(r + 1) * hw];
                if with_inj {
                    let ir = &self.dinj[l - 1][r * hw..(r + 1) * hw];
                    for j in 0..hw {
                        zn[j] = s * src[j] * dr[j] + ir[j];
                    }
                } else {
                    for j in 0..hw {
                        zn[j] = s * src[j] * dr[j];
                    }
                }
            }
            std::mem::swap(&mut self.zbar, &mut self.zbar_next);
        }
    }
}

/// dst (`m` × `n`, row stride `dst_rs`) = [dst +] lhs · rhs, with `lhs` (`m` × `k`) and `rhs`
/// (`k` × `n`) given by their row and column strides.
#[allow(clippy::too_many_arguments)]
fn mm<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[T],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[T],
    rhs_rs: usize,
    rhs_cs: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n]
                    .iter_mut()
                    .for_each(|v| *v = T::ZERO);
            }
        }
        return;
    }
    assert!(
        (m - 1) * dst_rs + n <= dst.len(),
        "fused MLP: dst too small"
    );
    assert!(
        (m - 1) * lhs_rs + (k - 1) * lhs_cs < lhs.len(),
        "fused MLP: lhs too small"
    );
    assert!(
        (k - 1) * rhs_rs + (n - 1) * rhs_cs < rhs.len(),
        "fused MLP: rhs too small"
    );
    // SAFETY: the asserts above keep every index the product touches inside the slices; dst
    // does not alias lhs or rhs (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Measures single-precision matmul throughput through the same kernel: GFLOP/s of an
/// `n` × `n` × `n` product (best of `reps`), with `threads` rayon threads each running its own
/// product (so the figure is the machine's aggregate peak for independent blocks, which is how
/// the fused op uses the kernel).
pub fn sgemm_gflops(n: usize, reps: usize) -> f64 {
    let threads = rayon::current_num_threads().max(1);
    let a = vec![1.0f32 / n as f32; n * n];
    let b = vec![0.5f32; n * n];
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = std::time::Instant::now();
        (0..threads).into_par_iter().for_each(|_| {
            let mut c = vec![0f32; n * n];
            mm(n, n, n, &mut c, n, false, &a, n, 1, &b, n, 1);
            std::hint::black_box(&c);
        });
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n * n * n * threads) as f64 / best / 1e9
}

/// Floating-point types of the fused kernels.
pub trait Real:
    Copy
    + Send
    + Sync
    + 'static
    + PartialOrd
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::AddAssign
    + candle_core::WithDType
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// From f64 (rounded).
    fn from_f64(v: f64) -> Self;
    /// h = s · φ(z + b) and d = φ'(z + b) for one row (`b` the layer's bias).
    fn activation_row(
        act: Activation,
        z: &[Self],
        b: &[Self],
        s: Self,
        h: &mut [Self],
        d: &mut [Self],
    );
    /// h = s · φ(z + b) alone, the same values as [`Self::activation_row`].
    fn activation_value_row(act: Activation, z: &[Self], b: &[Self], s: Self, h: &mut [Self]);
    /// φ''(z) from d = φ'(z).
    fn second_derivative(act: Activation, d: Self) -> Self;
    /// The pool of finished workspaces of this type.
    #[doc(hidden)]
    #[allow(private_interfaces)]
    fn pool() -> &'static std::sync::Mutex<Vec<Workspace<Self>>>;
}

/// softplus_β(z) = max(z, 0) + log1p(e^(−β|z|))/β in f64, with t = e^(−β|z|).
fn softplus_f64(z: f64, beta: f64) -> (f64, f64) {
    let t = (-beta * z.abs()).exp();
    (z.max(0.0) + t.ln_1p() / beta, t)
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[allow(private_interfaces)]
    fn pool() -> &'static std::sync::Mutex<Vec<Workspace<f64>>> {
        &POOL_F64
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    fn activation_row(act: Activation, z: &[f64], b: &[f64], s: f64, h: &mut [f64], d: &mut [f64]) {
        let n = z.len().min(b.len()).min(h.len()).min(d.len());
        match act {
            Activation::Relu => {
                for j in 0..n {
                    let zj = z[j] + b[j];
                    h[j] = s * zj.max(0.0);
                    d[j] = if zj >= 0.0 { 1.0 } else { 0.0 };
                }
            }
            Activation::Softplus { beta } => {
                for j in 0..n {
                    let zj = z[j] + b[j];
                    let (sp, t) = softplus_f64(zj, beta);
                    h[j] = s * sp;
                    let inv = 1.0 / (1.0 + t);
                    d[j] = if zj >= 0.0 { inv } else { t * inv };
                }
            }
        }
    }
    fn activation_value_row(act: Activation, z: &[f64], b: &[f64], s: f64, h: &mut [f64]) {
        for ((hj, &zj), &bj) in h.iter_mut().zip(z).zip(b) {
            let zj = zj + bj;
            *hj = match act {
                Activation::Relu => s * zj.max(0.0),
                Activation::Softplus { beta } => s * softplus_f64(zj, beta).0,
            };
        }
    }
    fn second_derivative(act: Activation, d: f64) -> f64 {
        match act {
            Activation::Relu => 0.0,
            Activation::Softplus { beta } => beta * d * (1.0 - d),
        }
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[allow(private_interfaces)]
    fn pool() -> &'static std::sync::Mutex<Vec<Workspace<f32>>> {
        &POOL_F32
    }
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn activation_row(act: Activation, z: &[f32], b: &[f32], s: f32, h: &mut [f32], d: &mut [f32]) {
        match act {
            Activation::Relu => {
                let n = z.len().min(b.len()).min(h.len()).min(d.len());
                for j in 0..n {
                    let zj = z[j] + b[j];
                    h[j] = s * zj.max(0.0);
                    d[j] = if zj >= 0.0 { 1.0 } else { 0.0 };
                }
            }
            Activation::Softplus { beta } => simd::softplus_row(z, b, beta as f32, s, h, d),
        }
    }
    fn activation_value_row(act: Activation, z: &[f32], b: &[f32], s: f32, h: &mut [f32]) {
        match act {
            Activation::Relu => {
                for ((hj, &zj), &bj) in h.iter_mut().zip(z).zip(b) {
                    *hj = s * (zj + bj).max(0.0);
                }
            }
            Activation::Softplus { beta } => simd::softplus_value_row(z, b, beta as f32, s, h),
        }
    }
    fn second_derivative(act: Activation, d: f32) -> f32 {
        match act {
            Activation::Relu => 0.0,
            Activation::Softplus { beta } => beta as f32 * d * (1.0 - d),
        }
    }
}

/// Vectorizable f32 exp / log1p / softplus, compiled for AVX-512 and AVX2 with runtime dispatch.
pub mod simd {
    /// a·b + c, fused (one rounding) where the CPU has FMA (`FMA`), else two operations: the
    /// polynomials below are chains of these.
    #[inline(always)]
    fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
        if FMA { a.mul_add(b, c) } else { a * b + c }
    }

    /// e^x = 2^n · e^r, r = x − n ln 2 in [−ln 2/2, ln 2/2], e^r = 1 + r + r² q(r) with q of
    /// degree 4 (minimax in relative error, 3.1e-9; 1.2e-7 after f32 rounding, as the degree-5
    /// form of Cephes' `expf`, one FMA fewer); coefficients from
    /// `scripts/fit_activation_polynomials.py`.
    #[inline(always)]
    fn exp_neg_impl<const FMA: bool>(x: f32) -> f32 {
        const LOG2E: f32 = std::f32::consts::LOG2_E;
        // ln 2 = LN2_HI + LN2_LO, the high part with few mantissa bits so that n · LN2_HI is
        // exact (Cody–Waite; Cephes' split).
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer.
        // Below −87.3 the scale 2^n would leave the normal range; x ≤ 0 needs no upper clamp.
        // A compare-and-select rather than `max`, which would turn NaN into −87.3.
        let x = if x < -87.3 { -87.3 } else { x };
        let shifted = madd::<FMA>(x, LOG2E, MAGIC);
        let n = shifted - MAGIC;
        // n as an integer, read from the mantissa of `shifted` (an `as i32` cast saturates, which
        // compiles to scalar code).
        let n_int = shifted.to_bits() as i32 - MAGIC.to_bits() as i32;
        let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
        let mut q = 1.381_46e-3f32;
        q = madd::<FMA>(q, r, 8.368_71e-3);
        q = madd::<FMA>(q, r, 4.166_839e-2);
        q = madd::<FMA>(q, r, 1.666_652_1e-1);
        q = madd::<FMA>(q, r, 4.999_999_4e-1);
        let e = madd::<FMA>(q, r * r, r + 1.0);
        let bits = ((n_int + 127) as u32) << 23;
        e * f32::from_bits(bits)
    }

    /// log(1 + t) for t in [0, 1] as t · g(t), g(t) = log(1 + t)/t by a degree-8 polynomial
    /// (minimax in relative error on [0, 1], 3.0e-8; 2.3e-7 measured after f32 rounding): no
    /// division and no range reduction, and small t stays within an ulp since g(0) ≈ 1.
    /// Coefficients from `scripts/fit_activation_polynomials.py`.
    #[inline(always)]
    fn log1p_unit_impl<const FMA: bool>(t: f32) -> f32 {
        let mut g = 5.232_717e-3f32;
        g = madd::<FMA>(g, t, -2.950_536_6e-2);
        g = madd::<FMA>(g, t, 7.822_623e-2);
        g = madd::<FMA>(g, t, -1.366_327_7e-1);
        g = madd::<FMA>(g, t, 1.910_602_6e-1);
        g = madd::<FMA>(g, t, -2.484_299e-1);
        g = madd::<FMA>(g, t, 3.331_909_8e-1);
        g = madd::<FMA>(g, t, -4.999_949_3e-1);
        g = madd::<FMA>(g, t, 9.999_999_4e-1);
        t * g
    }

    /// e^x for x ≤ 0 (clamped at −87.3, below which it returns ~1.2e-38), within 1.2e-7 relative
    /// (Cody–Waite reduction by ln 2, degree-6 polynomial), branch-free so loops of it vectorize.
    #[inline(always)]
    pub fn exp_neg(x: f32) -> f32 {
        exp_neg_impl::<false>(x)
    }

    /// log(1 + t) for t in [0, 1], within 2.3e-7 relative, without division: t times a
    /// polynomial in t.
    #[inline(always)]
    pub fn log1p_unit(t: f32) -> f32 {
        log1p_unit_impl::<false>(t)
    }

    /// One row of softplus and its derivative: the value needs no division (the slowest vector
    /// instruction here), the derivative one, 1/(1 + t). With `D` false only h is written (`d`
    /// may be empty); h is the same either way.
    #[inline(always)]
    fn softplus_row_impl<const FMA: bool, const D: bool>(
        z: &[f32],
        bias: &[f32],
        beta: f32,
        s: f32,
        h: &mut [f32],
        d: &mut [f32],
    ) {
        let n = z.len().min(bias.len()).min(h.len());
        let n = if D { n.min(d.len()) } else { n };
        let (z, bias, h) = (&z[..n], &bias[..n], &mut h[..n]);
        let d = if D { &mut d[..n] } else { &mut d[..0] };
        let inv_beta = 1.0 / beta;
        for j in 0..n {
            let zj = z[j] + bias[j];
            let t = exp_neg_impl::<FMA>(-beta * zj.abs());
            let l = log1p_unit_impl::<FMA>(t);
            h[j] = s * madd::<FMA>(l, inv_beta, zj.max(0.0));
            if D {
                let inv = 1.0 / (1.0 + t);
                d[j] = if zj >= 0.0 { inv } else { t * inv };
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn softplus_row_avx512<const D: bool>(
        z: &[f32],
        bias: &[f32],
        beta: f32,
        s: f32,
        h: &mut [f32],
        d: &mut [f32],
    ) {
        softplus_row_impl::<true, D>(z, bias, beta, s, h, d)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn softplus_row_avx2<const D: bool>(
        z: &[f32],
        bias: &[f32],
        beta: f32,
        s: f32,
        h: &mut [f32],
        d: &mut [f32],
    ) {
        softplus_row_impl::<true, D>(z, bias, beta, s, h, d)
    }

    /// [`softplus_row_impl`] with the best SIMD the CPU has.
    fn softplus_dispatch<const D: bool>(
        z: &[f32],
        bias: &[f32],
        beta: f32,
        s: f32,
        h: &mut [f32],
        d: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports AVX-512F and FMA (checked above).
                return unsafe { softplus_row_avx512::<D>(z, bias, beta, s, h, d) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports AVX2 and FMA (checked above).
                return unsafe { softplus_row_avx2::<D>(z, bias, beta, s, h, d) };
            }
        }
        softplus_row_impl::<false, D>(z, bias, beta, s, h, d)
    }

    /// h = s · softplus_β(z + bias), d = σ(β(z + bias)) for one row, with the best SIMD the
    /// CPU has.
    pub fn softplus_row(z: &[f32], bias: &[f32], beta: f32, s: f32, h: &mut [f32], d: &mut [f32]) {
        softplus_dispatch::<true>(z, bias, beta, s, h, d)
    }

    /// h = s · softplus_β(z + bias) alone for one row: the h of [`softplus_row`], without the
    /// derivative's store (no-gradient forwards).
    pub fn softplus_value_row(z: &[f32], bias: &[f32], beta: f32, s: f32, h: &mut [f32]) {
        softplus_dispatch::<false>(z, bias, beta, s, h, &mut [])
    }
}

#[cfg(test)]
mod tests {
    use super::simd::*;

    #[test]
    fn exp_and_log1p_are_accurate() {
        let mut max_e = 0f64;
        let mut max_l = 0f64;
        for k in 0..200_000 {
            let x = -87.0 * k as f64 / 200_000.0;
            let e = exp_neg(x as f32) as f64;
            let r = (x as f32 as f64).exp();
            max_e = max_e.max(((e - r) / r).abs());
            let t = k as f64 / 200_000.0;
            let l = log1p_unit(t as f32) as f64;
            let rl = (t as f32 as f64).ln_1p();
            if rl > 0.0 {
                max_l = max_l.max(((l - rl) / rl).abs());
            }
        }
        // Small t, where 1 + t rounds to 1: log1p must still keep t's relative precision.
        for k in 0..2000 {
            let t = (-(k as f64) * 0.04).exp2() as f32;
            let (l, rl) = (log1p_unit(t) as f64, (t as f64).ln_1p());
            max_l = max_l.max(((l - rl) / rl).abs());
        }
        assert!(exp_neg(f32::NAN).is_nan() && log1p_unit(f32::NAN).is_nan());
        assert!(max_e < 3.0e-7, "exp relative error {max_e}");
        assert!(max_l < 3.0e-7, "log1p relative error {max_l}");
    }

    /// The dispatched row kernel (FMA) against f64: h = s · softplus_β(z) and
    /// d = σ(βz), for β = 100 (the SDF's) and 1, across the range the networks see, with a
    /// row length that leaves a tail after the vector loop.
    #[test]
    fn softplus_row_is_accurate() {
        for beta in [100.0f32, 1.0] {
            let n = 4001;
            let z: Vec<f32> = (0..n)
                .map(|k| (-1.0 + 2.0 * k as f32 / (n - 1) as f32) * 40.0 / beta)
                .collect();
            let (mut h, mut d) = (vec![0f32; n], vec![0f32; n]);
            // The bias is added first: z split as (z - c) + c gives the same bits where exact.
            let c: Vec<f32> = (0..n)
                .map(|k| if k % 3 == 0 { 0.0 } else { 0.25 })
                .collect();
            let zc: Vec<f32> = z.iter().zip(&c).map(|(a, b)| a - b).collect();
            let zero = vec![0f32; n];
            softplus_row(&z, &zero, beta, 0.5, &mut h, &mut d);
            let mut h_only = vec![0f32; n];
            softplus_value_row(&z, &zero, beta, 0.5, &mut h_only);
            assert_eq!(h_only, h, "beta {beta}: the value-only row differs");
            let (mut hb, mut db) = (vec![0f32; n], vec![0f32; n]);
            softplus_row(&zc, &c, beta, 0.5, &mut hb, &mut db);
            for k in 0..n {
                if zc[k] + c[k] == z[k] {
                    assert_eq!((hb[k], db[k]), (h[k], d[k]), "beta {beta}: bias at {k}");
                }
            }
            let (mut eh, mut ed) = (0f64, 0f64);
            for k in 0..n {
                let (zk, b) = (z[k] as f64, beta as f64);
                let rh = 0.5 * (zk.max(0.0) + (-b * zk.abs()).exp().ln_1p() / b);
                let rd = 1.0 / (1.0 + (-b * zk).exp());
                eh = eh.max(((h[k] as f64 - rh) / rh).abs());
                ed = ed.max(((d[k] as f64 - rd) / rd).abs());
            }
            // f32 rounding of β|z| (up to 40) alone moves e^(-β|z|) by ~2.4e-6 relative: the
            // kernel before this FMA/one-division form measured 1.53e-6 and 1.49e-6 here.
            eprintln!("beta {beta}: softplus {eh:.3e}, sigmoid {ed:.3e}");
            assert!(eh < 2.5e-6, "beta {beta}: softplus relative error {eh}");
            assert!(ed < 2.5e-6, "beta {beta}: sigmoid relative error {ed}");
        }
        // NaN stays NaN (the trainers' finiteness checks rely on it), in the vector loop too.
        let nan = vec![f32::NAN; 35];
        let (mut h, mut d) = (vec![0f32; 35], vec![0f32; 35]);
        softplus_row(&nan, &[0f32; 35], 100.0, 1.0, &mut h, &mut d);
        assert!(h.iter().chain(&d).all(|v| v.is_nan()), "{h:?} {d:?}");
    }
}
