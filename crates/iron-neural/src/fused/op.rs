//! [`FusedMlpOp`], the candle [`CustomOp2`] of the fused MLP: what it returns ([`FusedMode`]),
//! the checks of its inputs, the drivers that split the points into blocks (in parallel) for the
//! forward and into chunks for the backward, and the tape of blocks kept between the two.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::BLOCK;
use super::kernels::{BlockCotangent, chunk_rows, lean_block_rows, sum_in_order};
use super::math::Real;
use super::plan::{FusedPlan, TransposedWeights, Weights, worth_transposing};
use super::workspace::Workspace;
use crate::host::{HostForward, cpu_forward, with_host_slice};

/// What the op returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FusedMode {
    /// y `[N, d_out]`.
    Forward,
    /// `[y | ∂y_i/∂x]`, `[N, d_out + d_in]`.
    WithInputGrad(usize),
}

/// The forward's per-block buffers, kept for the backward.
pub(super) enum Tape {
    F32(Vec<Workspace<f32>>),
    F64(Vec<Workspace<f64>>),
}

/// Element types whose tapes the op can keep.
pub(super) trait TapeElem: Real {
    /// The tape of these blocks.
    fn wrap(blocks: Vec<Workspace<Self>>) -> Tape;
    /// The blocks of `tape`, when it holds this element type.
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<Self>>>;
}

impl TapeElem for f32 {
    fn wrap(blocks: Vec<Workspace<Self>>) -> Tape {
        Tape::F32(blocks)
    }
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<Self>>> {
        match tape {
            Tape::F32(b) => Some(b),
            Tape::F64(_) => None,
        }
    }
}

impl TapeElem for f64 {
    fn wrap(blocks: Vec<Workspace<Self>>) -> Tape {
        Tape::F64(blocks)
    }
    fn unwrap(tape: Tape) -> Option<Vec<Workspace<Self>>> {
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
                    let cot = BlockCotangent {
                        grad: gb,
                        cols: oc,
                        rows,
                        unit,
                        want_x,
                    };
                    ws.backward(t, plan, w, &cot, &mut pg);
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

impl HostForward for FusedMlpOp {
    fn forward_f32(&self, inputs: &[&[f32]]) -> Result<Vec<f32>> {
        self.forward_host(inputs[0], inputs[1])
    }
    fn forward_f64(&self, inputs: &[&[f64]]) -> Result<Vec<f64>> {
        self.forward_host(inputs[0], inputs[1])
    }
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
