//! The block kernels of the fused MLP, on one block of at most [`BLOCK`] points in a
//! [`Workspace`]: the forward (with the sweep giving ∂y_i/∂x), and the backward (the adjoint
//! sweep, then the ordinary backward of the forward network); and how the op's drivers split
//! the points, into blocks for a forward without tape and into chunks for the backward whose
//! parameter gradients are summed in chunk order.

use rayon::prelude::*;

use super::gemm::{MatMut, MatRef, mm};
use super::math::Real;
use super::plan::{FusedPlan, Weights};
use super::workspace::Workspace;
use super::{BLOCK, MAX_CHUNKS, MIN_CHUNK};

/// Rows per block of a forward without tape over `n` points: [`BLOCK`], or fewer so that the
/// blocks come in an even number of equal size (the two cores of a small machine get equal
/// shares of the small calls of sphere tracing and bisection). It depends on `n` alone, so
/// results do not depend on the thread count.
pub(super) fn lean_block_rows(n: usize) -> usize {
    let blocks = n.div_ceil(BLOCK).max(1);
    n.div_ceil(blocks + blocks % 2).max(1)
}

/// Rows per chunk of a backward over `n` points: a multiple of [`BLOCK`], with at most
/// [`MAX_CHUNKS`] chunks whose count depends only on `n`, so the reduction order is fixed.
pub(super) fn chunk_rows(n: usize) -> usize {
    let n_chunks = n.div_ceil(MIN_CHUNK).clamp(1, MAX_CHUNKS);
    n.div_ceil(n_chunks).div_ceil(BLOCK).max(1) * BLOCK
}

/// Σ of the chunks' parameter gradients `parts` (each at least `len` long), added in chunk
/// order (deterministic whatever the thread count).
pub(super) fn sum_in_order<T: Real>(parts: &[&[T]], len: usize) -> Vec<T> {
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

/// The cotangent of a block's output and what its backward computes ([`Workspace::backward`]).
#[derive(Clone, Copy)]
pub(super) struct BlockCotangent<'a, T> {
    /// ∂L/∂(output) of the block, `rows` × `cols` row-major (`[ȳ | ḡ]` with the sweep).
    pub grad: &'a [T],
    /// Columns of `grad`.
    pub cols: usize,
    /// Rows (points) of the block.
    pub rows: usize,
    /// The output column the forward's sweep differentiated, if any.
    pub unit: Option<usize>,
    /// Whether x̄ is wanted.
    pub want_x: bool,
}

impl<T: Real> Workspace<T> {
    /// Forward (and the sweep when `unit` is set) of `rows` points `x`. With `tape` every
    /// layer's input and φ' stay in the workspace for a backward; without, the layer inputs
    /// take turns in two buffers and φ' is kept only for the sweep, so that a block's working
    /// set stays in cache (no-gradient queries).
    pub(super) fn forward(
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
            let a: &[T] = if l == 0 {
                x
            } else if tape {
                &self.a[l]
            } else {
                &self.lean[l % 2]
            };
            let a = MatRef::row_major(a, rows, inp);
            mm(MatMut::row_major(dst, rows, out), last, a, wts.wt(lp));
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
            let q = MatMut::row_major(&mut q_lo[l - 1], rows, lp.inp);
            mm(q, false, MatRef::row_major(ul, rows, lp.out), wts.w(lp));
        }
        for (g, v) in gx.iter_mut().zip(&self.q[0][..rows * d_in]) {
            *g += *v;
        }
    }

    /// Backward of the block whose forward (and sweep) `t` holds, with `self` as scratch:
    /// the cotangent `cot`, parameter gradients accumulated into `pg`, x̄ into `self.xbar`.
    pub(super) fn backward(
        &mut self,
        t: &Self,
        plan: &FusedPlan,
        wts: Weights<'_, T>,
        cot: &BlockCotangent<'_, T>,
        pg: &mut [T],
    ) {
        let BlockCotangent {
            grad,
            cols: oc,
            rows,
            unit,
            want_x,
        } = *cot;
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
                let qbar = MatRef::row_major(&self.qbar, rows, inp);
                // W̄_l += u_lᵀ q̄_l.
                let wbar = MatMut::row_major(&mut pg[lp.w_off..], out, inp);
                mm(wbar, true, MatRef::row_major(&t.u[l], rows, out).t(), qbar);
                // ū_l = q̄_l W_lᵀ.
                let ubar = MatMut::row_major(&mut self.ubar, rows, out);
                mm(ubar, false, qbar, wts.wt(lp));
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
            let zbar = MatRef::row_major(&self.zbar, rows, out);
            // W̄_l += z̄_lᵀ a_l; b̄_l += Σ z̄_l.
            let wbar = MatMut::row_major(&mut pg[lp.w_off..], out, inp);
            mm(wbar, true, zbar.t(), MatRef::row_major(&t.a[l], rows, inp));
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
            let abar = MatMut::row_major(&mut self.abar, rows, inp);
            mm(abar, false, zbar, wts.w(lp));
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
