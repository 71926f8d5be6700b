//! The arithmetic of the fused kernels that is not a matrix product: the [`Real`] trait of their
//! element types (f32, f64), which apply the activations row by row, and [`simd`], the f32
//! exp, log1p and softplus that vectorize (f64 uses the standard library).

use super::workspace::{POOL_F32, POOL_F64, Workspace};
use crate::mlp::Activation;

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
    fn pool() -> &'static std::sync::Mutex<Vec<Workspace<Self>>> {
        &POOL_F64
    }
    fn from_f64(v: f64) -> Self {
        v
    }
    fn activation_row(
        act: Activation,
        z: &[Self],
        b: &[Self],
        s: Self,
        h: &mut [Self],
        d: &mut [Self],
    ) {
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
    fn activation_value_row(act: Activation, z: &[Self], b: &[Self], s: Self, h: &mut [Self]) {
        for ((hj, &zj), &bj) in h.iter_mut().zip(z).zip(b) {
            let zj = zj + bj;
            *hj = match act {
                Activation::Relu => s * zj.max(0.0),
                Activation::Softplus { beta } => s * softplus_f64(zj, beta).0,
            };
        }
    }
    fn second_derivative(act: Activation, d: Self) -> Self {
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
    fn pool() -> &'static std::sync::Mutex<Vec<Workspace<Self>>> {
        &POOL_F32
    }
    fn from_f64(v: f64) -> Self {
        v as Self
    }
    fn activation_row(
        act: Activation,
        z: &[Self],
        b: &[Self],
        s: Self,
        h: &mut [Self],
        d: &mut [Self],
    ) {
        match act {
            Activation::Relu => {
                let n = z.len().min(b.len()).min(h.len()).min(d.len());
                for j in 0..n {
                    let zj = z[j] + b[j];
                    h[j] = s * zj.max(0.0);
                    d[j] = if zj >= 0.0 { 1.0 } else { 0.0 };
                }
            }
            Activation::Softplus { beta } => simd::softplus_row(z, b, beta as Self, s, h, d),
        }
    }
    fn activation_value_row(act: Activation, z: &[Self], b: &[Self], s: Self, h: &mut [Self]) {
        match act {
            Activation::Relu => {
                for ((hj, &zj), &bj) in h.iter_mut().zip(z).zip(b) {
                    *hj = s * (zj + bj).max(0.0);
                }
            }
            Activation::Softplus { beta } => simd::softplus_value_row(z, b, beta as Self, s, h),
        }
    }
    fn second_derivative(act: Activation, d: Self) -> Self {
        match act {
            Activation::Relu => 0.0,
            Activation::Softplus { beta } => beta as Self * d * (1.0 - d),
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
        softplus_row_impl::<true, D>(z, bias, beta, s, h, d);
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
        softplus_row_impl::<true, D>(z, bias, beta, s, h, d);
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
        softplus_row_impl::<false, D>(z, bias, beta, s, h, d);
    }

    /// h = s · softplus_β(z + bias), d = σ(β(z + bias)) for one row, with the best SIMD the
    /// CPU has.
    pub fn softplus_row(z: &[f32], bias: &[f32], beta: f32, s: f32, h: &mut [f32], d: &mut [f32]) {
        softplus_dispatch::<true>(z, bias, beta, s, h, d);
    }

    /// h = s · softplus_β(z + bias) alone for one row: the h of [`softplus_row`], without the
    /// derivative's store (no-gradient forwards).
    pub fn softplus_value_row(z: &[f32], bias: &[f32], beta: f32, s: f32, h: &mut [f32]) {
        softplus_dispatch::<false>(z, bias, beta, s, h, &mut []);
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
            // bound allows for that rounding, well above the polynomials' own error (< 3e-7).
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
