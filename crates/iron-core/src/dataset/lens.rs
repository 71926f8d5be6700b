//! Lens distortion of imported cameras and the image resampling that removes it or downscales.
//!
//! IRON's cameras are pinholes. Imported cameras with distortion keep their `K` (fx, fy, cx, cy)
//! and size; their images are **undistorted by inverse mapping**: every pixel centre of the
//! output pinhole image is taken to normalized coordinates with `K⁻¹`, distorted with the
//! source model, mapped back with `K` and sampled bilinearly from the photo (black outside it).
//! Only the forward model is needed, so no iterative inversion. Downscaling is an exact area
//! (box) filter, after undistortion.
//!
//! Pixel convention (this crate's and COLMAP's): pixel (i, j) covers [i, i+1) x [j, j+1), its
//! centre is (i + 0.5, j + 0.5). An image scaled from W to W' = s·W maps every continuous
//! coordinate u to s·u, so the intrinsics scale as `fx' = s·fx`, `cx' = s·cx` — no half-pixel
//! shift, which the (cx + 0.5)·s − 0.5 formula would need only for centre-at-integer
//! conventions.

use glam::{DMat3, DVec2, DVec3};

use crate::image::Image;

/// A lens distortion model on normalized image coordinates `(x/z, y/z)`, after COLMAP's models.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Distortion {
    /// A pinhole: nothing to undo.
    None,
    /// `x_d = x (1 + k1 r² + k2 r⁴)` (COLMAP SIMPLE_RADIAL with k2 = 0, RADIAL).
    Radial { k1: f64, k2: f64 },
    /// OpenCV's rational radial + tangential model (COLMAP OPENCV with k3..k6 = 0, FULL_OPENCV;
    /// instant-ngp's k1 k2 p1 p2): radial factor
    /// `(1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)`, `k = [k1..k6]`, `p = [p1, p2]`.
    OpenCv { k: [f64; 6], p: [f64; 2] },
    /// Equidistant fisheye: `θ = atan r`, `θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`, point
    /// scaled by `θ_d / r` (COLMAP OPENCV_FISHEYE, SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE).
    Fisheye { k: [f64; 4] },
    /// The FOV model of Devernay and Faugeras: `r_d = atan(2 r tan(ω/2)) / ω` (COLMAP FOV).
    Fov { omega: f64 },
}

impl Distortion {
    /// Whether the model is the identity.
    pub fn is_none(&self) -> bool {
        match *self {
            Self::None => true,
            Self::Radial { k1, k2 } => k1 == 0.0 && k2 == 0.0,
            Self::OpenCv { k, p } => k.iter().chain(p.iter()).all(|&v| v == 0.0),
            Self::Fisheye { .. } | Self::Fov { .. } => false,
        }
    }

    /// Distorts normalized coordinates (a pinhole's `K⁻¹ [u, v, 1]`).
    pub fn distort(&self, n: DVec2) -> DVec2 {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        match *self {
            Self::None => n,
            Self::Radial { k1, k2 } => n * (1.0 + k1 * r2 + k2 * r2 * r2),
            Self::OpenCv { k, p } => {
                let r4 = r2 * r2;
                let r6 = r4 * r2;
                let radial = (1.0 + k[0] * r2 + k[1] * r4 + k[2] * r6)
                    / (1.0 + k[3] * r2 + k[4] * r4 + k[5] * r6);
                let xy = x * y;
                DVec2::new(
                    x * radial + 2.0 * p[0] * xy + p[1] * (r2 + 2.0 * x * x),
                    y * radial + 2.0 * p[1] * xy + p[0] * (r2 + 2.0 * y * y),
                )
            }
            Self::Fisheye { k } => {
                let r = r2.sqrt();
                if r < 1e-12 {
                    return n;
                }
                let t = r.atan();
                let t2 = t * t;
                let td = t * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))));
                n * (td / r)
            }
            Self::Fov { omega } => {
                let r = r2.sqrt();
                if omega.abs() < 1e-9 || r < 1e-12 {
                    return n;
                }
                let rd = (2.0 * r * (0.5 * omega).tan()).atan() / omega;
                n * (rd / r)
            }
        }
    }
}

/// Bilinear sample of channel-interleaved `img` at continuous coordinates `q` (pixel centres at
/// +0.5); `None` outside [0, W] x [0, H]. Coordinates within half a pixel of the border clamp.
pub fn sample_bilinear(img: &Image, q: DVec2, out: &mut [f32]) -> bool {
    let (w, h) = (img.width as f64, img.height as f64);
    if !(q.x >= 0.0 && q.y >= 0.0 && q.x <= w && q.y <= h) {
        return false;
    }
    let x = (q.x - 0.5).clamp(0.0, w - 1.0);
    let y = (q.y - 0.5).clamp(0.0, h - 1.0);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    for (c, o) in out.iter_mut().enumerate() {
        let a = img.get(x0, y0, c) * (1.0 - fx) + img.get(x1, y0, c) * fx;
        let b = img.get(x0, y1, c) * (1.0 - fx) + img.get(x1, y1, c) * fx;
        *o = a * (1.0 - fy) + b * fy;
    }
    true
}

/// The pinhole image of a distorted photo with the same `k` and size (inverse mapping,
/// bilinear, black outside the photo; see the module documentation).
pub fn undistort(img: &Image, k: DMat3, d: &Distortion) -> Image {
    if d.is_none() {
        return img.clone();
    }
    let kinv = k.inverse();
    let c = img.channels;
    let mut out = Image::new(img.width, img.height, c);
    let mut px = vec![0.0f32; c];
    for j in 0..img.height {
        for i in 0..img.width {
            let n = kinv * DVec3::new(i as f64 + 0.5, j as f64 + 0.5, 1.0);
            let nd = d.distort(DVec2::new(n.x / n.z, n.y / n.z));
            let q = k * nd.extend(1.0);
            if sample_bilinear(img, DVec2::new(q.x, q.y), &mut px) {
                out.pixel_mut(i, j).copy_from_slice(&px);
            }
        }
    }
    out
}

/// Output size for `--max-size`: the longer side becomes at most `max_size`, aspect kept
/// (rounded to whole pixels, at least 1). Unchanged when it already fits.
pub fn fit_size(width: u32, height: u32, max_size: Option<u32>) -> (u32, u32) {
    match max_size {
        Some(m) if width.max(height) > m && m > 0 => {
            let s = m as f64 / width.max(height) as f64;
            let w = ((width as f64 * s).round() as u32).clamp(1, m);
            let h = ((height as f64 * s).round() as u32).clamp(1, m);
            (w, h)
        }
        _ => (width, height),
    }
}

/// Intrinsics for an image resized from `from` to `to` pixels: row x scales by `to.0 / from.0`,
/// row y by `to.1 / from.1` (corner-origin convention, see the module documentation).
pub fn scale_intrinsics(k: DMat3, from: (u32, u32), to: (u32, u32)) -> DMat3 {
    let sx = to.0 as f64 / from.0 as f64;
    let sy = to.1 as f64 / from.1 as f64;
    DMat3::from_diagonal(DVec3::new(sx, sy, 1.0)) * k
}

/// One axis of an area resize: for each output pixel, the (source index, weight) pairs of the
/// source interval it covers, weights summing to 1.
fn box_weights(from: usize, to: usize) -> Vec<Vec<(usize, f32)>> {
    let ratio = from as f64 / to as f64;
    (0..to)
        .map(|o| {
            let (a, b) = (o as f64 * ratio, (o + 1) as f64 * ratio);
            let mut w = Vec::new();
            let mut s = a.floor() as usize;
            while (s as f64) < b && s < from {
                let overlap = (b.min(s as f64 + 1.0) - a.max(s as f64)).max(0.0);
                if overlap > 0.0 {
                    w.push((s, (overlap / ratio) as f32));
                }
                s += 1;
            }
            w
        })
        .collect()
}

/// Area-averaging (box filter) resize to `width` x `height`: output pixel [i, i+1) averages the
/// source interval [i·W/W', (i+1)·W/W'), so continuous coordinates scale exactly and
/// [`scale_intrinsics`] gives the matching camera. Meant for downscaling.
pub fn resize_area(img: &Image, width: usize, height: usize) -> Image {
    if (width, height) == img.size() {
        return img.clone();
    }
    let c = img.channels;
    let wx = box_weights(img.width, width);
    let wy = box_weights(img.height, height);
    let mut tmp = Image::new(width, img.height, c);
    for y in 0..img.height {
        for (x, ws) in wx.iter().enumerate() {
            for ch in 0..c {
                let v: f32 = ws.iter().map(|&(s, w)| img.get(s, y, ch) * w).sum();
                tmp.pixel_mut(x, y)[ch] = v;
            }
        }
    }
    let mut out = Image::new(width, height, c);
    for (y, ws) in wy.iter().enumerate() {
        for x in 0..width {
            for ch in 0..c {
                let v: f32 = ws.iter().map(|&(s, w)| tmp.get(x, s, ch) * w).sum();
                out.pixel_mut(x, y)[ch] = v;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;

    #[test]
    fn downscaled_image_content_matches_scaled_intrinsics() {
        // Image value = the continuous x (channel 0) and y (channel 1) coordinate of each pixel
        // centre. After an area resize, the value at an output pixel centre is the source
        // coordinate it stands for; the scaled K must map the same 3D point there.
        let (w, h) = (60usize, 45usize);
        let img = Image::from_fn(w, h, 2, |x, y, c| {
            if c == 0 {
                x as f32 + 0.5
            } else {
                y as f32 + 0.5
            }
        });
        let cam = Camera::look_at(
            DVec3::new(0.3, -2.0, 0.5),
            DVec3::ZERO,
            DVec3::Z,
            50.0,
            w as u32,
            h as u32,
        );
        assert_eq!(fit_size(w as u32, h as u32, Some(24)), (24, 18));
        assert_eq!(fit_size(w as u32, h as u32, Some(100)), (60, 45));
        // Integer factor 3: exact. Factor 0.4: the box average of pixel-centre samples is off
        // by at most a fraction of a source pixel (a half-weighted border pixel), no drift.
        for (max, tol) in [(20u32, 1e-4), (24, 0.08)] {
            let to = fit_size(w as u32, h as u32, Some(max));
            let small = resize_area(&img, to.0 as usize, to.1 as usize);
            let k2 = scale_intrinsics(cam.k, (w as u32, h as u32), to);
            let cam2 = Camera {
                k: k2,
                width: to.0,
                height: to.1,
                ..cam.clone()
            };
            for (i, j) in [
                (0usize, 0usize),
                (5, 7),
                (to.0 as usize - 1, to.1 as usize - 1),
                (12, 9),
            ] {
                // The 3D point seen at the centre of output pixel (i, j)...
                let p = cam2.pixel_ray(i as u32, j as u32).at(2.0);
                let (q, _) = cam.project(p).unwrap();
                // ...is where the source image's coordinate says it comes from.
                let got = DVec2::new(small.get(i, j, 0) as f64, small.get(i, j, 1) as f64);
                assert!(
                    (got - q).length() < tol,
                    "{max}: pixel ({i},{j}): {got:?} vs {q:?}"
                );
            }
        }
        // Box weights sum to one.
        for ws in box_weights(45, 18) {
            assert!((ws.iter().map(|w| w.1).sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn undistortion_samples_where_the_distorted_camera_sees_the_point() {
        let k = DMat3::from_cols(
            DVec3::new(40.0, 0.0, 0.0),
            DVec3::new(0.0, 42.0, 0.0),
            DVec3::new(31.0, 23.5, 1.0),
        );
        let d = Distortion::OpenCv {
            k: [-0.2, 0.05, 0.0, 0.0, 0.0, 0.0],
            p: [0.001, -0.002],
        };
        // A photo whose value is its own continuous coordinate: the undistorted image then holds,
        // at each pixel, the photo coordinate it was sampled from = the distorted projection.
        let img = Image::from_fn(64, 48, 2, |x, y, c| {
            if c == 0 {
                x as f32 + 0.5
            } else {
                y as f32 + 0.5
            }
        });
        let u = undistort(&img, k, &d);
        for (i, j) in [(32usize, 24usize), (10, 10), (50, 40)] {
            let n = k.inverse() * DVec3::new(i as f64 + 0.5, j as f64 + 0.5, 1.0);
            let q = k * d.distort(DVec2::new(n.x, n.y)).extend(1.0);
            let got = DVec2::new(u.get(i, j, 0) as f64, u.get(i, j, 1) as f64);
            assert!(
                (got - DVec2::new(q.x, q.y)).length() < 1e-3,
                "{got:?} vs {q:?}"
            );
        }
        // The identity models leave the image alone; fisheye and FOV bend towards the centre.
        assert!(Distortion::Radial { k1: 0.0, k2: 0.0 }.is_none());
        let far = DVec2::new(0.8, 0.0);
        assert!(Distortion::Fisheye { k: [0.0; 4] }.distort(far).x < 0.8);
        assert!(Distortion::Fov { omega: 0.9 }.distort(far).x < 0.8);
    }
}
