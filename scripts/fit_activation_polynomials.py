#!/usr/bin/env python3
"""Fits the polynomials of the fused kernels' f32 exp and log1p (crates/iron-neural/src/fused.rs).

- exp: e^r = 1 + r + r^2 q(r) on r in [-ln 2/2, ln 2/2] (after the Cody-Waite reduction by ln 2),
  q of degree 4;
- log1p: log(1 + t) = t g(t) on t in [0, 1], g of degree 8.

Each is fitted for the least maximum relative error of the function it gives (e^r, log(1 + t)) by
Lawson's iteratively reweighted least squares on a fine grid, which converges to the minimax
polynomial. The script prints the f64 minimax error, the coefficients rounded to f32 (highest
degree first, the order of the Horner chains in the kernel), and the error of that f32 Horner
chain with FMA on a grid. The kernel's tests bound the whole functions (with exp's range
reduction, with and without FMA) at 3e-7.

    python3 scripts/fit_activation_polynomials.py

Needs numpy and mpmath (`pip install numpy mpmath`).
"""

import mpmath as mp
import numpy as np

mp.mp.dps = 40


def fma32(a, b, c):
    """a*b + c rounded to f32 (the f64 product of two f32 is exact; the sum's rounding to f64
    before f32 is far below the errors measured here)."""
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


def lawson(xs, target, weight_of_error, basis, iterations=300):
    """Coefficients of sum c_k basis_k(x) with the least max |weight_of_error(x) * error|."""
    a = np.stack([b(xs) for b in basis], axis=1)
    w = np.ones_like(xs)
    for _ in range(iterations):
        scale = np.sqrt(w) * weight_of_error
        c, *_ = np.linalg.lstsq(a * scale[:, None], target * scale, rcond=None)
        err = np.abs((a @ c - target) * weight_of_error)
        w = w * err + 1e-300
        w /= w.sum()
    return c, err.max()


def horner32(coeffs_high_first, x):
    p = coeffs_high_first[0]
    for c in coeffs_high_first[1:]:
        p = fma32(p, x, c)
    return p


def fit_exp(degree=4):
    half = float(mp.log(2)) / 2
    r = np.linspace(-half, half, 20001)
    r = r[np.abs(r) > 1e-9]
    q = np.array([float((mp.exp(mp.mpf(x)) - 1 - x) / x**2) for x in r])
    basis = [lambda x, k=k: x**k for k in range(degree + 1)]
    # The error of e^r is r^2 (q_fit - q); relative to e^r.
    c, minimax = lawson(r, q, r**2 / np.exp(r), basis)
    c32 = [np.float32(v) for v in c[::-1]]
    worst = 0.0
    for x in np.linspace(-half, half, 20001).astype(np.float32):
        e = fma32(horner32(c32, x), np.float32(x * x), np.float32(x + np.float32(1)))
        ref = float(mp.exp(mp.mpf(float(x))))
        worst = max(worst, abs(float(e) - ref) / ref)
    return c32, minimax, worst


def fit_log1p(degree=8):
    t = np.linspace(0, 1, 20001)
    g = np.array([float(mp.log1p(x) / x) if x > 0 else 1.0 for x in t])
    basis = [lambda x, k=k: x**k for k in range(degree + 1)]
    c, minimax = lawson(t, g, 1 / g, basis)
    c32 = [np.float32(v) for v in c[::-1]]
    worst = 0.0
    for x in np.linspace(0, 1, 200001).astype(np.float32)[1:]:
        l = np.float32(horner32(c32, x) * x)
        ref = float(mp.log1p(mp.mpf(float(x))))
        worst = max(worst, abs(float(l) - ref) / ref)
    return c32, minimax, worst


def main():
    for name, fit in (("exp: q(r)", fit_exp), ("log1p: g(t)", fit_log1p)):
        c32, minimax, worst = fit()
        print(f"{name}: minimax relative error {minimax:.2e} (f64), {worst:.2e} (f32 Horner, FMA)")
        print("  f32 coefficients, highest degree first:", ", ".join(str(v) for v in c32))


if __name__ == "__main__":
    main()
