//! The stage-2 losses against direct scalar implementations (values and gradients), and the
//! tensor SSIM against `iron_core::metrics::ssim`.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use iron_core::image::Image;
use iron_core::metrics::{SsimOptions, ssim};
use iron_neural::losses::{
    SATURATED, curvature_loss, eikonal_loss, masked_ssim, pyramid_l2_loss, roughness_range_loss,
    saturation_bound, ssim_loss,
};
use iron_neural::params::HostRng;

const DEV: Device = Device::Cpu;

/// Seeded values in [lo, hi], rounded to f32 (so f32 images and the f64 tensors agree).
fn values(seed: u64, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    let mut rng = HostRng::for_param(seed, "loss-values");
    (0..n).map(|_| rng.uniform(lo, hi) as f32 as f64).collect()
}

fn image_tensor(v: &[f64], h: usize, w: usize, c: usize, dtype: DType) -> Result<Tensor> {
    Ok(Tensor::from_vec(v.to_vec(), (h, w, c), &DEV)?.to_dtype(dtype)?)
}

fn host(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Direct Gaussian-pyramid L2: 2-D 7x7 kernel exp(-(dx² + dy²)/2) normalized, zero padding,
/// 2x2 average pooling (floor), Σ_levels Σ Δ² / pixels. Images `[h][w][c]` flattened.
/// A check of a gradient against central differences at `picks` entries drawn by the
/// `(seed, "pick")` stream.
struct CentralDifferences {
    seed: u64,
    picks: usize,
    /// The step on each side.
    step: f64,
    /// The smallest |difference| a relative error is taken against.
    floor: f64,
}

impl CentralDifferences {
    /// The worst relative error of `grad` against the central differences of `f` at `x`.
    fn worst(
        &self,
        x: &[f64],
        grad: &[f64],
        mut f: impl FnMut(&[f64]) -> Result<f64>,
    ) -> Result<f64> {
        let n = x.len();
        let mut rng = HostRng::for_param(self.seed, "pick");
        let mut worst = 0.0f64;
        for _ in 0..self.picks {
            let i = (rng.uniform(0.0, n as f64) as usize).min(n - 1);
            let mut p = x.to_vec();
            p[i] += self.step;
            let fp = f(&p)?;
            p[i] -= 2.0 * self.step;
            let fm = f(&p)?;
            let fd = (fp - fm) / (2.0 * self.step);
            worst = worst.max((grad[i] - fd).abs() / fd.abs().max(self.floor));
        }
        Ok(worst)
    }
}

fn pyramid_direct(pred: &[f64], gt: &[f64], h: usize, w: usize, c: usize) -> f64 {
    let mut k2 = [[0.0f64; 7]; 7];
    let mut s = 0.0;
    for (dy, row) in k2.iter_mut().enumerate() {
        for (dx, v) in row.iter_mut().enumerate() {
            let (y, x) = (dy as f64 - 3.0, dx as f64 - 3.0);
            *v = (-(x * x + y * y) / 2.0).exp();
            s += *v;
        }
    }
    let mut delta: Vec<f64> = pred.iter().zip(gt).map(|(p, g)| p - g).collect();
    let (mut hk, mut wk) = (h, w);
    let mut loss = 0.0;
    for level in 0..5 {
        loss += delta.iter().map(|d| d * d).sum::<f64>() / (hk * wk) as f64;
        if level == 4 {
            break;
        }
        let mut blur = vec![0.0; hk * wk * c];
        for y in 0..hk {
            for x in 0..wk {
                for ch in 0..c {
                    let mut acc = 0.0;
                    for (dy, row) in k2.iter().enumerate() {
                        for (dx, kv) in row.iter().enumerate() {
                            let (yy, xx) =
                                (y as isize + dy as isize - 3, x as isize + dx as isize - 3);
                            if yy >= 0 && xx >= 0 && (yy as usize) < hk && (xx as usize) < wk {
                                acc += kv / s * delta[((yy as usize) * wk + xx as usize) * c + ch];
                            }
                        }
                    }
                    blur[(y * wk + x) * c + ch] = acc;
                }
            }
        }
        let (h2, w2) = (hk / 2, wk / 2);
        let mut next = vec![0.0; h2 * w2 * c];
        for y in 0..h2 {
            for x in 0..w2 {
                for ch in 0..c {
                    let at = |yy: usize, xx: usize| blur[(yy * wk + xx) * c + ch];
                    next[(y * w2 + x) * c + ch] = 0.25
                        * (at(2 * y, 2 * x)
                            + at(2 * y + 1, 2 * x)
                            + at(2 * y, 2 * x + 1)
                            + at(2 * y + 1, 2 * x + 1));
                }
            }
        }
        delta = next;
        hk = h2;
        wk = w2;
    }
    loss
}

#[test]
fn pyramid_l2_matches_direct_implementation() -> Result<()> {
    for (h, w, c, seed) in [
        (32usize, 24usize, 3usize, 1u64),
        (37, 21, 3, 2),
        (16, 16, 1, 3),
    ] {
        let n = h * w * c;
        let p = values(seed, n, 0.0, 1.0);
        let g = values(seed + 100, n, 0.0, 1.0);
        let direct = pyramid_direct(&p, &g, h, w, c);
        let pv = Var::from_tensor(&image_tensor(&p, h, w, c, DType::F64)?)?;
        let gt = image_tensor(&g, h, w, c, DType::F64)?;
        let loss = pyramid_l2_loss(pv.as_tensor(), &gt)?;
        let v = scalar(&loss)?;
        let r = (v - direct).abs() / direct;
        println!("pyramid {h}x{w}x{c}: f64 rel {r:.2e} (loss {v:.6})");
        assert!(r < 1e-12, "{v} vs {direct}");
        let v32 = scalar(&pyramid_l2_loss(
            &image_tensor(&p, h, w, c, DType::F32)?,
            &image_tensor(&g, h, w, c, DType::F32)?,
        )?)?;
        let r32 = (v32 - direct).abs() / direct;
        println!("pyramid {h}x{w}x{c}: f32 rel {r32:.2e}");
        assert!(r32 < 1e-5);
        // Gradient against central differences of the direct implementation.
        let grad = host(loss.backward()?.get(pv.as_tensor()).unwrap())?;
        // The loss is quadratic: central differences are exact up to round-off.
        let fd = CentralDifferences {
            seed,
            picks: 25,
            step: 1e-3,
            floor: 1e-6,
        };
        let worst = fd.worst(&p, &grad, |pp| Ok(pyramid_direct(pp, &g, h, w, c)))?;
        println!("pyramid {h}x{w}x{c}: gradient worst rel vs FD {worst:.2e}");
        assert!(worst < 1e-6, "gradient off by {worst}");
    }
    // Too small for five levels, shape mismatch.
    let small = Tensor::zeros((15, 20, 3), DType::F32, &DEV)?;
    assert!(pyramid_l2_loss(&small, &small).is_err());
    let a = Tensor::zeros((16, 16, 3), DType::F32, &DEV)?;
    let b = Tensor::zeros((16, 16, 1), DType::F32, &DEV)?;
    assert!(pyramid_l2_loss(&a, &b).is_err());
    Ok(())
}

fn to_image(v: &[f64], h: usize, w: usize, c: usize) -> Result<Image> {
    Image::from_data(w, h, c, v.iter().map(|&x| x as f32).collect())
}

#[test]
fn ssim_matches_scalar_metric() -> Result<()> {
    let (h, w, c) = (23usize, 19usize, 3usize);
    let n = h * w * c;
    let a = values(11, n, 0.0, 1.0);
    // Correlated target so SSIM is far from 0.
    let noise = values(12, n, -0.15, 0.15);
    let b: Vec<f64> = a
        .iter()
        .zip(&noise)
        .map(|(x, e)| ((0.8 * x + 0.1 + e).clamp(0.0, 1.0)) as f32 as f64)
        .collect();
    let m: Vec<f64> = values(13, h * w, 0.0, 1.0)
        .iter()
        .map(|&v| if v > 0.6 { 1.0 } else { 0.0 })
        .collect();
    let (ia, ib) = (to_image(&a, h, w, c)?, to_image(&b, h, w, c)?);
    let im = to_image(&m, h, w, 1)?;
    let opt = SsimOptions::default();
    for dtype in [DType::F64, DType::F32] {
        let ta = image_tensor(&a, h, w, c, dtype)?;
        let tb = image_tensor(&b, h, w, c, dtype)?;
        let tm = Tensor::from_vec(m.clone(), (h, w), &DEV)?.to_dtype(dtype)?;
        let full = scalar(&masked_ssim(&ta, &tb, None, &opt)?.unwrap())?;
        let masked = scalar(&masked_ssim(&ta, &tb, Some(&tm), &opt)?.unwrap())?;
        let masked3 = scalar(&masked_ssim(&ta, &tb, Some(&tm.unsqueeze(2)?), &opt)?.unwrap())?;
        let (sf, sm) = (ssim(&ia, &ib, None)?, ssim(&ia, &ib, Some(&im))?);
        println!(
            "SSIM {dtype:?}: full {full:.7} vs {sf:.7} ({:.1e}), masked {masked:.7} vs {sm:.7} ({:.1e})",
            (full - sf).abs(),
            (masked - sm).abs()
        );
        let tol = if dtype == DType::F64 { 1e-6 } else { 2e-6 };
        assert!((full - sf).abs() < tol && (masked - sm).abs() < tol);
        assert_eq!(masked, masked3);
        assert!(
            (masked - full).abs() > 1e-4,
            "the mask must matter in this test"
        );
        let loss = scalar(&ssim_loss(&ta, &tb, Some(&tm), 0.0)?)?;
        assert!((loss - (1.0 - masked)).abs() < 1e-7);
    }
    // A mask with only border pixels: no window centre inside.
    let mut border = vec![0.0; h * w];
    border[0] = 1.0;
    border[h * w - 1] = 1.0;
    let tb = Tensor::from_vec(border, (h, w), &DEV)?;
    let ta = image_tensor(&a, h, w, c, DType::F64)?;
    assert!(masked_ssim(&ta, &ta, Some(&tb), &opt)?.is_none());
    assert_eq!(scalar(&ssim_loss(&ta, &ta, Some(&tb), 0.0)?)?, 0.0);
    // Identical images: SSIM 1.
    assert!((scalar(&masked_ssim(&ta, &ta, None, &opt)?.unwrap())? - 1.0).abs() < 1e-12);
    // Smaller than the window, bad mask shape.
    let tiny = Tensor::zeros((10, 30, 3), DType::F64, &DEV)?;
    assert!(masked_ssim(&tiny, &tiny, None, &opt).is_err());
    let bad = Tensor::zeros((h, w + 1), DType::F64, &DEV)?;
    assert!(masked_ssim(&ta, &ta, Some(&bad), &opt).is_err());
    Ok(())
}

#[test]
fn ssim_loss_gradient_matches_finite_differences() -> Result<()> {
    let (h, w, c) = (16usize, 15usize, 3usize);
    let n = h * w * c;
    let a = values(21, n, 0.0, 1.0);
    let b = values(22, n, 0.0, 1.0);
    let m: Vec<f64> = values(23, h * w, 0.0, 1.0)
        .iter()
        .map(|&v| if v > 0.4 { 1.0 } else { 0.0 })
        .collect();
    let tm = Tensor::from_vec(m, (h, w), &DEV)?;
    let tb = image_tensor(&b, h, w, c, DType::F64)?;
    // Without and with the photo's noise removed from its variance.
    for noise in [0.0, 0.05] {
        let f = |v: &[f64]| -> Result<f64> {
            scalar(&ssim_loss(
                &image_tensor(v, h, w, c, DType::F64)?,
                &tb,
                Some(&tm),
                noise,
            )?)
        };
        let pv = Var::from_tensor(&image_tensor(&a, h, w, c, DType::F64)?)?;
        let grad = host(
            ssim_loss(pv.as_tensor(), &tb, Some(&tm), noise)?
                .backward()?
                .get(pv.as_tensor())
                .unwrap(),
        )?;
        let fd = CentralDifferences {
            seed: 24,
            picks: 30,
            step: 1e-6,
            floor: 1e-5,
        };
        let worst = fd.worst(&a, &grad, f)?;
        println!("SSIM loss gradient (noise {noise}): worst rel vs FD {worst:.2e}");
        assert!(worst < 1e-5, "{worst}");
    }
    Ok(())
}

/// Against a noisy photo, plain SSIM is best for a prediction with exaggerated contrast; with
/// the photo's noise variance removed, for the noise-free target's own contrast.
#[test]
fn denoised_ssim_is_best_at_the_targets_contrast() -> Result<()> {
    let (h, w) = (48usize, 48usize);
    let sigma = 0.05;
    let clean: Vec<f64> = (0..h * w)
        .map(|k| 0.5 + 0.05 * ((k % w) as f64 * 0.4).sin() * ((k / w) as f64 * 0.3).cos())
        .collect();
    // Uniform noise of deviation sigma.
    let noise = values(41, h * w, -sigma * 3f64.sqrt(), sigma * 3f64.sqrt());
    let photo: Vec<f64> = clean.iter().zip(&noise).map(|(c, n)| c + n).collect();
    let tp = image_tensor(&photo, h, w, 1, DType::F64)?;
    let best_contrast = |gt_noise: f64| -> Result<f64> {
        let mut best = (f64::NEG_INFINITY, 0.0);
        for step in 0..=30 {
            let a = 0.7 + 0.05 * step as f64;
            let pred: Vec<f64> = clean.iter().map(|c| 0.5 + a * (c - 0.5)).collect();
            let tx = image_tensor(&pred, h, w, 1, DType::F64)?;
            let s = scalar(&ssim_loss(&tx, &tp, None, gt_noise)?)?;
            if -s > best.0 {
                best = (-s, a);
            }
        }
        Ok(best.1)
    };
    let (plain, denoised) = (best_contrast(0.0)?, best_contrast(sigma)?);
    println!("best contrast: plain SSIM {plain:.2}, denoised {denoised:.2}");
    assert!(plain >= 1.3, "{plain}");
    assert!((denoised - 1.0).abs() <= 0.1, "{denoised}");
    Ok(())
}

#[test]
fn eikonal_roughness_and_curvature_match_direct_formulas() -> Result<()> {
    let n = 40;
    let gv = values(31, 3 * n, -2.0, 2.0);
    let g = Var::from_tensor(&Tensor::from_vec(gv.clone(), (n, 3), &DEV)?)?;
    let loss = eikonal_loss(g.as_tensor())?;
    let grad = host(loss.backward()?.get(g.as_tensor()).unwrap())?;
    let mut direct = 0.0;
    for r in 0..n {
        let row = &gv[3 * r..3 * r + 3];
        let norm = row.iter().map(|x| x * x).sum::<f64>().sqrt();
        direct += (norm - 1.0).powi(2) / n as f64;
        for k in 0..3 {
            let dg = 2.0 * (norm - 1.0) * row[k] / norm / n as f64;
            assert!((grad[3 * r + k] - dg).abs() < 1e-14, "eikonal gradient");
        }
    }
    assert!((scalar(&loss)? - direct).abs() < 1e-14);
    assert_eq!(
        scalar(&eikonal_loss(&Tensor::zeros((0, 3), DType::F32, &DEV)?)?)?,
        0.0
    );
    assert!(eikonal_loss(&Tensor::zeros((4, 2), DType::F32, &DEV)?).is_err());

    let av = values(32, n, 0.0, 1.0);
    let a = Var::from_tensor(&Tensor::from_vec(av.clone(), (n, 1), &DEV)?)?;
    let loss = roughness_range_loss(a.as_tensor())?;
    let grad = host(loss.backward()?.get(a.as_tensor()).unwrap())?;
    let direct: f64 = av.iter().map(|&x| (x - 0.5).max(0.0)).sum::<f64>() / n as f64;
    assert!((scalar(&loss)? - direct).abs() < 1e-15);
    for (gk, &x) in grad.iter().zip(&av) {
        let d = if x > 0.5 { 1.0 / n as f64 } else { 0.0 };
        assert!((gk - d).abs() < 1e-15);
    }
    let flat = Tensor::from_vec(av, n, &DEV)?;
    assert!((scalar(&roughness_range_loss(&flat)?)? - direct).abs() < 1e-15);
    assert_eq!(
        scalar(&roughness_range_loss(&Tensor::zeros(
            (0, 1),
            DType::F32,
            &DEV
        )?)?)?,
        0.0
    );
    assert!(roughness_range_loss(&Tensor::zeros((4, 3), DType::F32, &DEV)?).is_err());

    // Curvature: mean |ΔS|, derivative sign(ΔS)/n.
    let lv = values(33, n, -3.0, 3.0);
    let l = Var::from_tensor(&Tensor::from_vec(lv.clone(), (n, 1), &DEV)?)?;
    let loss = curvature_loss(l.as_tensor())?;
    let grad = host(loss.backward()?.get(l.as_tensor()).unwrap())?;
    let direct: f64 = lv.iter().map(|x| x.abs()).sum::<f64>() / n as f64;
    assert!((scalar(&loss)? - direct).abs() < 1e-14);
    for (gk, &x) in grad.iter().zip(&lv) {
        assert!((gk - x.signum() / n as f64).abs() < 1e-15);
    }
    assert_eq!(
        scalar(&curvature_loss(&Tensor::zeros((0, 1), DType::F32, &DEV)?)?)?,
        0.0
    );
    assert!(curvature_loss(&Tensor::zeros((4, 3), DType::F32, &DEV)?).is_err());
    Ok(())
}

/// The saturation bound against its definition: a prediction above a clipped photo value
/// matches it and gets no gradient; below it, or at an unclipped value, the residual and its
/// gradient are as without the bound. Gradients of `Σ (bound(p) − g)²` against central
/// differences of the scalar definition.
#[test]
fn saturation_bound_treats_clipped_pixels_as_lower_bounds() -> Result<()> {
    let gt = [0.6, 1.0, 1.0, 0.95, SATURATED, SATURATED - 1e-3];
    let pred = [0.5, 1.2, 0.9, 1.1, SATURATED + 0.05, SATURATED + 0.05];
    let bound = |p: f64, g: f64| if g >= SATURATED && p > g { g } else { p };
    let loss = |p: &[f64]| -> f64 {
        p.iter()
            .zip(&gt)
            .map(|(&p, &g)| (bound(p, g) - g).powi(2))
            .sum()
    };
    let var = Var::from_tensor(&Tensor::from_vec(pred.to_vec(), (2, 3), &DEV)?)?;
    let g = Tensor::from_vec(gt.to_vec(), (2, 3), &DEV)?;
    let b = saturation_bound(var.as_tensor(), &g)?;
    let want: Vec<f64> = pred.iter().zip(&gt).map(|(&p, &g)| bound(p, g)).collect();
    assert_eq!(host(&b)?, want);
    assert_eq!(want, [0.5, 1.0, 0.9, 1.1, SATURATED, SATURATED + 0.05]);
    let grads = (&b - &g)?.sqr()?.sum_all()?.backward()?;
    let got = host(grads.get(&var).unwrap())?;
    for k in 0..pred.len() {
        let h = 1e-6;
        let (mut up, mut down) = (pred, pred);
        up[k] += h;
        down[k] -= h;
        let fd = (loss(&up) - loss(&down)) / (2.0 * h);
        assert!((got[k] - fd).abs() < 1e-6, "value {k}: {} vs {fd}", got[k]);
    }
    assert_eq!(got[1], 0.0);
    assert_eq!(got[4], 0.0);
    assert!(got[0] < 0.0 && got[2] < 0.0 && got[3] > 0.0 && got[5] > 0.0);
    // Shapes must agree.
    assert!(saturation_bound(var.as_tensor(), &g.reshape(6)?).is_err());
    Ok(())
}
