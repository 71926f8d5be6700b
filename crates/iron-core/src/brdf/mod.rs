//! Mitsuba 0.6 `roughplastic` (GGX) as IRON uses it, and the rough-dielectric transmittance
//! tables it needs.
//!
//! Conventions of this module (and of everything under it):
//! - Directions are **unit vectors pointing away from the surface** (towards the camera, towards
//!   the light); `n` is the unit shading normal. They are not renormalized.
//! - Albedos (`diffuse`, `specular`) are **linear** RGB; `roughness` is the GGX `alpha` (not
//!   squared).
//! - BRDF evaluations return **BSDF · cos θ_o** (θ_o the angle between `n` and the light
//!   direction), which is what Mitsuba's `BSDF::eval` returns: radiance towards the camera is
//!   `value · L / d²` for a point light of intensity `L` at distance `d`.
//! - Scalar code is generic over [`BrdfFloat`] (`f32` and `f64`); the transmittance tables are
//!   built and stored in `f64`.
//!
//! Modules: [`fresnel`] (dielectric Fresnel, refraction), [`ggx`] (the microfacet distribution),
//! [`interp`] (C¹ Catmull-Rom interpolation with analytic gradients), [`transmittance`]
//! (Mitsuba 0.6 `RoughTransmittance` tables computed by quadrature, cached per eta) and
//! [`roughplastic`] (the BRDF itself).

pub mod fresnel;
pub mod ggx;
pub mod interp;
pub mod roughplastic;
pub mod transmittance;

pub use roughplastic::{LobeFactors, Lobes, RoughPlastic};
pub use transmittance::TransmittanceTables;

/// Interior index of refraction of IRON's material (Mitsuba's `intIOR`, polypropylene).
pub const IRON_INT_IOR: f64 = 1.49;
/// Exterior index of refraction of IRON's material (Mitsuba's `extIOR`, air).
pub const IRON_EXT_IOR: f64 = 1.000277;
/// Relative index of refraction `IRON_INT_IOR / IRON_EXT_IOR` ≈ 1.48959.
pub const IRON_ETA: f64 = IRON_INT_IOR / IRON_EXT_IOR;
/// Mitsuba 0.6's lower bound on the GGX alpha (`MicrofacetDistribution` clamps to it).
pub const MIN_ALPHA: f64 = 1e-4;

/// Floating-point type the scalar BRDF code is generic over (`f32` and `f64`).
pub trait BrdfFloat: num_traits::Float + num_traits::FloatConst + Send + Sync + 'static {
    /// Converts an `f64` constant (rounding to nearest for `f32`).
    fn of(x: f64) -> Self;
    /// Converts to `f64` (exact).
    fn to64(self) -> f64;
}

impl BrdfFloat for f32 {
    #[inline]
    fn of(x: f64) -> Self {
        x as Self
    }
    #[inline]
    fn to64(self) -> f64 {
        self as f64
    }
}

impl BrdfFloat for f64 {
    #[inline]
    fn of(x: f64) -> Self {
        x
    }
    #[inline]
    fn to64(self) -> f64 {
        self
    }
}

/// Dot product of two 3-vectors.
#[inline]
pub(crate) fn dot<F: BrdfFloat>(a: [F; 3], b: [F; 3]) -> F {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Surface material of IRON's model at one point.
///
/// `diffuse` is the linear diffuse albedo in the Mitsuba 0.6 / IRON convention, `specular` the
/// linear specular albedo (grey unless metal mode), `roughness` the GGX alpha (not squared).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Material {
    pub diffuse: [f64; 3],
    pub specular: [f64; 3],
    pub roughness: f64,
}

impl Default for Material {
    fn default() -> Self {
        Self {
            diffuse: [0.5; 3],
            specular: [1.0; 3],
            roughness: 0.3,
        }
    }
}
