//! Stage-2 edge-aware sampling (docs/method.md §4, steps 1–4) on an analytic sphere: Sobel
//! candidates, the surface walk to the silhouette, edge pixels and their inside/outside rays, the
//! symmetric disk-area weight, and the derivative of a blended edge pixel with respect to the
//! sphere radius against finite differences of a supersampled render of the pixel disk.

use anyhow::Result;
use candle_core::{DType, Device};
use iron_core::camera::{Camera, Ray};
use iron_core::{DVec2, DVec3};
use iron_neural::config::RunConfig;
use iron_neural::renderers::edges::{
    EdgeConfig, EdgeSamples, PixelWindow, blend, disk_coverage, disk_coverage_derivative,
    edge_candidates, sample_edges, sobel_magnitude,
};
use iron_neural::renderers::surface::{SphereField, intersect};

const R: f64 = 0.3;

fn camera() -> Camera {
    Camera::look_at(
        DVec3::new(0.3, -2.4, 0.5),
        DVec3::ZERO,
        DVec3::Z,
        30.0,
        512,
        512,
    )
}

/// Whether the ray through image point `u` hits the sphere of radius `r` at the origin.
fn hits_sphere(cam: &Camera, u: DVec2, r: f64) -> bool {
    let ray: Ray = cam.ray(u.x, u.y);
    let m = -ray.origin.dot(ray.dir);
    m > 0.0 && ray.origin.length_squared() - m * m < r * r
}

/// A 32x32 window straddling the silhouette where its outward image normal points at `angle`
/// (radians, image axes) from the projected centre.
fn window_at(cam: &Camera, angle: f64) -> PixelWindow {
    let (c, _) = cam.project(DVec3::ZERO).unwrap();
    let dir = DVec2::new(angle.cos(), angle.sin());
    // Find the silhouette along `dir` by bisection on the hit predicate.
    let (mut lo, mut hi) = (0.0, 400.0);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if hits_sphere(cam, c + mid * dir, R) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let p = c + lo * dir;
    PixelWindow {
        x0: (p.x - 16.0).round() as u32,
        y0: (p.y - 16.0).round() as u32,
        width: 32,
        height: 32,
    }
}

fn run_edges(field: &SphereField, cfg: &EdgeConfig, window: &PixelWindow) -> Result<EdgeSamples> {
    let cam = camera();
    let hits = intersect(
        field,
        &window.rays(&cam),
        &RunConfig::paper().stage2.intersect,
    )?;
    sample_edges(field, field, &cam, window, &hits, cfg)
}

#[test]
fn sobel_and_candidates() -> Result<()> {
    // A ramp of slope 0.3 per pixel along x: |g| = 0.3 inside (kernel / 8), half at the
    // replicate-padded left and right columns.
    let (w, h) = (6, 5);
    let ramp: Vec<f64> = (0..w * h).map(|k| 0.3 * (k % w) as f64).collect();
    let m = sobel_magnitude(&ramp, w, h)?;
    assert!((m[2 * w + 2] - (0.09f64 + 1e-6).sqrt()).abs() < 1e-12);
    assert!((m[2 * w] - (0.0225f64 + 1e-6).sqrt()).abs() < 1e-12);
    // Constant image: √1e-6 everywhere.
    let flat = sobel_magnitude(&[2.0; 30], w, h)?;
    assert!(flat.iter().all(|v| (v - 1e-3).abs() < 1e-15));
    // A depth step: candidates are the hit pixels next to it only.
    let depth: Vec<f64> = (0..w * h)
        .map(|k| if k % w < 3 { 2.0 } else { 0.0 })
        .collect();
    let hit: Vec<bool> = depth.iter().map(|&d| d > 0.0).collect();
    let cand = edge_candidates(&depth, &hit, w, h, 1e-2)?;
    assert!(!cand.is_empty() && cand.iter().all(|&k| k % w == 2));
    assert_eq!(cand.len(), h);
    assert!(sobel_magnitude(&[0.0; 3], 2, 2).is_err());
    Ok(())
}

#[test]
fn disk_coverage_is_the_area_fraction() {
    let r = 0.707;
    // Numeric area of the disk part with s < d: ∫ 2√(r² − s²) ds, midpoint rule.
    let numeric = |d: f64| {
        let n = 200_000;
        let (a, b) = (-r, d.clamp(-r, r));
        let hs = (b - a) / n as f64;
        (0..n)
            .map(|k| {
                let s = a + (k as f64 + 0.5) * hs;
                2.0 * (r * r - s * s).max(0.0).sqrt() * hs
            })
            .sum::<f64>()
            / (std::f64::consts::PI * r * r)
    };
    let mut max_err = 0.0f64;
    for k in -12..=12 {
        let d = 0.07 * k as f64;
        let w = disk_coverage(d, r);
        max_err = max_err.max((w - numeric(d)).abs());
        assert!(
            (w + disk_coverage(-d, r) - 1.0).abs() < 1e-14,
            "symmetry at {d}"
        );
        let h = 1e-6;
        let fd = (disk_coverage(d + h, r) - disk_coverage(d - h, r)) / (2.0 * h);
        assert!(
            (fd - disk_coverage_derivative(d, r)).abs() < 1e-6,
            "derivative at {d}"
        );
    }
    eprintln!("disk coverage vs numeric area integral: max abs error {max_err:.2e}");
    assert!(max_err < 1e-8);
    assert!((disk_coverage(0.0, r) - 0.5).abs() < 1e-15);
    assert_eq!(disk_coverage(r, r), 1.0);
    assert_eq!(disk_coverage(-r, r), 0.0);
    assert_eq!(disk_coverage(2.0, r), 1.0);
    assert_eq!(disk_coverage(-2.0, r), 0.0);
    // Not IRON's saturation: below 1/2 for d < 0.
    assert!(disk_coverage(-0.3, r) < 0.5 - 0.1);
}

/// Step 2 and 3 on the analytic sphere (paper settings): edge points are tangent (|n̂·v| ≤ δ)
/// and lie on the silhouette cone within 1e-3; inside rays hit and outside rays miss; `d > 0`
/// exactly when the pixel centre is inside the silhouette (away from the line).
#[test]
fn edge_points_lie_on_the_silhouette() -> Result<()> {
    let cam = camera();
    let eye = cam.center();
    let field = SphereField::new(DVec3::ZERO, R, DType::F64, &Device::Cpu)?;
    let cfg = RunConfig::paper().stage2.edges;
    let mut total = 0;
    for angle in [0.5f64, 2.2, 4.0] {
        let window = window_at(&cam, angle);
        let edges = run_edges(&field, &cfg, &window)?;
        let d = edges.signed_distance.flatten_all()?.to_vec1::<f64>()?;
        let (mut max_sil, mut max_q) = (0.0f64, 0.0f64);
        for (k, e) in edges.pixels.iter().enumerate() {
            let p = e.edge.point;
            let v = (eye - p).normalize();
            let q = p.normalize().dot(v);
            // Distance of the centre to the line of sight through p, minus R: 0 on the cone of
            // rays tangent to the sphere, i.e. the silhouette.
            let sil = ((p.cross(v)).length() - R).abs();
            max_sil = max_sil.max(sil);
            max_q = max_q.max(q.abs());
            assert!(q.abs() <= cfg.tangency + 1e-12);
            assert!(
                sil <= 1e-3,
                "edge point {k} is {sil:.2e} off the silhouette"
            );
            assert!(
                hits_sphere(&cam, e.inside_point(cfg.disk_radius), R),
                "inside ray {k}"
            );
            assert!(
                !hits_sphere(&cam, e.outside_point(cfg.disk_radius), R),
                "outside ray {k}"
            );
            assert!(
                (edges.inside_rays[k].dir
                    - cam
                        .ray(e.inside_point(0.707).x, e.inside_point(0.707).y)
                        .dir)
                    .length()
                    < 1e-12
            );
            if d[k].abs() > 0.3 {
                assert_eq!(
                    hits_sphere(&cam, e.center, R),
                    d[k] > 0.0,
                    "sign of d at {k}"
                );
            }
            assert!((e.image_pos - cam.project(p).unwrap().0).length() < 1e-9);
        }
        eprintln!(
            "angle {angle}: {} candidates, {} walks reached |q| <= delta, {} edge pixels; max |q| {max_q:.3}, max silhouette distance {max_sil:.2e}",
            edges.candidates,
            edges.found,
            edges.len()
        );
        assert!(edges.len() >= 8);
        total += edges.len();
    }
    assert!(total >= 30);
    // The switch.
    let off = EdgeConfig {
        enabled: false,
        ..RunConfig::paper().stage2.edges
    };
    assert!(run_edges(&field, &off, &window_at(&cam, 0.5))?.is_empty());
    Ok(())
}

/// Fraction of the disk of radius `r` around `c` covered by the sphere of radius `radius`:
/// a supersampled render of the pixel disk with flat colours (1 inside, 0 outside). 4000
/// sub-pixel rows; in each row the silhouette crossing is located by bisection on the hit
/// predicate of sub-pixel rays (to 1e-13 px), so the result is smooth in the radius.
fn supersampled_coverage(cam: &Camera, c: DVec2, r: f64, radius: f64) -> f64 {
    let rows = 4000;
    let hs = 2.0 * r / rows as f64;
    let mut area = 0.0;
    for k in 0..rows {
        let s = -r + (k as f64 + 0.5) * hs;
        let half = (r * r - s * s).sqrt();
        let (a, b) = (
            DVec2::new(c.x - half, c.y + s),
            DVec2::new(c.x + half, c.y + s),
        );
        let (ha, hb) = (hits_sphere(cam, a, radius), hits_sphere(cam, b, radius));
        let len = if ha == hb {
            if ha { 2.0 * half } else { 0.0 }
        } else {
            let (mut lo, mut hi) = (0.0, 1.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if hits_sphere(cam, a + mid * (b - a), radius) == ha {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let x = 0.5 * (lo + hi) * 2.0 * half;
            if ha { x } else { 2.0 * half - x }
        };
        area += len * hs;
    }
    area / (std::f64::consts::PI * r * r)
}

/// d(blended pixel)/d(radius) through u_e → w against central differences of the supersampled
/// render; with the paper's δ = 0.05 and, to show what limits it, a finer walk (δ = 2e-3).
#[test]
fn blended_edge_pixel_derivative_matches_supersampled_fd() -> Result<()> {
    let cam = camera();
    let dev = Device::Cpu;
    let fine = EdgeConfig {
        tangency: 1e-3,
        step: 2e-5,
        max_steps: 6000,
        ..RunConfig::paper().stage2.edges
    };
    for (name, cfg, tol) in [
        ("paper (delta 5e-2)", RunConfig::paper().stage2.edges, 0.6),
        ("fine walk (delta 1e-3, eps 2e-5)", fine, 1.5e-2),
    ] {
        let field = SphereField::new(DVec3::ZERO, R, DType::F64, &dev)?;
        let window = window_at(&cam, 0.5);
        let edges = run_edges(&field, &cfg, &window)?;
        assert!(edges.len() >= 5, "{name}: {} edge pixels", edges.len());
        let n = edges.len();
        // Flat shading: inside colour 1, outside 0, so the blend is w.
        let c_in = candle_core::Tensor::ones((n, 1), DType::F64, &dev)?;
        let c_out = candle_core::Tensor::zeros((n, 1), DType::F64, &dev)?;
        let colour = blend(&edges.weights, &c_in, &c_out)?;
        let values = colour.flatten_all()?.to_vec1::<f64>()?;
        let h = 1e-5;
        let r = cfg.disk_radius;
        let (mut ad, mut fd, mut value_err) = (Vec::new(), Vec::new(), 0.0f64);
        for (k, e) in edges.pixels.iter().enumerate() {
            let g = colour.narrow(0, k, 1)?.sum_all()?.backward()?;
            let dr = g
                .get(field.radius.as_tensor())
                .map(|t| t.sum_all()?.to_scalar::<f64>())
                .transpose()?
                .unwrap_or(0.0);
            let up = supersampled_coverage(&cam, e.center, r, R + h);
            let down = supersampled_coverage(&cam, e.center, r, R - h);
            ad.push(dr);
            fd.push((up - down) / (2.0 * h));
            value_err =
                value_err.max((values[k] - supersampled_coverage(&cam, e.center, r, R)).abs());
        }
        let dd = edges.signed_distance.flatten_all()?.to_vec1::<f64>()?;
        // True signed distance of the silhouette from the centre along n2 (bisection on the hit
        // predicate): the walk's edge points sit inside it by R δ²/2 plus the drift of the walk
        // off the surface (its correction is only ε S per step), which is what limits the match.
        let (mut offset, mut corrected) = (0.0f64, Vec::new());
        for (k, e) in edges.pixels.iter().enumerate() {
            let (mut lo, mut hi) = (-1.0, 1.0);
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                if hits_sphere(&cam, e.center + mid * e.normal_2d, R) {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            offset = offset.max((lo - dd[k]).abs());
            // The derivative with the disk weight's slope taken at the true distance: isolates
            // the gradient path u_e → w from the position error of the edge point.
            let r = cfg.disk_radius;
            corrected
                .push(ad[k] * disk_coverage_derivative(lo, r) / disk_coverage_derivative(dd[k], r));
        }
        let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let rel = |a: &[f64]| {
            a.iter().zip(&fd).fold(0.0f64, |m, (a, f)| {
                m.max((a - f).abs() / f.abs().max(0.2 * scale))
            })
        };
        let (max_rel, max_rel_corrected) = (rel(&ad), rel(&corrected));
        eprintln!(
            "{name}: {n} edge pixels, d(pixel)/dR AD vs FD of the supersampled disk: max relative error {max_rel:.2e} (largest FD {scale:.1}, e.g. AD {:.4} vs FD {:.4}); max |blend - supersampled coverage| {value_err:.3}; max |d - d_true| {offset:.4} px; with the slope at d_true: {max_rel_corrected:.2e}",
            ad[0], fd[0]
        );
        assert!(max_rel <= tol, "{name}: {max_rel}");
        assert!(max_rel_corrected <= 6e-3, "{name}: {max_rel_corrected}");
        // Gradients of the silhouette position: the disk weight moves the right way (a growing
        // sphere covers more of every edge pixel).
        assert!(ad.iter().all(|&a| a >= 0.0));
    }
    Ok(())
}

#[test]
fn bad_inputs_are_errors() -> Result<()> {
    let cam = camera();
    let dev = Device::Cpu;
    let field = SphereField::new(DVec3::ZERO, R, DType::F64, &dev)?;
    let window = window_at(&cam, 0.5);
    let hits = intersect(
        &field,
        &window.rays(&cam)[..10],
        &RunConfig::paper().stage2.intersect,
    )?;
    let cfg = RunConfig::paper().stage2.edges;
    assert!(sample_edges(&field, &field, &cam, &window, &hits, &cfg).is_err());
    let bad = EdgeConfig {
        step: 0.0,
        ..RunConfig::paper().stage2.edges
    };
    let hits = intersect(
        &field,
        &window.rays(&cam),
        &RunConfig::paper().stage2.intersect,
    )?;
    assert!(sample_edges(&field, &field, &cam, &window, &hits, &bad).is_err());
    let ones = candle_core::Tensor::ones((3, 3), DType::F64, &dev)?;
    assert!(blend(&ones, &ones, &ones).is_err());
    Ok(())
}
