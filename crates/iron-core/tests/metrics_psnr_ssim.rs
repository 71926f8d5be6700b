//! PSNR and SSIM against closed forms and a brute-force, per-window SSIM.

use iron_core::image::Image;
use iron_core::metrics::{SsimOptions, mse, psnr, psnr_with_peak, ssim, ssim_map, ssim_with};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn random(w: usize, h: usize, c: usize, seed: u64) -> Image {
    let mut r = Pcg64::seed_from_u64(seed);
    Image::from_fn(w, h, c, |_, _, _| r.random::<f32>())
}

/// `a` plus uniform noise of amplitude `amp` (clipped to [0, 1]) and a smooth gradient, so that
/// the pair is correlated but not equal.
fn perturbed(a: &Image, amp: f32, seed: u64) -> Image {
    let mut r = Pcg64::seed_from_u64(seed);
    Image::from_fn(a.width, a.height, a.channels, |x, y, c| {
        let v = a.get(x, y, c) + amp * (r.random::<f32>() - 0.5) + 0.01 * (x + y) as f32;
        v.clamp(0.0, 1.0)
    })
}

fn random_mask(w: usize, h: usize, seed: u64) -> Image {
    let mut r = Pcg64::seed_from_u64(seed);
    Image::from_fn(
        w,
        h,
        1,
        |_, _, _| if r.random::<f32>() < 0.4 { 1.0 } else { 0.0 },
    )
}

#[test]
fn psnr_closed_form_for_a_constant_offset() {
    // Values on a 1/256 grid, offset 1/16: every difference is exactly 1/16, MSE = 1/256.
    let mut r = Pcg64::seed_from_u64(3);
    let a = Image::from_fn(20, 15, 3, |_, _, _| r.random_range(0..200) as f32 / 256.0);
    let b = a.map(|v| v + 1.0 / 16.0);
    assert_eq!(mse(&a, &b, None).unwrap(), 1.0 / 256.0);
    let expect = 10.0 * 256f64.log10();
    assert!((psnr(&a, &b, None).unwrap() - expect).abs() < 1e-12);
    assert!((psnr(&b, &a, None).unwrap() - expect).abs() < 1e-12);
    // The same in 8-bit units with peak 255.
    let (a8, b8) = (a.map(|v| v * 255.0), b.map(|v| v * 255.0));
    assert!((psnr_with_peak(&a8, &b8, None, 255.0).unwrap() - expect).abs() < 1e-9);
    assert_eq!(psnr(&a, &a, None).unwrap(), f64::INFINITY);
}

#[test]
fn masked_psnr_uses_only_pixels_inside_all_channels() {
    let a = random(17, 9, 3, 1);
    let mask = random_mask(17, 9, 2);
    // Offset 1/4 inside the mask, 1/2 outside (both exact in f32 for values in [0, 1)).
    let b = Image::from_fn(17, 9, 3, |x, y, c| {
        a.get(x, y, c) + if mask.get(x, y, 0) > 0.5 { 0.25 } else { 0.5 }
    });
    let inside = psnr(&a, &b, Some(&mask)).unwrap();
    assert!((inside - 10.0 * 16f64.log10()).abs() < 1e-5, "{inside}");
    let all = mse(&a, &b, None).unwrap();
    let n_in = mask.data.iter().filter(|&&m| m > 0.5).count() as f64;
    let n = 17.0 * 9.0;
    let expect = (n_in * 0.0625 + (n - n_in) * 0.25) / n;
    assert!((all - expect).abs() < 1e-6, "{all} vs {expect}");
    // Soft masks: only values > 0.5 count.
    let soft = mask.map(|m| if m > 0.5 { 0.6 } else { 0.5 });
    assert!((psnr(&a, &b, Some(&soft)).unwrap() - inside).abs() < 1e-12);
}

#[test]
fn metric_errors_instead_of_panics() {
    let a = random(12, 12, 3, 1);
    assert!(psnr(&a, &random(12, 11, 3, 1), None).is_err());
    assert!(psnr(&a, &random(12, 12, 1, 1), None).is_err());
    assert!(
        psnr(&a, &a, Some(&Image::new(12, 12, 1)))
            .unwrap_err()
            .to_string()
            .contains("no pixel inside")
    );
    assert!(psnr(&a, &a, Some(&Image::new(11, 12, 1))).is_err());
    assert!(psnr_with_peak(&a, &a, None, 0.0).is_err());
    let mut nan = a.clone();
    nan.data[5] = f32::NAN;
    assert!(
        psnr(&a, &nan, None)
            .unwrap_err()
            .to_string()
            .contains("non-finite")
    );
    assert!(
        ssim(&random(10, 30, 3, 1), &random(10, 30, 3, 2), None)
            .unwrap_err()
            .to_string()
            .contains("smaller than")
    );
    let even = SsimOptions {
        window: 10,
        ..SsimOptions::default()
    };
    assert!(ssim_with(&a, &a, None, &even).is_err());
    // A mask whose only pixels lie in the 5-px border has no valid window centre.
    let border = Image::from_fn(12, 12, 1, |x, _, _| if x < 5 { 1.0 } else { 0.0 });
    assert!(ssim(&a, &a, Some(&border)).is_err());
}

#[test]
fn ssim_of_an_image_with_itself_is_one() {
    let a = random(31, 23, 3, 7);
    assert_eq!(ssim(&a, &a, None).unwrap(), 1.0);
    assert_eq!(ssim(&a, &a, Some(&random_mask(31, 23, 8))).unwrap(), 1.0);
    let b = perturbed(&a, 0.3, 9);
    let s = ssim(&a, &b, None).unwrap();
    assert!(s < 0.95 && s > 0.0, "{s}");
    assert!((ssim(&b, &a, None).unwrap() - s).abs() < 1e-12, "symmetric");
}

#[test]
fn ssim_of_constant_images_is_the_luminance_term() {
    // The contrast-structure term of constant images is (0 + C2) / (0 + C2) = 1.
    let c1 = 0.01f64 * 0.01;
    for (x, y) in [(0.2f32, 0.7f32), (0.5, 0.5), (0.0, 1.0), (0.01, 0.03)] {
        let a = Image::filled(16, 14, &[x, x, x]);
        let b = Image::filled(16, 14, &[y, y, y]);
        let (x, y) = (x as f64, y as f64);
        let expect = (2.0 * x * y + c1) / (x * x + y * y + c1);
        let got = ssim(&a, &b, None).unwrap();
        assert!((got - expect).abs() < 1e-6, "{got} vs {expect}");
    }
    // Per-channel mean: channels with different constants average their luminance terms.
    let a = Image::filled(12, 12, &[0.2, 0.5]);
    let b = Image::filled(12, 12, &[0.4, 0.5]);
    let l = |x: f64, y: f64| (2.0 * x * y + c1) / (x * x + y * y + c1);
    let expect = 0.5 * (l(0.2f32 as f64, 0.4f32 as f64) + 1.0);
    assert!((ssim(&a, &b, None).unwrap() - expect).abs() < 1e-6);
}

/// SSIM of the window centred on (cx, cy), channel c, straight from the definition: 2-D
/// Gaussian weights normalized over the window, two-pass weighted moments.
fn brute_force_window(
    a: &Image,
    b: &Image,
    cx: usize,
    cy: usize,
    c: usize,
    opt: &SsimOptions,
) -> f64 {
    let r = (opt.window / 2) as i64;
    let mut wsum = 0.0;
    let mut items = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let w = (-((dx * dx + dy * dy) as f64) / (2.0 * opt.sigma * opt.sigma)).exp();
            let (x, y) = ((cx as i64 + dx) as usize, (cy as i64 + dy) as usize);
            items.push((w, a.get(x, y, c) as f64, b.get(x, y, c) as f64));
            wsum += w;
        }
    }
    let mx: f64 = items.iter().map(|(w, p, _)| w * p).sum::<f64>() / wsum;
    let my: f64 = items.iter().map(|(w, _, q)| w * q).sum::<f64>() / wsum;
    let vx: f64 = items
        .iter()
        .map(|(w, p, _)| w * (p - mx).powi(2))
        .sum::<f64>()
        / wsum;
    let vy: f64 = items
        .iter()
        .map(|(w, _, q)| w * (q - my).powi(2))
        .sum::<f64>()
        / wsum;
    let cxy: f64 = items
        .iter()
        .map(|(w, p, q)| w * (p - mx) * (q - my))
        .sum::<f64>()
        / wsum;
    let c1 = (opt.k1 * opt.data_range).powi(2);
    let c2 = (opt.k2 * opt.data_range).powi(2);
    ((2.0 * mx * my + c1) * (2.0 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
}

/// Mean of the brute-force SSIM over valid windows (centre in the mask, if any) and channels.
fn brute_force(a: &Image, b: &Image, mask: Option<&Image>, opt: &SsimOptions) -> f64 {
    let r = opt.window / 2;
    let (mut s, mut n) = (0.0, 0);
    for cy in r..a.height - r {
        for cx in r..a.width - r {
            if mask.is_some_and(|m| m.get(cx, cy, 0) <= 0.5) {
                continue;
            }
            for c in 0..a.channels {
                s += brute_force_window(a, b, cx, cy, c, opt);
                n += 1;
            }
        }
    }
    s / n as f64
}

#[test]
fn ssim_matches_a_brute_force_per_window_implementation() {
    let a = random(27, 21, 3, 11);
    let b = perturbed(&a, 0.4, 12);
    for opt in [
        SsimOptions::default(),
        SsimOptions {
            window: 7,
            sigma: 1.0,
            ..SsimOptions::default()
        },
    ] {
        let map = ssim_map(&a, &b, &opt).unwrap();
        let r = opt.window / 2;
        assert_eq!(
            (map.width, map.height, map.channels),
            (27 - 2 * r, 21 - 2 * r, 3),
            "'valid' region"
        );
        let mut worst = 0.0f64;
        for y in 0..map.height {
            for x in 0..map.width {
                for c in 0..3 {
                    let e = brute_force_window(&a, &b, x + r, y + r, c, &opt);
                    worst = worst.max((map.get(x, y, c) as f64 - e).abs());
                }
            }
        }
        assert!(
            worst < 1e-6,
            "window {}: worst map difference {worst}",
            opt.window
        );
        let got = ssim_with(&a, &b, None, &opt).unwrap();
        let expect = brute_force(&a, &b, None, &opt);
        assert!((got - expect).abs() < 1e-7, "{got} vs {expect}");
        assert!(expect < 0.9, "a non-trivial pair: {expect}");
        // Masked: the map averaged over windows whose centre is in the mask.
        let mask = random_mask(27, 21, 13);
        let got = ssim_with(&a, &b, Some(&mask), &opt).unwrap();
        let expect = brute_force(&a, &b, Some(&mask), &opt);
        assert!((got - expect).abs() < 1e-7, "masked {got} vs {expect}");
        assert!(
            (got - ssim_with(&a, &b, None, &opt).unwrap()).abs() > 1e-5,
            "the mask matters"
        );
    }
}
