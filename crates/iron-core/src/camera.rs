//! Pinhole cameras in the OpenCV convention (x right, y down, z forward) and their rays.
//!
//! A pixel (i, j) (column i, row j) covers [i, i+1) x [j, j+1) in continuous image coordinates,
//! so its centre is (i + 0.5, j + 0.5). No lens distortion.

use anyhow::{Result, bail};
use glam::{DMat3, DMat4, DVec2, DVec3, DVec4};

/// A ray `origin + t * dir`, `dir` of unit length, in world units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: DVec3,
    pub dir: DVec3,
}

impl Ray {
    /// The point at distance `t` along the ray.
    pub fn at(&self, t: f64) -> DVec3 {
        self.origin + self.dir * t
    }
}

/// A pinhole camera: intrinsics `k` (pixels) and a rigid world-to-camera transform.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels.
    pub k: DMat3,
    /// Rotation world -> camera (orthonormal, det +1).
    pub rotation: DMat3,
    /// Translation world -> camera: x_cam = rotation * x_world + translation.
    pub translation: DVec3,
}

/// Tolerance on orthonormality of a W2C rotation block.
const RIGID_TOLERANCE: f64 = 1e-4;

impl Camera {
    /// Builds a camera from IRON's row-major 4x4 `K` and `W2C` and the image size.
    ///
    /// Fails when the size is beyond [`crate::limits::check_image_size`], K is not an
    /// upper-triangular pinhole matrix with focal lengths in pixels that make sense for the size
    /// ([`crate::limits::MIN_FOCAL_FRACTION`] to [`crate::limits::MAX_FOCAL_MULTIPLE`] times the
    /// longer side), or W2C is not rigid (rotation orthonormal with determinant +1, last row 0 0 0 1).
    pub fn from_iron(k: &[f64; 16], w2c: &[f64; 16], width: u32, height: u32) -> Result<Self> {
        if let Some(v) = k.iter().chain(w2c.iter()).find(|v| !v.is_finite()) {
            bail!("K or W2C contains a non-finite value ({v})");
        }
        crate::limits::check_image_size(u64::from(width), u64::from(height), "img_size")?;
        let kk = DMat4::from_cols_array(k).transpose();
        let m = DMat4::from_cols_array(w2c).transpose();
        let kmat = DMat3::from_mat4(kk);
        if kmat.x_axis.y != 0.0 || kmat.x_axis.z != 0.0 || kmat.y_axis.z != 0.0 {
            bail!("K is not an upper-triangular pinhole matrix: {k:?}");
        }
        if (kmat.z_axis.z - 1.0).abs() > 1e-9 {
            bail!("K[2][2] must be 1, found {}", kmat.z_axis.z);
        }
        if kmat.x_axis.x <= 0.0 || kmat.y_axis.y <= 0.0 {
            bail!(
                "K has non-positive focal lengths fx = {}, fy = {}",
                kmat.x_axis.x,
                kmat.y_axis.y
            );
        }
        let side = f64::from(width.max(height));
        let (lo, hi) = (
            crate::limits::MIN_FOCAL_FRACTION * side,
            crate::limits::MAX_FOCAL_MULTIPLE * side,
        );
        for (name, f) in [("fx", kmat.x_axis.x), ("fy", kmat.y_axis.y)] {
            if !(lo..=hi).contains(&f) {
                bail!(
                    "K has a degenerate focal length {name} = {f:e} pixels for a {width}x{height} \
                     image (expected {lo:.3} to {hi:.0}: a field of view between 0.006° and \
                     170°); K must be in pixels"
                );
            }
        }
        let margin = crate::limits::PRINCIPAL_POINT_MARGIN;
        for (name, c, size) in [
            ("cx", kmat.z_axis.x, f64::from(width)),
            ("cy", kmat.z_axis.y, f64::from(height)),
        ] {
            if !(-margin * size..=(1.0 + margin) * size).contains(&c) {
                bail!(
                    "K has its principal point {name} = {c:e} pixels far outside the \
                     {width}x{height} image (at most {margin} image sizes away); K must be in \
                     pixels"
                );
            }
        }
        let skew = kmat.y_axis.x;
        if skew.abs() > crate::limits::MAX_SKEW_RATIO * kmat.x_axis.x {
            bail!("K has a skew of {skew:e} pixels, more than fx: not a camera's intrinsics");
        }
        let last = m.row(3);
        if (last - DVec4::new(0.0, 0.0, 0.0, 1.0)).abs().max_element() > 1e-9 {
            bail!("W2C last row must be [0, 0, 0, 1], found {last:?}");
        }
        let rotation = DMat3::from_mat4(m);
        let det = rotation.determinant();
        if det.abs() < 1e-12 {
            bail!("W2C is not invertible (rotation block determinant {det:.3e})");
        }
        let ortho = (rotation * rotation.transpose() - DMat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f64, |a, v| a.max(v.abs()));
        if ortho > RIGID_TOLERANCE || (det - 1.0).abs() > RIGID_TOLERANCE {
            bail!(
                "W2C is not rigid: its rotation block has |R R^T - I| = {ortho:.3e} and det {det:.6} \
                 (expected an orthonormal rotation with det +1; scale or reflection is not allowed)"
            );
        }
        Ok(Self {
            width,
            height,
            k: kmat,
            rotation,
            translation: m.w_axis.truncate(),
        })
    }

    /// A camera at `eye` looking at `target`, with `up` roughly the world's up direction (the
    /// image's y axis points away from it), horizontal field of view `fov_x_deg`.
    pub fn look_at(
        eye: DVec3,
        target: DVec3,
        up: DVec3,
        fov_x_deg: f64,
        width: u32,
        height: u32,
    ) -> Self {
        let z = (target - eye).normalize();
        let mut x = z.cross(up);
        if x.length_squared() < 1e-12 {
            x = z.any_orthonormal_vector();
        }
        let x = x.normalize();
        let y = z.cross(x);
        let rotation = DMat3::from_cols(x, y, z).transpose();
        let fx = 0.5 * width as f64 / (0.5 * fov_x_deg.to_radians()).tan();
        let k = DMat3::from_cols(
            DVec3::new(fx, 0.0, 0.0),
            DVec3::new(0.0, fx, 0.0),
            DVec3::new(0.5 * width as f64, 0.5 * height as f64, 1.0),
        );
        Self {
            width,
            height,
            k,
            rotation,
            translation: -(rotation * eye),
        }
    }

    /// Row-major 4x4 K as stored in `cam_dict_norm.json`.
    pub fn k_row_major(&self) -> [f64; 16] {
        DMat4::from_mat3(self.k).transpose().to_cols_array()
    }

    /// Row-major 4x4 W2C as stored in `cam_dict_norm.json`.
    pub fn w2c_row_major(&self) -> [f64; 16] {
        let mut m = DMat4::from_mat3(self.rotation);
        m.w_axis = self.translation.extend(1.0);
        m.transpose().to_cols_array()
    }

    /// Camera centre (also the flash position) in world coordinates.
    pub fn center(&self) -> DVec3 {
        -(self.rotation.transpose() * self.translation)
    }

    /// Unit viewing direction (camera +z) in world coordinates.
    pub fn forward(&self) -> DVec3 {
        self.rotation.row(2)
    }

    /// World-space ray through the continuous image point `(u, v)` (pixel centres at +0.5).
    pub fn ray(&self, u: f64, v: f64) -> Ray {
        let d_cam = self.k.inverse() * DVec3::new(u, v, 1.0);
        Ray {
            origin: self.center(),
            dir: (self.rotation.transpose() * d_cam).normalize(),
        }
    }

    /// Ray through the centre of pixel (column `i`, row `j`).
    pub fn pixel_ray(&self, i: u32, j: u32) -> Ray {
        self.ray(i as f64 + 0.5, j as f64 + 0.5)
    }

    /// Projects a world point to continuous image coordinates and its camera-space depth z.
    /// Returns `None` for points at or behind the camera plane.
    pub fn project(&self, p: DVec3) -> Option<(DVec2, f64)> {
        let pc = self.rotation * p + self.translation;
        if pc.z <= 1e-12 {
            return None;
        }
        let q = self.k * (pc / pc.z);
        Some((DVec2::new(q.x, q.y), pc.z))
    }

    /// This camera turned about its own centre by `turn` (a rotation of world directions) and
    /// its centre moved by `shift`: `R' = R·turnᵀ`, `C' = C + shift`, so that the ray of a pixel
    /// has direction `turn·d` from `C + shift`. Pose noise and pose corrections are both this
    /// change.
    pub fn with_pose_change(&self, turn: DMat3, shift: DVec3) -> Self {
        let rotation = self.rotation * turn.transpose();
        let center = self.center() + shift;
        Self {
            rotation,
            translation: -(rotation * center),
            ..self.clone()
        }
    }

    /// Camera-space depth (z) of a world point.
    pub fn depth(&self, p: DVec3) -> f64 {
        (self.rotation * p + self.translation).z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::look_at(
            DVec3::new(1.0, -2.0, 2.5),
            DVec3::ZERO,
            DVec3::Z,
            40.0,
            64,
            48,
        )
    }

    #[test]
    fn ray_and_projection_are_inverse() {
        let c = cam();
        for (u, v) in [(0.5, 0.5), (31.5, 20.25), (63.5, 47.5), (10.0, 40.0)] {
            let r = c.ray(u, v);
            let (q, z) = c.project(r.at(2.7)).unwrap();
            assert!((q - DVec2::new(u, v)).length() < 1e-9, "{q:?} vs {u},{v}");
            assert!(z > 0.0);
        }
    }

    #[test]
    fn look_at_centre_pixel_sees_target_and_round_trips_through_iron_matrices() {
        let c = cam();
        let (q, _) = c.project(DVec3::ZERO).unwrap();
        assert!((q - DVec2::new(32.0, 24.0)).length() < 1e-9);
        assert!((c.center() - DVec3::new(1.0, -2.0, 2.5)).length() < 1e-12);
        let back = Camera::from_iron(&c.k_row_major(), &c.w2c_row_major(), 64, 48).unwrap();
        assert!((back.center() - c.center()).length() < 1e-12);
        assert_eq!(back.k, c.k);
    }

    #[test]
    fn opencv_axes_y_down() {
        // A camera looking along +x from the origin side with world z up: image y grows downwards,
        // so a point above the target projects to a smaller row.
        let c = Camera::look_at(
            DVec3::new(-3.0, 0.0, 0.0),
            DVec3::ZERO,
            DVec3::Z,
            60.0,
            32,
            32,
        );
        let (up, _) = c.project(DVec3::new(0.0, 0.0, 0.5)).unwrap();
        assert!(up.y < 16.0);
        // x right: world -y is to the right when looking along +x with z up.
        let (right, _) = c.project(DVec3::new(0.0, -0.5, 0.0)).unwrap();
        assert!(right.x > 16.0);
    }

    #[test]
    fn rejects_non_rigid_and_singular_w2c() {
        let c = cam();
        let k = c.k_row_major();
        let mut w = c.w2c_row_major();
        w[0] *= 2.0;
        assert!(
            Camera::from_iron(&k, &w, 64, 48)
                .unwrap_err()
                .to_string()
                .contains("not rigid")
        );
        let zero = [0.0; 16];
        let mut z = zero;
        z[15] = 1.0;
        assert!(
            Camera::from_iron(&k, &z, 64, 48)
                .unwrap_err()
                .to_string()
                .contains("not invertible")
        );
        let mut n = c.w2c_row_major();
        n[3] = f64::NAN;
        assert!(
            Camera::from_iron(&k, &n, 64, 48)
                .unwrap_err()
                .to_string()
                .contains("non-finite")
        );
    }
}
