//! The matrix products of the fused kernels: strided views of slices ([`MatRef`], [`MatMut`]),
//! each carrying its own shape and layout, and [`mm`], one single-threaded call of the `gemm`
//! crate's kernel on them (the op runs its blocks in parallel itself); and [`sgemm_gflops`], the
//! throughput of that kernel on this machine.

use rayon::prelude::*;

use super::math::Real;

/// A read-only `rows` × `cols` matrix in a slice: element (r, c) is
/// `data[r · row_stride + c · col_stride]`.
#[derive(Clone, Copy)]
pub(super) struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T> MatRef<'a, T> {
    /// The first `rows` · `cols` elements of `data` as a packed row-major matrix.
    pub(super) fn row_major(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self {
            data: &data[..rows * cols],
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// `data` read as a `rows` × `cols` matrix with the given strides.
    pub(super) fn strided(
        data: &'a [T],
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> Self {
        Self {
            data,
            rows,
            cols,
            row_stride,
            col_stride,
        }
    }

    /// The transpose: the same elements with rows and columns (and their strides) swapped.
    pub(super) fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
        }
    }

    /// Whether the last element, and so every element, lies inside the slice (for a view of at
    /// least one row and one column).
    fn fits(&self) -> bool {
        (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride < self.data.len()
    }
}

/// A writable `rows` × `cols` matrix in a slice, row-major (columns contiguous): element (r, c)
/// is `data[r · row_stride + c]`.
pub(super) struct MatMut<'a, T> {
    data: &'a mut [T],
    rows: usize,
    cols: usize,
    row_stride: usize,
}

impl<'a, T> MatMut<'a, T> {
    /// The first `rows` · `cols` elements of `data` as a packed row-major matrix.
    pub(super) fn row_major(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        Self {
            data: &mut data[..rows * cols],
            rows,
            cols,
            row_stride: cols,
        }
    }
}

/// dst = [dst +] lhs · rhs: `dst` is `m` × `n`, `lhs` `m` × `k` and `rhs` `k` × `n`; with
/// `accumulate` the product is added to dst's values, else it replaces them. One call of the
/// `gemm` crate's kernel (alpha = beta = 1, no parallelism of its own).
// The views are passed by value, as the `gemm` crate's own are: small, and `dst` borrows mutably.
#[allow(clippy::needless_pass_by_value)]
pub(super) fn mm<T: Real>(
    dst: MatMut<'_, T>,
    accumulate: bool,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
) {
    let (m, n, k) = (dst.rows, dst.cols, lhs.cols);
    assert!(
        lhs.rows == m && rhs.rows == k && rhs.cols == n,
        "fused MLP: product of mismatched shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    let dst_rs = dst.row_stride;
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst.data[r * dst_rs..r * dst_rs + n]
                    .iter_mut()
                    .for_each(|v| *v = T::ZERO);
            }
        }
        return;
    }
    assert!(
        (m - 1) * dst_rs + n <= dst.data.len(),
        "fused MLP: dst too small"
    );
    assert!(lhs.fits(), "fused MLP: lhs too small");
    assert!(rhs.fits(), "fused MLP: rhs too small");
    // SAFETY: the asserts above keep every index the product touches inside the slices (the
    // shapes agree and each view fits its slice); dst does not alias lhs or rhs (a mutable
    // borrow beside shared ones).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.data.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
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
            let (a, b) = (MatRef::row_major(&a, n, n), MatRef::row_major(&b, n, n));
            mm(MatMut::row_major(&mut c, n, n), false, a, b);
            std::hint::black_box(&c);
        });
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n * n * n * threads) as f64 / best / 1e9
}
