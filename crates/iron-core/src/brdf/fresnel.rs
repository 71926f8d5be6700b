//! Unpolarized Fresnel reflectance of a smooth dielectric interface, and refraction.

use super::BrdfFloat;

/// Fresnel reflectance of a dielectric interface and the cosine of the refracted ray.
///
/// `cos_i` is the cosine between the incident direction (pointing away from the interface) and
/// the interface normal; `eta` the relative index of refraction, interior over exterior, where
/// the normal points to the exterior. A negative `cos_i` means the light arrives from the
/// interior (the relative index used is then `1 / eta`).
///
/// Returns `(R, cos_t)`: the unpolarized reflectance `R` ∈ [0, 1] (average of the s and p
/// intensities) and `cos_t` ≥ 0, the cosine of the refracted direction with the (flipped) normal;
/// under total internal reflection `R = 1` and `cos_t = 0`. `eta == 1` gives `(0, |cos_i|)`.
/// NaN inputs give NaN.
#[inline]
pub fn fresnel_dielectric<F: BrdfFloat>(cos_i: F, eta: F) -> (F, F) {
    let one = F::one();
    if cos_i.is_nan() || eta.is_nan() {
        return (F::nan(), F::nan());
    }
    let (ci, eta) = if cos_i < F::zero() {
        (-cos_i, one / eta)
    } else {
        (cos_i, eta)
    };
    if eta == one {
        return (F::zero(), ci);
    }
    let ci = ci.min(one);
    let sin2_t = (one - ci * ci) / (eta * eta);
    if sin2_t >= one {
        return (one, F::zero());
    }
    let ct = (one - sin2_t).sqrt();
    let rs = (ci - eta * ct) / (ci + eta * ct);
    let rp = (eta * ci - ct) / (eta * ci + ct);
    (F::of(0.5) * (rs * rs + rp * rp), ct)
}

/// Fresnel reflectance at normal incidence, `((eta - 1) / (eta + 1))²`.
#[inline]
pub fn fresnel_normal_incidence<F: BrdfFloat>(eta: F) -> F {
    let r = (eta - F::one()) / (eta + F::one());
    r * r
}

/// Refracts the unit direction `wi` (pointing away from the interface, on the side `m` points
/// to, `wi·m = cos_i > 0`) through the interface with normal `m` and relative index `eta`
/// (far side over near side); `cos_t` must be the value returned by [`fresnel_dielectric`].
/// The result is a unit vector on the far side (`result·m = -cos_t`).
#[inline]
pub fn refract<F: BrdfFloat>(wi: [F; 3], m: [F; 3], cos_i: F, cos_t: F, eta: F) -> [F; 3] {
    let r = F::one() / eta;
    let k = r * cos_i - cos_t;
    [
        -r * wi[0] + k * m[0],
        -r * wi[1] + k * m[1],
        -r * wi[2] + k * m[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_incidence_and_grazing() {
        let eta = 1.49 / 1.000277;
        let (r, ct) = fresnel_dielectric(1.0f64, eta);
        assert!((r - fresnel_normal_incidence(eta)).abs() < 1e-15);
        assert!((ct - 1.0).abs() < 1e-15);
        assert!((fresnel_normal_incidence(eta) - 0.038_672_806_272_855_74).abs() < 1e-15);
        assert_eq!(fresnel_dielectric(0.0f64, eta).0, 1.0);
        // Total internal reflection from inside beyond the critical angle.
        let crit = (1.0 - 1.0 / (eta * eta)).sqrt();
        assert_eq!(fresnel_dielectric(-(crit - 1e-3), eta), (1.0, 0.0));
        assert!(fresnel_dielectric(-(crit + 1e-3), eta).0 < 1.0);
        assert!(fresnel_dielectric(f64::NAN, eta).0.is_nan());
    }

    #[test]
    fn reciprocal_across_interface() {
        // R is the same for the incident and the refracted ray (Stokes relations).
        let eta = 1.5f64;
        for k in 1..20 {
            let ci = k as f64 / 20.0;
            let (r, ct) = fresnel_dielectric(ci, eta);
            let (r2, ci2) = fresnel_dielectric(-ct, eta);
            assert!((r - r2).abs() < 1e-13, "{r} {r2}");
            assert!((ci2 - ci).abs() < 1e-13);
        }
    }

    #[test]
    fn refraction_obeys_snell() {
        let eta = 1.5f64;
        let wi = [0.6f64, 0.0, 0.8];
        let (_, ct) = fresnel_dielectric(0.8, eta);
        let t = refract(wi, [0.0, 0.0, 1.0], 0.8, ct, eta);
        let len = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-14);
        assert!((t[2] + ct).abs() < 1e-14);
        assert!((0.6 - eta * -t[0]).abs() < 1e-14); // sin_i = eta sin_t, on the other side
    }
}
