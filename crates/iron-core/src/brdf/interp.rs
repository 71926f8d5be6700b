//! C¹ cubic interpolation (Catmull-Rom / cubic Hermite) on uniform grids over [0, 1], with the
//! analytic derivative of the interpolant.
//!
//! Node `k` of an `n`-node axis sits at `k / (n - 1)`. The tangent at an interior node is the
//! central difference, at the two end nodes the one-sided difference (the scheme of Mitsuba's
//! `interpCubic1D`). The interpolant passes through every node, is a cubic on each interval and
//! has a continuous first derivative everywhere (tangents are shared by adjacent intervals).
//! Arguments outside [0, 1] are clamped (constant extension, derivative 0 there); a NaN argument
//! gives NaN.

/// The interpolant is linear in the data: `value = Σ w[k] · data[idx[k]]`,
/// `d value / dx = Σ dw[k] · data[idx[k]]`. Unused slots have zero weight and a valid index.
#[derive(Clone, Copy, Debug)]
pub struct CubicWeights {
    /// Indices into the data (always `< n`).
    pub idx: [usize; 4],
    /// Weights of the value.
    pub w: [f64; 4],
    /// Weights of the derivative with respect to the unwarped grid coordinate `x` ∈ [0, 1].
    pub dw: [f64; 4],
}

impl CubicWeights {
    /// Weights for evaluating at `x` on an `n`-node uniform grid over [0, 1]. `n ≥ 2`.
    /// For NaN `x` all weights are NaN.
    pub fn new(x: f64, n: usize) -> Self {
        debug_assert!(n >= 2);
        if x.is_nan() {
            return Self {
                idx: [0; 4],
                w: [f64::NAN; 4],
                dw: [f64::NAN; 4],
            };
        }
        let inside = (0.0..=1.0).contains(&x);
        let scale = (n - 1) as f64;
        let t = x.clamp(0.0, 1.0) * scale;
        let i = (t.floor() as usize).min(n - 2);
        let f = t - i as f64;
        let (f2, f3) = (f * f, f * f * f);
        // Hermite basis and derivatives with respect to f.
        let h00 = 2.0 * f3 - 3.0 * f2 + 1.0;
        let h10 = f3 - 2.0 * f2 + f;
        let h01 = -2.0 * f3 + 3.0 * f2;
        let h11 = f3 - f2;
        let d00 = 6.0 * f2 - 6.0 * f;
        let d10 = 3.0 * f2 - 4.0 * f + 1.0;
        let d01 = -d00;
        let d11 = 3.0 * f2 - 2.0 * f;
        // Slots hold data indices i-1, i, i+1, i+2 (clamped; out-of-range slots stay at 0).
        let mut w = [0.0; 4];
        let mut dw = [0.0; 4];
        let mut add = |slot: usize, a: f64, b: f64| {
            w[slot] += a;
            dw[slot] += b;
        };
        add(1, h00, d00);
        add(2, h01, d01);
        // Tangent at node i (times h10), at node i+1 (times h11), as combinations of the data.
        let tangent = |node: usize, hv: f64, hd: f64, add: &mut dyn FnMut(usize, f64, f64)| {
            // slot of data index k is k + 1 - i
            let slot = |k: usize| k + 1 - i;
            if node == 0 {
                add(slot(1), hv, hd);
                add(slot(0), -hv, -hd);
            } else if node == n - 1 {
                add(slot(n - 1), hv, hd);
                add(slot(n - 2), -hv, -hd);
            } else {
                add(slot(node + 1), 0.5 * hv, 0.5 * hd);
                add(slot(node - 1), -0.5 * hv, -0.5 * hd);
            }
        };
        tangent(i, h10, d10, &mut add);
        tangent(i + 1, h11, d11, &mut add);
        let idx = [i.saturating_sub(1), i, i + 1, (i + 2).min(n - 1)];
        let ds = if inside { scale } else { 0.0 };
        for d in &mut dw {
            *d *= ds;
        }
        Self { idx, w, dw }
    }
}

/// 1D interpolation: `(value, d value / dx)` of the data (`data.len() ≥ 2` nodes) at `x`.
pub fn cubic_1d(data: &[f64], x: f64) -> (f64, f64) {
    let c = CubicWeights::new(x, data.len());
    let mut v = 0.0;
    let mut d = 0.0;
    for k in 0..4 {
        let p = data[c.idx[k]];
        v += c.w[k] * p;
        d += c.dw[k] * p;
    }
    (v, d)
}

/// 2D tensor-product interpolation of row-major data `[y][x]` (`ny` rows of `nx` values, both
/// ≥ 2) at `(x, y)`: returns `(value, d/dx, d/dy)`. C¹ in both variables.
pub fn cubic_2d(data: &[f64], nx: usize, ny: usize, x: f64, y: f64) -> (f64, f64, f64) {
    debug_assert_eq!(data.len(), nx * ny);
    let cx = CubicWeights::new(x, nx);
    let cy = CubicWeights::new(y, ny);
    let (mut v, mut dx, mut dy) = (0.0, 0.0, 0.0);
    for b in 0..4 {
        if cy.w[b] == 0.0 && cy.dw[b] == 0.0 {
            continue;
        }
        let row = &data[cy.idx[b] * nx..(cy.idx[b] + 1) * nx];
        let (mut rv, mut rd) = (0.0, 0.0);
        for a in 0..4 {
            let p = row[cx.idx[a]];
            rv += cx.w[a] * p;
            rd += cx.dw[a] * p;
        }
        v += cy.w[b] * rv;
        dx += cy.w[b] * rd;
        dy += cy.dw[b] * rv;
    }
    (v, dx, dy)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(n: usize) -> Vec<f64> {
        (0..n)
            .map(|k| ((k * 7919) % 13) as f64 * 0.1 + (k as f64).sin())
            .collect()
    }

    #[test]
    fn exact_at_nodes_and_cubic_reproduction() {
        for n in [2usize, 3, 4, 7, 20] {
            let d = data(n);
            for k in 0..n {
                let (v, _) = cubic_1d(&d, k as f64 / (n - 1) as f64);
                assert!((v - d[k]).abs() < 1e-12, "n {n} k {k}");
            }
        }
        // Catmull-Rom reproduces quadratics on interior intervals (central tangents are exact).
        let n = 11;
        let q: Vec<f64> = (0..n).map(|k| (k as f64 / 10.0).powi(2)).collect();
        for &x in &[0.15, 0.47, 0.81] {
            let (v, d) = cubic_1d(&q, x);
            assert!((v - x * x).abs() < 1e-12);
            assert!((d - 2.0 * x).abs() < 1e-10);
        }
    }

    #[test]
    fn derivative_matches_finite_differences_and_is_continuous() {
        let n = 9;
        let d = data(n);
        for k in 1..400 {
            let x = k as f64 / 400.0 + 1e-4;
            if x >= 1.0 {
                continue;
            }
            let h = 1e-6;
            let (_, g) = cubic_1d(&d, x);
            let fd = (cubic_1d(&d, x + h).0 - cubic_1d(&d, x - h).0) / (2.0 * h);
            assert!(
                (g - fd).abs() < 1e-6 * (1.0 + g.abs()),
                "x {x}: {g} vs {fd}"
            );
        }
        for k in 1..n - 1 {
            let x = k as f64 / (n - 1) as f64;
            let (vl, gl) = cubic_1d(&d, x - 1e-12);
            let (vr, gr) = cubic_1d(&d, x + 1e-12);
            assert!((vl - vr).abs() < 1e-9 && (gl - gr).abs() < 1e-8, "node {k}");
        }
    }

    #[test]
    fn clamping_and_nan() {
        let d = data(5);
        assert_eq!(cubic_1d(&d, -1.0), (d[0], 0.0));
        assert_eq!(cubic_1d(&d, 2.0), (d[4], 0.0));
        assert!(cubic_1d(&d, f64::NAN).0.is_nan());
        let (v, gx, gy) = cubic_2d(&data(20), 5, 4, f64::NAN, 0.5);
        assert!(v.is_nan() && gx.is_nan() && gy.is_nan());
    }

    #[test]
    fn two_d_gradient_and_nodes() {
        let (nx, ny) = (6, 5);
        let d = data(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let (v, _, _) = cubic_2d(&d, nx, ny, i as f64 / 5.0, j as f64 / 4.0);
                assert!((v - d[j * nx + i]).abs() < 1e-12);
            }
        }
        let h = 1e-6;
        for &(x, y) in &[(0.13, 0.77), (0.5, 0.01), (0.99, 0.42)] {
            let (_, gx, gy) = cubic_2d(&d, nx, ny, x, y);
            let fx =
                (cubic_2d(&d, nx, ny, x + h, y).0 - cubic_2d(&d, nx, ny, x - h, y).0) / (2.0 * h);
            let fy =
                (cubic_2d(&d, nx, ny, x, y + h).0 - cubic_2d(&d, nx, ny, x, y - h).0) / (2.0 * h);
            assert!((gx - fx).abs() < 1e-6 && (gy - fy).abs() < 1e-6);
        }
    }
}
