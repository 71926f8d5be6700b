//! Image metrics: PSNR and SSIM, optionally restricted to a mask.
//!
//! The metrics compare the values they are given: pass linear images for linear-space figures,
//! or [`crate::image::Image::to_gamma`] of both for figures on the gamma-encoded images (IRON
//! reports its PSNR/SSIM on the encoded PNGs). Masks have one channel (extra channels are
//! ignored: channel 0 is used); a pixel is inside when its mask value is > 0.5.

mod psnr;
mod ssim;

pub use psnr::{mse, psnr, psnr_with_peak};
pub use ssim::{SsimOptions, ssim, ssim_map, ssim_with};

use anyhow::{Result, bail};

use crate::image::Image;

/// Checks that two images have the same shape and an optional mask the same size.
fn check_inputs(a: &Image, b: &Image, mask: Option<&Image>, what: &str) -> Result<()> {
    if !a.same_shape(b) {
        bail!(
            "{what}: images differ in shape ({}x{}x{} vs {}x{}x{})",
            a.width,
            a.height,
            a.channels,
            b.width,
            b.height,
            b.channels
        );
    }
    if a.data.len() != a.width * a.height * a.channels || b.data.len() != a.data.len() {
        bail!("{what}: image data length does not match its size");
    }
    if a.len_pixels() == 0 || a.channels == 0 {
        bail!("{what}: empty image");
    }
    if let Some(m) = mask
        && (m.size() != a.size()
            || m.channels == 0
            || m.data.len() != m.width * m.height * m.channels)
    {
        bail!(
            "{what}: mask is {}x{}x{}, images are {}x{}",
            m.width,
            m.height,
            m.channels,
            a.width,
            a.height
        );
    }
    if let Some((x, y, c, v)) = a.first_non_finite() {
        bail!("{what}: first image has non-finite value {v} at ({x}, {y}) channel {c}");
    }
    if let Some((x, y, c, v)) = b.first_non_finite() {
        bail!("{what}: second image has non-finite value {v} at ({x}, {y}) channel {c}");
    }
    Ok(())
}

/// Whether pixel (x, y) is inside the mask (channel 0 > 0.5); always true without a mask.
fn inside(mask: Option<&Image>, x: usize, y: usize) -> bool {
    mask.is_none_or(|m| m.get(x, y, 0) > 0.5)
}
