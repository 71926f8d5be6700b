//! Rough-dielectric transmittance tables (Mitsuba 0.6 `RoughTransmittance`), computed by this
//! project by deterministic numerical integration for any relative index of refraction.
//!
//! **Definition** (that of Mitsuba's `rdielprec` utility, which integrates the weight returned
//! by `roughdielectric`'s transmission-only sampling over the unit square):
//!
//! `T(cos θ_i, α; η) = ∫ D_wi(m) (1 - F(wi·m; η)) G1(wt(m), m) dm`,
//!
//! the fraction of the power arriving from direction `wi` (outside, `cos θ_i = n·wi`) that is
//! refracted into the medium by a GGX interface of roughness `α` and relative index `η`
//! (inside over outside). `D_wi` is the GGX visible-normal density, `F` the dielectric Fresnel
//! reflectance, `wt(m)` the direction refracted at the microfacet `m` and `G1` Smith's masking
//! of it (0 when `wt` leaves above the macro surface). Single scattering only: what the
//! microsurface reflects, or shadows, is lost. For `α = 0` it is `1 - F(cos θ_i)`.
//!
//! The **internal** transmittance is the same quantity from inside (`η → 1/η`, with total
//! internal reflection); its cosine-weighted hemispherical average is the diffuse internal
//! transmittance, and `Fdr(α) = 1 - that` is the internal diffuse reflectance of Mitsuba 0.6's
//! `roughplastic`. As in Mitsuba, this average is the exact integral `∫₀¹ 2c T̃(c) dc` of the
//! cubic interpolant `T̃` of the tabulated internal transmittance (100 cosine nodes warped by
//! `x⁴`), not of `T` itself: near α = 0 the spline overshoots at the kink of total internal
//! reflection, which makes the average ≈ 1.4% larger than the exact one at α = 0 for IRON's η
//! (0.41591 here, 0.41635 in Mitsuba's file, exactly 0.41001), ≈ 0.4% at α = 0.01 and < 0.03%
//! from α = 0.05 on. We follow Mitsuba's definition because IRON's results rest on it.
//!
//! **Grid** (Mitsuba's `ggx.dat` layout): `n_alpha = 50` roughness nodes `α_i = 4 (i/49)⁴` and
//! `n_cos = 100` cosine nodes `cos_j = (j/99)⁴`; the `j = 0` value is integrated at
//! `t = 0.1/99` instead of 0 (as Mitsuba does) to avoid the degenerate grazing direction.
//! Lookups interpolate with C¹ Catmull-Rom splines in the warped coordinates
//! `x = cos^{1/4}`, `y = (α/4)^{1/4}` ([`super::interp`]), clamped at the ends; they are exact
//! at the nodes and provide analytic gradients.
//!
//! **Quadrature** (deterministic, reproducible; resolution [`Quadrature`]). Without total
//! internal reflection (`η ≥ 1`): Heitz's disk map of the visible normals
//! ([`super::ggx::VisibleNormalDisk`]) with Gauss-Legendre in `θ` (disk radius `sin θ`) and the
//! midpoint rule in the azimuth over half the circle (the integrand is periodic and mirror-
//! symmetric about the plane of incidence); this converges to ~1e-5. With it (`η < 1`): polar
//! coordinates around the stretched direction ([`super::ggx::VisibleNormals`]); each azimuth
//! line is cut exactly at the horizon and at the roots of `wi·m = cos θ_crit` (a quadratic), and
//! each piece is integrated by Gauss-Legendre after a smoothstep substitution that absorbs the
//! square-root behaviour of `1 - F` at the critical angle; the azimuth is Gauss-Legendre on
//! [-π/2, 0] and [0, π/2]. The remaining error (~1e-3 on single internal values, ~1e-4 on the
//! diffuse average) comes from azimuths where the critical curve becomes tangent to a line.
//!
//! **Cost.** Tables are built once per η per process and cached ([`TransmittanceTables::for_eta`]);
//! a build (both tables, 2 × 50 × 100 nodes at the default 16 × 24 points) takes ≈ 0.35 s in
//! release mode on one core of the 2-core development machine and ≈ 0.25 s on both (nodes are
//! split over the available cores with scoped threads).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use super::fresnel::{fresnel_dielectric, refract};
use super::ggx::{VisibleNormalDisk, VisibleNormals, smith_g1};
use super::interp::{CubicWeights, cubic_1d, cubic_2d};

/// Number of roughness nodes of Mitsuba 0.6's tables.
pub const MITSUBA_N_ALPHA: usize = 50;
/// Number of cosine nodes of Mitsuba 0.6's tables.
pub const MITSUBA_N_COS: usize = 100;
/// Largest tabulated roughness of Mitsuba 0.6's GGX tables.
pub const MITSUBA_ALPHA_MAX: f64 = 4.0;

/// Resolution of the quadrature used per table node.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Quadrature {
    /// Gauss-Legendre nodes in the radial angle θ ∈ [0, π/2].
    pub n_theta: usize,
    /// Midpoint nodes in the polar angle over [-π/2, π/2] (half the circle, by symmetry).
    pub n_phi: usize,
}

impl Default for Quadrature {
    /// 16 × 24 points. Against a 64 × 128 quadrature over the whole Mitsuba grid for IRON's η:
    /// external table within 2e-5 absolute, internal table within 1e-3 (the kinks of total
    /// internal reflection converge slowly in the azimuth), internal diffuse average within
    /// 7e-5 (tests `default_quadrature_is_converged` and `print_quadrature_convergence`).
    fn default() -> Self {
        Self {
            n_theta: 16,
            n_phi: 24,
        }
    }
}

/// Gauss-Legendre nodes and weights on [-1, 1] (Newton iteration on Legendre polynomials).
pub fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    for i in 0..n.div_ceil(2) {
        let mut z = (std::f64::consts::PI * (i as f64 + 0.75) / (n as f64 + 0.5)).cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            // P_n(z) and P_n'(z) by the three-term recurrence.
            let (mut p0, mut p1) = (1.0, z);
            for k in 2..=n {
                let p2 = ((2 * k - 1) as f64 * z * p1 - (k - 1) as f64 * p0) / k as f64;
                p0 = p1;
                p1 = p2;
            }
            let pn = if n == 1 { z } else { p1 };
            let pm = if n == 1 { 1.0 } else { p0 };
            dp = n as f64 * (z * pn - pm) / (z * z - 1.0);
            let dz = pn / dp;
            z -= dz;
            if dz.abs() < 1e-16 {
                break;
            }
        }
        x[i] = -z;
        x[n - 1 - i] = z;
        let wi = 2.0 / ((1.0 - z * z) * dp * dp);
        w[i] = wi;
        w[n - 1 - i] = wi;
    }
    (x, w)
}

/// Precomputed quadrature rules: Gauss-Legendre on [0, 1] for the radial segments (used through
/// the smoothstep substitution `u ↦ 3u² - 2u³`, which clusters nodes at both segment ends and
/// makes square-root end behaviour smooth) and Gauss-Legendre in the azimuth on [0, π/2] and
/// [-π/2, 0] (the integrand is mirror-symmetric about the plane of incidence, and the horizon
/// limit `θmax(φ)` has a kink at `φ = 0`).
struct QuadraturePoints {
    /// (u, weight) on [0, 1], after the smoothstep substitution: (s(u), w s'(u)).
    radial: Vec<(f64, f64)>,
    /// (sin θ, cos θ, weight) for the disk map: Gauss-Legendre in θ ∈ [0, π/2], weight
    /// including `2 sin θ cos θ` and the normalization of the azimuth midpoint rule.
    disk_radial: Vec<(f64, f64, f64)>,
    /// (sin φ, cos φ) midpoints over [-π/2, π/2] for the disk map.
    disk_polar: Vec<(f64, f64)>,
    /// (sin φ, cos φ, weight) over [-π/2, π/2].
    polar: Vec<(f64, f64, f64)>,
}

impl QuadraturePoints {
    fn new(q: Quadrature) -> Self {
        let (nt, np) = (q.n_theta.max(1), q.n_phi.max(1));
        let half_pi = std::f64::consts::FRAC_PI_2;
        let (x, w) = gauss_legendre(nt);
        let disk_radial = x
            .iter()
            .zip(&w)
            .map(|(&x, &w)| {
                let (s, c) = (half_pi * 0.5 * (x + 1.0)).sin_cos();
                (s, c, w * half_pi * 0.5 * 2.0 * s * c / np as f64)
            })
            .collect();
        let disk_polar = (0..np)
            .map(|k| (-half_pi + std::f64::consts::PI * (k as f64 + 0.5) / np as f64).sin_cos())
            .collect();
        let radial = x
            .iter()
            .zip(&w)
            .map(|(&x, &w)| {
                let u = 0.5 * (x + 1.0);
                (u * u * (3.0 - 2.0 * u), 0.5 * w * 6.0 * u * (1.0 - u))
            })
            .collect();
        let (x, w) = gauss_legendre(np);
        let quarter = std::f64::consts::FRAC_PI_4;
        let mut polar = Vec::with_capacity(2 * x.len());
        for sign in [-1.0, 1.0] {
            for (&x, &w) in x.iter().zip(&w) {
                let (sp, cp) = (sign * quarter * (x + 1.0)).sin_cos();
                polar.push((sp, cp, w * quarter));
            }
        }
        Self {
            radial,
            polar,
            disk_radial,
            disk_polar,
        }
    }
}

/// Rough-dielectric transmittance `T(cos_i, alpha; eta)` (see the module documentation) by
/// direct quadrature, without tables. `cos_i` is clamped to [0, 1]; `alpha ≤ 0` gives the
/// smooth interface `1 - F(cos_i)`; `eta` is inside over outside (use `1/eta` for light
/// leaving the medium). NaN inputs give NaN. Costs about `2 n_phi · n_theta` integrand
/// evaluations (up to three times that where total internal reflection splits the lines).
pub fn rough_transmittance(cos_i: f64, alpha: f64, eta: f64, q: Quadrature) -> f64 {
    transmittance_with(cos_i, alpha, eta, &QuadraturePoints::new(q))
}

fn transmittance_with(cos_i: f64, alpha: f64, eta: f64, qp: &QuadraturePoints) -> f64 {
    if cos_i.is_nan() || alpha.is_nan() || eta.is_nan() {
        return f64::NAN;
    }
    let c = cos_i.clamp(0.0, 1.0);
    if alpha <= 0.0 {
        return 1.0 - fresnel_dielectric(c, eta).0;
    }
    let wi = [(1.0 - c * c).max(0.0).sqrt(), 0.0, c];
    let integrand = |m: [f64; 3]| -> f64 {
        let cim = wi[0] * m[0] + wi[1] * m[1] + wi[2] * m[2];
        if cim <= 0.0 {
            return 0.0;
        }
        let (fr, ct) = fresnel_dielectric(cim, eta);
        if fr >= 1.0 {
            return 0.0;
        }
        let wt = refract(wi, m, cim, ct, eta);
        let wtm = wt[0] * m[0] + wt[1] * m[1] + wt[2] * m[2];
        (1.0 - fr) * smith_g1(wt[2], wtm, alpha)
    };
    if eta >= 1.0 {
        // No total internal reflection: the integrand is smooth on Heitz's disk map.
        let vn = VisibleNormalDisk::new(wi, alpha);
        let mut sum = 0.0;
        for &(r, rz, w) in &qp.disk_radial {
            let line: f64 = qp
                .disk_polar
                .iter()
                .map(|&(sp, cp)| integrand(vn.normal(r, rz, sp, cp)))
                .sum();
            sum += w * line;
        }
        return sum;
    }
    // Total internal reflection for wi·m < c_crit: polar parametrization, split at the kink.
    let vn = VisibleNormals::new(wi, alpha);
    let c_crit = (1.0 - eta * eta).sqrt();
    let mut sum = 0.0;
    for &(sp, cp, wp) in &qp.polar {
        let tmax = vn.theta_max(sp);
        let mut breaks = [0.0, tmax, tmax, tmax];
        let mut nb = 1;
        for th in vn.theta_where_cos_wi_m(c_crit, sp).into_iter().flatten() {
            if th > 0.0 && th < tmax {
                breaks[nb] = th;
                nb += 1;
            }
        }
        breaks[nb] = tmax;
        let mut line = 0.0;
        for seg in 0..nb {
            let (a, b) = (breaks[seg], breaks[seg + 1]);
            let len = b - a;
            if len <= 0.0 {
                continue;
            }
            for &(u, wu) in &qp.radial {
                let (st, ct) = (a + len * u).sin_cos();
                line += wu * len * ct * st * integrand(vn.normal(st, ct, sp, cp));
            }
        }
        sum += wp * line;
    }
    // Both halves of the circle (mirror symmetry), normalized by the projected area.
    2.0 * sum / vn.projected_area()
}

/// Tabulated external and internal rough-dielectric transmittance for one relative index of
/// refraction, with the internal diffuse transmittance and smooth (C¹) lookups.
///
/// Units: all values are dimensionless fractions in [0, 1]; cosines are `n·w` of the incident
/// direction (outside for the external table, inside for the internal one), `alpha` the GGX
/// roughness.
#[derive(Clone, Debug)]
pub struct TransmittanceTables {
    eta: f64,
    n_alpha: usize,
    n_cos: usize,
    alpha_max: f64,
    /// `[alpha][cos]`, light arriving from outside (η).
    external: Vec<f64>,
    /// `[alpha][cos]`, light arriving from inside (1/η).
    internal: Vec<f64>,
    /// `[alpha]`, cosine-weighted average of the interpolated internal row.
    internal_diffuse: Vec<f64>,
}

type Cache = Mutex<HashMap<u64, Arc<OnceLock<Arc<TransmittanceTables>>>>>;

impl TransmittanceTables {
    /// The tables for relative index `eta` (inside over outside) on Mitsuba's grid with the
    /// default quadrature, computed on first use and cached for the rest of the process (keyed
    /// by the bits of `eta`; concurrent first calls for the same `eta` compute once).
    /// Errors when `eta` is not finite and positive.
    pub fn for_eta(eta: f64) -> anyhow::Result<Arc<Self>> {
        anyhow::ensure!(
            eta.is_finite() && eta > 0.0,
            "relative IOR must be finite and > 0, got {eta}"
        );
        static CACHE: OnceLock<Cache> = OnceLock::new();
        let cell = {
            let mut map = CACHE
                .get_or_init(Default::default)
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            map.entry(eta.to_bits()).or_default().clone()
        };
        Ok(cell
            .get_or_init(|| {
                Arc::new(Self::compute(
                    eta,
                    MITSUBA_N_ALPHA,
                    MITSUBA_N_COS,
                    MITSUBA_ALPHA_MAX,
                    Quadrature::default(),
                ))
            })
            .clone())
    }

    /// Computes (uncached) tables for relative index `eta` on a grid of `n_alpha ≥ 2` roughness
    /// nodes `alpha_max (i/(n_alpha-1))⁴` and `n_cos ≥ 2` cosine nodes `(j/(n_cos-1))⁴`, with
    /// quadrature `q` per node. Uses all available cores (scoped threads).
    pub fn compute(eta: f64, n_alpha: usize, n_cos: usize, alpha_max: f64, q: Quadrature) -> Self {
        let n_alpha = n_alpha.max(2);
        let n_cos = n_cos.max(2);
        let qp = QuadraturePoints::new(q);
        let rows = |inv: bool| -> Vec<f64> {
            let eta_side = if inv { 1.0 / eta } else { eta };
            let mut out = vec![0.0; n_alpha * n_cos];
            let threads = std::thread::available_parallelism()
                .map_or(1, |n| n.get())
                .clamp(1, 16);
            // Rows i ≡ k (mod threads) go to thread k (costs vary with alpha).
            let chunks: Vec<Vec<(usize, Vec<f64>)>> = std::thread::scope(|s| {
                let handles: Vec<_> = (0..threads)
                    .map(|k| {
                        let qp = &qp;
                        s.spawn(move || {
                            (k..n_alpha)
                                .step_by(threads)
                                .map(|i| {
                                    let alpha = alpha_node(i, n_alpha, alpha_max);
                                    let row = (0..n_cos)
                                        .map(|j| {
                                            transmittance_with(
                                                cos_node(j, n_cos),
                                                alpha,
                                                eta_side,
                                                qp,
                                            )
                                        })
                                        .collect();
                                    (i, row)
                                })
                                .collect()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().expect("transmittance worker panicked"))
                    .collect()
            });
            for (i, row) in chunks.into_iter().flatten() {
                out[i * n_cos..(i + 1) * n_cos].copy_from_slice(&row);
            }
            out
        };
        let external = rows(false);
        let internal = rows(true);
        let internal_diffuse = (0..n_alpha)
            .map(|i| cosine_weighted_spline_average(&internal[i * n_cos..(i + 1) * n_cos]))
            .collect();
        Self {
            eta,
            n_alpha,
            n_cos,
            alpha_max,
            external,
            internal,
            internal_diffuse,
        }
    }

    /// The relative index of refraction (inside over outside) of these tables.
    pub fn eta(&self) -> f64 {
        self.eta
    }
    /// Number of roughness nodes.
    pub fn n_alpha(&self) -> usize {
        self.n_alpha
    }
    /// Number of cosine nodes.
    pub fn n_cos(&self) -> usize {
        self.n_cos
    }
    /// Largest tabulated roughness (lookups clamp above it).
    pub fn alpha_max(&self) -> f64 {
        self.alpha_max
    }
    /// Roughness of node `i`: `alpha_max (i/(n_alpha-1))⁴`.
    pub fn alpha_at(&self, i: usize) -> f64 {
        alpha_node(i, self.n_alpha, self.alpha_max)
    }
    /// Nominal cosine of node `j`: `(j/(n_cos-1))⁴` (node 0's value is integrated at
    /// `(0.1/(n_cos-1))⁴`, see the module documentation).
    pub fn cos_at(&self, j: usize) -> f64 {
        (j as f64 / (self.n_cos - 1) as f64).powi(4)
    }
    /// Tabulated external transmittance at node `(i, j)` (alpha index, cosine index).
    pub fn external_node(&self, i: usize, j: usize) -> f64 {
        self.external[i * self.n_cos + j]
    }
    /// Tabulated internal transmittance at node `(i, j)`.
    pub fn internal_node(&self, i: usize, j: usize) -> f64 {
        self.internal[i * self.n_cos + j]
    }
    /// Internal diffuse transmittance at roughness node `i`.
    pub fn internal_diffuse_node(&self, i: usize) -> f64 {
        self.internal_diffuse[i]
    }

    /// External transmittance `T(cos, alpha)` for light arriving from outside (interpolated).
    /// `cos` is clamped to [0, 1], `alpha` to [0, alpha_max]; NaN gives NaN.
    pub fn external(&self, cos: f64, alpha: f64) -> f64 {
        self.external_value_and_gradient(cos, alpha).0
    }

    /// `(T, ∂T/∂cos, ∂T/∂alpha)` of the external interpolant: the analytic derivatives of the
    /// bicubic spline, chained through the `x⁴` warps. Outside the clamping ranges the
    /// derivative along the clamped variable is 0. The warp makes `∂/∂cos` grow like
    /// `cos^{-3/4}` towards grazing (and `∂/∂alpha` like `alpha^{-3/4}` towards 0); it is
    /// evaluated at `max(cos, 1e-12)` / `max(alpha, 1e-12)` to stay finite. Callers that need
    /// well-conditioned gradients clamp `cos ≥ 1e-5` and `alpha ≥ 1e-4` (docs/method.md §4).
    pub fn external_value_and_gradient(&self, cos: f64, alpha: f64) -> (f64, f64, f64) {
        lookup_2d(
            &self.external,
            self.n_cos,
            self.n_alpha,
            self.alpha_max,
            cos,
            alpha,
        )
    }

    /// Internal transmittance (light arriving from inside at cosine `cos` with the inward
    /// normal), interpolated like [`Self::external`].
    pub fn internal(&self, cos: f64, alpha: f64) -> f64 {
        self.internal_value_and_gradient(cos, alpha).0
    }

    /// `(T, ∂T/∂cos, ∂T/∂alpha)` of the internal interpolant (as
    /// [`Self::external_value_and_gradient`]).
    pub fn internal_value_and_gradient(&self, cos: f64, alpha: f64) -> (f64, f64, f64) {
        lookup_2d(
            &self.internal,
            self.n_cos,
            self.n_alpha,
            self.alpha_max,
            cos,
            alpha,
        )
    }

    /// Internal diffuse transmittance (cosine-weighted hemispherical average of the internal
    /// transmittance) at roughness `alpha`, interpolated; `1 - Fdr(alpha)`.
    pub fn internal_diffuse(&self, alpha: f64) -> f64 {
        self.internal_diffuse_value_and_gradient(alpha).0
    }

    /// `(value, d value / d alpha)` of [`Self::internal_diffuse`].
    pub fn internal_diffuse_value_and_gradient(&self, alpha: f64) -> (f64, f64) {
        let (y, dy) = warp(alpha / self.alpha_max);
        let (v, d) = cubic_1d(&self.internal_diffuse, y);
        (v, d * dy / self.alpha_max)
    }

    /// Internal diffuse reflectance `Fdr(alpha) = 1 - internal_diffuse(alpha)`.
    pub fn fdr(&self, alpha: f64) -> f64 {
        1.0 - self.internal_diffuse(alpha)
    }
}

fn alpha_node(i: usize, n_alpha: usize, alpha_max: f64) -> f64 {
    alpha_max * (i as f64 / (n_alpha - 1) as f64).powi(4)
}

/// Cosine at which node `j` is integrated (node 0 at t = 0.1 step, as Mitsuba).
fn cos_node(j: usize, n_cos: usize) -> f64 {
    let step = 1.0 / (n_cos - 1) as f64;
    let t = if j == 0 { 0.1 * step } else { j as f64 * step };
    t.powi(4)
}

/// `(u^{1/4}, d u^{1/4} / du)` for `u` clamped to [0, 1] (derivative 0 outside; evaluated at
/// `max(u, 1e-12)` inside).
fn warp(u: f64) -> (f64, f64) {
    if u.is_nan() {
        return (f64::NAN, f64::NAN);
    }
    let uc = u.clamp(0.0, 1.0);
    let d = if (0.0..=1.0).contains(&u) {
        0.25 * uc.max(1e-12).powf(-0.75)
    } else {
        0.0
    };
    (uc.sqrt().sqrt(), d)
}

fn lookup_2d(
    data: &[f64],
    n_cos: usize,
    n_alpha: usize,
    alpha_max: f64,
    cos: f64,
    alpha: f64,
) -> (f64, f64, f64) {
    let (x, dx) = warp(cos);
    let (y, dy) = warp(alpha / alpha_max);
    let (v, gx, gy) = cubic_2d(data, n_cos, n_alpha, x, y);
    (v, gx * dx, gy * dy / alpha_max)
}

/// `∫₀¹ 2c S(c^{1/4}) dc = 8 ∫₀¹ x⁷ S(x) dx` for the Catmull-Rom spline `S` through `row`
/// (nodes at `x = j/(n-1)`), exactly: on each interval the integrand is a polynomial of degree
/// 10, integrated by 6-point Gauss-Legendre.
fn cosine_weighted_spline_average(row: &[f64]) -> f64 {
    let n = row.len();
    let (gx, gw) = gauss_legendre(6);
    let h = 1.0 / (n - 1) as f64;
    let mut sum = 0.0;
    for seg in 0..n - 1 {
        for (&x, &w) in gx.iter().zip(&gw) {
            let xx = (seg as f64 + 0.5 * (x + 1.0)) * h;
            let c = CubicWeights::new(xx, n);
            let s: f64 = (0..4).map(|k| c.w[k] * row[c.idx[k]]).sum();
            sum += 0.5 * h * w * 8.0 * xx.powi(7) * s;
        }
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gauss_legendre_integrates_polynomials() {
        for n in [1usize, 2, 5, 24] {
            let (x, w) = gauss_legendre(n);
            assert!((w.iter().sum::<f64>() - 2.0).abs() < 1e-13);
            // Exact up to degree 2n - 1: the even power 2n - 2 and the odd power 2n - 1.
            let even = 2 * n as i32 - 2;
            let s: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(even)).sum();
            assert!((s - 2.0 / (even + 1) as f64).abs() < 1e-12, "n {n}");
            let s: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(even + 1)).sum();
            assert!(s.abs() < 1e-12, "n {n}");
        }
    }

    #[test]
    fn smooth_limit_and_eta_one() {
        // Tiny roughness tends to the smooth interface away from grazing.
        let eta = 1.5;
        for &c in &[0.3, 0.7, 1.0] {
            let t = rough_transmittance(c, 1e-5, eta, Quadrature::default());
            assert!((t - (1.0 - fresnel_dielectric(c, eta).0)).abs() < 1e-4);
        }
        // eta = 1: no Fresnel; the refracted ray continues straight, T = E[G1(-wi)] < 1.
        let t = rough_transmittance(0.5, 0.5, 1.0, Quadrature::default());
        assert!(t > 0.5 && t < 1.0);
        assert!(rough_transmittance(f64::NAN, 0.5, 1.5, Quadrature::default()).is_nan());
    }

    #[test]
    fn default_quadrature_is_converged() {
        let fine = Quadrature {
            n_theta: 64,
            n_phi: 96,
        };
        for (eta, tol) in [(1.49 / 1.000277, 5e-5), (1.000277 / 1.49, 2e-3)] {
            let mut worst: f64 = 0.0;
            for i in (1..50).step_by(4) {
                let alpha = 4.0 * (i as f64 / 49.0).powi(4);
                for j in (0..100).step_by(9) {
                    let c = cos_node(j, 100);
                    let a = rough_transmittance(c, alpha, eta, Quadrature::default());
                    let b = rough_transmittance(c, alpha, eta, fine);
                    worst = worst.max((a - b).abs());
                }
            }
            assert!(worst < tol, "eta {eta}: default quadrature off by {worst}");
        }
    }
}
