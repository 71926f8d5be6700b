//! Positional encoding γ_L and its (diagonal) Jacobian.
//!
//! γ_L(p) = [p, sin(2⁰p), cos(2⁰p), sin(2¹p), cos(2¹p), …, sin(2^{L-1}p), cos(2^{L-1}p)]
//! (no π), the ordering of the IDR / NeuS embedder: the raw input first, then for each frequency
//! the `d_in` sines followed by the `d_in` cosines. Output size `d_in · (1 + 2L)`; L = 0 is the
//! identity.
//!
//! Every output column depends on exactly one input coordinate, so the Jacobian is stored as the
//! `[N, d_in·(1+2L)]` tensor D of ∂γ_c/∂p_{c mod d_in}: 1 for the raw block,
//! 2^k cos(2^k p) for the sine blocks and −2^k sin(2^k p) for the cosine blocks. A
//! vector–Jacobian product is then an elementwise product and a sum over blocks
//! ([`PositionalEncoding::vjp`]), built from ordinary differentiable ops.
//!
//! Points that need no gradient (sample points, the intersection's and the meshing's queries)
//! are encoded on the host with rows in parallel; candle's element-wise ops would run on one
//! thread while the fused networks' workers wait. The values are the same bits: the same
//! scaling and the same `sin`/`cos` per element.

use candle_core::{DType, Result, Tensor, WithDType};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The element types the host encoding handles, with the `sin`/`cos` candle's ops use.
trait Trig: WithDType {
    fn sin(self) -> Self;
    fn cos(self) -> Self;
}

impl Trig for f32 {
    fn sin(self) -> Self {
        Self::sin(self)
    }
    fn cos(self) -> Self {
        Self::cos(self)
    }
}

impl Trig for f64 {
    fn sin(self) -> Self {
        Self::sin(self)
    }
    fn cos(self) -> Self {
        Self::cos(self)
    }
}

/// Rows per parallel task of the host encoding.
const HOST_ROWS: usize = 1024;

/// The positional encoding γ_L of `d_in`-dimensional points with `n_freqs` = L frequencies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PositionalEncoding {
    /// Dimension of the encoded points (3 for positions and directions, 4 for NeRF++).
    pub d_in: usize,
    /// Number of frequencies L (2⁰ … 2^{L-1}); 0 means no encoding (identity).
    pub n_freqs: usize,
}

impl PositionalEncoding {
    /// γ_L for `d_in`-dimensional inputs.
    pub fn new(d_in: usize, n_freqs: usize) -> Self {
        Self { d_in, n_freqs }
    }

    /// Output width `d_in · (1 + 2L)` (39 for γ6 of 3-D points, 63 for γ10, 27 for γ4).
    pub fn out_dim(&self) -> usize {
        self.d_in * (1 + 2 * self.n_freqs)
    }

    fn check(&self, x: &Tensor) -> Result<usize> {
        match x.dims() {
            &[n, d] if d == self.d_in => Ok(n),
            dims => candle_core::bail!(
                "positional encoding expects [N, {}], got {dims:?}",
                self.d_in
            ),
        }
    }

    /// γ_L(x) for `x` of shape `[N, d_in]`; returns `[N, out_dim]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.check(x)?;
        if let Some((y, _)) = self.forward_host(x, false)? {
            return Ok(y);
        }
        let mut parts = Vec::with_capacity(1 + 2 * self.n_freqs);
        parts.push(x.clone());
        for k in 0..self.n_freqs {
            let xk = x.affine((1u64 << k) as f64, 0.0)?;
            parts.push(xk.sin()?);
            parts.push(xk.cos()?);
        }
        Tensor::cat(&parts, 1)
    }

    /// γ_L(x) and its diagonal Jacobian D (module docs), both `[N, out_dim]`.
    pub fn forward_with_derivative(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.check(x)?;
        if let Some((y, Some(d))) = self.forward_host(x, true)? {
            return Ok((y, d));
        }
        let mut parts = Vec::with_capacity(1 + 2 * self.n_freqs);
        let mut derivs = Vec::with_capacity(1 + 2 * self.n_freqs);
        parts.push(x.clone());
        derivs.push(x.ones_like()?);
        for k in 0..self.n_freqs {
            let f = (1u64 << k) as f64;
            let xk = x.affine(f, 0.0)?;
            let (s, c) = (xk.sin()?, xk.cos()?);
            derivs.push(c.affine(f, 0.0)?);
            derivs.push(s.affine(-f, 0.0)?);
            parts.push(s);
            parts.push(c);
        }
        Ok((Tensor::cat(&parts, 1)?, Tensor::cat(&derivs, 1)?))
    }

    /// γ_L(x) (and D with `with_d`) on the host, rows in parallel, for an `x` that needs no
    /// gradient on the CPU in f32/f64; `None` otherwise (the candle-op path then runs). The same
    /// values as that path: x·2^k + 0, its sine and cosine, D = 2^k cos and −2^k sin.
    fn forward_host(&self, x: &Tensor, with_d: bool) -> Result<Option<(Tensor, Option<Tensor>)>> {
        if x.track_op() || !x.device().is_cpu() {
            return Ok(None);
        }
        match x.dtype() {
            DType::F32 => self.encode_rows::<f32>(x, with_d).map(Some),
            DType::F64 => self.encode_rows::<f64>(x, with_d).map(Some),
            _ => Ok(None),
        }
    }

    fn encode_rows<T: Trig>(&self, x: &Tensor, with_d: bool) -> Result<(Tensor, Option<Tensor>)> {
        let (n, d_in, w) = (x.dim(0)?, self.d_in, self.out_dim());
        let xs = x.flatten_all()?.to_vec1::<T>()?;
        let mut y = vec![T::zero(); n * w];
        let mut dv = vec![T::zero(); if with_d { n * w } else { 0 }];
        let (zero, one) = (T::from_f64(0.0), T::from_f64(1.0));
        let encode = |xr: &[T], yr: &mut [T], dr: &mut [T]| {
            yr[..d_in].copy_from_slice(xr);
            if with_d {
                dr[..d_in].iter_mut().for_each(|v| *v = one);
            }
            for k in 0..self.n_freqs {
                let f = (1u64 << k) as f64;
                let (mul, neg) = (T::from_f64(f), T::from_f64(-f));
                let (so, co) = ((1 + 2 * k) * d_in, (2 + 2 * k) * d_in);
                for (j, &p) in xr.iter().enumerate() {
                    let xk = p * mul + zero;
                    let (sv, cv) = (xk.sin(), xk.cos());
                    yr[so + j] = sv;
                    yr[co + j] = cv;
                    if with_d {
                        dr[so + j] = cv * mul + zero;
                        dr[co + j] = sv * neg + zero;
                    }
                }
            }
        };
        let rows = HOST_ROWS;
        if with_d {
            y.par_chunks_mut(rows * w)
                .zip(dv.par_chunks_mut(rows * w))
                .zip(xs.par_chunks(rows * d_in))
                .for_each(|((yc, dc), xc)| {
                    for ((yr, dr), xr) in
                        yc.chunks_mut(w).zip(dc.chunks_mut(w)).zip(xc.chunks(d_in))
                    {
                        encode(xr, yr, dr);
                    }
                });
        } else {
            y.par_chunks_mut(rows * w)
                .zip(xs.par_chunks(rows * d_in))
                .for_each(|(yc, xc)| {
                    for (yr, xr) in yc.chunks_mut(w).zip(xc.chunks(d_in)) {
                        encode(xr, yr, &mut []);
                    }
                });
        }
        let dev = x.device();
        let d = if with_d {
            Some(Tensor::from_vec(dv, (n, w), dev)?)
        } else {
            None
        };
        Ok((Tensor::from_vec(y, (n, w), dev)?, d))
    }

    /// Vector–Jacobian product: given D from [`Self::forward_with_derivative`] and the cotangent
    /// `g_enc` = ∂L/∂γ (`[N, out_dim]`), returns ∂L/∂x = Σ_blocks g_enc ⊙ D, shape `[N, d_in]`.
    pub fn vjp(&self, deriv: &Tensor, g_enc: &Tensor) -> Result<Tensor> {
        let n = deriv.dim(0)?;
        if deriv.dims() != [n, self.out_dim()] || g_enc.dims() != [n, self.out_dim()] {
            candle_core::bail!(
                "positional encoding vjp: expected [N, {}] tensors, got {:?} and {:?}",
                self.out_dim(),
                deriv.dims(),
                g_enc.dims()
            );
        }
        if n == 0 {
            // candle's CPU reductions panic on empty tensors.
            return Tensor::zeros((0, self.d_in), g_enc.dtype(), g_enc.device());
        }
        (g_enc * deriv)?
            .reshape((n, 1 + 2 * self.n_freqs, self.d_in))?
            .sum(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::HostRng;
    use candle_core::{DType, Device};

    #[test]
    fn layout_and_values() -> Result<()> {
        let pe = PositionalEncoding::new(3, 2);
        assert_eq!(pe.out_dim(), 15);
        let x = Tensor::new(&[[0.3f64, -0.7, 1.1]], &Device::Cpu)?;
        let y = pe.forward(&x)?.to_vec2::<f64>()?[0].clone();
        let p = [0.3f64, -0.7, 1.1];
        for j in 0..3 {
            assert_eq!(y[j], p[j]);
            assert!((y[3 + j] - p[j].sin()).abs() < 1e-15);
            assert!((y[6 + j] - p[j].cos()).abs() < 1e-15);
            assert!((y[9 + j] - (2.0 * p[j]).sin()).abs() < 1e-15);
            assert!((y[12 + j] - (2.0 * p[j]).cos()).abs() < 1e-15);
        }
        Ok(())
    }

    /// The host path (constant points) gives the candle-op path's bits (the same points as a
    /// variable take that path), values and Jacobian, f32 and f64, with a partial last task.
    #[test]
    fn host_encoding_matches_the_candle_ops_bit_for_bit() -> Result<()> {
        for dtype in [DType::F32, DType::F64] {
            for (d_in, l) in [(3, 6), (3, 10), (3, 4), (4, 10), (3, 0)] {
                let pe = PositionalEncoding::new(d_in, l);
                let x = HostRng::for_param(3, "x").uniform_tensor(
                    &[2 * HOST_ROWS + 37, d_in],
                    -1.5,
                    1.5,
                    dtype,
                    &Device::Cpu,
                )?;
                let var = candle_core::Var::from_tensor(&x)?;
                let bits = |t: &Tensor| -> Result<Vec<f64>> {
                    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
                };
                assert!(pe.forward_host(&x, true)?.is_some());
                assert!(pe.forward_host(var.as_tensor(), true)?.is_none());
                assert_eq!(
                    bits(&pe.forward(&x)?)?,
                    bits(&pe.forward(var.as_tensor())?)?
                );
                let (y, d) = pe.forward_with_derivative(&x)?;
                let (yv, dv) = pe.forward_with_derivative(var.as_tensor())?;
                assert_eq!(bits(&y)?, bits(&yv)?, "{dtype:?} d_in {d_in} L {l}");
                assert_eq!(bits(&d)?, bits(&dv)?, "{dtype:?} d_in {d_in} L {l}");
            }
        }
        Ok(())
    }

    #[test]
    fn identity_when_no_frequencies() -> Result<()> {
        let pe = PositionalEncoding::new(4, 0);
        let x = HostRng::for_param(1, "x").normal_tensor(
            &[5, 4],
            0.0,
            1.0,
            DType::F64,
            &Device::Cpu,
        )?;
        let diff = (pe.forward(&x)? - &x)?
            .abs()?
            .max_all()?
            .to_scalar::<f64>()?;
        assert_eq!(diff, 0.0);
        Ok(())
    }

    #[test]
    fn vjp_matches_finite_differences() -> Result<()> {
        let dev = Device::Cpu;
        let pe = PositionalEncoding::new(3, 5);
        let x = Tensor::new(&[[0.3f64, -0.7, 0.45], [-0.2, 0.9, 0.1]], &dev)?;
        let w = HostRng::for_param(2, "w").normal_tensor(
            &[2, pe.out_dim()],
            0.0,
            1.0,
            DType::F64,
            &dev,
        )?;
        let (_, d) = pe.forward_with_derivative(&x)?;
        let g = pe.vjp(&d, &w)?.to_vec2::<f64>()?;
        let h = 1e-6;
        for i in 0..2 {
            for j in 0..3 {
                let mut e = vec![0f64; 6];
                e[i * 3 + j] = h;
                let e = Tensor::from_vec(e, (2, 3), &dev)?;
                let f = |x: &Tensor| -> Result<f64> {
                    (pe.forward(x)? * &w)?.sum_all()?.to_scalar::<f64>()
                };
                let fd = (f(&(&x + &e)?)? - f(&(&x - &e)?)?) / (2.0 * h);
                assert!(
                    (fd - g[i][j]).abs() < 1e-7 * (1.0 + fd.abs()),
                    "{fd} vs {}",
                    g[i][j]
                );
            }
        }
        assert!(
            pe.forward(&Tensor::zeros((2, 4), DType::F64, &dev)?)
                .is_err()
        );
        Ok(())
    }
}
