//! Structural similarity (Wang, Bovik, Sheikh, Simoncelli 2004).
//!
//! Gaussian-weighted local statistics (default window 11x11, σ = 1.5, weights normalized to sum
//! 1), `C1 = (K1 L)²`, `C2 = (K2 L)²` with K1 = 0.01, K2 = 0.03 and data range L = 1:
//!
//! `SSIM = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))`
//!
//! with population (not sample-corrected) moments, as in the reference MATLAB implementation.
//! **Border handling: 'valid'.** Only windows that lie entirely inside the image are evaluated
//! (no padding), so the SSIM map is `(W - 10) x (H - 10)` and entry (i, j) belongs to the window
//! centred on pixel (i + 5, j + 5); this is what Wang et al.'s `filter2(..., 'valid')` and
//! skimage's cropping of the border amount to. Channels are treated independently and the result
//! is the mean over channels (of the mean over the map). With a mask, the map is averaged over
//! the windows whose **centre pixel** is inside the mask (> 0.5).

use anyhow::{Result, bail};

use super::{check_inputs, inside};
use crate::image::Image;

/// Parameters of SSIM; [`Default`] is the standard setting (11, 1.5, 0.01, 0.03, 1.0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SsimOptions {
    /// Window side in pixels (odd).
    pub window: usize,
    /// Standard deviation of the Gaussian weights, in pixels.
    pub sigma: f64,
    /// Luminance stabilizer: C1 = (k1 · data_range)².
    pub k1: f64,
    /// Contrast stabilizer: C2 = (k2 · data_range)².
    pub k2: f64,
    /// Dynamic range L of the values (1 for images in [0, 1]).
    pub data_range: f64,
}

impl Default for SsimOptions {
    fn default() -> Self {
        Self {
            window: 11,
            sigma: 1.5,
            k1: 0.01,
            k2: 0.03,
            data_range: 1.0,
        }
    }
}

impl SsimOptions {
    /// The normalized 1-D Gaussian weights (the 2-D window is their outer product).
    pub fn weights(&self) -> Vec<f64> {
        let r = (self.window / 2) as f64;
        let w: Vec<f64> = (0..self.window)
            .map(|i| (-((i as f64 - r).powi(2)) / (2.0 * self.sigma * self.sigma)).exp())
            .collect();
        let s: f64 = w.iter().sum();
        w.into_iter().map(|v| v / s).collect()
    }

    fn check(&self) -> Result<()> {
        if self.window == 0 || self.window.is_multiple_of(2) {
            bail!("SSIM: window must be odd, got {}", self.window);
        }
        if !(self.sigma > 0.0 && self.sigma.is_finite()) {
            bail!("SSIM: sigma must be positive, got {}", self.sigma);
        }
        if !(self.data_range > 0.0 && self.data_range.is_finite()) {
            bail!("SSIM: data range must be positive, got {}", self.data_range);
        }
        if !(self.k1 > 0.0 && self.k2 > 0.0) {
            bail!("SSIM: K1 and K2 must be positive");
        }
        Ok(())
    }
}

/// SSIM with the standard options ([`SsimOptions::default`]), optionally masked.
pub fn ssim(a: &Image, b: &Image, mask: Option<&Image>) -> Result<f64> {
    ssim_with(a, b, mask, &SsimOptions::default())
}

/// SSIM with explicit options: mean over channels and over the valid map (or over the map
/// entries whose window centre is inside `mask`). Fails on shape mismatch, non-finite values,
/// an image smaller than the window, or a mask with no window centre inside.
pub fn ssim_with(a: &Image, b: &Image, mask: Option<&Image>, opt: &SsimOptions) -> Result<f64> {
    check_inputs(a, b, mask, "SSIM")?;
    let map = ssim_map(a, b, opt)?;
    let r = opt.window / 2;
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in 0..map.height {
        for x in 0..map.width {
            if !inside(mask, x + r, y + r) {
                continue;
            }
            sum += map.pixel(x, y).iter().map(|&v| v as f64).sum::<f64>();
            n += map.channels;
        }
    }
    if n == 0 {
        bail!("SSIM: the mask has no pixel inside (> 0.5) at least {r} pixels from the border");
    }
    Ok(sum / n as f64)
}

/// The SSIM map, 'valid' region: `(W - window + 1) x (H - window + 1)`, one channel per input
/// channel; entry (i, j) is the SSIM of the window centred on pixel (i + r, j + r), r = window/2.
pub fn ssim_map(a: &Image, b: &Image, opt: &SsimOptions) -> Result<Image> {
    check_inputs(a, b, None, "SSIM")?;
    opt.check()?;
    let win = opt.window;
    if a.width < win || a.height < win {
        bail!(
            "SSIM: image {}x{} is smaller than the {win}x{win} window",
            a.width,
            a.height
        );
    }
    let g = opt.weights();
    let (w, h, ch) = (a.width, a.height, a.channels);
    let (ow, oh) = (w - win + 1, h - win + 1);
    let c1 = (opt.k1 * opt.data_range).powi(2);
    let c2 = (opt.k2 * opt.data_range).powi(2);
    let mut out = Image::new(ow, oh, ch);
    // Per channel: horizontal then vertical pass of the five moments x, y, x², y², xy.
    let mut rows = vec![[0.0f64; 5]; ow * h];
    for c in 0..ch {
        for y in 0..h {
            for ox in 0..ow {
                let mut acc = [0.0f64; 5];
                for (k, &wk) in g.iter().enumerate() {
                    let i = (y * w + ox + k) * ch + c;
                    let (p, q) = (a.data[i] as f64, b.data[i] as f64);
                    acc[0] += wk * p;
                    acc[1] += wk * q;
                    acc[2] += wk * p * p;
                    acc[3] += wk * q * q;
                    acc[4] += wk * p * q;
                }
                rows[y * ow + ox] = acc;
            }
        }
        for oy in 0..oh {
            for ox in 0..ow {
                let mut m = [0.0f64; 5];
                for (k, &wk) in g.iter().enumerate() {
                    let r = &rows[(oy + k) * ow + ox];
                    for t in 0..5 {
                        m[t] += wk * r[t];
                    }
                }
                let (mx, my) = (m[0], m[1]);
                let vx = m[2] - mx * mx;
                let vy = m[3] - my * my;
                let cxy = m[4] - mx * my;
                let s = ((2.0 * mx * my + c1) * (2.0 * cxy + c2))
                    / ((mx * mx + my * my + c1) * (vx + vy + c2));
                out.pixel_mut(ox, oy)[c] = s as f32;
            }
        }
    }
    Ok(out)
}
