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
//! [`FusedMlpOp`] is a [`CustomOp2`](candle_core::CustomOp2) of `x` `[N, d_in]` and `p`, the
//! flat buffer of the *effective* weights and biases (`W_0, b_0, W_1, b_1, …`, each `W_l`
//! `[out, in]` row-major; the weight-norm reparametrization stays outside, as ordinary candle
//! ops, so its gradient is candle's). In [`FusedMode::Forward`] it returns y `[N, d_out]`; in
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
//!
//! # Files
//! - `plan.rs`: [`FusedPlan`], the layout of a network in the flat parameter buffer, and the
//!   transposed weights ([`transposed_weights`], [`TransposedWeights`]);
//! - `op.rs`: [`FusedMlpOp`], the candle op: its checks, the tape, the drivers that split the
//!   points into blocks and chunks;
//! - `kernels.rs`: the block kernels (forward with the sweep, adjoint sweep and backward), the
//!   rows of each block and chunk, and the ordered reduction of the chunks' gradients;
//! - `workspace.rs`: the per-block buffers and their pool ([`clear_pool`], [`pool_stats`]);
//! - `gemm.rs`: the matrix views and the product over the `gemm` crate ([`sgemm_gflops`]);
//! - `math.rs`: [`Real`], the activations row by row, and the f32 [`simd`] functions.

pub mod chain;
mod gemm;
mod kernels;
mod math;
pub(crate) mod op;
mod plan;
mod workspace;

pub use gemm::sgemm_gflops;
pub use math::{Real, simd};
pub use op::{FusedMlpOp, FusedMode};
pub use plan::{FusedPlan, TransposedWeights, transposed_weights};
pub use workspace::{clear_pool, pool_stats};

/// Rows (points) per block: the unit of work (about 9 MiB of tape for the paper's 8 x 256
/// network with the sweep; each product is 256 x 256 x 256, large enough for the gemm kernel).
pub const BLOCK: usize = 256;
/// The backward's parameter gradients are accumulated in at most this many chunks.
pub const MAX_CHUNKS: usize = 32;
/// The smallest chunk of the backward, in points.
pub const MIN_CHUNK: usize = 512;
