//! IDR / NeuS cameras: `cameras_sphere.npz` with `world_mat_i` (the projection `P = K [R | t]`,
//! 3x4 or 4x4, world to pixels in OpenCV axes) and `scale_mat_i` (normalized → world: a uniform
//! scale and translation that maps the unit sphere onto the object's bounding sphere).
//!
//! View i is the i-th image of the image folder in sorted order (as NeuS loads them). P is
//! decomposed into K (upper triangular, positive diagonal, `K[2][2] = 1`) and a rotation with
//! an RQ decomposition ([`decompose_projection`]).

use std::path::Path;

use anyhow::{Result, anyhow, bail};
use glam::{DMat3, DVec3};

use crate::camera::Camera;

use super::import::{SourceScene, SourceView};
use super::lens::Distortion;
use super::normalize::Sphere;
use super::npy::{NpyArray, read_npz};

/// Splits a 3x4 projection matrix (row-major rows) into `(K, R, t)` with `P ∝ K [R | t]`,
/// K upper triangular with positive diagonal and `K[2][2] = 1`, R a rotation (det +1).
///
/// RQ decomposition through the upper Cholesky factor of `M Mᵀ` (M the left 3x3 block):
/// `M Mᵀ = λ² K Kᵀ`, so that factor is `|λ| K`; then `R = (|λ| K)⁻¹ M`, and the sign of λ is
/// fixed so that det R = +1.
pub fn decompose_projection(p: [[f64; 4]; 3]) -> Result<(DMat3, DMat3, DVec3)> {
    let m = DMat3::from_cols(
        DVec3::new(p[0][0], p[1][0], p[2][0]),
        DVec3::new(p[0][1], p[1][1], p[2][1]),
        DVec3::new(p[0][2], p[1][2], p[2][2]),
    );
    let p4 = DVec3::new(p[0][3], p[1][3], p[2][3]);
    if !m.is_finite() || !p4.is_finite() || m.determinant().abs() < 1e-300 {
        bail!("the projection matrix is singular or not finite");
    }
    let a = m * m.transpose();
    let at = |r: usize, c: usize| a.col(c)[r];
    let u22 = at(2, 2).sqrt();
    let u12 = at(1, 2) / u22;
    let u02 = at(0, 2) / u22;
    let u11 = (at(1, 1) - u12 * u12).sqrt();
    let u01 = (at(0, 1) - u02 * u12) / u11;
    let u00 = (at(0, 0) - u01 * u01 - u02 * u02).sqrt();
    let u = DMat3::from_cols(
        DVec3::new(u00, 0.0, 0.0),
        DVec3::new(u01, u11, 0.0),
        DVec3::new(u02, u12, u22),
    );
    if !u.is_finite() {
        bail!("the projection matrix is degenerate (no positive-definite K Kᵀ)");
    }
    let ui = u.inverse();
    let mut r = ui * m;
    let mut t = ui * p4;
    if r.determinant() < 0.0 {
        r = -r;
        t = -t;
    }
    let k = u * (1.0 / u22);
    Ok((k, r, t))
}

fn mat(a: &NpyArray, key: &str) -> Result<[[f64; 4]; 4]> {
    let rows = match a.shape.as_slice() {
        [3, 4] => 3,
        [4, 4] => 4,
        s => bail!("{key} has shape {s:?}, expected 4x4 or 3x4"),
    };
    let mut m = [[0.0; 4]; 4];
    m[3][3] = 1.0;
    for r in 0..rows {
        for c in 0..4 {
            m[r][c] = a.data[r * 4 + c];
        }
    }
    Ok(m)
}

/// Reads `cameras_sphere.npz` (or a folder holding it) with photos in `images_dir` (default:
/// the `image/` folder beside the npz), sorted by name: view i ↔ `world_mat_i`.
///
/// The cameras stay in the world frame of `world_mat`; `scale_mat_0`, when present, becomes the
/// scene's own bounding sphere (`format_sphere`): centre its translation, radius its scale.
/// Fails when counts differ, a matrix is missing or singular, or `scale_mat` is not a uniform
/// scale plus translation.
pub fn source_scene(input: &Path, images_dir: Option<&Path>) -> Result<SourceScene> {
    let npz = if input.is_dir() {
        input.join("cameras_sphere.npz")
    } else {
        input.to_path_buf()
    };
    let arrays = read_npz(&npz)?;
    let root = npz.parent().unwrap_or(Path::new("."));
    let images_dir = images_dir.map_or_else(|| root.join("image"), Path::to_path_buf);
    let mut photos: Vec<String> = std::fs::read_dir(&images_dir)
        .map_err(|e| anyhow!("cannot list images {}: {e}", images_dir.display()))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| {
            let l = n.to_ascii_lowercase();
            !n.starts_with('.')
                && [".png", ".jpg", ".jpeg", ".exr"]
                    .iter()
                    .any(|e| l.ends_with(e))
        })
        .collect();
    photos.sort();
    let count = (0..)
        .take_while(|i| arrays.contains_key(&format!("world_mat_{i}")))
        .count();
    if count == 0 {
        bail!(
            "{}: no world_mat_0 (keys: {:?})",
            npz.display(),
            arrays.keys().collect::<Vec<_>>()
        );
    }
    if count != photos.len() {
        bail!(
            "{}: {count} cameras (world_mat_0..{}) but {} images in {}",
            npz.display(),
            count - 1,
            photos.len(),
            images_dir.display()
        );
    }
    let format_sphere = match arrays.get("scale_mat_0") {
        None => None,
        Some(a) => {
            let s = mat(a, "scale_mat_0").map_err(|e| anyhow!("{}: {e}", npz.display()))?;
            let r = s[0][0];
            let uniform = (s[1][1] - r).abs() <= 1e-9 * r.abs()
                && (s[2][2] - r).abs() <= 1e-9 * r.abs()
                && [
                    s[0][1], s[0][2], s[1][0], s[1][2], s[2][0], s[2][1], s[3][0], s[3][1], s[3][2],
                ]
                .iter()
                .all(|v| v.abs() <= 1e-12 * r.abs());
            if !(uniform && r > 0.0 && (s[3][3] - 1.0).abs() < 1e-12) {
                bail!(
                    "{}: scale_mat_0 is not a uniform scale plus translation: {s:?}",
                    npz.display()
                );
            }
            Some(Sphere {
                center: DVec3::new(s[0][3], s[1][3], s[2][3]),
                radius: r,
            })
        }
    };
    let mut views = Vec::with_capacity(count);
    for (i, name) in photos.iter().enumerate() {
        let key = format!("world_mat_{i}");
        let w = mat(&arrays[&key], &key).map_err(|e| anyhow!("{}: {e}", npz.display()))?;
        let (k, r, t) = decompose_projection([w[0], w[1], w[2]])
            .map_err(|e| anyhow!("{}: {key}: {e}", npz.display()))?;
        let path = crate::paths::join_inside(&images_dir, name)
            .map_err(|e| anyhow!("{}: {e:#}", images_dir.display()))?;
        let (wd, ht) = image::image_dimensions(&path)
            .or_else(|_| {
                crate::image::read_image(&path, crate::image::ChannelMode::Rgb)
                    .map(|im| (im.width as u32, im.height as u32))
            })
            .map_err(|e| anyhow!("cannot read the size of {}: {e}", path.display()))?;
        views.push(SourceView {
            name: name.clone(),
            image: path,
            camera: Camera {
                width: wd,
                height: ht,
                k,
                rotation: r,
                translation: t,
            },
            distortion: Distortion::None,
        });
    }
    Ok(SourceScene {
        description: format!("IDR/NeuS cameras {}", npz.display()),
        views,
        points: Vec::new(),
        format_sphere,
    })
}

/// `world_mat = K [R | t]` (4x4, last row 0 0 0 1) of a camera, as IDR stores it.
pub fn world_mat(cam: &Camera) -> [[f64; 4]; 4] {
    let mut o = [[0.0; 4]; 4];
    for r in 0..3 {
        let kr = cam.k.row(r);
        for c in 0..3 {
            o[r][c] = kr.dot(cam.rotation.col(c));
        }
        o[r][3] = kr.dot(cam.translation);
    }
    o[3][3] = 1.0;
    o
}

/// The same as an [`NpyArray`] of shape (4, 4).
pub fn mat_array(m: &[[f64; 4]; 4]) -> NpyArray {
    NpyArray {
        shape: vec![4, 4],
        data: m.iter().flatten().copied().collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rq_recovers_k_r_t_from_a_scaled_projection() {
        let mut cam = Camera::look_at(
            DVec3::new(1.0, 2.0, -3.0),
            DVec3::ZERO,
            DVec3::Y,
            35.0,
            800,
            600,
        );
        cam.k.y_axis.x = 0.5; // skew survives
        cam.k.z_axis.y = 310.0;
        let w = world_mat(&cam);
        for lambda in [1.0, -2.5, 1e-3] {
            let p = [0, 1, 2].map(|r| w[r].map(|v| v * lambda));
            let (k, r, t) = decompose_projection(p).unwrap();
            assert!(
                (k - cam.k).to_cols_array().iter().all(|v| v.abs() < 1e-9),
                "{k:?}"
            );
            assert!(
                (r - cam.rotation)
                    .to_cols_array()
                    .iter()
                    .all(|v| v.abs() < 1e-12)
            );
            assert!((t - cam.translation).length() < 1e-12);
        }
    }
}
