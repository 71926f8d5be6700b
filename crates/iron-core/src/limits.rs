//! Upper bounds of every size a user can set or a file can declare, checked with a clear error
//! before anything of that size is allocated, and the memory check of large allocations.
//!
//! The bounds are far above any sensible use (a 12-megapixel phone photo is 4032 x 3024; the
//! paper's meshes are 512³) and far below what would exhaust a machine's memory or run for days:
//! a request beyond them is a typo or a hostile file, and is refused at once.

use anyhow::{Result, bail};

/// Longest image side, in pixels, of a camera or an image file (a 200-megapixel sensor is
/// 16320 x 12240).
pub const MAX_IMAGE_SIDE: u32 = 32_768;
/// Most pixels of one image or camera (256 megapixels).
pub const MAX_IMAGE_PIXELS: u64 = 1 << 28;
/// Smallest focal length, as a fraction of the longer image side: below it a pinhole camera
/// would see more than 170° across (fx < side / (2 tan 85°) ≈ 0.0437 side).
pub const MIN_FOCAL_FRACTION: f64 = 0.04;
/// Largest focal length, as a multiple of the longer image side: a field of view of about
/// 0.006°, beyond any lens.
pub const MAX_FOCAL_MULTIPLE: f64 = 10_000.0;
/// How far the principal point may lie outside the image, in image sides: a crop of a larger
/// sensor can move it off the image, but not by ten times its size.
pub const PRINCIPAL_POINT_MARGIN: f64 = 10.0;
/// Largest skew of K relative to fx (a 45° shear of the pixel grid).
pub const MAX_SKEW_RATIO: f64 = 1.0;
/// Largest marching-cubes grid per axis (`iron export --resolution`, `mesh_resolution`): 2048³
/// samples of the SDF.
pub const MAX_GRID_RESOLUTION: usize = 2048;
/// Largest texture side (`iron export --texture-size`).
pub const MAX_TEXTURE_SIZE: usize = 16_384;
/// Largest frame side of the report's pictures and turntable (`iron report --frame-size`).
pub const MAX_FRAME_SIZE: u32 = 4096;
/// Largest `--image-memory` (MiB) of the training image store: 1 TiB.
pub const MAX_IMAGE_MEMORY_MIB: usize = 1 << 20;

/// Checks an image size (`what` names it in the message: a camera, a file) against
/// [`MAX_IMAGE_SIDE`] and [`MAX_IMAGE_PIXELS`].
pub fn check_image_size(width: u64, height: u64, what: &str) -> Result<()> {
    if width == 0 || height == 0 {
        bail!("{what}: the image size {width}x{height} is empty");
    }
    let side = u64::from(MAX_IMAGE_SIDE);
    if width > side || height > side || width.saturating_mul(height) > MAX_IMAGE_PIXELS {
        bail!(
            "{what}: the image size {width}x{height} exceeds iron's bound ({MAX_IMAGE_SIDE} \
             pixels a side, {} megapixels in all); downscale the photos or fix the size",
            MAX_IMAGE_PIXELS >> 20
        );
    }
    Ok(())
}

/// Checks a user-set size `value` of `option` against `1..=max`.
pub fn check_size(option: &str, value: usize, max: usize) -> Result<()> {
    check_range(option, value, 1, max)
}

/// Checks a user-set value `value` of `option` against `min..=max`.
pub fn check_range<T: PartialOrd + std::fmt::Display + Copy>(
    option: &str,
    value: T,
    min: T,
    max: T,
) -> Result<()> {
    if !(min <= value && value <= max) {
        bail!("{option} {value} is out of range: it must be between {min} and {max}");
    }
    Ok(())
}

/// The memory this machine has available for a new allocation, in bytes (`MemAvailable` of
/// `/proc/meminfo`), or `None` where the system does not say.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib.saturating_mul(1024))
}

/// Refuses work estimated to need `bytes` of memory when that is more than the machine has
/// available (when it says), naming `what` and the option that sets its size.
pub fn check_memory(bytes: u64, what: &str, option: &str) -> Result<()> {
    if let Some(free) = available_memory()
        && bytes > free
    {
        bail!(
            "{what} needs about {:.1} GiB of memory, more than the {:.1} GiB available; lower \
             {option}",
            bytes as f64 / f64::from(1u32 << 30),
            free as f64 / f64::from(1u32 << 30)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn absurd_image_sizes_are_refused_and_real_ones_accepted() {
        check_image_size(4032, 3024, "photo").unwrap();
        check_image_size(16320, 12240, "photo").unwrap();
        for (w, h) in [(0, 10), (4_000_000_000, 1), (32_769, 2), (20_000, 20_000)] {
            assert!(check_image_size(w, h, "photo").is_err(), "{w}x{h}");
        }
    }

    #[test]
    fn sizes_are_bounded_on_both_sides() {
        check_size("--resolution", 512, MAX_GRID_RESOLUTION).unwrap();
        assert!(check_size("--resolution", 0, MAX_GRID_RESOLUTION).is_err());
        let err = check_size("--resolution", 100_000, MAX_GRID_RESOLUTION).unwrap_err();
        assert!(err.to_string().contains("--resolution 100000"), "{err}");
    }

    #[test]
    fn more_memory_than_the_machine_has_is_refused() {
        if available_memory().is_some() {
            assert!(check_memory(u64::MAX, "the grid", "--resolution").is_err());
            check_memory(1 << 20, "the grid", "--resolution").unwrap();
        }
    }
}
