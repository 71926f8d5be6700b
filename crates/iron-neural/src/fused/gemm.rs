//! The matrix product of the fused kernels, [`mm`]: one single-threaded call of the `gemm`
//! crate's kernel (the op runs its blocks in parallel itself); and [`sgemm_gflops`], the
//! throughput of that kernel on this machine.

use rayon::prelude::*;

use super::math::Real;

/// dst (`m` × `n`, row stride `dst_rs`) = [dst +] lhs · rhs, with `lhs` (`m` × `k`) and `rhs`
/// (`k` × `n`) given by their row and column strides.
#[allow(clippy::too_many_arguments)]
pub(super) fn mm<T: Real>(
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
/// `n` × `n` × `n` product (best of `reps`), with every rayon thread running its own product
/// (so the figure is the machine's aggregate peak for independent blocks, which is how the
/// fused op uses the kernel).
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
