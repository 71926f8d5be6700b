//! Mitsuba 0.6 `roughplastic` BSDF with the GGX distribution and `nonlinear = false`, the
//! material model of IRON.
//!
//! For a view direction `wi` (to the camera), a light direction `wo` (to the light; unit
//! vectors pointing away from the surface, Mitsuba's naming) and the unit normal `n`, with `h =
//! normalize(wi + wo)`, `a = max(alpha, 1e-4)` and `η = intIOR / extIOR`, the value returned is
//! **BSDF · cos θ_o** (`cos θ_o = n·wo`), the quantity Mitsuba's `eval` returns:
//!
//! - specular: `ks · F(wi·h; η) · D(h) · G1(wi) G1(wo) / (4 cos θ_i)`
//! - diffuse:  `kd / (1 - Fdr(a)) · (1/π) · cos θ_o · T(cos θ_i, a) · T(cos θ_o, a) / η²`
//!
//! with `D`, `G1` of GGX ([`super::ggx`]), `F` the dielectric Fresnel reflectance
//! ([`super::fresnel`]), `T` the external rough transmittance and `Fdr` the internal diffuse
//! reflectance ([`super::transmittance`]). Radiance towards the camera from a point light of
//! intensity `L` at distance `d` is `value · L / d²`. Both lobes are reciprocal:
//! `value(wi, wo) / cos θ_o = value(wo, wi) / cos θ_i`.

use std::sync::{Arc, OnceLock};

use super::fresnel::{fresnel_dielectric, fresnel_normal_incidence};
use super::transmittance::TransmittanceTables;
use super::{BrdfFloat, IRON_EXT_IOR, IRON_INT_IOR, MIN_ALPHA, Material, dot};

/// The two lobes of a BRDF evaluation, each already multiplied by its albedo and by
/// `cos θ_o` (linear RGB; see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lobes<F> {
    /// Diffuse (subsurface) lobe, `kd ·` [`LobeFactors::diffuse`].
    pub diffuse: [F; 3],
    /// Specular (interface reflection) lobe, `ks ·` [`LobeFactors::specular`].
    pub specular: [F; 3],
}

impl<F: BrdfFloat> Lobes<F> {
    /// Both lobes zero.
    pub fn zero() -> Self {
        Self {
            diffuse: [F::zero(); 3],
            specular: [F::zero(); 3],
        }
    }

    /// `diffuse + specular`.
    pub fn total(&self) -> [F; 3] {
        std::array::from_fn(|k| self.diffuse[k] + self.specular[k])
    }
}

/// The albedo-independent factors of an evaluation: `value = kd · diffuse + ks · specular`
/// (per channel), both including `cos θ_o`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LobeFactors<F> {
    /// Diffuse factor `T(cos θ_i) T(cos θ_o) cos θ_o / (π η² (1 - Fdr))`.
    pub diffuse: F,
    /// Specular factor `F D G / (4 cos θ_i)`.
    pub specular: F,
}

impl<F: BrdfFloat> LobeFactors<F> {
    /// Applies the albedos.
    pub fn apply(&self, kd: [F; 3], ks: [F; 3]) -> Lobes<F> {
        Lobes {
            diffuse: std::array::from_fn(|k| kd[k] * self.diffuse),
            specular: std::array::from_fn(|k| ks[k] * self.specular),
        }
    }

    fn nan() -> Self {
        Self {
            diffuse: F::nan(),
            specular: F::nan(),
        }
    }
}

/// Mitsuba 0.6 `roughplastic` (GGX, linear diffuse) for one pair of indices of refraction,
/// holding the shared, cached transmittance tables. Cheap to clone.
#[derive(Clone, Debug)]
pub struct RoughPlastic {
    eta: f64,
    inv_eta2: f64,
    f0: f64,
    tables: Arc<TransmittanceTables>,
}

impl RoughPlastic {
    /// IRON's configuration: intIOR 1.49, extIOR 1.000277 (η ≈ 1.48959, F(normal) ≈ 0.03867).
    /// The first call in a process builds the tables (see [`TransmittanceTables::for_eta`]).
    pub fn iron() -> Self {
        static IRON: OnceLock<RoughPlastic> = OnceLock::new();
        IRON.get_or_init(|| {
            Self::new(IRON_INT_IOR, IRON_EXT_IOR).expect("IRON's indices of refraction are valid")
        })
        .clone()
    }

    /// Any pair of indices of refraction (`eta = int_ior / ext_ior`); tables are cached per eta.
    /// Errors when an index is not finite and positive.
    pub fn new(int_ior: f64, ext_ior: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(
            int_ior.is_finite() && ext_ior.is_finite() && int_ior > 0.0 && ext_ior > 0.0,
            "indices of refraction must be finite and positive, got int {int_ior}, ext {ext_ior}"
        );
        let eta = int_ior / ext_ior;
        let tables = TransmittanceTables::for_eta(eta)?;
        Ok(Self {
            eta,
            inv_eta2: 1.0 / (eta * eta),
            f0: fresnel_normal_incidence(eta),
            tables,
        })
    }

    /// Relative index of refraction `int_ior / ext_ior`.
    pub fn eta(&self) -> f64 {
        self.eta
    }

    /// Fresnel reflectance at normal incidence, `((η-1)/(η+1))²` (0.03867 for IRON).
    pub fn f0(&self) -> f64 {
        self.f0
    }

    /// The transmittance tables used for the diffuse lobe.
    pub fn tables(&self) -> &TransmittanceTables {
        &self.tables
    }

    /// The diffuse normalization `1 / (π η² (1 - Fdr(a)))` at roughness `a` (clamped like the
    /// BRDF), so that `diffuse factor = norm · T(cos θ_i) T(cos θ_o) cos θ_o`.
    pub fn diffuse_normalization(&self, alpha: f64) -> f64 {
        let a = alpha.max(MIN_ALPHA);
        self.inv_eta2 / (std::f64::consts::PI * self.tables.internal_diffuse(a))
    }

    /// Albedo-independent factors for any pair of directions (see [`Self::eval`]).
    pub fn factors<F: BrdfFloat, V: Into<[F; 3]>>(
        &self,
        n: V,
        wi: V,
        wo: V,
        alpha: F,
    ) -> LobeFactors<F> {
        let (n, wi, wo) = (n.into(), wi.into(), wo.into());
        let cos_i = dot(n, wi);
        let cos_o = dot(n, wo);
        if cos_i.is_nan() || cos_o.is_nan() || alpha.is_nan() {
            return LobeFactors::nan();
        }
        if cos_i <= F::zero() || cos_o <= F::zero() {
            return LobeFactors {
                diffuse: F::zero(),
                specular: F::zero(),
            };
        }
        let a = alpha.max(F::of(MIN_ALPHA));
        let one = F::one();
        // Half vector. wi + wo cannot vanish when both are above the surface.
        let hs = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
        let hl = dot(hs, hs).sqrt();
        let h = [hs[0] / hl, hs[1] / hl, hs[2] / hl];
        let cos_h = dot(n, h);
        let i_h = dot(wi, h);
        let o_h = dot(wo, h);
        // sin² from cross products: accurate for nearly parallel vectors (small alpha, f32).
        let sin2_h = cross_norm2(n, h);
        let d = if cos_h <= F::zero() {
            F::zero()
        } else {
            let a2 = a * a;
            let s = cos_h * cos_h * a2 + sin2_h;
            a2 / (F::PI() * s * s)
        };
        let g1 = |c: F, vm: F, s2: F| {
            if vm * c <= F::zero() {
                F::zero()
            } else {
                F::of(2.0) / (one + (one + a * a * s2 / (c * c)).sqrt())
            }
        };
        let g = g1(cos_i, i_h, cross_norm2(n, wi)) * g1(cos_o, o_h, cross_norm2(n, wo));
        let fr = fresnel_dielectric(i_h, F::of(self.eta)).0;
        let specular = fr * d * g / (F::of(4.0) * cos_i);
        let a64 = a.to64();
        let t_i = self.tables.external(cos_i.to64(), a64);
        let t_o = self.tables.external(cos_o.to64(), a64);
        let diffuse = F::of(self.diffuse_normalization(a64) * t_i * t_o) * cos_o;
        LobeFactors { diffuse, specular }
    }

    /// Mitsuba 0.6 `roughplastic` for any pair of directions: **BSDF · cos θ_o** with
    /// `cos θ_o = n·wo`, split into lobes (Mitsuba's `eval(wi, wo)`).
    ///
    /// `n`: unit normal; `wi`: unit direction **to the camera**; `wo`: unit direction **to the
    /// light** (the cosine factor is the light's, so radiance = value · L / d²); `kd`, `ks`:
    /// linear diffuse and specular albedos; `alpha`: GGX roughness (clamped to ≥ 1e-4).
    /// Vectors are `[F; 3]` or anything convertible (e.g. `glam::DVec3`). Zero when either
    /// direction is at or below the surface (`n·wi ≤ 0` or `n·wo ≤ 0`); NaN when a cosine or
    /// `alpha` is NaN (the specular lobe is also NaN for `alpha = ∞`). Inputs are not renormalized.
    /// The BSDF itself is symmetric, so swapping `wi` and `wo` only changes the cosine factor.
    pub fn eval<F: BrdfFloat, V: Into<[F; 3]>>(
        &self,
        n: V,
        wi: V,
        wo: V,
        kd: [F; 3],
        ks: [F; 3],
        alpha: F,
    ) -> Lobes<F> {
        self.factors(n, wi, wo, alpha).apply(kd, ks)
    }

    /// [`Self::eval`] for a [`Material`] (f64).
    pub fn eval_material<V: Into<[f64; 3]>>(&self, n: V, wi: V, wo: V, m: &Material) -> Lobes<f64> {
        self.eval(n, wi, wo, m.diffuse, m.specular, m.roughness)
    }

    /// Albedo-independent factors of the collocated case (see [`Self::eval_collocated`]).
    pub fn factors_collocated<F: BrdfFloat>(&self, cos: F, alpha: F) -> LobeFactors<F> {
        if cos.is_nan() || alpha.is_nan() {
            return LobeFactors::nan();
        }
        let one = F::one();
        let c = cos.max(F::of(1e-5)).min(F::of(0.99999));
        let a = alpha.max(F::of(MIN_ALPHA));
        let c2 = c * c;
        let a2 = a * a;
        let q = c2 + (one - c2) / a2;
        let d = one / (F::PI() * a2 * q * q);
        let tan2 = (one - c2) / c2;
        let g1 = F::of(2.0) / (one + (one + a2 * tan2).sqrt());
        let specular = F::of(self.f0) * d * g1 * g1 / (F::of(4.0) * c);
        let a64 = a.to64();
        let t = self.tables.external(c.to64(), a64);
        let diffuse = F::of(self.diffuse_normalization(a64) * t * t) * c;
        LobeFactors { diffuse, specular }
    }

    /// Fast path for a collocated light (`wi = wo = v`, IRON's flash), exactly docs/method.md §4,
    /// BSDF · cos as [`Self::eval`]: with `cos = n·v`, `c = clamp(cos, 1e-5, 0.99999)`,
    /// `a = max(alpha, 1e-4)`: specular `ks F(1) D G1² / (4c)`, diffuse
    /// `kd / (1 - Fdr(a)) / π · c · T(c, a)² / η²`. As in IRON there is no below-surface test:
    /// `cos ≤ 1e-5` is clamped to 1e-5. Equals [`Self::eval`] with `wi = wo` for `cos` inside the
    /// clamping range. NaN `cos` or `alpha` give NaN.
    pub fn eval_collocated<F: BrdfFloat>(
        &self,
        cos: F,
        kd: [F; 3],
        ks: [F; 3],
        alpha: F,
    ) -> Lobes<F> {
        self.factors_collocated(cos, alpha).apply(kd, ks)
    }
}

/// `|a × b|²`.
#[inline]
fn cross_norm2<F: BrdfFloat>(a: [F; 3], b: [F; 3]) -> F {
    let x = a[1] * b[2] - a[2] * b[1];
    let y = a[2] * b[0] - a[0] * b[2];
    let z = a[0] * b[1] - a[1] * b[0];
    x * x + y * y + z * z
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::brdf::ggx::ggx_d;

    #[test]
    fn inlined_d_matches_ggx_d() {
        let rp = RoughPlastic::iron();
        // At wi = wo = n the specular factor is F0 D(1) / 4 with G = 1.
        let n = [0.0f64, 0.0, 1.0];
        let f = rp.factors(n, n, n, 0.3);
        assert!((f.specular - rp.f0() * ggx_d(1.0, 0.3) / 4.0).abs() < 1e-12 * f.specular);
    }

    #[test]
    fn below_surface_and_nan() {
        let rp = RoughPlastic::iron();
        let n = [0.0f64, 0.0, 1.0];
        let up = [0.0, 0.6, 0.8];
        let down = [0.0, 0.6, -0.8];
        assert_eq!(rp.eval(n, up, down, [1.0; 3], [1.0; 3], 0.3), Lobes::zero());
        assert_eq!(rp.eval(n, down, up, [1.0; 3], [1.0; 3], 0.3), Lobes::zero());
        assert!(rp.eval(n, up, up, [1.0; 3], [1.0; 3], f64::NAN).total()[0].is_nan());
        assert!(
            rp.eval(n, [f64::NAN; 3], up, [1.0; 3], [1.0; 3], 0.3)
                .total()[0]
                .is_nan()
        );
        assert!(
            rp.eval_collocated(f64::NAN, [1.0; 3], [1.0; 3], 0.3)
                .total()[0]
                .is_nan()
        );
        // alpha = 0 and negative alpha are clamped, not NaN.
        assert!(rp.eval(n, up, up, [1.0; 3], [1.0; 3], 0.0).total()[0].is_finite());
        assert!(
            rp.eval_collocated(-0.5, [1.0f64; 3], [1.0; 3], -1.0)
                .total()[0]
                .is_finite()
        );
        assert!(RoughPlastic::new(f64::NAN, 1.0).is_err());
    }

    #[test]
    fn accepts_glam_vectors_and_materials() {
        use glam::DVec3;
        let rp = RoughPlastic::iron();
        let (n, wi, wo) = (
            DVec3::Z,
            DVec3::new(0.3, 0.1, 0.9).normalize(),
            DVec3::new(-0.5, 0.2, 0.7).normalize(),
        );
        let m = Material::default();
        let a = rp.eval(n, wi, wo, m.diffuse, m.specular, m.roughness);
        let b = rp.eval_material(n.to_array(), wi.to_array(), wo.to_array(), &m);
        assert_eq!(a, b);
        assert!(a.total()[0] > 0.0);
    }
}
