//! Ray samplers of the NeuS volume renderer (docs/method.md §3), on the host in `f64`.
//!
//! Sample depths never carry a gradient (positions along a ray are constants of the rendering
//! integral; the gradient flows through the field values at those positions), so everything here
//! works on plain slices, one ray at a time: ray–sphere bounds, stratified samples inside the unit
//! sphere, NeRF++ inverse-depth samples outside it, and the NeuS hierarchical up-sampler
//! (inverse-CDF sampling of the weights of a fixed-`inv_s` NeuS opacity), plus the sorted merge of
//! old and new samples.
//!
//! Depths `t` are distances along a unit direction, in scene units (the scene is normalized so that
//! the object lies inside the unit sphere).

use anyhow::{Result, bail, ensure};
use iron_core::DVec3;
use rand::{Rng, RngCore};

/// Smallest inverse-depth fraction of the background samples: they reach `far / 1e-3`.
pub const INVERSE_DEPTH_MIN: f64 = 1e-3;

/// Near and far distances of the segment of a ray that NeuS samples inside the unit sphere.
///
/// With `m = -o·d` the distance to the point of the ray closest to the origin, NeuS (and IRON)
/// sample `[m - 1, m + 1]` whether or not the ray meets the sphere: for a hitting ray this segment
/// contains the chord; for a ray that misses, every point of it lies outside the sphere, so the
/// renderer gives all its samples to the background field and the foreground weight is 0.
///
/// `dir` must be of unit length. `near` is clamped to at least `near_min > 0` (a camera inside
/// the sphere, or a ray pointing away from it); `far` to at least `near + near_min`, so that the
/// segment is never empty or reversed.
pub fn sphere_near_far(origin: DVec3, dir: DVec3, near_min: f64) -> (f64, f64) {
    let m = -origin.dot(dir);
    let near = (m - 1.0).max(near_min);
    let far = (m + 1.0).max(near + near_min);
    (near, far)
}

/// `n` stratified depths in `[near, far]`: one per bin of width `(far - near) / n`, at the bin's
/// midpoint when `rng` is `None` (evaluation), uniformly jittered inside the bin otherwise
/// (training). Returned in increasing order.
pub fn stratified(near: f64, far: f64, n: usize, rng: Option<&mut dyn RngCore>) -> Vec<f64> {
    let step = (far - near) / n as f64;
    match rng {
        None => (0..n).map(|k| near + (k as f64 + 0.5) * step).collect(),
        Some(rng) => (0..n)
            .map(|k| near + (k as f64 + rng.random::<f64>()) * step)
            .collect(),
    }
}

/// `n` background depths beyond `far`, uniform in inverse depth (NeRF++): the fraction
/// `s = far / t` is stratified over `[INVERSE_DEPTH_MIN, 1]` (bin midpoints when `rng` is `None`,
/// jittered in the bins otherwise), so `t` runs from just beyond `far` to `far / 1e-3`.
/// Returned in increasing order.
pub fn inverse_depth(far: f64, n: usize, rng: Option<&mut dyn RngCore>) -> Vec<f64> {
    let width = (1.0 - INVERSE_DEPTH_MIN) / n as f64;
    let to_t = |k: usize, u: f64| far / (1.0 - (k as f64 + u) * width);
    match rng {
        None => (0..n).map(|k| to_t(k, 0.5)).collect(),
        Some(rng) => (0..n).map(|k| to_t(k, rng.random::<f64>())).collect(),
    }
}

/// The logistic function.
#[inline]
pub fn logistic(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Weights of the `n - 1` sections between consecutive samples of one ray under the NeuS
/// opacity with a fixed `inv_s`, as NeuS's up-sampler defines them.
///
/// `t` (sorted) and `sdf` are the depths and SDF values of the samples, `origin`/`dir` the ray
/// (unit `dir`). The slope of the SDF along the ray in section `k` is estimated from the two SDF
/// values, replaced by the smaller of it and the previous section's slope (0 before the first),
/// clamped to `[-1e3, 0]`, and zeroed unless one end of the section lies inside the unit sphere.
/// With `S_mid` the mean of the two SDF values and `δ` the section length,
/// `S_prev/next = S_mid ∓ slope·δ/2`, `α = (σ(s S_prev) - σ(s S_next) + 1e-5) / (σ(s S_prev) +
/// 1e-5)`, and the weight is `α` times the transmittance `Π (1 - α_j + 1e-7)` of the sections
/// before.
pub fn neus_section_weights(
    t: &[f64],
    sdf: &[f64],
    origin: DVec3,
    dir: DVec3,
    inv_s: f64,
) -> Result<Vec<f64>> {
    ensure!(
        t.len() == sdf.len(),
        "{} depths but {} SDF values",
        t.len(),
        sdf.len()
    );
    if t.len() < 2 {
        return Ok(Vec::new());
    }
    let inside = |tk: f64| (origin + dir * tk).length() < 1.0;
    let mut weights = Vec::with_capacity(t.len() - 1);
    let mut transmittance = 1.0;
    let mut prev_slope = 0.0;
    for k in 0..t.len() - 1 {
        let delta = t[k + 1] - t[k];
        let slope = (sdf[k + 1] - sdf[k]) / (delta + 1e-5);
        let mut est = slope.min(prev_slope).clamp(-1e3, 0.0);
        prev_slope = slope;
        if !(inside(t[k]) || inside(t[k + 1])) {
            est = 0.0;
        }
        let mid = 0.5 * (sdf[k] + sdf[k + 1]);
        let cdf_prev = logistic((mid - est * delta * 0.5) * inv_s);
        let cdf_next = logistic((mid + est * delta * 0.5) * inv_s);
        let alpha = (cdf_prev - cdf_next + 1e-5) / (cdf_prev + 1e-5);
        weights.push(alpha * transmittance);
        transmittance *= 1.0 - alpha + 1e-7;
    }
    Ok(weights)
}

/// `n` depths drawn from the piecewise-constant density given by `weights` over the sections
/// between consecutive `bins` (inverse-CDF sampling, as NeRF's `sample_pdf`).
///
/// `weights` has one entry per section (`bins.len() - 1`); 1e-5 is added to each so that an
/// all-zero row still yields a valid (uniform) density. With `rng` `None` the quantiles are the
/// deterministic `(k + 0.5) / n`, otherwise uniform random numbers. Returned in increasing order.
pub fn sample_pdf(
    bins: &[f64],
    weights: &[f64],
    n: usize,
    rng: Option<&mut dyn RngCore>,
) -> Result<Vec<f64>> {
    if bins.len() < 2 {
        bail!("sample_pdf needs at least 2 bin edges, got {}", bins.len());
    }
    ensure!(
        weights.len() + 1 == bins.len(),
        "sample_pdf: {} weights for {} bin edges",
        weights.len(),
        bins.len()
    );
    if let Some(w) = weights.iter().find(|w| !w.is_finite() || **w < 0.0) {
        bail!("sample_pdf: invalid weight {w}");
    }
    let total: f64 = weights.iter().map(|w| w + 1e-5).sum();
    let mut cdf = Vec::with_capacity(bins.len());
    cdf.push(0.0);
    let mut acc = 0.0;
    for w in weights {
        acc += (w + 1e-5) / total;
        cdf.push(acc);
    }
    let mut u: Vec<f64> = match rng {
        None => (0..n).map(|k| (k as f64 + 0.5) / n as f64).collect(),
        Some(rng) => (0..n).map(|_| rng.random::<f64>()).collect(),
    };
    u.sort_by(f64::total_cmp);
    let last = cdf.len() - 1;
    Ok(u.into_iter()
        .map(|u| {
            // First edge whose CDF exceeds u (searchsorted, right side).
            let idx = cdf.partition_point(|&c| c <= u);
            let below = idx.saturating_sub(1);
            let above = idx.min(last);
            let mut denom = cdf[above] - cdf[below];
            if denom < 1e-5 {
                denom = 1.0;
            }
            let f = (u - cdf[below]) / denom;
            bins[below] + f * (bins[above] - bins[below])
        })
        .collect())
}

/// Merges two sorted lists of depths with one value each (e.g. SDF values) into one sorted list,
/// keeping each value with its depth. Ties keep `a`'s sample first.
pub fn merge_sorted(t_a: &[f64], v_a: &[f64], t_b: &[f64], v_b: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = t_a.len() + t_b.len();
    let (mut t, mut v) = (Vec::with_capacity(n), Vec::with_capacity(n));
    let (mut i, mut j) = (0, 0);
    while i < t_a.len() || j < t_b.len() {
        if j == t_b.len() || (i < t_a.len() && t_a[i] <= t_b[j]) {
            t.push(t_a[i]);
            v.push(v_a[i]);
            i += 1;
        } else {
            t.push(t_b[j]);
            v.push(v_b[j]);
            j += 1;
        }
    }
    (t, v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    #[test]
    fn near_far_is_centred_on_the_closest_point() {
        let (n, f) = sphere_near_far(DVec3::new(0.0, 0.3, -3.0), DVec3::Z, 1e-3);
        assert!((n - 2.0).abs() < 1e-12 && (f - 4.0).abs() < 1e-12);
        // Camera inside the sphere: near clamped, segment still forward.
        let (n, f) = sphere_near_far(DVec3::ZERO, DVec3::X, 0.05);
        assert!((n - 0.05).abs() < 1e-12 && (f - 1.0).abs() < 1e-12);
        // Ray pointing away: a tiny forward segment, not a reversed one.
        let (n, f) = sphere_near_far(DVec3::new(0.0, 0.0, -3.0), -DVec3::Z, 1e-3);
        assert!(n > 0.0 && f > n);
    }

    #[test]
    fn stratified_and_inverse_depth_are_sorted_and_in_range() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for jitter in [false, true] {
            let r: Option<&mut dyn RngCore> = if jitter { Some(&mut rng) } else { None };
            let t = stratified(2.0, 4.0, 64, r);
            assert_eq!(t.len(), 64);
            assert!(t.windows(2).all(|w| w[0] <= w[1]));
            assert!(t[0] >= 2.0 && t[63] <= 4.0);
            let r: Option<&mut dyn RngCore> = if jitter { Some(&mut rng) } else { None };
            let o = inverse_depth(4.0, 32, r);
            assert!(o.windows(2).all(|w| w[0] <= w[1]));
            assert!(o[0] > 4.0 && o[31] <= 4.0 / INVERSE_DEPTH_MIN * (1.0 + 1e-9));
        }
        let t = stratified(2.0, 4.0, 4, None);
        assert_eq!(t, vec![2.25, 2.75, 3.25, 3.75]);
    }

    #[test]
    fn sample_pdf_follows_the_weights() {
        let bins = [0.0, 1.0, 2.0, 3.0];
        let s = sample_pdf(&bins, &[0.0, 1.0, 0.0], 100, None).unwrap();
        let inside = s.iter().filter(|t| (1.0..=2.0).contains(*t)).count();
        assert!(inside >= 99, "{inside}");
        assert!(s.windows(2).all(|w| w[0] <= w[1]));
        assert!(sample_pdf(&bins, &[0.0, 1.0], 4, None).is_err());
        assert!(sample_pdf(&bins, &[0.0, f64::NAN, 1.0], 4, None).is_err());
    }

    #[test]
    fn section_weights_peak_at_the_zero_crossing() {
        // Head-on ray into a sphere of radius 0.5 from z = -3: S(t) = |t - 3| - 0.5, surface at
        // t = 2.5, samples every 0.1 from 2.05.
        let (o, d) = (DVec3::new(0.0, 0.0, -3.0), DVec3::Z);
        let t: Vec<f64> = (0..20).map(|k| 2.05 + 0.1 * k as f64).collect();
        let sdf: Vec<f64> = t.iter().map(|t| (t - 3.0).abs() - 0.5).collect();
        let w = neus_section_weights(&t, &sdf, o, d, 64.0).unwrap();
        assert_eq!(w.len(), 19);
        let best = (0..19).max_by(|&a, &b| w[a].total_cmp(&w[b])).unwrap();
        assert!(t[best] < 2.5 && t[best + 1] > 2.5, "peak in section {best}");
        assert!(w[best] > 0.9 && w.iter().sum::<f64>() < 1.0 + 1e-6);
        // Outside the unit sphere the slope is ignored: a ray that misses gets only the floor.
        let o = DVec3::new(0.0, 1.5, -3.0);
        let w = neus_section_weights(&t, &[1.0; 20], o, d, 64.0).unwrap();
        assert!(w.iter().all(|&w| w < 2e-5));
        assert!(neus_section_weights(&t, &sdf[1..], o, d, 64.0).is_err());
    }

    #[test]
    fn merge_keeps_values_with_depths() {
        let (t, v) = merge_sorted(
            &[0.0, 2.0, 4.0],
            &[0.0, 20.0, 40.0],
            &[1.0, 3.0],
            &[10.0, 30.0],
        );
        assert_eq!(t, vec![0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(v, vec![0.0, 10.0, 20.0, 30.0, 40.0]);
    }
}
