//! Normalization of an imported scene into IRON's frame: the object inside the unit sphere.
//!
//! The transform is a similarity without rotation, `x_normalized = (x_original - center) * scale`
//! (the convention of the reference data's `normalization.json`), inverse
//! `x_original = x_normalized / scale + center`. Cameras keep their rotation; their translation
//! becomes `t' = scale (R center + t)`, i.e. the centre `C' = (C - center) * scale`.
//!
//! The sphere comes from, in order of preference: the user (`--sphere cx,cy,cz,r`), the sparse
//! points ([`robust_sphere`]), a format's own normalization (IDR's `scale_mat`), or the cameras
//! ([`sphere_from_cameras`]).

use std::path::Path;

use anyhow::{Result, anyhow, bail};
use glam::{DMat4, DVec3};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;

/// A sphere in the original (source) frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sphere {
    pub center: DVec3,
    pub radius: f64,
}

impl Sphere {
    /// Parses `cx,cy,cz,r` (the `--sphere` flag).
    pub fn parse(s: &str) -> Result<Self> {
        let v: Vec<f64> = s
            .split(',')
            .map(|x| {
                x.trim()
                    .parse::<f64>()
                    .map_err(|e| anyhow!("`{x}` is not a number ({e})"))
            })
            .collect::<Result<_>>()?;
        if v.len() != 4 || v.iter().any(|x| !x.is_finite()) || v[3] <= 0.0 {
            bail!("expected a sphere `cx,cy,cz,r` with four finite numbers and r > 0, got `{s}`");
        }
        Ok(Self {
            center: DVec3::new(v[0], v[1], v[2]),
            radius: v[3],
        })
    }
}

/// The similarity `x_normalized = (x_original - center) * scale` applied by an import.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Centre of the bounding sphere in the original frame.
    pub center: DVec3,
    /// 1 / (radius of the bounding sphere).
    pub scale: f64,
}

impl Normalization {
    /// Maps `sphere` onto the unit sphere.
    pub fn from_sphere(sphere: &Sphere) -> Self {
        Self {
            center: sphere.center,
            scale: 1.0 / sphere.radius,
        }
    }

    /// Original → normalized.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        (p - self.center) * self.scale
    }

    /// Normalized → original.
    pub fn invert(&self, p: DVec3) -> DVec3 {
        p / self.scale + self.center
    }

    /// The camera in the normalized frame (same K, size and rotation; see the module docs).
    pub fn apply_camera(&self, cam: &Camera) -> Camera {
        Camera {
            translation: (cam.rotation * self.center + cam.translation) * self.scale,
            ..cam.clone()
        }
    }

    /// Row-major 4x4 matrix original → normalized (homogeneous points).
    pub fn matrix(&self) -> [f64; 16] {
        let m = DMat4::from_scale(DVec3::splat(self.scale)) * DMat4::from_translation(-self.center);
        m.transpose().to_cols_array()
    }

    /// Row-major 4x4 matrix normalized → original.
    pub fn inverse_matrix(&self) -> [f64; 16] {
        let m = DMat4::from_translation(self.center)
            * DMat4::from_scale(DVec3::splat(1.0 / self.scale));
        m.transpose().to_cols_array()
    }
}

/// `normalization.json` as written by `iron import`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NormalizationFile {
    pub center: [f64; 3],
    pub scale: f64,
    /// `"x_normalized = (x_original - center) * scale"`.
    pub formula: String,
    /// `"x_original = x_normalized / scale + center"`.
    pub inverse_formula: String,
    /// Row-major 4x4 original → normalized.
    pub to_normalized: [f64; 16],
    /// Row-major 4x4 normalized → original (apply it to meshes to get back to the source frame).
    pub to_original: [f64; 16],
    /// The bounding sphere in the original frame, `[cx, cy, cz, r]`.
    pub sphere: [f64; 4],
    /// Where the sphere came from (e.g. `"sparse points: 1234 of 1300 kept"`).
    pub source: String,
    /// The input that was imported, e.g. `"colmap text model /data/sparse/0"`.
    pub imported_from: String,
    /// Camera axes of `cam_dict_norm.json`: always OpenCV.
    pub camera_axes: String,
    /// How well the imported cameras explain the sparse points (COLMAP's per-point mean
    /// reprojection errors), when the import had points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reprojection_error_px: Option<ReprojectionSpread>,
}

/// The spread of the sparse points' reprojection errors, in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReprojectionSpread {
    /// Number of points.
    pub points: usize,
    /// Median of their mean reprojection errors.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
}

impl ReprojectionSpread {
    /// The spread of `errors` (pixels; non-finite ones dropped); `None` without any.
    pub fn of(errors: impl IntoIterator<Item = f64>) -> Option<Self> {
        let mut e: Vec<f64> = errors.into_iter().filter(|e| e.is_finite()).collect();
        if e.is_empty() {
            return None;
        }
        e.sort_by(f64::total_cmp);
        let at = |q: f64| e[((e.len() - 1) as f64 * q).round() as usize];
        Some(Self {
            points: e.len(),
            median: at(0.5),
            p90: at(0.9),
        })
    }
}

impl NormalizationFile {
    /// The file contents for a normalization.
    pub fn new(n: &Normalization, source: &str, imported_from: &str) -> Self {
        Self {
            center: n.center.to_array(),
            scale: n.scale,
            formula: "x_normalized = (x_original - center) * scale".into(),
            inverse_formula: "x_original = x_normalized / scale + center".into(),
            to_normalized: n.matrix(),
            to_original: n.inverse_matrix(),
            sphere: [n.center.x, n.center.y, n.center.z, 1.0 / n.scale],
            source: source.into(),
            imported_from: imported_from.into(),
            camera_axes: "OpenCV (x right, y down, z forward), W2C world to camera".into(),
            reprojection_error_px: None,
        }
    }

    /// The normalization it describes.
    pub fn normalization(&self) -> Normalization {
        Normalization {
            center: DVec3::from_array(self.center),
            scale: self.scale,
        }
    }

    /// Writes it as pretty JSON.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let s = serde_json::to_string_pretty(self)?;
        std::fs::write(path, s + "\n").map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
    }

    /// Reads a `normalization.json` written by [`NormalizationFile::write`].
    pub fn read(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let s = std::fs::read_to_string(path)
            .map_err(|e| anyhow!("cannot read {}: {e}", path.display()))?;
        serde_json::from_str(&s).map_err(|e| anyhow!("{}: {e}", path.display()))
    }
}

/// Settings of [`robust_sphere`].
#[derive(Clone, Copy, Debug)]
pub struct SphereOptions {
    /// Keep points seen by at least this many images (COLMAP track length).
    pub min_track: usize,
    /// Keep points with a mean reprojection error of at most this many pixels.
    pub max_error: f64,
    /// Fraction of the remaining points that must lie inside the sphere (the rest are trimmed).
    pub keep_fraction: f64,
    /// Margin: the sphere's radius is multiplied by this.
    pub radius_scale: f64,
}

impl Default for SphereOptions {
    fn default() -> Self {
        Self {
            min_track: 3,
            max_error: 2.0,
            keep_fraction: 0.99,
            radius_scale: 1.1,
        }
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i.min(v.len() - 1)]
}

/// A bounding sphere of sparse points robust to outliers, with a description of what it did.
///
/// `points` are `(position, track length, reprojection error)`. Steps: keep points with
/// `track >= min_track` and `error <= max_error` (all points if fewer than 20 pass); a robust
/// centre, the coordinate-wise median; discard gross outliers farther than
/// `median distance + 6 · 1.4826 · MAD` from it; re-centre on the middle of the bounding box
/// of the survivors' 1st..99th percentiles per axis; the radius is the `keep_fraction`
/// quantile of the survivors' distances from that centre, times `radius_scale`.
pub fn robust_sphere(
    points: &[(DVec3, usize, f64)],
    o: &SphereOptions,
) -> Result<(Sphere, String)> {
    if points.is_empty() {
        bail!("no sparse points to bound the object; pass --sphere cx,cy,cz,r");
    }
    let good: Vec<DVec3> = points
        .iter()
        .filter(|(_, t, e)| *t >= o.min_track && *e <= o.max_error)
        .map(|p| p.0)
        .collect();
    let (pts, filter_note) = if good.len() >= 20 {
        (
            good,
            format!("track >= {} and error <= {} px", o.min_track, o.max_error),
        )
    } else {
        (
            points.iter().map(|p| p.0).collect(),
            "all points (too few passed the track/error filter)".to_owned(),
        )
    };
    let med = |f: fn(&DVec3) -> f64| median(&mut pts.iter().map(f).collect::<Vec<_>>());
    let c0 = DVec3::new(med(|p| p.x), med(|p| p.y), med(|p| p.z));
    let mut d: Vec<f64> = pts.iter().map(|p| (*p - c0).length()).collect();
    let md = median(&mut d.clone());
    let mad = median(&mut d.iter().map(|x| (x - md).abs()).collect::<Vec<_>>());
    let cut = md + 6.0 * 1.4826 * mad.max(1e-12 * md.max(1.0));
    let inl: Vec<DVec3> = pts
        .iter()
        .zip(d.drain(..))
        .filter(|(_, di)| *di <= cut)
        .map(|(p, _)| *p)
        .collect();
    let axis = |f: fn(&DVec3) -> f64| {
        let mut v: Vec<f64> = inl.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        0.5 * (quantile_sorted(&v, 0.01) + quantile_sorted(&v, 0.99))
    };
    let c = DVec3::new(axis(|p| p.x), axis(|p| p.y), axis(|p| p.z));
    let mut dist: Vec<f64> = inl.iter().map(|p| (*p - c).length()).collect();
    dist.sort_by(f64::total_cmp);
    let r = quantile_sorted(&dist, o.keep_fraction.clamp(0.0, 1.0)) * o.radius_scale;
    if !(r.is_finite() && r > 0.0) {
        bail!("the sparse points give a degenerate bounding sphere (radius {r}); pass --sphere");
    }
    let note = format!(
        "sparse points: {} of {} after filter ({filter_note}), {} after outlier removal, radius = \
         {:.1}% quantile of distances x {}",
        pts.len(),
        points.len(),
        inl.len(),
        o.keep_fraction * 100.0,
        o.radius_scale
    );
    Ok((
        Sphere {
            center: c,
            radius: r,
        },
        note,
    ))
}

/// A sphere from the cameras alone (no sparse points): centred at the point closest, in least
/// squares, to all optical axes, with the largest radius such that every camera sees the whole
/// sphere (the sphere inside each view frustum), times `radius_scale` (≤ 1 keeps it in view).
/// A heuristic for object-centred captures; pass `--sphere` when it is wrong.
pub fn sphere_from_cameras(cams: &[Camera], radius_scale: f64) -> Result<(Sphere, String)> {
    if cams.len() < 2 {
        bail!("need at least two cameras to guess the object's position; pass --sphere");
    }
    // Σ (I - d dᵀ) c = Σ (I - d dᵀ) o
    let mut a = glam::DMat3::ZERO;
    let mut b = DVec3::ZERO;
    for cam in cams {
        let d = cam.forward();
        let m = glam::DMat3::IDENTITY - glam::DMat3::from_cols(d * d.x, d * d.y, d * d.z);
        a += m;
        b += m * cam.center();
    }
    if a.determinant().abs() < 1e-9 * cams.len() as f64 {
        bail!(
            "the optical axes are (nearly) parallel, they do not meet at an object; pass --sphere"
        );
    }
    let c = a.inverse() * b;
    let mut r = f64::INFINITY;
    for cam in cams {
        r = r.min(frustum_inradius(cam, c));
    }
    if !(r.is_finite() && r > 0.0) {
        bail!("the point where the optical axes meet is not seen by every camera; pass --sphere");
    }
    Ok((
        Sphere {
            center: c,
            radius: r * radius_scale,
        },
        format!(
            "cameras: centre where the optical axes meet, radius of the largest sphere all {} cameras see x {radius_scale}",
            cams.len()
        ),
    ))
}

/// Signed distance from `p` to the nearest of the four side planes of the camera's frustum
/// (positive inside); negative when `p` is outside the frustum or behind the camera.
pub fn frustum_inradius(cam: &Camera, p: DVec3) -> f64 {
    let (w, h) = (cam.width as f64, cam.height as f64);
    let o = cam.center();
    let corner = |u: f64, v: f64| cam.ray(u, v).dir;
    let cs = [
        corner(0.0, 0.0),
        corner(w, 0.0),
        corner(w, h),
        corner(0.0, h),
    ];
    let inside = cam.forward();
    let mut r = f64::INFINITY;
    for i in 0..4 {
        let mut n = cs[i].cross(cs[(i + 1) % 4]).normalize();
        if n.dot(inside) < 0.0 {
            n = -n;
        }
        r = r.min((p - o).dot(n));
    }
    if cam.depth(p) <= 0.0 { -r.abs() } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_normalization_keeps_projections() {
        let cam = Camera::look_at(
            DVec3::new(3.0, 1.0, 7.0),
            DVec3::new(1.0, 2.0, 3.0),
            DVec3::Y,
            45.0,
            64,
            48,
        );
        let n = Normalization::from_sphere(&Sphere {
            center: DVec3::new(1.0, 2.0, 3.0),
            radius: 2.5,
        });
        let cn = n.apply_camera(&cam);
        let p = DVec3::new(1.5, 2.2, 2.7);
        let (a, _) = cam.project(p).unwrap();
        let (b, _) = cn.project(n.apply(p)).unwrap();
        assert!((a - b).length() < 1e-9);
        assert!((cn.center() - n.apply(cam.center())).length() < 1e-12);
        assert!((n.invert(n.apply(p)) - p).length() < 1e-12);
        let m = DMat4::from_cols_array(&n.matrix()).transpose();
        assert!((m.transform_point3(p) - n.apply(p)).length() < 1e-12);
        let mi = DMat4::from_cols_array(&n.inverse_matrix()).transpose();
        assert!(
            (mi * m - DMat4::IDENTITY)
                .to_cols_array()
                .iter()
                .all(|v| v.abs() < 1e-12)
        );
    }

    #[test]
    fn sphere_from_cameras_finds_the_look_at_point() {
        let target = DVec3::new(0.5, -1.0, 2.0);
        let cams: Vec<Camera> = [DVec3::X, DVec3::Y, DVec3::Z, -DVec3::X]
            .iter()
            .map(|d| {
                Camera::look_at(
                    target + *d * 4.0,
                    target,
                    DVec3::new(0.3, 1.0, 0.2),
                    40.0,
                    64,
                    64,
                )
            })
            .collect();
        let (s, _) = sphere_from_cameras(&cams, 1.0).unwrap();
        assert!((s.center - target).length() < 1e-9);
        assert!(
            (s.radius - 4.0 * 20f64.to_radians().sin()).abs() < 1e-6,
            "{}",
            s.radius
        );
        assert!(Sphere::parse("1,2,3,0.5").is_ok());
        assert!(Sphere::parse("1,2,3").is_err());
        assert!(Sphere::parse("1,2,3,-1").is_err());
    }
}
