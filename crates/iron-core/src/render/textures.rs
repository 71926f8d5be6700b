//! Material texture maps for the reference renderer.

use crate::brdf::Material;
use crate::image::Image;
use glam::DVec2;

/// Linear material maps addressed by OBJ-convention UVs (u right, v up; v = 0 is the bottom
/// row of the image). Sampling is bilinear with clamping at the borders.
#[derive(Clone, Debug)]
pub struct MaterialTextures {
    /// Linear diffuse albedo, 3 channels.
    pub diffuse: Image,
    /// Linear specular albedo, 1 (grey) or 3 channels.
    pub specular: Image,
    /// GGX alpha, 1 channel (the first channel is used if more).
    pub roughness: Image,
}

impl MaterialTextures {
    /// The material at texture coordinate `uv`.
    pub fn sample(&self, uv: DVec2) -> Material {
        let d = bilinear(&self.diffuse, uv);
        let s = bilinear(&self.specular, uv);
        let r = bilinear(&self.roughness, uv);
        let grey_or =
            |v: &[f64; 4], c: usize, img: &Image| if img.channels >= 3 { v[c] } else { v[0] };
        Material {
            diffuse: std::array::from_fn(|c| grey_or(&d, c, &self.diffuse)),
            specular: std::array::from_fn(|c| grey_or(&s, c, &self.specular)),
            roughness: r[0],
        }
    }
}

/// Bilinear lookup of up to 4 channels at OBJ-convention `uv`, texel centres at (i + 0.5) / w.
pub fn bilinear(img: &Image, uv: DVec2) -> [f64; 4] {
    let x = (uv.x * img.width as f64 - 0.5).clamp(0.0, (img.width - 1) as f64);
    let y = ((1.0 - uv.y) * img.height as f64 - 0.5).clamp(0.0, (img.height - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let mut out = [0.0; 4];
    for (c, o) in out.iter_mut().enumerate().take(img.channels.min(4)) {
        let p = |x: usize, y: usize| img.pixel(x, y)[c] as f64;
        let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
        let bottom = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
        *o = top * (1.0 - fy) + bottom * fy;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_hits_texel_centres_and_interpolates_between() {
        let mut img = Image::new(2, 2, 1);
        // Row 0 is the top of the image (v = 1).
        img.data.copy_from_slice(&[0.0, 1.0, 2.0, 3.0]);
        assert_eq!(bilinear(&img, DVec2::new(0.25, 0.75))[0], 0.0);
        assert_eq!(bilinear(&img, DVec2::new(0.75, 0.75))[0], 1.0);
        assert_eq!(bilinear(&img, DVec2::new(0.25, 0.25))[0], 2.0);
        assert!((bilinear(&img, DVec2::new(0.5, 0.5))[0] - 1.5).abs() < 1e-12);
        // Clamped outside.
        assert_eq!(bilinear(&img, DVec2::new(-1.0, 2.0))[0], 0.0);
    }
}
