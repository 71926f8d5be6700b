//! Two fused MLPs in one op, the second fed by the first: the SDF network and the radiance
//! network of stage 1 (the radiance input holds the SDF's feature and ∇ₓS), or the background
//! trunk and its view head.
//!
//! Run as two [`FusedMlpOp`](super::FusedMlpOp)s, the first network's wide output (`[N, 296]`
//! for the paper's SDF with its sweep) and the second network's input (`[N, 349]`) are candle
//! tensors: they are written out, split and concatenated, and in the backward candle gives
//! every piece a zeroed gradient, pads it to full width and adds it up, single-threaded. The
//! chain keeps both inside one block of points: the second network's input is assembled in
//! cache from the first's output, and the op returns only the narrow results
//! `[y₁ columns | ∇ | y₂]`.
//!
//! # What the op computes
//! [`FusedChainOp`] is a [`CustomOp3`] of `c` `[N, C]` (constant per-point inputs: encodings and
//! the encoding's Jacobian; no gradient), `p₁` and `p₂` (the two networks' flat effective
//! parameter buffers, as for the single op). Per point, with the layout [`ChainLayout`]:
//! - y₁ = MLP₁(c\[first_input\]) and, with [`ChainLayout::gradient`], the sweep ∂y₁ᵤ/∂x₁ and the
//!   spatial gradient ∇_k = Σ_{j ≡ k mod coords} (∂y₁ᵤ/∂x₁)_j D_j, D = c\[jacobian\] the diagonal
//!   Jacobian of a positional encoding ([`crate::encodings`]);
//! - x₂ = the concatenation of [`ChainInput`] segments (constant columns, columns of y₁, ∇);
//! - y₂ = MLP₂(x₂);
//! - output `[y₁[emit] | ∇ | y₂]`.
//!
//! The backward runs MLP₂'s backward with its input gradient, routes x̄₂ back onto y₁ and ∇,
//! maps ∇̄ onto the sweep's cotangent through D, and runs MLP₁'s backward (with the sweep's
//! second-order terms); it returns p̄₁ and p̄₂ (c gets none), reduced in chunk order like the
//! single op's.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::BLOCK;
use super::kernels::{BlockCotangent, chunk_rows, sum_in_order};
use super::math::Real;
use super::op::{Tape, TapeElem};
use super::plan::{FusedPlan, Weights, worth_transposing};
use super::workspace::Workspace;
use crate::host::{HostForward, cpu_forward, with_host_slice};

/// Where a column range of the second network's input comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChainInput {
    /// Columns `off..off + len` of the constant input `c`.
    Const {
        /// First column.
        off: usize,
        /// Width.
        len: usize,
    },
    /// Columns `off..off + len` of the first network's output y₁.
    First {
        /// First column.
        off: usize,
        /// Width.
        len: usize,
    },
    /// The spatial gradient ∇ (its `coords` columns; needs [`ChainLayout::gradient`]).
    Gradient,
}

impl ChainInput {
    fn width(&self, coords: usize) -> usize {
        match *self {
            Self::Const { len, .. } | Self::First { len, .. } => len,
            Self::Gradient => coords,
        }
    }
}

/// The spatial gradient of the first network's output `unit` with respect to the points that
/// its input encodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChainGradient {
    /// Output column of the first network that is differentiated (0: the SDF).
    pub unit: usize,
    /// Column of the constant input where the encoding's diagonal Jacobian D starts (it is as
    /// wide as the first network's input).
    pub jacobian_off: usize,
    /// Dimension of the encoded points (3): input column j belongs to coordinate j mod coords.
    pub coords: usize,
}

/// How the chain's inputs and output are laid out (module docs).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChainLayout {
    /// Columns of the constant input `c`.
    pub consts: usize,
    /// Column of `c` where the first network's input starts.
    pub first_input_off: usize,
    /// The spatial gradient, when the first network runs with its sweep.
    pub gradient: Option<ChainGradient>,
    /// The second network's input, segment by segment.
    pub second_input: Vec<ChainInput>,
    /// Columns `(off, len)` of y₁ that the output starts with.
    pub emit_first: (usize, usize),
}

impl ChainLayout {
    fn coords(&self) -> usize {
        self.gradient.map_or(0, |g| g.coords)
    }

    /// Output columns: `emit_first.1 + coords + d_out₂`.
    fn out_cols(&self, second: &FusedPlan) -> usize {
        self.emit_first.1 + self.coords() + second.d_out
    }

    fn validate(&self, first: &FusedPlan, second: &FusedPlan) -> Result<()> {
        let fail = |what: String| Err(candle_core::Error::Msg(format!("fused chain: {what}")));
        if self.first_input_off + first.d_in > self.consts {
            return fail(format!(
                "first input {}..{} outside {} constant columns",
                self.first_input_off,
                self.first_input_off + first.d_in,
                self.consts
            ));
        }
        if let Some(g) = self.gradient {
            if g.unit >= first.d_out {
                return fail(format!("gradient of output {} of {}", g.unit, first.d_out));
            }
            if g.coords == 0 || !first.d_in.is_multiple_of(g.coords) {
                return fail(format!(
                    "{} inputs are not in {} coordinates",
                    first.d_in, g.coords
                ));
            }
            if g.jacobian_off + first.d_in > self.consts {
                return fail("Jacobian outside the constant input".into());
            }
        }
        let coords = self.coords();
        let mut width = 0;
        for seg in &self.second_input {
            match *seg {
                ChainInput::Const { off, len } if off + len > self.consts => {
                    return fail(format!(
                        "constant columns {off}..{} out of range",
                        off + len
                    ));
                }
                ChainInput::First { off, len } if off + len > first.d_out => {
                    return fail(format!(
                        "first-output columns {off}..{} out of range",
                        off + len
                    ));
                }
                ChainInput::Gradient if self.gradient.is_none() => {
                    return fail("a gradient input without ChainLayout::gradient".into());
                }
                _ => {}
            }
            width += seg.width(coords);
        }
        if width != second.d_in {
            return fail(format!(
                "second input is {width} wide, the network takes {}",
                second.d_in
            ));
        }
        if self.emit_first.0 + self.emit_first.1 > first.d_out {
            return fail("emitted first-output columns out of range".into());
        }
        Ok(())
    }
}

/// The chained op (module docs).
#[derive(Clone)]
pub struct FusedChainOp {
    first: Arc<FusedPlan>,
    second: Arc<FusedPlan>,
    layout: Arc<ChainLayout>,
    /// Keep both networks' activations for the backward instead of recomputing them.
    keep_tape: bool,
    tape: Arc<Mutex<Option<(Tape, Tape)>>>,
}

impl std::fmt::Debug for FusedChainOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusedChainOp")
            .field("layout", &self.layout)
            .field("keep_tape", &self.keep_tape)
            .finish()
    }
}

/// A block's assembled inputs and cotangents (row-major, `BLOCK` rows).
struct Scratch<T> {
    x1: Vec<T>,
    x2: Vec<T>,
    grad: Vec<T>,
    g1: Vec<T>,
    g2: Vec<T>,
}

impl FusedChainOp {
    /// The chain of `first` into `second` with `layout`; `keep_tape` as for
    /// [`super::FusedMlpOp::new`].
    pub fn new(
        first: Arc<FusedPlan>,
        second: Arc<FusedPlan>,
        layout: ChainLayout,
        keep_tape: bool,
    ) -> Result<Self> {
        layout.validate(&first, &second)?;
        Ok(Self {
            first,
            second,
            layout: Arc::new(layout),
            keep_tape,
            tape: Default::default(),
        })
    }

    /// Output columns per point.
    pub fn out_cols(&self) -> usize {
        self.layout.out_cols(&self.second)
    }

    fn unit(&self) -> Option<usize> {
        self.layout.gradient.map(|g| g.unit)
    }

    /// Columns of the first network's cotangent: `[ȳ₁ | ḡ]` with the sweep.
    fn first_cols(&self) -> usize {
        self.first.d_out
            + if self.unit().is_some() {
                self.first.d_in
            } else {
                0
            }
    }

    fn check(&self, c_len: usize, p1: usize, p2: usize) -> Result<usize> {
        if p1 != self.first.param_len || p2 != self.second.param_len {
            candle_core::bail!(
                "fused chain: {p1} + {p2} parameters for networks of {} + {}",
                self.first.param_len,
                self.second.param_len
            );
        }
        if !c_len.is_multiple_of(self.layout.consts) {
            candle_core::bail!("fused chain: constants are not [N, {}]", self.layout.consts);
        }
        Ok(c_len / self.layout.consts)
    }

    fn scratch<T: Real>(&self) -> Scratch<T> {
        let b = BLOCK;
        Scratch {
            x1: vec![T::ZERO; b * self.first.d_in],
            x2: vec![T::ZERO; b * self.second.d_in],
            grad: vec![T::ZERO; b * self.layout.coords()],
            g1: vec![T::ZERO; b * self.first_cols()],
            g2: vec![T::ZERO; b * self.second.d_out],
        }
    }

    /// Both forwards of one block of `rows` points with constants `c`; ∇ lands in `s.grad`.
    fn forward_block<T: Real>(
        &self,
        c: &[T],
        rows: usize,
        (p1, p2): (Weights<'_, T>, Weights<'_, T>),
        tape: bool,
        (w1, w2): (&mut Workspace<T>, &mut Workspace<T>),
        s: &mut Scratch<T>,
    ) {
        let lay = &*self.layout;
        let (cw, d1, d2) = (lay.consts, self.first.d_in, self.second.d_in);
        let do1 = self.first.d_out;
        for r in 0..rows {
            let src = &c[r * cw + lay.first_input_off..r * cw + lay.first_input_off + d1];
            s.x1[r * d1..(r + 1) * d1].copy_from_slice(src);
        }
        w1.forward(&self.first, p1, &s.x1, rows, self.unit(), tape);
        let k = lay.coords();
        if let Some(g) = lay.gradient {
            for r in 0..rows {
                let gr = &mut s.grad[r * k..(r + 1) * k];
                gr.iter_mut().for_each(|v| *v = T::ZERO);
                let jac = &c[r * cw + g.jacobian_off..r * cw + g.jacobian_off + d1];
                for (j, (q, dj)) in w1.gx[r * d1..(r + 1) * d1].iter().zip(jac).enumerate() {
                    gr[j % k] += *q * *dj;
                }
            }
        }
        for r in 0..rows {
            let mut col = r * d2;
            for seg in &lay.second_input {
                let src: &[T] = match *seg {
                    ChainInput::Const { off, len } => &c[r * cw + off..r * cw + off + len],
                    ChainInput::First { off, len } => &w1.y[r * do1 + off..r * do1 + off + len],
                    ChainInput::Gradient => &s.grad[r * k..(r + 1) * k],
                };
                s.x2[col..col + src.len()].copy_from_slice(src);
                col += src.len();
            }
        }
        w2.forward(&self.second, p2, &s.x2, rows, None, tape);
    }

    /// Writes a block's output rows `[y₁[emit] | ∇ | y₂]`.
    fn write_out<T: Real>(
        &self,
        o: &mut [T],
        rows: usize,
        w1: &Workspace<T>,
        w2: &Workspace<T>,
        s: &Scratch<T>,
    ) {
        let (eo, el) = self.layout.emit_first;
        let (do1, do2, k) = (self.first.d_out, self.second.d_out, self.layout.coords());
        let oc = self.out_cols();
        for r in 0..rows {
            let row = &mut o[r * oc..(r + 1) * oc];
            row[..el].copy_from_slice(&w1.y[r * do1 + eo..r * do1 + eo + el]);
            row[el..el + k].copy_from_slice(&s.grad[r * k..(r + 1) * k]);
            row[el + k..].copy_from_slice(&w2.y[r * do2..(r + 1) * do2]);
        }
    }

    /// Evaluates the chain on host slices (the kernel behind `cpu_fwd`).
    #[allow(private_bounds)]
    pub fn forward_host<T: TapeElem>(&self, c: &[T], p1: &[T], p2: &[T]) -> Result<Vec<T>> {
        let n = self.check(c.len(), p1.len(), p2.len())?;
        let (cw, oc) = (self.layout.consts, self.out_cols());
        let mut out = vec![T::ZERO; n * oc];
        let sweep = self.unit().is_some();
        let (f, s) = (&*self.first, &*self.second);
        let (mut owned1, mut owned2) = (Vec::new(), Vec::new());
        let build = worth_transposing(n, true);
        let ps = (
            Weights::for_call(f, p1, None, build, &mut owned1),
            Weights::for_call(s, p2, None, build, &mut owned2),
        );
        let chunks = out.par_chunks_mut(BLOCK * oc).zip(c.par_chunks(BLOCK * cw));
        if self.keep_tape {
            let blocks: Vec<(Workspace<T>, Workspace<T>)> = chunks
                .map_init(
                    || self.scratch::<T>(),
                    |sc, (o, cb)| {
                        let rows = cb.len() / cw;
                        let mut w1 = Workspace::take(f, sweep, false);
                        let mut w2 = Workspace::take(s, false, false);
                        self.forward_block(cb, rows, ps, true, (&mut w1, &mut w2), sc);
                        self.write_out(o, rows, &w1, &w2, sc);
                        (w1, w2)
                    },
                )
                .collect();
            let (t1, t2): (Vec<_>, Vec<_>) = blocks.into_iter().unzip();
            *self.tape.lock().unwrap_or_else(|e| e.into_inner()) = Some((T::wrap(t1), T::wrap(t2)));
        } else {
            chunks.for_each_init(
                || {
                    (
                        Workspace::take(f, sweep, false),
                        Workspace::take(s, false, false),
                        self.scratch::<T>(),
                    )
                },
                |(w1, w2, sc), (o, cb)| {
                    let rows = cb.len() / cw;
                    self.forward_block(cb, rows, ps, false, (w1, w2), sc);
                    self.write_out(o, rows, w1, w2, sc);
                },
            );
        }
        Ok(out)
    }

    /// The backward on host slices: (p̄₁, p̄₂) for the output cotangent `grad` `[N, out_cols]`.
    /// Uses the tape of the last forward when there is one (and drops it).
    #[allow(private_bounds)]
    pub fn backward_host<T: TapeElem>(
        &self,
        c: &[T],
        p1: &[T],
        p2: &[T],
        grad: &[T],
    ) -> Result<(Vec<T>, Vec<T>)> {
        let n = self.check(c.len(), p1.len(), p2.len())?;
        let oc = self.out_cols();
        if grad.len() != n * oc {
            candle_core::bail!("fused chain: output cotangent of the wrong size");
        }
        let (f, s) = (&*self.first, &*self.second);
        if n == 0 {
            return Ok((vec![T::ZERO; f.param_len], vec![T::ZERO; s.param_len]));
        }
        let blocks = n.div_ceil(BLOCK);
        let tape = self
            .tape
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .and_then(|(a, b)| Some((T::unwrap(a)?, T::unwrap(b)?)))
            .filter(|(a, b)| a.len() == blocks && b.len() == blocks);
        let sweep = self.unit().is_some();
        // Transposed weights are read by recomputed forwards and by the first network's
        // adjoint sweep.
        let (mut owned1, mut owned2) = (Vec::new(), Vec::new());
        let recompute = tape.is_none();
        let ps = (
            Weights::for_call(
                f,
                p1,
                None,
                worth_transposing(n, recompute || sweep),
                &mut owned1,
            ),
            Weights::for_call(s, p2, None, worth_transposing(n, recompute), &mut owned2),
        );
        let chunk = chunk_rows(n);
        let grads: Vec<(Workspace<T>, Workspace<T>)> = (0..n.div_ceil(chunk))
            .into_par_iter()
            .map(|ci| {
                let start = ci * chunk;
                let rows_c = chunk.min(n - start);
                let mut b1 = Workspace::take(f, sweep, true);
                let mut b2 = Workspace::take(s, false, true);
                let mut fw = tape.is_none().then(|| {
                    (
                        Workspace::take(f, sweep, false),
                        Workspace::take(s, false, false),
                    )
                });
                let mut sc = self.scratch::<T>();
                let mut pg1 = std::mem::take(&mut b1.pg);
                let mut pg2 = std::mem::take(&mut b2.pg);
                pg1.iter_mut().for_each(|v| *v = T::ZERO);
                pg2.iter_mut().for_each(|v| *v = T::ZERO);
                let mut r0 = 0;
                while r0 < rows_c {
                    let rows = BLOCK.min(rows_c - r0);
                    let g0 = start + r0;
                    let cb = &c[g0 * self.layout.consts..(g0 + rows) * self.layout.consts];
                    let (t1, t2) = match (&tape, &mut fw) {
                        (Some((a, b)), _) => (&a[g0 / BLOCK], &b[g0 / BLOCK]),
                        (None, Some((w1, w2))) => {
                            self.forward_block(cb, rows, ps, true, (w1, w2), &mut sc);
                            (&*w1, &*w2)
                        }
                        (None, None) => unreachable!("a chunk without tape recomputes"),
                    };
                    let gb = &grad[g0 * oc..(g0 + rows) * oc];
                    self.backward_block(
                        cb,
                        gb,
                        rows,
                        ps,
                        (t1, t2),
                        (&mut b1, &mut b2),
                        &mut sc,
                        (&mut pg1, &mut pg2),
                    );
                    r0 += rows;
                }
                b1.pg = pg1;
                b2.pg = pg2;
                (b1, b2)
            })
            .collect();
        drop(tape);
        let parts1: Vec<&[T]> = grads.iter().map(|g| &g.0.pg[..]).collect();
        let parts2: Vec<&[T]> = grads.iter().map(|g| &g.1.pg[..]).collect();
        Ok((
            sum_in_order(&parts1, f.param_len),
            sum_in_order(&parts2, s.param_len),
        ))
    }

    /// One block's backward: MLP₂ with its input gradient, x̄₂ routed onto y₁ and ∇, ∇̄ onto
    /// the sweep through D, then MLP₁.
    // The block's inputs, and the two networks' operands in pairs: a struct would only rename
    // them.
    #[allow(clippy::too_many_arguments)]
    fn backward_block<T: Real>(
        &self,
        c: &[T],
        grad: &[T],
        rows: usize,
        (p1, p2): (Weights<'_, T>, Weights<'_, T>),
        (t1, t2): (&Workspace<T>, &Workspace<T>),
        (b1, b2): (&mut Workspace<T>, &mut Workspace<T>),
        s: &mut Scratch<T>,
        (pg1, pg2): (&mut [T], &mut [T]),
    ) {
        let lay = &*self.layout;
        let (cw, d1, d2) = (lay.consts, self.first.d_in, self.second.d_in);
        let (do1, do2, k) = (self.first.d_out, self.second.d_out, lay.coords());
        let (oc, oc1) = (self.out_cols(), self.first_cols());
        let (eo, el) = lay.emit_first;
        for r in 0..rows {
            s.g2[r * do2..(r + 1) * do2].copy_from_slice(&grad[r * oc + el + k..(r + 1) * oc]);
        }
        let cot2 = BlockCotangent {
            grad: &s.g2,
            cols: do2,
            rows,
            unit: None,
            want_x: true,
        };
        b2.backward(t2, &self.second, p2, &cot2, pg2);
        let g1 = &mut s.g1[..rows * oc1];
        g1.iter_mut().for_each(|v| *v = T::ZERO);
        for r in 0..rows {
            let g1r = &mut g1[r * oc1..(r + 1) * oc1];
            for (dst, v) in g1r[eo..eo + el].iter_mut().zip(&grad[r * oc..r * oc + el]) {
                *dst += *v;
            }
            let gbar = &mut s.grad[r * k..(r + 1) * k];
            gbar.copy_from_slice(&grad[r * oc + el..r * oc + el + k]);
            let x2bar = &b2.xbar[r * d2..(r + 1) * d2];
            let mut col = 0;
            for seg in &lay.second_input {
                match *seg {
                    ChainInput::Const { len, .. } => col += len,
                    ChainInput::First { off, len } => {
                        for (dst, v) in g1r[off..off + len].iter_mut().zip(&x2bar[col..col + len]) {
                            *dst += *v;
                        }
                        col += len;
                    }
                    ChainInput::Gradient => {
                        for (dst, v) in gbar.iter_mut().zip(&x2bar[col..col + k]) {
                            *dst += *v;
                        }
                        col += k;
                    }
                }
            }
            if let Some(g) = lay.gradient {
                let jac = &c[r * cw + g.jacobian_off..r * cw + g.jacobian_off + d1];
                for (j, (dst, dj)) in g1r[do1..do1 + d1].iter_mut().zip(jac).enumerate() {
                    *dst = gbar[j % k] * *dj;
                }
            }
        }
        let cot1 = BlockCotangent {
            grad: &s.g1,
            cols: oc1,
            rows,
            unit: self.unit(),
            want_x: false,
        };
        b1.backward(t1, &self.first, p1, &cot1, pg1);
    }

    fn bwd_typed<T: TapeElem>(
        &self,
        c: &Tensor,
        p1: &Tensor,
        p2: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g1, g2) = with_host_slice::<T, _>(c, |cs| {
            with_host_slice::<T, _>(p1, |a| {
                with_host_slice::<T, _>(p2, |b| {
                    with_host_slice::<T, _>(grad, |gs| self.backward_host::<T>(cs, a, b, gs))
                })
            })
        })?;
        let dev = c.device();
        Ok((
            None,
            Some(Tensor::from_vec(g1, p1.shape(), dev)?),
            Some(Tensor::from_vec(g2, p2.shape(), dev)?),
        ))
    }
}

impl HostForward for FusedChainOp {
    fn forward_f32(&self, inputs: &[&[f32]]) -> Result<Vec<f32>> {
        self.forward_host(inputs[0], inputs[1], inputs[2])
    }
    fn forward_f64(&self, inputs: &[&[f64]]) -> Result<Vec<f64>> {
        self.forward_host(inputs[0], inputs[1], inputs[2])
    }
}

impl CustomOp3 for FusedChainOp {
    fn name(&self) -> &'static str {
        "fused-mlp-chain"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        cpu_forward(
            self,
            &[(s1, l1), (s2, l2), (s3, l3)],
            self.out_cols(),
            "fused chain",
        )
    }

    fn bwd(
        &self,
        c: &Tensor,
        p1: &Tensor,
        p2: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        match c.dtype() {
            DType::F32 => self.bwd_typed::<f32>(c, p1, p2, grad),
            DType::F64 => self.bwd_typed::<f64>(c, p1, p2, grad),
            dt => candle_core::bail!("fused chain: unsupported dtype {dt:?}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::{Activation, MlpConfig, SkipStyle};
    use crate::params::HostRng;

    fn plan(
        d_in: usize,
        d_out: usize,
        skips: Vec<usize>,
        activation: Activation,
    ) -> Arc<FusedPlan> {
        Arc::new(FusedPlan::new(&MlpConfig {
            d_in,
            d_out,
            hidden_layers: 3,
            width: 16,
            skips,
            skip_style: SkipStyle::Idr,
            activation,
            weight_norm: false,
        }))
    }

    /// A small SDF-like chain: first 6 → 1 + 5 with the sweep over 2 coordinates, second
    /// [const 4 | ∇ | y₁ 1..6] → 2.
    fn small() -> (Arc<FusedPlan>, Arc<FusedPlan>, ChainLayout) {
        let first = plan(6, 6, vec![2], Activation::Softplus { beta: 10.0 });
        let second = plan(4 + 2 + 5, 2, vec![], Activation::Relu);
        let layout = ChainLayout {
            consts: 16,
            first_input_off: 0,
            gradient: Some(ChainGradient {
                unit: 0,
                jacobian_off: 6,
                coords: 2,
            }),
            second_input: vec![
                ChainInput::Const { off: 12, len: 4 },
                ChainInput::Gradient,
                ChainInput::First { off: 1, len: 5 },
            ],
            emit_first: (0, 1),
        };
        (first, second, layout)
    }

    fn uniform(seed: u64, n: usize) -> Vec<f64> {
        let mut r = HostRng::for_param(seed, "v");
        (0..n).map(|_| r.uniform(-1.0, 1.0)).collect()
    }

    #[test]
    fn backward_with_and_without_tape_agree() -> Result<()> {
        let (first, second, layout) = small();
        let n = 600;
        let c = uniform(1, n * layout.consts);
        let p1 = uniform(2, first.param_len());
        let p2 = uniform(3, second.param_len());
        let mut grads = Vec::new();
        for keep_tape in [true, false] {
            let op = FusedChainOp::new(first.clone(), second.clone(), layout.clone(), keep_tape)?;
            let y = op.forward_host(&c, &p1, &p2)?;
            assert_eq!(y.len(), n * (1 + 2 + 2));
            let g = uniform(4, y.len());
            grads.push((y, op.backward_host(&c, &p1, &p2, &g)?));
        }
        assert_eq!(grads[0], grads[1]);
        let (_, (g1, g2)) = &grads[0];
        assert!(g1.iter().any(|v| *v != 0.0) && g2.iter().any(|v| *v != 0.0));
        Ok(())
    }

    #[test]
    fn bad_layouts_are_errors() {
        let (first, second, layout) = small();
        let bad = |f: &dyn Fn(&mut ChainLayout)| {
            let mut l = layout.clone();
            f(&mut l);
            FusedChainOp::new(first.clone(), second.clone(), l, true).is_err()
        };
        assert!(!bad(&|_| {}));
        assert!(bad(&|l| l.consts = 10));
        assert!(bad(&|l| l.second_input.pop().map_or((), |_| ())));
        assert!(bad(
            &|l| l.second_input[2] = ChainInput::First { off: 2, len: 5 }
        ));
        assert!(bad(&|l| l.gradient = None));
        assert!(bad(&|l| l.emit_first = (5, 2)));
        assert!(bad(&|l| {
            if let Some(g) = &mut l.gradient {
                g.coords = 4;
            }
        }));
        let op = FusedChainOp::new(first.clone(), second.clone(), layout.clone(), true).unwrap();
        assert!(
            op.forward_host(&[0.0f64; 15], &[0.0; 3], &[0.0; 3])
                .is_err()
        );
    }
}
