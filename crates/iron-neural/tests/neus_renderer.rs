//! The NeuS renderer on analytic fields: a sphere SDF `S(x) = k (‖x‖ - r)` with its exact
//! gradient, a constant radiance, a constant background, a fixed `inv_s`.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use iron_core::DVec3;
use iron_core::camera::Ray;
use iron_neural::config::RunConfig;
use iron_neural::renderers::{NeusConfig, NeusFields, NeusRenderer, ShadedSamples, transmittance};
use iron_neural::{BackgroundOutput, Sdf, SdfOutput, SdfRequest, SdfShading};
use rand::{RngCore, SeedableRng};
use rand_pcg::Pcg64Mcg;
use std::cell::RefCell;

/// A sphere of learnable radius centred at the origin, its SDF scaled by `scale`.
struct SphereFields {
    radius: Var,
    color: Var,
    scale: f64,
    bg_density: f64,
    bg_rgb: [f64; 3],
    /// Colours that vary with position (radiance `c (1 + 0.1 x)`, background `c exp(-‖x‖/20)`),
    /// so that a sample mixed up with another shows.
    varying: bool,
    inv_s: Tensor,
}

impl SphereFields {
    fn new(radius: f64, inv_s: f64, dtype: DType) -> Result<Self> {
        let dev = Device::Cpu;
        Ok(Self {
            radius: Var::from_tensor(&Tensor::new(&[[radius]], &dev)?.to_dtype(dtype)?)?,
            color: Var::from_tensor(&Tensor::new(&[[0.9, 0.1, 0.3]], &dev)?.to_dtype(dtype)?)?,
            scale: 1.0,
            bg_density: 0.0,
            bg_rgb: [0.2, 0.4, 0.6],
            varying: false,
            inv_s: Tensor::new(&[[inv_s]], &dev)?.to_dtype(dtype)?,
        })
    }

    fn norm(x: &Tensor) -> Result<Tensor> {
        // Regularized at the centre, where the exact gradient x/‖x‖ is undefined.
        Ok((x.sqr()?.sum_keepdim(1)? + 1e-24)?.sqrt()?)
    }
}

impl SphereFields {
    fn sdf(&self, x: &Tensor) -> Result<Tensor> {
        Ok((Self::norm(x)?.broadcast_sub(self.radius.as_tensor())? * self.scale)?)
    }

    fn gradient(&self, x: &Tensor) -> Result<Tensor> {
        Ok((x.broadcast_div(&Self::norm(x)?)? * self.scale)?)
    }

    fn radiance(&self, x: &Tensor) -> Result<Tensor> {
        let rgb = self.color.as_tensor().broadcast_as((x.dim(0)?, 3))?;
        if self.varying {
            let gain = (x.narrow(1, 0, 1)? * 0.1)?.affine(1.0, 1.0)?;
            Ok(rgb.broadcast_mul(&gain)?)
        } else {
            Ok(rgb.contiguous()?)
        }
    }
}

impl Sdf for SphereFields {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        Ok(SdfOutput {
            sdf: self.sdf(x)?,
            feature: None,
            gradient: if request.gradient {
                Some(self.gradient(x)?)
            } else {
                None
            },
            laplacian: None,
        })
    }

    fn dtype(&self) -> DType {
        self.inv_s.dtype()
    }

    fn device(&self) -> Device {
        self.inv_s.device().clone()
    }
}

impl NeusFields for SphereFields {
    fn shade(&self, x: &Tensor, _dirs: &Tensor) -> Result<SdfShading> {
        Ok(SdfShading {
            sdf: self.sdf(x)?,
            gradient: self.gradient(x)?,
            rgb: self.radiance(x)?,
            laplacian: None,
        })
    }

    fn sdf_gradient(&self, x: &Tensor) -> Result<Tensor> {
        self.gradient(x)
    }

    fn background(&self, x: &Tensor, _dirs: &Tensor) -> Result<BackgroundOutput> {
        // Opaque (with `bg_density`) only far out, beyond radius 1.5: NeuS also gives the
        // background field the inside samples that lie outside the unit sphere.
        let n = x.dim(0)?;
        let far_out = Self::norm(x)?.gt(1.5)?.to_dtype(x.dtype())?;
        let density = (far_out * self.bg_density)?;
        let rgb = Tensor::new(&[self.bg_rgb], x.device())?
            .to_dtype(x.dtype())?
            .broadcast_as((n, 3))?
            .contiguous()?;
        if self.varying {
            let gain = (Self::norm(x)? * (-1.0 / 20.0))?.exp()?;
            return Ok(BackgroundOutput {
                density,
                rgb: rgb.broadcast_mul(&gain)?,
            });
        }
        Ok(BackgroundOutput { density, rgb })
    }

    fn inv_s(&self) -> Result<Tensor> {
        Ok(self.inv_s.clone())
    }
}

const EYE: DVec3 = DVec3::new(0.0, 0.0, -3.0);

/// Rays from `EYE` through points `(x, y, 0)`.
fn rays_through(targets: &[(f64, f64)]) -> Vec<Ray> {
    targets
        .iter()
        .map(|&(x, y)| Ray {
            origin: EYE,
            dir: (DVec3::new(x, y, 0.0) - EYE).normalize(),
        })
        .collect()
}

/// Distance to the first intersection with the sphere of radius `r`, if any.
fn sphere_hit(ray: &Ray, r: f64) -> Option<f64> {
    let b = ray.origin.dot(ray.dir);
    let disc = b * b - (ray.origin.length_squared() - r * r);
    (disc > 0.0).then(|| -b - disc.sqrt())
}

/// 16 + 8 inside samples in 2 up-sampling rounds, `n_outside` background samples.
fn small_config(n_outside: usize) -> NeusConfig {
    NeusConfig {
        n_samples: 16,
        n_importance: 8,
        up_sample_steps: 2,
        n_outside,
        ..RunConfig::paper().stage1.renderer
    }
}

/// Midpoint depth and length of the section `[t_i, t_{i+1}]` of each sorted depth `t_i`, the last
/// one `last` long (docs/method.md §3).
fn sections(t: &[f64], last: f64) -> Vec<(f64, f64)> {
    (0..t.len())
        .map(|i| {
            let delta = if i + 1 < t.len() {
                t[i + 1] - t[i]
            } else {
                last
            };
            (t[i] + delta / 2.0, delta)
        })
        .collect()
}

fn col(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?)
}

fn rows3(t: &Tensor) -> Result<Vec<[f64; 3]>> {
    Ok(col(t)?.chunks(3).map(|c| [c[0], c[1], c[2]]).collect())
}

const HITS: [(f64, f64); 5] = [
    (0.0, 0.0),
    (0.2, 0.1),
    (-0.3, 0.25),
    (0.0, -0.4),
    (0.45, 0.1),
];
const MISSES: [(f64, f64); 2] = [(0.8, 0.0), (1.6, 0.3)];

/// Depth, weight sum and normal of a sphere at a high `inv_s`, deterministic sampling.
fn check_sphere(config: NeusConfig, inv_s: f64, depth_tol: f64) -> Result<f64> {
    let r = 0.5;
    let fields = SphereFields::new(r, inv_s, DType::F64)?;
    let renderer = NeusRenderer::new(config)?;
    let mut targets = HITS.to_vec();
    targets.extend(MISSES);
    let rays = rays_through(&targets);
    let out = renderer.render(&fields, &fields, &rays, 1_000_000, None)?;
    let depth = col(&out.depth)?;
    let wsum = col(&out.weight_sum)?;
    let normal = rows3(&out.normal)?;
    let mut max_err: f64 = 0.0;
    for (k, ray) in rays.iter().enumerate() {
        match sphere_hit(ray, r) {
            Some(t) => {
                let err = (depth[k] - t).abs();
                max_err = max_err.max(err);
                assert!(err < depth_tol, "ray {k}: depth {} vs {t}", depth[k]);
                assert!(
                    (wsum[k] - 1.0).abs() < 1e-3,
                    "ray {k}: weight sum {}",
                    wsum[k]
                );
                let n = ray.at(t).normalize();
                let got = DVec3::from_array(normal[k]);
                assert!((got - n).length() < 1e-2, "ray {k}: normal {got} vs {n}");
            }
            None => {
                assert!(wsum[k] < 2e-3, "ray {k} misses but weight sum {}", wsum[k]);
            }
        }
    }
    Ok(max_err)
}

#[test]
fn sphere_depth_matches_ray_sphere_distance_at_high_inv_s() -> Result<()> {
    // Paper sampling (64 + 4x16, up-sampling inv_s up to 512) rendered with inv_s = 1e4.
    let err = check_sphere(RunConfig::paper().stage1.renderer, 1e4, 1e-3)?;
    eprintln!("paper sampling, inv_s 1e4: max depth error {err:.2e}");
    // Finer up-sampling: 8 rounds of 16 (inv_s up to 8192).
    let fine = NeusConfig {
        n_importance: 128,
        up_sample_steps: 8,
        ..RunConfig::paper().stage1.renderer
    };
    let err = check_sphere(fine, 1e4, 1e-3)?;
    eprintln!("8x16 up-sampling, inv_s 1e4: max depth error {err:.2e}");
    Ok(())
}

#[test]
fn up_sampled_samples_concentrate_near_the_surface() -> Result<()> {
    let r = 0.5;
    let fields = SphereFields::new(r, 1e4, DType::F64)?;
    let config = RunConfig::paper().stage1.renderer;
    let renderer = NeusRenderer::new(config)?;
    let rays = rays_through(&HITS);
    let samples = renderer.sample(&fields, &rays, None)?;
    for (k, ray) in rays.iter().enumerate() {
        let t_hit = sphere_hit(ray, r).unwrap();
        let t = samples.inside_of(k);
        assert_eq!(t.len(), 128);
        assert!(t.windows(2).all(|w| w[0] <= w[1]), "ray {k} unsorted");
        assert!(t[0] >= samples.near[k] && t[127] <= samples.far[k]);
        let within = |h: f64| t.iter().filter(|&&tk| (tk - t_hit).abs() < h).count();
        eprintln!(
            "ray {k}: {} / {} / {} of 128 samples within 0.1 / 0.02 / 0.005 of the surface",
            within(0.1),
            within(0.02),
            within(0.005)
        );
        // The 64 uniform samples alone put ~6.4 within ±0.1 and ~1.3 within ±0.02.
        assert!(within(0.1) >= 64, "ray {k}: samples not concentrated");
        assert!(within(0.02) >= 40, "ray {k}: samples not concentrated");
    }
    // A ray that misses the sphere gets no concentration: its up-sampled depths spread out.
    let miss = rays_through(&[(1.6, 0.3)]);
    let s = renderer.sample(&fields, &miss, None)?;
    let t = s.inside_of(0);
    assert!(t[127] - t[0] > 1.5);
    Ok(())
}

#[test]
fn jittered_sampling_is_seeded_sorted_and_bounded() -> Result<()> {
    let fields = SphereFields::new(0.5, 1e3, DType::F64)?;
    let config = NeusConfig {
        importance_perturb: true,
        ..RunConfig::paper().stage1.renderer
    };
    let renderer = NeusRenderer::new(config)?;
    let rays = rays_through(&HITS);
    let draw = |seed: u64| -> Result<_> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        renderer.sample(&fields, &rays, Some(&mut rng as &mut dyn RngCore))
    };
    let (a, b, c) = (draw(7)?, draw(7)?, draw(8)?);
    assert_eq!(a, b);
    assert_ne!(a.inside, c.inside);
    for k in 0..rays.len() {
        let t = a.inside_of(k);
        assert!(t.windows(2).all(|w| w[0] <= w[1]));
        assert!(t[0] >= a.near[k] && *t.last().unwrap() <= a.far[k]);
        let o = a.outside_of(k);
        assert_eq!(o.len(), 32);
        assert!(o.windows(2).all(|w| w[0] <= w[1]) && o[0] > a.far[k]);
    }
    Ok(())
}

#[test]
fn opaque_background_shows_through_misses_only() -> Result<()> {
    let mut fields = SphereFields::new(0.5, 1e4, DType::F64)?;
    fields.bg_density = 1e4;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    let rays = rays_through(&[(0.0, 0.0), (0.2, 0.1), (0.8, 0.0), (1.6, 0.3)]);
    let out = renderer.render(&fields, &fields, &rays, 1_000_000, None)?;
    let color = rows3(&out.color)?;
    let wsum = col(&out.weight_sum)?;
    for k in 0..2 {
        for c in 0..3 {
            assert!(
                (color[k][c] - [0.9, 0.1, 0.3][c]).abs() < 1e-3,
                "hit {k}: {:?}",
                color[k]
            );
        }
    }
    // The miss through the unit sphere keeps the floor α = 1e-5 of NeuS's opacity at each of
    // its ~80 samples inside the unit sphere; the one outside it is pure background.
    for (k, tol) in [(2, 2e-3), (3, 1e-6)] {
        assert!(wsum[k] < tol, "miss {k}: weight sum {}", wsum[k]);
        for c in 0..3 {
            let err = (color[k][c] - fields.bg_rgb[c]).abs();
            assert!(err < tol, "miss {k}: {:?}", color[k]);
        }
    }
    let all: f64 = col(&out.weights.sum(1)?)?
        .iter()
        .fold(0.0, |a, w| a.max(*w));
    // Σ w may exceed 1 by ~1e-7 per sample behind an opaque one: NeuS adds 1e-7 to 1 - α.
    assert!(all <= 1.0 + 1e-4, "{all}");
    Ok(())
}

/// The field values of `SphereFields` (varying, f64) at one point, on the host.
struct HostSphere {
    radius: f64,
    scale: f64,
    color: [f64; 3],
    bg_density: f64,
    bg_rgb: [f64; 3],
}

impl HostSphere {
    fn sdf_grad(&self, p: DVec3) -> (f64, DVec3) {
        let n = (p.length_squared() + 1e-24).sqrt();
        (self.scale * (n - self.radius), p * (self.scale / n))
    }
    fn rgb(&self, p: DVec3) -> DVec3 {
        DVec3::from_array(self.color) * (1.0 + 0.1 * p.x)
    }
    fn background(&self, p: DVec3) -> (f64, DVec3) {
        let density = if p.length() > 1.5 {
            self.bg_density
        } else {
            0.0
        };
        (
            density,
            DVec3::from_array(self.bg_rgb) * (-p.length() / 20.0).exp(),
        )
    }
}

#[test]
fn rendering_matches_a_scalar_implementation_of_method_section_3() -> Result<()> {
    let (radius, scale, inv_s, bg_density) = (0.5, 1.3, 50.0, 0.7);
    let mut fields = SphereFields::new(radius, inv_s, DType::F64)?;
    fields.scale = scale;
    fields.bg_density = bg_density;
    fields.varying = true;
    let host = HostSphere {
        radius,
        scale,
        color: [0.9, 0.1, 0.3],
        bg_density,
        bg_rgb: fields.bg_rgb,
    };
    let config = small_config(6);
    let renderer = NeusRenderer::new(config.clone())?;
    let rays = rays_through(&[(0.1, 0.05), (0.45, 0.1), (0.8, 0.0), (1.6, 0.3)]);
    let mut rng = Pcg64Mcg::seed_from_u64(11);
    let samples = renderer.sample(&fields, &rays, Some(&mut rng))?;
    let iteration = 15_000; // annealing ratio 0.3
    let ratio = 0.3;
    let out = renderer.render_samples(&fields, samples.clone(), iteration, None)?;
    let (color, depth) = (rows3(&out.color)?, col(&out.depth)?);
    let (wsum, normal) = (col(&out.weight_sum)?, rows3(&out.normal)?);
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    for (r, ray) in rays.iter().enumerate() {
        let (o, d) = (ray.origin, ray.dir);
        let last = (samples.far[r] - samples.near[r]) / config.n_samples as f64;
        // (alpha, rgb, foreground?, midpoint depth, unit normal) of every sample, front to back.
        let mut seq = Vec::new();
        for (tm, delta) in sections(samples.inside_of(r), last) {
            let p = o + d * tm;
            if p.length() < 1.0 {
                let (s, g) = host.sdf_grad(p);
                let c = d.dot(g);
                let c_hat = -((-c / 2.0 + 0.5).max(0.0) * (1.0 - ratio) + (-c).max(0.0) * ratio);
                let prev = sigmoid(inv_s * (s - c_hat * delta / 2.0));
                let next = sigmoid(inv_s * (s + c_hat * delta / 2.0));
                let alpha = ((prev - next + 1e-5) / (prev + 1e-5)).clamp(0.0, 1.0);
                seq.push((alpha, host.rgb(p), true, tm, g.normalize()));
            } else {
                let (sigma, rgb) = host.background(p);
                seq.push((1.0 - (-sigma * delta).exp(), rgb, false, tm, DVec3::ZERO));
            }
        }
        for (tm, delta) in sections(samples.outside_of(r), last) {
            let (sigma, rgb) = host.background(o + d * tm);
            seq.push((1.0 - (-sigma * delta).exp(), rgb, false, 0.0, DVec3::ZERO));
        }
        let (mut trans, mut c_sum, mut d_sum, mut w_sum, mut n_sum) =
            (1.0, DVec3::ZERO, 0.0, 0.0, DVec3::ZERO);
        for (alpha, rgb, fg, tm, n) in seq {
            let w = alpha * trans;
            c_sum += rgb * w;
            if fg {
                d_sum += w * tm;
                w_sum += w;
                n_sum += n * w;
            }
            trans *= 1.0 - alpha + 1e-7;
        }
        let close = |a: f64, b: f64| (a - b).abs() < 1e-10;
        assert!(
            close(depth[r], d_sum),
            "ray {r}: depth {} vs {d_sum}",
            depth[r]
        );
        assert!(
            close(wsum[r], w_sum),
            "ray {r}: weight sum {} vs {w_sum}",
            wsum[r]
        );
        for c in 0..3 {
            assert!(
                close(color[r][c], c_sum[c]),
                "ray {r}: {:?} vs {c_sum}",
                color[r]
            );
            assert!(
                close(normal[r][c], n_sum[c]),
                "ray {r}: {:?} vs {n_sum}",
                normal[r]
            );
        }
    }
    Ok(())
}

#[test]
fn transmittance_matches_a_scalar_cumulative_product() -> Result<()> {
    let alpha_rows = [
        vec![0.0, 0.1, 0.5, 1.0, 0.3, 0.9],
        vec![0.2, 0.2, 0.0, 0.0, 0.7, 1.0],
        vec![1.0, 0.5, 0.5, 0.5, 0.5, 0.5],
    ];
    let flat: Vec<f64> = alpha_rows.concat();
    let alpha = Var::from_tensor(&Tensor::from_vec(flat, (3, 6), &Device::Cpu)?)?;
    let trans = transmittance(alpha.as_tensor())?;
    let got = col(&trans)?;
    // Loss Σ_i c_i α_i T_i, and its gradient, against a direct scalar implementation.
    let coef = [0.3, -1.0, 2.0, 0.5, 1.5, -0.7];
    let scalar_loss = |row: &[f64]| {
        let (mut t, mut loss) = (1.0, 0.0);
        for (i, a) in row.iter().enumerate() {
            loss += coef[i] * a * t;
            t *= 1.0 - a + 1e-7;
        }
        loss
    };
    for (r, row) in alpha_rows.iter().enumerate() {
        let mut t = 1.0;
        for (i, a) in row.iter().enumerate() {
            assert!((got[r * 6 + i] - t).abs() < 1e-12 * t.max(1e-7) + 1e-15);
            t *= 1.0 - a + 1e-7;
        }
    }
    let c = Tensor::new(&coef, &Device::Cpu)?.unsqueeze(0)?;
    let loss = (alpha.as_tensor() * &trans)?.broadcast_mul(&c)?.sum_all()?;
    let grad = col(loss.backward()?.get(&alpha).unwrap())?;
    for (r, row) in alpha_rows.iter().enumerate() {
        for i in 0..6 {
            let mut exact = 0.0;
            // ∂/∂α_i of Σ_k c_k α_k Π_{j<k} (1 - α_j + 1e-7).
            let keep = |j: usize| 1.0 - row[j] + 1e-7;
            let prefix: f64 = (0..i).map(keep).product();
            exact += coef[i] * prefix;
            for k in i + 1..6 {
                let others: f64 = (0..k).filter(|&j| j != i).map(keep).product();
                exact -= coef[k] * row[k] * others;
            }
            let g = grad[r * 6 + i];
            assert!((g - exact).abs() < 1e-9, "row {r}, α_{i}: {g} vs {exact}");
        }
    }
    let expect: f64 = alpha_rows.iter().map(|row| scalar_loss(row)).sum();
    let value = loss.to_scalar::<f64>()?;
    assert!((value - expect).abs() < 1e-12, "{value} vs {expect}");
    Ok(())
}

#[test]
fn colour_gradient_is_the_weight_sum() -> Result<()> {
    let fields = SphereFields::new(0.5, 1e3, DType::F64)?;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    let rays = rays_through(&[(0.0, 0.0), (0.3, 0.2), (0.8, 0.0)]);
    let out = renderer.render(&fields, &fields, &rays, 1_000_000, None)?;
    let loss = out.color.sum(0)?; // [3]: channel sums
    let loss = (loss * Tensor::new(&[1.0, 2.0, 3.0], &Device::Cpu)?)?.sum_all()?;
    let grads = loss.backward()?;
    let g = col(grads.get(&fields.color).unwrap())?;
    let wsum: f64 = col(&out.weight_sum)?.iter().sum();
    for (c, gc) in g.iter().enumerate() {
        let expect = (c as f64 + 1.0) * wsum;
        assert!((gc - expect).abs() < 1e-9, "channel {c}: {gc} vs {expect}");
    }
    assert!(wsum > 1.9 && wsum < 2.01, "{wsum}");
    Ok(())
}

#[test]
fn depth_gradient_wrt_radius_matches_finite_differences() -> Result<()> {
    // Fixed samples (no up-sampling, so the depths do not move with r) and a moderate inv_s,
    // so that the rendered depth is a smooth function of the radius.
    let config = NeusConfig {
        n_samples: 256,
        n_importance: 0,
        n_outside: 8,
        ..RunConfig::paper().stage1.renderer
    };
    let renderer = NeusRenderer::new(config)?;
    let rays = rays_through(&[(0.0, 0.0), (0.25, -0.1)]);
    let r0 = 0.5;
    let fields = SphereFields::new(r0, 40.0, DType::F64)?;
    let samples = renderer.sample(&fields, &rays, None)?;
    let depth_at = |r: f64| -> Result<Vec<f64>> {
        let f = SphereFields::new(r, 40.0, DType::F64)?;
        col(&renderer
            .render_samples(&f, samples.clone(), 20_000, None)?
            .depth)
    };
    let h = 1e-5;
    let (dp, dm) = (depth_at(r0 + h)?, depth_at(r0 - h)?);
    for k in 0..rays.len() {
        let out = renderer.render_samples(&fields, samples.clone(), 20_000, None)?;
        let d_k = out.depth.narrow(0, k, 1)?.sum_all()?;
        let g = col(d_k.backward()?.get(&fields.radius).unwrap())?[0];
        let fd = (dp[k] - dm[k]) / (2.0 * h);
        eprintln!("ray {k}: d depth / d r = {g:.6} (central FD {fd:.6})");
        assert!(g < 0.0, "a larger sphere must come closer: {g}");
        assert!((g - fd).abs() < 1e-6 * fd.abs().max(1.0), "{g} vs FD {fd}");
    }
    Ok(())
}

#[test]
fn depth_gradient_wrt_radius_approaches_the_analytic_one() -> Result<()> {
    // Full sampling pipeline: the gradient has the sign and roughly the size of
    // dt_hit/dr = -r / sqrt(b² - |o|² + r²).
    let r = 0.5;
    let fields = SphereFields::new(r, 200.0, DType::F64)?;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    let rays = rays_through(&[(0.0, 0.0), (0.3, 0.2)]);
    for (k, ray) in rays.iter().enumerate() {
        let out = renderer.render(&fields, &fields, std::slice::from_ref(ray), 1_000_000, None)?;
        let g = col(out
            .depth
            .sum_all()?
            .backward()?
            .get(&fields.radius)
            .unwrap())?[0];
        let b = ray.origin.dot(ray.dir);
        let exact = -r / (b * b - ray.origin.length_squared() + r * r).sqrt();
        eprintln!("ray {k}: d depth / d r = {g:.4}, analytic {exact:.4}");
        assert!((g - exact).abs() < 0.05 * exact.abs(), "{g} vs {exact}");
    }
    Ok(())
}

#[test]
fn eikonal_term_is_the_gradient_norm_error() -> Result<()> {
    let mut fields = SphereFields::new(0.5, 1e3, DType::F64)?;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    // Not the ray through the centre, where the sphere's gradient is undefined.
    let rays = rays_through(&HITS[1..]);
    let out = renderer.render(&fields, &fields, &rays, 0, None)?;
    assert!(out.eikonal.to_scalar::<f64>()?.abs() < 1e-12);
    assert_eq!(out.gradients.dims(), &[4, 128, 3]);
    assert_eq!(out.eikonal_mask.dims(), &[4, 128]);
    fields.scale = 2.0;
    let out = renderer.render(&fields, &fields, &rays, 0, None)?;
    assert!((out.eikonal.to_scalar::<f64>()? - 1.0).abs() < 1e-9);
    // Rays far outside the 1.2 sphere have no eikonal samples.
    let out = renderer.render(&fields, &fields, &rays_through(&[(4.0, 0.0)]), 0, None)?;
    assert_eq!(out.eikonal.to_scalar::<f64>()?, 0.0);
    Ok(())
}

/// `S(x) = k (‖x‖² - r²)` with a learnable `k`, whose gradient `2k x` has the norm `2k‖x‖`, so
/// that the eikonal term and its derivative in `k` show which samples it averages; records the
/// points of every shading call.
struct RecordingFields {
    inner: SphereFields,
    k: Var,
    shaded: RefCell<Vec<DVec3>>,
    gradient_only: RefCell<Vec<DVec3>>,
}

impl RecordingFields {
    fn quadratic(&self, x: &Tensor, log: &RefCell<Vec<DVec3>>) -> Result<(Tensor, Tensor)> {
        log.borrow_mut()
            .extend(rows3(x)?.into_iter().map(DVec3::from_array));
        let k = self.k.as_tensor();
        Ok((self.sdf(x)?, (x.broadcast_mul(k)? * 2.0)?))
    }

    fn sdf(&self, x: &Tensor) -> Result<Tensor> {
        let r2 = self.inner.radius.as_tensor().sqr()?;
        let k = self.k.as_tensor();
        Ok(x.sqr()?
            .sum_keepdim(1)?
            .broadcast_sub(&r2)?
            .broadcast_mul(k)?)
    }
}

/// Sample placement queries S alone (not recorded).
impl Sdf for RecordingFields {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        assert!(!request.gradient, "sample placement asked for a gradient");
        Ok(SdfOutput {
            sdf: self.sdf(x)?,
            feature: None,
            gradient: None,
            laplacian: None,
        })
    }

    fn dtype(&self) -> DType {
        self.inner.dtype()
    }

    fn device(&self) -> Device {
        self.inner.device()
    }
}

impl NeusFields for RecordingFields {
    fn sdf_gradient(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.quadratic(x, &self.gradient_only)?.1)
    }

    fn shade(&self, x: &Tensor, _dirs: &Tensor) -> Result<SdfShading> {
        let (sdf, gradient) = self.quadratic(x, &self.shaded)?;
        let rgb = self.inner.radiance(x)?;
        // A stand-in ΔS that varies with the point and the parameter, k (x₀ − 0.1), for the
        // curvature term's mean and derivative (the quadratic's own ΔS = 6k is constant).
        let laplacian = Some((x.narrow(1, 0, 1)? - 0.1)?.broadcast_mul(self.k.as_tensor())?);
        Ok(SdfShading {
            sdf,
            gradient,
            rgb,
            laplacian,
        })
    }

    fn background(&self, x: &Tensor, dirs: &Tensor) -> Result<BackgroundOutput> {
        self.inner.background(x, dirs)
    }

    fn inv_s(&self) -> Result<Tensor> {
        self.inner.inv_s()
    }
}

/// Renders `rays` with [`RecordingFields`] and checks that only the samples that reach the output
/// were shaded, against the midpoints of docs/method.md §3; returns the numbers of samples in the
/// unit sphere and in the shell `1 <= ‖p‖ < 1.2`.
fn check_shaded_samples(rays: &[Ray]) -> Result<(usize, usize)> {
    let k = 0.8;
    let fields = RecordingFields {
        inner: SphereFields::new(0.5, 50.0, DType::F64)?,
        k: Var::from_tensor(&Tensor::new(&[[k]], &Device::Cpu)?)?,
        shaded: RefCell::default(),
        gradient_only: RefCell::default(),
    };
    let config = small_config(4);
    let renderer = NeusRenderer::new(config.clone())?;
    let samples = renderer.sample(&fields, rays, None)?;
    let out = renderer.render_samples(&fields, samples.clone(), 0, None)?;
    let gradients = rows3(&out.gradients)?;
    // Σ (‖∇S‖ - 1)² and its derivative in k over the eikonal mask.
    let (mut inside, mut shell, mut err_sum, mut d_err_sum) = (0, 0, 0.0, 0.0);
    for r in 0..rays.len() {
        let (o, d) = (samples.origins[r], samples.dirs[r]);
        let last = (samples.far[r] - samples.near[r]) / config.n_samples as f64;
        let sections = sections(samples.inside_of(r), last);
        for (i, &(tm, _)) in sections.iter().enumerate() {
            let p = o + d * tm;
            let g = DVec3::from_array(gradients[r * sections.len() + i]);
            if p.length() < 1.2 {
                inside += usize::from(p.length() < 1.0);
                shell += usize::from(p.length() >= 1.0);
                err_sum += (2.0 * k * p.length() - 1.0).powi(2);
                d_err_sum += 2.0 * (2.0 * k * p.length() - 1.0) * 2.0 * p.length();
                assert!((g - 2.0 * k * p).length() < 1e-12, "gradient {g} at {p}");
            } else {
                assert_eq!(g, DVec3::ZERO, "a gradient outside the eikonal mask at {p}");
            }
        }
    }
    let n_inside = rays.len() * (config.n_samples + config.n_importance);
    let expected = ShadedSamples {
        foreground: inside,
        shell,
        background: n_inside - inside + rays.len() * config.n_outside,
        skipped: 0,
    };
    assert_eq!(out.shaded, expected);
    let shaded = fields.shaded.borrow();
    let gradient_only = fields.gradient_only.borrow();
    assert_eq!(shaded.len(), inside);
    assert_eq!(gradient_only.len(), shell);
    assert!(shaded.iter().all(|p| p.length() < 1.0));
    assert!(
        gradient_only
            .iter()
            .all(|p| (1.0..1.2).contains(&p.length()))
    );
    assert_eq!(
        col(&out.eikonal_mask)?.iter().sum::<f64>(),
        (inside + shell) as f64
    );
    let eikonal = out.eikonal.to_scalar::<f64>()?;
    let n = (inside + shell).max(1) as f64;
    assert!(
        (eikonal - err_sum / n).abs() < 1e-12,
        "eikonal {eikonal} vs {}",
        err_sum / n
    );
    // Through the parameters too: every sample of the mask, shell included, reaches k.
    let d_k = match out.eikonal.backward()?.get(&fields.k) {
        Some(g) => g.flatten_all()?.to_vec1::<f64>()?[0],
        None => 0.0,
    };
    let expected = d_err_sum / n;
    assert!(
        (d_k - expected).abs() < 1e-10,
        "d eikonal / dk {d_k} vs {expected}"
    );
    // The curvature term: mean |ΔS| over the samples in the unit sphere, and its derivative.
    match &out.laplacian {
        Some(l) => {
            let c = iron_neural::losses::curvature_loss(l)?;
            let n = shaded.len() as f64;
            let expected = shaded.iter().map(|p| (k * (p.x - 0.1)).abs()).sum::<f64>() / n;
            let d_expected = shaded.iter().map(|p| (p.x - 0.1).abs()).sum::<f64>() / n;
            let value = c.to_scalar::<f64>()?;
            assert!(
                (value - expected).abs() < 1e-12,
                "curvature {value} vs {expected}"
            );
            let d_k = c.backward()?.get(&fields.k).unwrap().to_vec2::<f64>()?[0][0];
            assert!((d_k - d_expected).abs() < 1e-12, "d curvature / dk {d_k}");
        }
        None => assert_eq!(inside, 0, "no curvature term with samples in the sphere"),
    }
    if inside == 0 {
        assert!(col(&out.weight_sum)?.iter().all(|&w| w == 0.0));
        assert!(col(&out.normal)?.iter().all(|&n| n == 0.0));
    }
    Ok((inside, shell))
}

#[test]
fn only_the_samples_that_reach_the_output_are_shaded() -> Result<()> {
    // Through the unit sphere, through the shell 1 <= ‖p‖ < 1.2 only, and outside both.
    let (inside, shell) = check_shaded_samples(&rays_through(&[
        (0.1, 0.05),
        (0.8, 0.0),
        (1.1, 0.0),
        (1.6, 0.3),
    ]))?;
    assert!(
        inside > 0 && shell > 0,
        "{inside} samples in the sphere, {shell} in the shell"
    );
    // Rays that meet the shell but not the sphere: nothing to shade in colour.
    let (inside, shell) = check_shaded_samples(&rays_through(&[(1.1, 0.0), (1.6, 0.3)]))?;
    assert!(
        inside == 0 && shell > 0,
        "{inside} samples in the sphere, {shell} in the shell"
    );
    Ok(())
}

#[test]
fn f32_rendering_during_annealing_is_finite_and_close() -> Result<()> {
    let fields = SphereFields::new(0.5, 500.0, DType::F32)?;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    let rays = rays_through(&HITS);
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    for iteration in [0, 25_000, 50_000] {
        let out = renderer.render(&fields, &fields, &rays, iteration, Some(&mut rng))?;
        assert_eq!(out.color.dtype(), DType::F32);
        let depth = col(&out.depth)?;
        let wsum = col(&out.weight_sum)?;
        for (k, ray) in rays.iter().enumerate() {
            let t = sphere_hit(ray, 0.5).unwrap();
            assert!(
                (depth[k] - t).abs() < 1e-2,
                "it {iteration}, ray {k}: {} vs {t}",
                depth[k]
            );
            assert!((wsum[k] - 1.0).abs() < 1e-2);
        }
        let loss = (out.color.sum_all()? + out.eikonal)?;
        let grads = loss.backward()?;
        let g = col(grads.get(&fields.radius).unwrap())?[0];
        assert!(g.is_finite(), "it {iteration}: {g}");
    }
    Ok(())
}

#[test]
fn invalid_input_is_an_error() -> Result<()> {
    let fields = SphereFields::new(0.5, 1e3, DType::F64)?;
    let renderer = NeusRenderer::new(RunConfig::paper().stage1.renderer)?;
    assert!(renderer.render(&fields, &fields, &[], 0, None).is_err());
    let bad = Ray {
        origin: EYE,
        dir: DVec3::ZERO,
    };
    assert!(renderer.render(&fields, &fields, &[bad], 0, None).is_err());
    let config = NeusConfig {
        n_samples: 0,
        ..RunConfig::paper().stage1.renderer
    };
    assert!(NeusRenderer::new(config).is_err());
    Ok(())
}

/// Empty-space skipping: a grid with every cell occupied changes nothing; the grid of the
/// sphere itself skips most samples in the unit sphere, shades none of them, and leaves the
/// colour, opacity and depth as they were up to the NeuS opacity floor: α ≥ ~1e-5 for every
/// sample (the `+ 1e-5` of docs/method.md §3), ~1e-3 of weight over a ray's ~100 samples,
/// which the skipped ones no longer add.
#[test]
fn skipping_empty_cells_keeps_the_image() -> Result<()> {
    use iron_neural::occupancy::OccupancyGrid;
    use std::sync::Arc;
    let inv_s = 400.0;
    let fields = SphereFields::new(0.5, inv_s, DType::F64)?;
    let config = NeusConfig {
        n_samples: 64,
        n_importance: 32,
        ..small_config(4)
    };
    let renderer = NeusRenderer::new(config)?;
    let rays = rays_through(&[(0.0, 0.0), (0.2, 0.1), (0.45, 0.0), (0.7, 0.2), (1.3, 0.0)]);
    let samples = renderer.sample(&fields, &rays, None)?;
    let plain = renderer.render_samples(&fields, samples.clone(), 20_000, None)?;
    let res = 64;
    let centres = OccupancyGrid::cell_centres(res);
    let everywhere = OccupancyGrid::from_sdf(res, &vec![0.0; centres.len()], 1.0, 0)?;
    let sphere: Vec<f32> = centres
        .iter()
        .map(|c| (DVec3::new(c[0].into(), c[1].into(), c[2].into()).length() - 0.5) as f32)
        .collect();
    let grid = OccupancyGrid::from_sdf(res, &sphere, OccupancyGrid::margin(res, inv_s), 1)?;
    let full = renderer.render_samples(
        &fields,
        iron_neural::renderers::neus::RaySamples {
            skip: Some(Arc::new(everywhere)),
            ..samples.clone()
        },
        20_000,
        None,
    )?;
    assert_eq!(col(&full.color)?, col(&plain.color)?);
    assert_eq!(full.shaded, plain.shaded);
    let skipped = renderer.render_samples(
        &fields,
        iron_neural::renderers::neus::RaySamples {
            skip: Some(Arc::new(grid)),
            ..samples
        },
        20_000,
        None,
    )?;
    let s = skipped.shaded;
    assert!(s.skipped > 0, "{s:?}");
    assert_eq!(s.foreground + s.skipped, plain.shaded.foreground);
    for (a, b) in [
        (col(&skipped.color)?, col(&plain.color)?),
        (col(&skipped.weight_sum)?, col(&plain.weight_sum)?),
        (col(&skipped.depth)?, col(&plain.depth)?),
    ] {
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 5e-3, "{x} vs {y}");
        }
    }
    Ok(())
}
