//! Peak signal-to-noise ratio.

use anyhow::{Result, bail};

use super::{check_inputs, inside};
use crate::image::Image;

/// Mean squared error over all channels of the pixels inside `mask` (all pixels without one).
/// Fails on shape mismatch, non-finite values, or a mask with no pixel inside.
pub fn mse(a: &Image, b: &Image, mask: Option<&Image>) -> Result<f64> {
    check_inputs(a, b, mask, "MSE")?;
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in 0..a.height {
        for x in 0..a.width {
            if !inside(mask, x, y) {
                continue;
            }
            for (p, q) in a.pixel(x, y).iter().zip(b.pixel(x, y)) {
                let d = *p as f64 - *q as f64;
                sum += d * d;
            }
            n += a.channels;
        }
    }
    if n == 0 {
        bail!("MSE: the mask has no pixel inside (> 0.5)");
    }
    Ok(sum / n as f64)
}

/// PSNR in dB with peak 1.0: `10 log10(1 / MSE)` ([`mse`]); +inf for identical images.
pub fn psnr(a: &Image, b: &Image, mask: Option<&Image>) -> Result<f64> {
    psnr_with_peak(a, b, mask, 1.0)
}

/// PSNR in dB for a given peak value: `10 log10(peak² / MSE)`; +inf for identical images.
pub fn psnr_with_peak(a: &Image, b: &Image, mask: Option<&Image>, peak: f64) -> Result<f64> {
    if !(peak.is_finite() && peak > 0.0) {
        bail!("PSNR: peak must be finite and positive, got {peak}");
    }
    let m = mse(a, b, mask)?;
    Ok(if m == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (peak * peak / m).log10()
    })
}
