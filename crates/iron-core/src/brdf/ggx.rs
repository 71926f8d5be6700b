//! The isotropic GGX (Trowbridge-Reitz) microfacet distribution with Smith shadowing, as in
//! Mitsuba 0.6 (`MicrofacetDistribution`, type `ggx`).
//!
//! All cosines are taken with respect to the macro-surface normal `n`; `alpha` is the GGX
//! roughness (not squared). Callers clamp `alpha` to [`super::MIN_ALPHA`] as Mitsuba does.

use super::BrdfFloat;

/// GGX normal distribution `D(m)` for a microfacet normal at cosine `cos_m = n·m`:
/// `alpha² / (π (1 + cos_m² (alpha² - 1))²)`, identical to docs/method.md's
/// `1 / (π a² (c² + (1 - c²)/a²)²)`. Zero for `cos_m ≤ 0`. Units: 1/sr (projected,
/// `∫ D(m) cos_m dm = 1`).
#[inline]
pub fn ggx_d<F: BrdfFloat>(cos_m: F, alpha: F) -> F {
    if cos_m <= F::zero() {
        return F::zero();
    }
    let a2 = alpha * alpha;
    let c2 = cos_m * cos_m;
    let s = c2 * a2 + (F::one() - c2);
    a2 / (F::PI() * s * s)
}

/// Smith's monodirectional shadowing-masking term `G1(v, m)` of GGX,
/// `2 / (1 + √(1 + alpha² tan²θ_v))`, where `cos_v = n·v` and `v_dot_m = v·m`.
/// Zero when `v` sees the back of the microfacet (`v_dot_m · cos_v ≤ 0`); 1 at normal incidence.
/// `cos_v` may be negative (directions below the macro surface, e.g. refracted ones).
#[inline]
pub fn smith_g1<F: BrdfFloat>(cos_v: F, v_dot_m: F, alpha: F) -> F {
    if v_dot_m.is_nan() || cos_v.is_nan() {
        return F::nan();
    }
    if v_dot_m * cos_v <= F::zero() {
        return F::zero();
    }
    let c2 = (cos_v * cos_v).min(F::one());
    let tan2 = (F::one() - c2) / c2;
    F::of(2.0) / (F::one() + (F::one() + alpha * alpha * tan2).sqrt())
}

/// Heitz's 2018 map from the unit disk to GGX visible normals ("Sampling the GGX distribution
/// of visible normals") for one direction `wi` (local frame, z = macro normal, `wi.z > 0`): a
/// point of the unit disk, given by its radius `r` and polar angle `φ`, is warped onto the
/// projected visible hemisphere of the stretched (alpha = 1) configuration, then unstretched.
///
/// With `r = √u1`, `φ = 2π u2` the map sends the uniform density on the unit square to the
/// visible-normal density `D_wi(m) = G1(wi, m) max(0, wi·m) D(m) / cos θ_i`, so
/// `∫∫ f(m(u1, u2)) du1 du2 = E_wi[f]`. The height over the disk `rz = √(1 - r²)` is passed
/// separately so that quadratures can use the smooth parametrization `r = sin θ`, `rz = cos θ`
/// (then `du1 = 2 sin θ cos θ dθ`).
#[derive(Clone, Copy, Debug)]
pub struct VisibleNormalDisk {
    alpha: f64,
    vh: [f64; 3],
    t1: [f64; 3],
    t2: [f64; 3],
    s: f64,
}

impl VisibleNormalDisk {
    /// Prepares the map for direction `wi` (unit, `wi.z > 0`) and roughness `alpha > 0`.
    pub fn new(wi: [f64; 3], alpha: f64) -> Self {
        let p = VisibleNormals::new(wi, alpha);
        Self {
            alpha,
            vh: p.vh,
            t1: p.t1,
            t2: p.t2,
            s: 0.5 * (1.0 + p.vh[2]),
        }
    }

    /// The visible normal for the disk point of radius `r` ∈ [0, 1] (`rz = √(1 - r²)`) and
    /// polar angle with sine `sin_phi` and cosine `cos_phi`. A unit vector with `z ≥ 0`.
    #[inline]
    pub fn normal(&self, r: f64, rz: f64, sin_phi: f64, cos_phi: f64) -> [f64; 3] {
        let p1 = r * cos_phi;
        let p2 = r * sin_phi;
        // Warp onto the visible part (half disk + half ellipse).
        let p2 = (1.0 - self.s) * (1.0 - p1 * p1).max(0.0).sqrt() + self.s * p2;
        // Height over the disk, sqrt(1 - p1² - p2²), written with rz² = 1 - r² so that it is
        // exact on the unwarped side; clamped for rounding.
        let pz = (rz * rz + r * r - p1 * p1 - p2 * p2).max(0.0).sqrt();
        let (t1, t2, vh) = (self.t1, self.t2, self.vh);
        let nh = [
            p1 * t1[0] + p2 * t2[0] + pz * vh[0],
            p1 * t1[1] + p2 * t2[1] + pz * vh[1],
            p1 * t1[2] + p2 * t2[2] + pz * vh[2],
        ];
        let ne = [self.alpha * nh[0], self.alpha * nh[1], nh[2].max(0.0)];
        let l = (ne[0] * ne[0] + ne[1] * ne[1] + ne[2] * ne[2]).sqrt();
        [ne[0] / l, ne[1] / l, ne[2] / l]
    }
}

/// Parametrization of the GGX visible normals of one direction `wi` (local frame, z = macro
/// normal, `wi.z > 0`) by polar coordinates in the stretched configuration (after Heitz 2018,
/// "Sampling the GGX distribution of visible normals").
///
/// Stretching by `1/alpha` in x and y turns GGX into the `alpha = 1` distribution, whose visible
/// normals for the stretched direction `vh` have the density `max(0, vh·nh)` on the upper
/// hemisphere (`nh.z > 0`), normalized by the projected area `π (1 + vh.z) / 2`. With `θ` the
/// angle between `nh` and `vh` and `φ` the azimuth around `vh` (in the basis `t1 ⊥ z`,
/// `t2 = vh × t1`):
///
/// `E_wi[f] = ∫ D_wi(m) f(m) dm = 1/A ∫₀^{2π} dφ ∫₀^{θmax(φ)} f(m(θ, φ)) cos θ sin θ dθ`,
///
/// `m = normalize(alpha nh.x, alpha nh.y, nh.z)`, where `D_wi(m) = G1(wi, m) max(0, wi·m) D(m) /
/// cos θ_i` and `θmax(φ) = π/2` except where the horizon `nh.z = 0` cuts the hemisphere
/// ([`Self::theta_max`]). Along each `φ` line `wi·m` reaches a given value at the roots of a
/// quadratic ([`Self::theta_where_cos_wi_m`]), which lets quadratures split at the kink of total
/// internal reflection.
#[derive(Clone, Copy, Debug)]
pub struct VisibleNormals {
    alpha: f64,
    /// |stretched wi| before normalization.
    swi_len: f64,
    vh: [f64; 3],
    t1: [f64; 3],
    t2: [f64; 3],
}

impl VisibleNormals {
    /// Prepares the parametrization for `wi` (unit, `wi.z > 0`) and roughness `alpha > 0`.
    pub fn new(wi: [f64; 3], alpha: f64) -> Self {
        let v = [alpha * wi[0], alpha * wi[1], wi[2]];
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let vh = [v[0] / l, v[1] / l, v[2] / l];
        let lensq = vh[0] * vh[0] + vh[1] * vh[1];
        let t1 = if lensq > 0.0 {
            let il = 1.0 / lensq.sqrt();
            [-vh[1] * il, vh[0] * il, 0.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let t2 = [
            vh[1] * t1[2] - vh[2] * t1[1],
            vh[2] * t1[0] - vh[0] * t1[2],
            vh[0] * t1[1] - vh[1] * t1[0],
        ];
        Self {
            alpha,
            swi_len: l,
            vh,
            t1,
            t2,
        }
    }

    /// Projected area `A = π (1 + vh.z) / 2` normalizing the density.
    pub fn projected_area(&self) -> f64 {
        0.5 * std::f64::consts::PI * (1.0 + self.vh[2])
    }

    /// Upper limit of `θ` on the azimuth line with sine `sin_phi`: `π/2`, or where the line
    /// meets the horizon `nh.z = 0` (only for `sin_phi < 0`).
    pub fn theta_max(&self, sin_phi: f64) -> f64 {
        let a = self.t2[2] * sin_phi; // nh.z = a sin θ + vh.z cos θ (t1.z = 0)
        if a >= 0.0 {
            std::f64::consts::FRAC_PI_2
        } else {
            (self.vh[2] / -a).atan()
        }
    }

    /// The microfacet normal (unit, unstretched) at `(θ, φ)` given their sines and cosines.
    #[inline]
    pub fn normal(&self, sin_t: f64, cos_t: f64, sin_phi: f64, cos_phi: f64) -> [f64; 3] {
        let (a, b) = (sin_t * cos_phi, sin_t * sin_phi);
        let nh = [
            a * self.t1[0] + b * self.t2[0] + cos_t * self.vh[0],
            a * self.t1[1] + b * self.t2[1] + cos_t * self.vh[1],
            a * self.t1[2] + b * self.t2[2] + cos_t * self.vh[2],
        ];
        let ne = [self.alpha * nh[0], self.alpha * nh[1], nh[2].max(0.0)];
        let l = (ne[0] * ne[0] + ne[1] * ne[1] + ne[2] * ne[2]).sqrt();
        [ne[0] / l, ne[1] / l, ne[2] / l]
    }

    /// The angles `θ` ∈ (0, π/2) on the azimuth line `sin_phi` where `wi·m = c` (at most two,
    /// ascending; `None` slots when absent). Uses `wi·m = |S wi| cos θ / |S nh|` with
    /// `|S nh|² = alpha² + (1 - alpha²) nh.z²`, a quadratic in `tan θ`.
    pub fn theta_where_cos_wi_m(&self, c: f64, sin_phi: f64) -> [Option<f64>; 2] {
        let k2 = (c / self.swi_len).powi(2);
        let a2 = self.alpha * self.alpha;
        let p = self.t2[2] * sin_phi; // nh.z / cos θ = p tan θ + q
        let q = self.vh[2];
        // 1 = k² (a² (1 + t²) + (1 - a²)(p t + q)²)
        let qa = k2 * (a2 + (1.0 - a2) * p * p);
        let qb = 2.0 * k2 * (1.0 - a2) * p * q;
        let qc = k2 * (a2 + (1.0 - a2) * q * q) - 1.0;
        let mut out = [None, None];
        let disc = qb * qb - 4.0 * qa * qc;
        if disc.is_nan() || disc < 0.0 || qa <= 0.0 {
            return out;
        }
        let sq = disc.sqrt();
        // Numerically stable pair of roots.
        let qq = -0.5 * (qb + qb.signum() * sq);
        let mut roots = [qq / qa, if qq != 0.0 { qc / qq } else { qq / qa }];
        roots.sort_by(|x, y| x.total_cmp(y));
        let mut k = 0;
        for t in roots {
            if t > 0.0 && t.is_finite() {
                let th = t.atan();
                if k == 0 || out[0] != Some(th) {
                    out[k] = Some(th);
                    k += 1;
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// ∫ D(m) cos θ_m dω = 1 (projected-area normalization), by Gauss-Legendre in θ.
    #[test]
    fn d_is_normalized() {
        for &alpha in &[0.05f64, 0.3, 1.0, 2.0] {
            // Substitute t = tan θ / alpha -> θ = atan(alpha t), t = tan(u), u in [0, π/2).
            let n = 4000;
            let mut s = 0.0;
            for k in 0..n {
                let u = (k as f64 + 0.5) / n as f64 * std::f64::consts::FRAC_PI_2;
                let t = u.tan();
                let th = (alpha * t).atan();
                let dth = alpha / (1.0 + alpha * alpha * t * t) / u.cos().powi(2);
                s += ggx_d(th.cos(), alpha) * th.cos() * th.sin() * dth;
            }
            s *= 2.0 * std::f64::consts::PI * std::f64::consts::FRAC_PI_2 / n as f64;
            assert!((s - 1.0).abs() < 1e-5, "alpha {alpha}: {s}");
        }
    }

    /// `E_wi[g] = G1(wi)/cos θ_i ∫ max(0, wi·m) D(m) g(m) dm` by direct quadrature over the
    /// hemisphere of normals (θ_m through `tan θ_m = alpha tan u`, which resolves the peak).
    fn direct_expectation(wi: [f64; 3], alpha: f64, g: impl Fn([f64; 3]) -> f64) -> f64 {
        use std::f64::consts::PI;
        let (nu, np) = (2000, 1000);
        let mut s = 0.0;
        for a in 0..nu {
            let u = (a as f64 + 0.5) / nu as f64 * 0.5 * PI;
            let th = (alpha * u.tan()).atan();
            let dth =
                alpha / (1.0 + (alpha * u.tan()).powi(2)) / u.cos().powi(2) * 0.5 * PI / nu as f64;
            let (st, ct) = th.sin_cos();
            for b in 0..np {
                let (sp, cp) = (2.0 * PI * (b as f64 + 0.5) / np as f64).sin_cos();
                let m = [st * cp, st * sp, ct];
                let wm = wi[0] * m[0] + wi[1] * m[1] + wi[2] * m[2];
                if wm > 0.0 {
                    s += wm * ggx_d(ct, alpha) * g(m) * st * dth * 2.0 * PI / np as f64;
                }
            }
        }
        s * smith_g1(wi[2], 1.0, alpha) / wi[2]
    }

    fn test_fn(m: [f64; 3]) -> f64 {
        m[2] * m[2] + 0.3 * m[0]
    }

    /// The polar parametrization integrates like the visible-normal density, and the roots of
    /// `theta_where_cos_wi_m` are where `wi·m` takes the value.
    #[test]
    fn visible_normals_have_smith_density() {
        use std::f64::consts::PI;
        for &alpha in &[0.1f64, 0.5, 1.5] {
            for &ci in &[0.2f64, 0.6, 1.0] {
                let wi = [(1.0 - ci * ci).sqrt(), 0.0, ci];
                let vn = VisibleNormals::new(wi, alpha);
                let (nt, np) = (400, 400);
                let mut s = 0.0;
                for b in 0..np {
                    let phi = 2.0 * PI * (b as f64 + 0.5) / np as f64;
                    let (sp, cp) = phi.sin_cos();
                    let tmax = vn.theta_max(sp);
                    for a in 0..nt {
                        let th = tmax * (a as f64 + 0.5) / nt as f64;
                        let (st, ct) = th.sin_cos();
                        let m = vn.normal(st, ct, sp, cp);
                        s += test_fn(m) * ct * st * tmax / nt as f64 * 2.0 * PI / np as f64;
                        if a % 97 == 0 {
                            let wm = wi[0] * m[0] + wi[1] * m[1] + wi[2] * m[2];
                            for th_r in vn
                                .theta_where_cos_wi_m(wm, sp)
                                .into_iter()
                                .flatten()
                                .filter(|&t| t < tmax)
                            {
                                let (st, ct) = th_r.sin_cos();
                                let m2 = vn.normal(st, ct, sp, cp);
                                let w2 = wi[0] * m2[0] + wi[1] * m2[1] + wi[2] * m2[2];
                                assert!((w2 - wm).abs() < 1e-9, "root gives {w2}, want {wm}");
                            }
                        }
                    }
                }
                s /= vn.projected_area();
                let reference = direct_expectation(wi, alpha, test_fn);
                assert!(
                    (s - reference).abs() < 1e-4,
                    "alpha {alpha} ci {ci}: {s} vs {reference}"
                );
            }
        }
    }

    #[test]
    fn disk_map_has_smith_density() {
        use std::f64::consts::PI;
        for &alpha in &[0.1f64, 0.5, 1.5] {
            for &ci in &[0.2f64, 0.6, 1.0] {
                let wi = [(1.0 - ci * ci).sqrt(), 0.0, ci];
                let vn = VisibleNormalDisk::new(wi, alpha);
                let (nt, np) = (400, 400);
                let mut s = 0.0;
                for a in 0..nt {
                    let th = 0.5 * PI * (a as f64 + 0.5) / nt as f64;
                    let (st, ct) = th.sin_cos();
                    for b in 0..np {
                        let (sp, cp) = (2.0 * PI * (b as f64 + 0.5) / np as f64).sin_cos();
                        s += test_fn(vn.normal(st, ct, sp, cp)) * 2.0 * st * ct * 0.5 * PI
                            / (nt * np) as f64;
                    }
                }
                let reference = direct_expectation(wi, alpha, test_fn);
                assert!(
                    (s - reference).abs() < 1e-4,
                    "alpha {alpha} ci {ci}: {s} vs {reference}"
                );
            }
        }
    }
}
