//! COLMAP sparse models (`cameras`, `images`, `points3D`), text and binary, read and written.
//!
//! Conventions of COLMAP's files, as documented in its output format description:
//! - `images`: the pose is **world to camera**, `x_cam = R(q) x_world + t`, with the quaternion
//!   stored **scalar first** `QW QX QY QZ` (Hamilton convention) and camera axes as in OpenCV
//!   (x right, y down, z forward) — the axes of [`crate::camera::Camera`].
//! - Image coordinates: the upper-left image corner is (0, 0) and the centre of the upper-left
//!   pixel is (0.5, 0.5) — the pixel convention of this crate, so `cx, cy` carry over unchanged.
//! - `points3D`: `ERROR` is the mean reprojection error in pixels, the track lists
//!   `(IMAGE_ID, POINT2D_IDX)` pairs; its length is the number of images that see the point.
//!
//! Text files: `#` starts a comment line; `images.txt` has two lines per image, the second (2D
//! points, possibly empty) is kept only as a count. Binary files are little-endian with `u64`
//! counts (layouts in [`read_binary_model`]). Errors name the file and the line (text) or the
//! byte offset and record (binary).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow, bail};
use glam::{DMat3, DQuat, DVec3};

use crate::camera::Camera;

use super::lens::Distortion;

/// COLMAP's camera models, with their ids (binary files) and names (text files).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraModel {
    /// id 0, `f, cx, cy`.
    SimplePinhole,
    /// id 1, `fx, fy, cx, cy`.
    Pinhole,
    /// id 2, `f, cx, cy, k`.
    SimpleRadial,
    /// id 3, `f, cx, cy, k1, k2`.
    Radial,
    /// id 4, `fx, fy, cx, cy, k1, k2, p1, p2`.
    OpenCv,
    /// id 5, `fx, fy, cx, cy, k1, k2, k3, k4`.
    OpenCvFisheye,
    /// id 6, `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6`.
    FullOpenCv,
    /// id 7, `fx, fy, cx, cy, omega`.
    Fov,
    /// id 8, `f, cx, cy, k`.
    SimpleRadialFisheye,
    /// id 9, `f, cx, cy, k1, k2`.
    RadialFisheye,
    /// id 10, `fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, sx1, sy1`.
    ThinPrismFisheye,
    /// id 11, `fx, fy, cx, cy, k0..k5, p0, p1, s0..s3`.
    RadTanThinPrismFisheye,
}

const MODELS: [(CameraModel, i32, &str, usize); 12] = [
    (CameraModel::SimplePinhole, 0, "SIMPLE_PINHOLE", 3),
    (CameraModel::Pinhole, 1, "PINHOLE", 4),
    (CameraModel::SimpleRadial, 2, "SIMPLE_RADIAL", 4),
    (CameraModel::Radial, 3, "RADIAL", 5),
    (CameraModel::OpenCv, 4, "OPENCV", 8),
    (CameraModel::OpenCvFisheye, 5, "OPENCV_FISHEYE", 8),
    (CameraModel::FullOpenCv, 6, "FULL_OPENCV", 12),
    (CameraModel::Fov, 7, "FOV", 5),
    (
        CameraModel::SimpleRadialFisheye,
        8,
        "SIMPLE_RADIAL_FISHEYE",
        4,
    ),
    (CameraModel::RadialFisheye, 9, "RADIAL_FISHEYE", 5),
    (CameraModel::ThinPrismFisheye, 10, "THIN_PRISM_FISHEYE", 12),
    (
        CameraModel::RadTanThinPrismFisheye,
        11,
        "RAD_TAN_THIN_PRISM_FISHEYE",
        16,
    ),
];

impl CameraModel {
    fn entry(self) -> &'static (Self, i32, &'static str, usize) {
        MODELS
            .iter()
            .find(|m| m.0 == self)
            .expect("every model is listed")
    }

    /// The model with COLMAP's numeric id (binary files).
    pub fn from_id(id: i32) -> Option<Self> {
        MODELS.iter().find(|m| m.1 == id).map(|m| m.0)
    }

    /// The model with COLMAP's name (text files), e.g. `"PINHOLE"`.
    pub fn from_name(name: &str) -> Option<Self> {
        MODELS.iter().find(|m| m.2 == name).map(|m| m.0)
    }

    /// COLMAP's numeric id.
    pub fn id(self) -> i32 {
        self.entry().1
    }

    /// COLMAP's name.
    pub fn name(self) -> &'static str {
        self.entry().2
    }

    /// Number of parameters the model stores.
    pub fn num_params(self) -> usize {
        self.entry().3
    }
}

/// One camera (intrinsics shared by the images that name its id).
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    /// Exactly `model.num_params()` values, in COLMAP's order.
    pub params: Vec<f64>,
}

impl ColmapCamera {
    /// The pinhole intrinsics `K` (no skew) and the distortion of the model.
    ///
    /// Fails for THIN_PRISM_FISHEYE and RAD_TAN_THIN_PRISM_FISHEYE, which iron does not
    /// undistort: the message tells the user to run COLMAP's `image_undistorter`.
    pub fn intrinsics(&self) -> Result<(DMat3, Distortion)> {
        use CameraModel as M;
        let p = &self.params;
        let (fx, fy, cx, cy, rest) = match self.model {
            M::SimplePinhole
            | M::SimpleRadial
            | M::Radial
            | M::SimpleRadialFisheye
            | M::RadialFisheye => (p[0], p[0], p[1], p[2], &p[3..]),
            _ => (p[0], p[1], p[2], p[3], &p[4..]),
        };
        let d = match self.model {
            M::SimplePinhole | M::Pinhole => Distortion::None,
            M::SimpleRadial => Distortion::Radial {
                k1: rest[0],
                k2: 0.0,
            },
            M::Radial => Distortion::Radial {
                k1: rest[0],
                k2: rest[1],
            },
            M::OpenCv => Distortion::OpenCv {
                k: [rest[0], rest[1], 0.0, 0.0, 0.0, 0.0],
                p: [rest[2], rest[3]],
            },
            M::FullOpenCv => Distortion::OpenCv {
                k: [rest[0], rest[1], rest[4], rest[5], rest[6], rest[7]],
                p: [rest[2], rest[3]],
            },
            M::OpenCvFisheye => Distortion::Fisheye {
                k: [rest[0], rest[1], rest[2], rest[3]],
            },
            M::SimpleRadialFisheye => Distortion::Fisheye {
                k: [rest[0], 0.0, 0.0, 0.0],
            },
            M::RadialFisheye => Distortion::Fisheye {
                k: [rest[0], rest[1], 0.0, 0.0],
            },
            M::Fov => Distortion::Fov { omega: rest[0] },
            M::ThinPrismFisheye | M::RadTanThinPrismFisheye => bail!(
                "camera {}: iron does not undistort the {} model; run COLMAP's undistorter \
                 first (`colmap image_undistorter --image_path IMAGES --input_path SPARSE \
                 --output_path UNDIST`) and import UNDIST/sparse with --images UNDIST/images",
                self.id,
                self.model.name()
            ),
        };
        if !(fx > 0.0
            && fy > 0.0
            && fx.is_finite()
            && fy.is_finite()
            && cx.is_finite()
            && cy.is_finite())
        {
            bail!(
                "camera {}: focal lengths must be positive and finite, principal point finite \
                 (fx {fx}, fy {fy}, cx {cx}, cy {cy})",
                self.id
            );
        }
        let k = DMat3::from_cols(
            DVec3::new(fx, 0.0, 0.0),
            DVec3::new(0.0, fy, 0.0),
            DVec3::new(cx, cy, 1.0),
        );
        Ok((k, d))
    }
}

/// One registered image: its pose (world to camera) and camera.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// Rotation world → camera as a unit quaternion, **scalar first**: `[qw, qx, qy, qz]`.
    pub qvec: [f64; 4],
    /// Translation world → camera: `x_cam = R(qvec) x_world + tvec`.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    /// File name relative to the image folder (may contain `/`).
    pub name: String,
    /// The image's 2D points `(x, y, point3D_id)`, `-1` for points without a 3D point.
    pub points2d: Vec<(f64, f64, i64)>,
}

impl ColmapImage {
    /// Rotation world → camera (Hamilton quaternion `qvec`, normalized first).
    pub fn rotation(&self) -> DMat3 {
        let [w, x, y, z] = self.qvec;
        DMat3::from_quat(DQuat::from_xyzw(x, y, z, w).normalize())
    }

    /// The world → camera quaternion of a rotation, scalar first (`qw >= 0`).
    pub fn qvec_from_rotation(r: DMat3) -> [f64; 4] {
        let q = DQuat::from_mat3(&r).normalize();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.x, s * q.y, s * q.z]
    }
}

/// One 3D point of the sparse reconstruction.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: DVec3,
    pub rgb: [u8; 3],
    /// Mean reprojection error in pixels.
    pub error: f64,
    /// `(image_id, point2d_idx)` observations.
    pub track: Vec<(u32, u32)>,
}

/// A COLMAP sparse model.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: Vec<ColmapImage>,
    pub points: Vec<ColmapPoint>,
}

impl ColmapModel {
    /// The pinhole [`Camera`] (OpenCV axes, world → camera, COLMAP's world) and distortion of
    /// each image, in file order. Fails on an unknown camera id or an unsupported model.
    pub fn cameras_of_images(&self) -> Result<Vec<(&ColmapImage, Camera, Distortion)>> {
        self.images
            .iter()
            .map(|im| {
                let cam = self.cameras.get(&im.camera_id).ok_or_else(|| {
                    anyhow!(
                        "image {} (\"{}\") refers to camera {}, which cameras.* does not define",
                        im.id,
                        im.name,
                        im.camera_id
                    )
                })?;
                let (k, d) = cam.intrinsics()?;
                let (w, h) = (u32::try_from(cam.width), u32::try_from(cam.height));
                let (Ok(width), Ok(height)) = (w, h) else {
                    bail!(
                        "camera {}: size {}x{} is too large",
                        cam.id,
                        cam.width,
                        cam.height
                    );
                };
                if width == 0 || height == 0 {
                    bail!("camera {}: empty image size {width}x{height}", cam.id);
                }
                let q = im.qvec;
                let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
                if !(n.is_finite() && n > 1e-9) || im.tvec.iter().any(|v| !v.is_finite()) {
                    bail!(
                        "image {} (\"{}\"): invalid pose {q:?} {:?}",
                        im.id,
                        im.name,
                        im.tvec
                    );
                }
                let camera = Camera {
                    width,
                    height,
                    k,
                    rotation: im.rotation(),
                    translation: DVec3::from_array(im.tvec),
                };
                Ok((im, camera, d))
            })
            .collect()
    }
}

/// Which files a model folder holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColmapFormat {
    Text,
    Binary,
}

/// Reads a sparse model folder (e.g. `sparse/0`): the `.bin` files when `cameras.bin`,
/// `images.bin` and `points3D.bin` exist, else the `.txt` files. Fails naming what is missing.
pub fn read_model(dir: impl AsRef<Path>) -> Result<(ColmapModel, ColmapFormat)> {
    let dir = dir.as_ref();
    let has = |ext: &str| {
        ["cameras", "images", "points3D"]
            .iter()
            .all(|n| dir.join(format!("{n}.{ext}")).is_file())
    };
    if has("bin") {
        Ok((read_binary_model(dir)?, ColmapFormat::Binary))
    } else if has("txt") {
        Ok((read_text_model(dir)?, ColmapFormat::Text))
    } else {
        bail!(
            "{} is not a COLMAP sparse model: expected cameras, images and points3D as .bin or \
             .txt files (COLMAP writes them to sparse/0)",
            dir.display()
        )
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| anyhow!("cannot read {}: {e}", path.display()))
}

// ---------------------------------------------------------------------------------------------
// Text

/// Reads `cameras.txt`, `images.txt` and `points3D.txt` of `dir`.
pub fn read_text_model(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    let text = |n: &str| -> Result<(PathBuf, String)> {
        let p = dir.join(n);
        let b = read_file(&p)?;
        let s =
            String::from_utf8(b).map_err(|e| anyhow!("{}: not UTF-8 text: {e}", p.display()))?;
        Ok((p, s))
    };
    let (p, s) = text("cameras.txt")?;
    let cameras = parse_cameras_txt(&s, &p)?;
    let (p, s) = text("images.txt")?;
    let images = parse_images_txt(&s, &p)?;
    let (p, s) = text("points3D.txt")?;
    let points = parse_points_txt(&s, &p)?;
    Ok(ColmapModel {
        cameras,
        images,
        points,
    })
}

fn num<T: std::str::FromStr>(tok: Option<&str>, what: &str, file: &Path, line: usize) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    let t = tok.ok_or_else(|| anyhow!("{}:{line}: missing {what}", file.display()))?;
    t.parse::<T>()
        .map_err(|e| anyhow!("{}:{line}: {what} `{t}` is not valid ({e})", file.display()))
}

fn finite(v: f64, what: &str, file: &Path, line: usize) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        bail!("{}:{line}: {what} is not finite ({v})", file.display())
    }
}

/// Parses the text of `cameras.txt` (`file` names it in messages):
/// `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` per line.
pub fn parse_cameras_txt(text: &str, file: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut t = l.split_whitespace();
        let id: u32 = num(t.next(), "CAMERA_ID", file, ln)?;
        let name = t
            .next()
            .ok_or_else(|| anyhow!("{}:{ln}: missing MODEL", file.display()))?;
        let model = CameraModel::from_name(name).ok_or_else(|| {
            anyhow!(
                "{}:{ln}: unknown camera model `{name}` (known: {})",
                file.display(),
                MODELS.iter().map(|m| m.2).collect::<Vec<_>>().join(", ")
            )
        })?;
        let width: u64 = num(t.next(), "WIDTH", file, ln)?;
        let height: u64 = num(t.next(), "HEIGHT", file, ln)?;
        let params = t
            .map(|s| {
                num::<f64>(Some(s), "parameter", file, ln)
                    .and_then(|v| finite(v, "parameter", file, ln))
            })
            .collect::<Result<Vec<_>>>()?;
        if params.len() != model.num_params() {
            bail!(
                "{}:{ln}: camera {id} of model {} has {} parameters, expected {}",
                file.display(),
                model.name(),
                params.len(),
                model.num_params()
            );
        }
        let cam = ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        };
        if out.insert(id, cam).is_some() {
            bail!("{}:{ln}: camera id {id} defined twice", file.display());
        }
    }
    Ok(out)
}

/// Parses the text of `images.txt`: per image a line
/// `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and a line of `X Y POINT3D_ID` triples.
pub fn parse_images_txt(text: &str, file: &Path) -> Result<Vec<ColmapImage>> {
    let mut out = Vec::new();
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim_start().starts_with('#'));
    while let Some((i, line)) = lines.next() {
        let ln = i + 1;
        let l = line.trim();
        if l.is_empty() {
            continue;
        }
        let mut t = l.splitn(10, char::is_whitespace).filter(|s| !s.is_empty());
        let id: u32 = num(t.next(), "IMAGE_ID", file, ln)?;
        let mut q = [0.0; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = finite(
                num(t.next(), ["QW", "QX", "QY", "QZ"][k], file, ln)?,
                "quaternion",
                file,
                ln,
            )?;
        }
        let mut tv = [0.0; 3];
        for (k, v) in tv.iter_mut().enumerate() {
            *v = finite(
                num(t.next(), ["TX", "TY", "TZ"][k], file, ln)?,
                "translation",
                file,
                ln,
            )?;
        }
        let camera_id: u32 = num(t.next(), "CAMERA_ID", file, ln)?;
        // The name is the rest of the line (COLMAP names have no spaces, but be lenient).
        let name = t
            .next()
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .ok_or_else(|| anyhow!("{}:{ln}: missing NAME", file.display()))?
            .to_owned();
        let qn = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-3 {
            bail!(
                "{}:{ln}: quaternion QW QX QY QZ = {q:?} is not of unit length (norm {qn})",
                file.display()
            );
        }
        let mut points2d = Vec::new();
        if let Some((j, pl)) = lines.next() {
            let toks: Vec<&str> = pl.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                bail!(
                    "{}:{}: the POINTS2D line of image {id} has {} values, not a multiple of 3 \
                     (X Y POINT3D_ID); each image takes two lines",
                    file.display(),
                    j + 1,
                    toks.len()
                );
            }
            for c in toks.chunks_exact(3) {
                let x: f64 = num(Some(c[0]), "X", file, j + 1)?;
                let y: f64 = num(Some(c[1]), "Y", file, j + 1)?;
                let p: i64 = num(Some(c[2]), "POINT3D_ID", file, j + 1)?;
                points2d.push((x, y, p));
            }
        }
        out.push(ColmapImage {
            id,
            qvec: q,
            tvec: tv,
            camera_id,
            name,
            points2d,
        });
    }
    Ok(out)
}

/// Parses the text of `points3D.txt`:
/// `POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)` per line.
pub fn parse_points_txt(text: &str, file: &Path) -> Result<Vec<ColmapPoint>> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut t = l.split_whitespace();
        let id: u64 = num(t.next(), "POINT3D_ID", file, ln)?;
        let mut xyz = [0.0; 3];
        for (k, v) in xyz.iter_mut().enumerate() {
            *v = finite(
                num(t.next(), ["X", "Y", "Z"][k], file, ln)?,
                "coordinate",
                file,
                ln,
            )?;
        }
        let mut rgb = [0u8; 3];
        for (k, v) in rgb.iter_mut().enumerate() {
            *v = num(t.next(), ["R", "G", "B"][k], file, ln)?;
        }
        let error: f64 = num(t.next(), "ERROR", file, ln)?;
        let rest: Vec<&str> = t.collect();
        if !rest.len().is_multiple_of(2) {
            bail!(
                "{}:{ln}: the track of point {id} has {} values, expected (IMAGE_ID, POINT2D_IDX) pairs",
                file.display(),
                rest.len()
            );
        }
        let track = rest
            .chunks_exact(2)
            .map(|c| {
                Ok((
                    num(Some(c[0]), "IMAGE_ID", file, ln)?,
                    num(Some(c[1]), "POINT2D_IDX", file, ln)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        out.push(ColmapPoint {
            id,
            xyz: DVec3::from_array(xyz),
            rgb,
            error,
            track,
        });
    }
    Ok(out)
}

/// Writes `cameras.txt`, `images.txt`, `points3D.txt` into `dir` (created), with full f64
/// precision (shortest round-trip form). Used to export and by the tests.
pub fn write_text_model(dir: impl AsRef<Path>, m: &ColmapModel) -> Result<()> {
    use std::fmt::Write;
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    let mut s = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    for c in m.cameras.values() {
        let _ = write!(s, "{} {} {} {}", c.id, c.model.name(), c.width, c.height);
        for p in &c.params {
            let _ = write!(s, " {p:?}");
        }
        s.push('\n');
    }
    write(&dir.join("cameras.txt"), s.as_bytes())?;
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    for im in &m.images {
        let [qw, qx, qy, qz] = im.qvec;
        let [tx, ty, tz] = im.tvec;
        let _ = writeln!(
            s,
            "{} {qw:?} {qx:?} {qy:?} {qz:?} {tx:?} {ty:?} {tz:?} {} {}",
            im.id, im.camera_id, im.name
        );
        let pts: Vec<String> = im
            .points2d
            .iter()
            .map(|(x, y, p)| format!("{x:?} {y:?} {p}"))
            .collect();
        let _ = writeln!(s, "{}", pts.join(" "));
    }
    write(&dir.join("images.txt"), s.as_bytes())?;
    let mut s = String::from(
        "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
    );
    for p in &m.points {
        let _ = write!(
            s,
            "{} {:?} {:?} {:?} {} {} {} {:?}",
            p.id, p.xyz.x, p.xyz.y, p.xyz.z, p.rgb[0], p.rgb[1], p.rgb[2], p.error
        );
        for (a, b) in &p.track {
            let _ = write!(s, " {a} {b}");
        }
        s.push('\n');
    }
    write(&dir.join("points3D.txt"), s.as_bytes())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
}

// ---------------------------------------------------------------------------------------------
// Binary

/// A little-endian reader that names the file, byte offset and record in its errors.
struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    file: &'a Path,
    record: String,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.data.len() - self.pos < n {
            bail!(
                "{}: unexpected end of file at byte offset {} reading {what} of {} ({} bytes \
                 needed, {} left)",
                self.file.display(),
                self.pos,
                self.record,
                n,
                self.data.len() - self.pos
            );
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        let at = self.pos;
        let v = f64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes"));
        if !v.is_finite() {
            bail!(
                "{}: {what} of {} at byte offset {at} is not finite ({v})",
                self.file.display(),
                self.record
            );
        }
        Ok(v)
    }
    /// A count of records each at least `min_size` bytes long, checked against the file size.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.data.len() - self.pos) as u64;
        if n.checked_mul(min_size as u64).is_none_or(|b| b > left) {
            bail!(
                "{}: {what} {n} at byte offset {at} ({}) needs at least {min_size} bytes each \
                 but only {left} bytes follow (truncated or not a COLMAP binary file)",
                self.file.display(),
                self.record
            );
        }
        Ok(n as usize)
    }
    fn bad(&self, at: usize, msg: impl std::fmt::Display) -> anyhow::Error {
        anyhow!(
            "{}: byte offset {at}, {}: {msg}",
            self.file.display(),
            self.record
        )
    }
    fn finish(&self) -> Result<()> {
        if self.pos != self.data.len() {
            bail!(
                "{}: {} trailing bytes after the last record (byte offset {})",
                self.file.display(),
                self.data.len() - self.pos,
                self.pos
            );
        }
        Ok(())
    }
}

/// Reads `cameras.bin`, `images.bin` and `points3D.bin` of `dir`. Layouts (little-endian):
/// - cameras: `u64 n`, then per camera `u32 id, i32 model_id, u64 width, u64 height, f64 params[]`
///   (as many as the model has);
/// - images: `u64 n`, then `u32 id, f64 qw qx qy qz, f64 tx ty tz, u32 camera_id, NAME\0,
///   u64 n2d, (f64 x, f64 y, i64 point3D_id) * n2d`;
/// - points3D: `u64 n`, then `u64 id, f64 x y z, u8 r g b, f64 error, u64 track_length,
///   (u32 image_id, u32 point2d_idx) * track_length`.
pub fn read_binary_model(dir: impl AsRef<Path>) -> Result<ColmapModel> {
    let dir = dir.as_ref();
    let p = dir.join("cameras.bin");
    let cameras = parse_cameras_bin(&read_file(&p)?, &p)?;
    let p = dir.join("images.bin");
    let images = parse_images_bin(&read_file(&p)?, &p)?;
    let p = dir.join("points3D.bin");
    let points = parse_points_bin(&read_file(&p)?, &p)?;
    Ok(ColmapModel {
        cameras,
        images,
        points,
    })
}

/// Parses the bytes of `cameras.bin` (see [`read_binary_model`]).
pub fn parse_cameras_bin(data: &[u8], file: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut r = Reader {
        data,
        pos: 0,
        file,
        record: "the header".into(),
    };
    let n = r.count("number of cameras", 24)?;
    let mut out = BTreeMap::new();
    for i in 0..n {
        let start = r.pos;
        r.record = format!("camera record {i}");
        let id = r.u32("CAMERA_ID")?;
        let at = r.pos;
        let mid = r.i32("MODEL_ID")?;
        let model = CameraModel::from_id(mid)
            .ok_or_else(|| r.bad(at, format!("unknown camera model id {mid} (known: 0..=11)")))?;
        let width = r.u64("WIDTH")?;
        let height = r.u64("HEIGHT")?;
        let params = (0..model.num_params())
            .map(|_| r.f64("a parameter"))
            .collect::<Result<Vec<_>>>()?;
        if out
            .insert(
                id,
                ColmapCamera {
                    id,
                    model,
                    width,
                    height,
                    params,
                },
            )
            .is_some()
        {
            return Err(r.bad(start, format!("camera id {id} defined twice")));
        }
    }
    r.finish()?;
    Ok(out)
}

/// Parses the bytes of `images.bin` (see [`read_binary_model`]).
pub fn parse_images_bin(data: &[u8], file: &Path) -> Result<Vec<ColmapImage>> {
    let mut r = Reader {
        data,
        pos: 0,
        file,
        record: "the header".into(),
    };
    let n = r.count("number of images", 4 + 56 + 4 + 1 + 8)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        r.record = format!("image record {i}");
        let id = r.u32("IMAGE_ID")?;
        let at = r.pos;
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = r.f64("the quaternion")?;
        }
        let qn = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (qn - 1.0).abs() > 1e-3 {
            return Err(r.bad(
                at,
                format!("quaternion {q:?} is not of unit length (norm {qn})"),
            ));
        }
        let mut tv = [0.0; 3];
        for v in &mut tv {
            *v = r.f64("the translation")?;
        }
        let camera_id = r.u32("CAMERA_ID")?;
        let at = r.pos;
        let end = data[r.pos..]
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| r.bad(at, "the image name has no terminating NUL byte"))?;
        let name = std::str::from_utf8(&data[r.pos..r.pos + end])
            .map_err(|e| r.bad(at, format!("the image name is not UTF-8 ({e})")))?
            .to_owned();
        if name.is_empty() {
            return Err(r.bad(at, "empty image name"));
        }
        r.pos += end + 1;
        let n2 = r.count("number of 2D points", 24)?;
        let mut points2d = Vec::with_capacity(n2);
        for _ in 0..n2 {
            let x = r.f64("a 2D point")?;
            let y = r.f64("a 2D point")?;
            let p = r.u64("a POINT3D_ID")? as i64;
            points2d.push((x, y, p));
        }
        out.push(ColmapImage {
            id,
            qvec: q,
            tvec: tv,
            camera_id,
            name,
            points2d,
        });
    }
    r.finish()?;
    Ok(out)
}

/// Parses the bytes of `points3D.bin` (see [`read_binary_model`]).
pub fn parse_points_bin(data: &[u8], file: &Path) -> Result<Vec<ColmapPoint>> {
    let mut r = Reader {
        data,
        pos: 0,
        file,
        record: "the header".into(),
    };
    let n = r.count("number of points", 8 + 24 + 3 + 8 + 8)?;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        r.record = format!("point record {i}");
        let id = r.u64("POINT3D_ID")?;
        let x = r.f64("X")?;
        let y = r.f64("Y")?;
        let z = r.f64("Z")?;
        let c = r.take(3, "RGB")?;
        let rgb = [c[0], c[1], c[2]];
        let error = r.u64("ERROR").map(f64::from_bits)?;
        let tn = r.count("track length", 8)?;
        let mut track = Vec::with_capacity(tn);
        for _ in 0..tn {
            track.push((r.u32("IMAGE_ID")?, r.u32("POINT2D_IDX")?));
        }
        out.push(ColmapPoint {
            id,
            xyz: DVec3::new(x, y, z),
            rgb,
            error,
            track,
        });
    }
    r.finish()?;
    Ok(out)
}

/// Writes `cameras.bin`, `images.bin`, `points3D.bin` into `dir` (created), the layouts of
/// [`read_binary_model`]. Used to export and by the tests.
pub fn write_binary_model(dir: impl AsRef<Path>, m: &ColmapModel) -> Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| anyhow!("cannot create {}: {e}", dir.display()))?;
    let mut b = Vec::new();
    b.extend((m.cameras.len() as u64).to_le_bytes());
    for c in m.cameras.values() {
        b.extend(c.id.to_le_bytes());
        b.extend(c.model.id().to_le_bytes());
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        for p in &c.params {
            b.extend(p.to_le_bytes());
        }
    }
    write(&dir.join("cameras.bin"), &b)?;
    let mut b = Vec::new();
    b.extend((m.images.len() as u64).to_le_bytes());
    for im in &m.images {
        b.extend(im.id.to_le_bytes());
        for v in im.qvec.iter().chain(im.tvec.iter()) {
            b.extend(v.to_le_bytes());
        }
        b.extend(im.camera_id.to_le_bytes());
        b.extend(im.name.as_bytes());
        b.push(0);
        b.extend((im.points2d.len() as u64).to_le_bytes());
        for (x, y, p) in &im.points2d {
            b.extend(x.to_le_bytes());
            b.extend(y.to_le_bytes());
            b.extend(p.to_le_bytes());
        }
    }
    write(&dir.join("images.bin"), &b)?;
    let mut b = Vec::new();
    b.extend((m.points.len() as u64).to_le_bytes());
    for p in &m.points {
        b.extend(p.id.to_le_bytes());
        for v in p.xyz.to_array() {
            b.extend(v.to_le_bytes());
        }
        b.extend(p.rgb);
        b.extend(p.error.to_le_bytes());
        b.extend((p.track.len() as u64).to_le_bytes());
        for (a, c) in &p.track {
            b.extend(a.to_le_bytes());
            b.extend(c.to_le_bytes());
        }
    }
    write(&dir.join("points3D.bin"), &b)
}

/// Reads a sparse model folder ([`read_model`]) into a [`SourceScene`](super::import::SourceScene)
/// whose photos are `images_dir/NAME`, with the sparse points and their track lengths/errors.
pub fn source_scene(sparse_dir: &Path, images_dir: &Path) -> Result<super::import::SourceScene> {
    let (model, format) = read_model(sparse_dir)?;
    if model.images.is_empty() {
        bail!(
            "{}: the model has no registered images",
            sparse_dir.display()
        );
    }
    let views = model
        .cameras_of_images()
        .map_err(|e| anyhow!("{}: {e}", sparse_dir.display()))?
        .into_iter()
        .map(|(im, camera, distortion)| {
            Ok(super::import::SourceView {
                name: im.name.clone(),
                image: crate::paths::join_inside(images_dir, &im.name).map_err(|e| {
                    anyhow!("{}: image \"{}\": {e:#}", sparse_dir.display(), im.name)
                })?,
                camera,
                distortion,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let points = model
        .points
        .iter()
        .map(|p| (p.xyz, p.track.len(), p.error))
        .collect();
    let kind = match format {
        ColmapFormat::Text => "text",
        ColmapFormat::Binary => "binary",
    };
    Ok(super::import::SourceScene {
        description: format!("COLMAP {kind} model {}", sparse_dir.display()),
        views,
        points,
        format_sphere: None,
    })
}
