//! The layout of an MLP for the fused kernels: layer widths, skip concatenations and the offsets
//! of every weight and bias in the flat parameter buffer ([`FusedPlan`]), and the same buffer with
//! transposed weights ([`transposed_weights`], [`TransposedWeights`]) that the forward's products
//! read.

use candle_core::{DType, Result, Tensor};

use super::BLOCK;
use super::gemm::MatRef;
use crate::host::with_host_slice;
use crate::mlp::{Activation, MlpConfig, SkipStyle};

/// Calls over at least this many points transpose the weights for themselves
/// ([`transposed_weights`]); smaller ones use transposed weights only when handed a copy
/// ([`FusedMlpOp::with_transposed_weights`](super::FusedMlpOp::with_transposed_weights)).
const TRANSPOSE_MIN_ROWS: usize = 8 * BLOCK;
/// Layers narrower than this keep the row-major weight (the SDF head alone: a thin product
/// that the transposed layout does not speed up).
const TRANSPOSE_MIN_OUT: usize = 16;

/// How a skip layer's input is laid out.
#[derive(Clone, Debug)]
pub(super) struct SkipPlan {
    /// Column of the MLP input inside the concatenation.
    pub(super) x_off: usize,
    /// Column of the previous activations.
    pub(super) h_off: usize,
    /// Scale of the whole concatenation.
    pub(super) scale: f64,
}

/// One layer: its widths and where its weight and bias sit in the flat parameter buffer.
#[derive(Clone, Debug)]
pub(super) struct LayerPlan {
    /// Input width (with the skip concatenation, when there is one).
    pub(super) inp: usize,
    /// Output width.
    pub(super) out: usize,
    /// Offset of the weight `W` (`[out, inp]` row-major).
    pub(super) w_off: usize,
    /// Offset of the bias (`out` values).
    pub(super) b_off: usize,
    /// Rows of the stored weight: `out`, unless [`FusedPlan::with_outputs`] uses only the first
    /// rows (the row stride of the transposed weight, [`transposed_weights`]).
    pub(super) w_rows: usize,
    /// Set when the input of this layer is a skip concatenation.
    pub(super) skip: Option<SkipPlan>,
}

/// The layout of an MLP for the fused kernels: layer widths, skips and parameter offsets.
#[derive(Clone, Debug)]
pub struct FusedPlan {
    /// Input width.
    pub(super) d_in: usize,
    /// Output width (the outputs computed: see [`FusedPlan::with_outputs`]).
    pub(super) d_out: usize,
    /// The hidden layers, then the output layer.
    pub(super) layers: Vec<LayerPlan>,
    /// φ of every hidden layer.
    pub(super) activation: Activation,
    /// Length of the flat parameter buffer.
    pub(super) param_len: usize,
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

    /// Number of hidden layers (the index of the output layer).
    pub(super) fn hidden(&self) -> usize {
        self.layers.len() - 1
    }

    /// The widest layer input or output (the width of the shared scratch buffers).
    pub(super) fn max_width(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.inp.max(l.out))
            .max()
            .unwrap_or(1)
    }

    /// Width of the h-part of layer `l`'s input (l ≥ 1).
    pub(super) fn h_width(&self, l: usize) -> usize {
        self.layers[l - 1].out
    }

    /// Column of the h-part inside layer `l`'s input (0 without a skip).
    pub(super) fn h_off(&self, l: usize) -> usize {
        self.layers[l].skip.as_ref().map_or(0, |s| s.h_off)
    }

    /// Scale of layer `l`'s input (1 without a skip).
    pub(super) fn skip_scale(&self, l: usize) -> f64 {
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
/// ([`FusedMlpOp::with_transposed_weights`](super::FusedMlpOp::with_transposed_weights)):
/// a detached parameter snapshot ([`crate::mlp::MlpParams::detached`]) keeps one for the dozens
/// of small calls it serves.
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

    /// The transposed buffer, when it holds `len` elements of type `T`.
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
pub(super) struct Weights<'a, T> {
    /// The flat buffer (row-major weights).
    pub(super) p: &'a [T],
    /// The same buffer with transposed weights, when built.
    pub(super) t: Option<&'a [T]>,
}

/// Whether a call over `n` points that reads transposed weights (`reads`) should build them.
pub(super) fn worth_transposing(n: usize, reads: bool) -> bool {
    reads && n >= TRANSPOSE_MIN_ROWS
}

impl<'a, T: Copy + 'static> Weights<'a, T> {
    /// The weights for a call: the `cached` transposed copy when there is one, else one built
    /// into `owned` when `build` ([`worth_transposing`]).
    pub(super) fn for_call(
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

    /// Layer `lp`'s weight `W` (`[out, in]`, row-major).
    pub(super) fn w(&self, lp: &LayerPlan) -> MatRef<'a, T> {
        MatRef::row_major(&self.p[lp.w_off..], lp.out, lp.inp)
    }

    /// `Wᵀ` of layer `lp` (`[in, out]`): rows of the transposed copy when there is one, else
    /// the transposed view of [`Self::w`].
    pub(super) fn wt(&self, lp: &LayerPlan) -> MatRef<'a, T> {
        match self.t {
            Some(t) if lp.out >= TRANSPOSE_MIN_OUT => MatRef::strided(
                &t[lp.w_off..lp.w_off + lp.inp * lp.w_rows],
                lp.inp,
                lp.out,
                lp.w_rows,
                1,
            ),
            _ => self.w(lp).t(),
        }
    }
}
