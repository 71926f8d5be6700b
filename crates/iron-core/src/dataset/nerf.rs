//! NeRF / instant-ngp `transforms.json`: per frame a **camera-to-world** 4x4
//! `transform_matrix` in **OpenGL/Blender axes** (x right, y up, z backward: the camera looks
//! along −z), converted here to OpenCV axes (x right, y down, z forward) by negating the camera's
//! y and z axes: `C2W_cv = C2W_gl · diag(1, −1, −1, 1)`.
//!
//! Intrinsics, top level (shared) or per frame (overriding): `fl_x`/`fl_y` (pixels), else
//! `camera_angle_x`/`camera_angle_y` (full field of view in radians, `fx = w / (2 tan(angle/2))`);
//! `cx`/`cy` default to the image centre and are read in the corner-origin convention (pixel
//! centres at +0.5, as instant-ngp's COLMAP converter writes them); `w`/`h` default to the
//! photo's size; instant-ngp's `k1 k2 p1 p2` (and `k3`) are an OpenCV distortion.
//! `file_path` is relative to the JSON file (or to `--images`), with or without an extension
//! (Blender scenes write `./train/r_0`: `.png`, `.jpg`, `.jpeg`, `.exr` are tried).
//!
//! Input may be a `transforms.json` or a folder holding it, or else `transforms_train.json`,
//! `transforms_val.json` and `transforms_test.json` (all read, frames in that order).

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow, bail};
use glam::{DMat3, DMat4, DVec3, DVec4};
use serde_json::Value;

use crate::camera::Camera;

use super::import::{SourceScene, SourceView};
use super::lens::Distortion;

fn get(frame: &Value, top: &Value, key: &str) -> Option<f64> {
    frame
        .get(key)
        .and_then(Value::as_f64)
        .or_else(|| top.get(key).and_then(Value::as_f64))
}

/// The photo of a frame: `base/file_path`, or that name with an image extension added (NeRF's
/// synthetic scenes omit it). The name must stay inside `base` ([`crate::paths::join_inside`]).
fn resolve(base: &Path, file_path: &str) -> Result<Option<PathBuf>> {
    let p = crate::paths::join_inside(base, file_path)?;
    if p.is_file() {
        return Ok(Some(p));
    }
    for e in ["png", "jpg", "jpeg", "exr", "PNG", "JPG", "JPEG"] {
        let c = crate::paths::join_inside(base, &format!("{file_path}.{e}"))?;
        if c.is_file() {
            return Ok(Some(c));
        }
    }
    Ok(None)
}

/// OpenGL camera-to-world → OpenCV world-to-camera `(R, t)`.
pub fn opengl_c2w_to_opencv_w2c(c2w: DMat4) -> (DMat3, DVec3) {
    let flip = DMat4::from_diagonal(DVec4::new(1.0, -1.0, -1.0, 1.0));
    let c2w_cv = c2w * flip;
    let r_c2w = DMat3::from_mat4(c2w_cv);
    let r = r_c2w.transpose();
    (r, -(r * c2w_cv.w_axis.truncate()))
}

/// OpenCV world-to-camera → the OpenGL camera-to-world matrix NeRF stores (for writing tests
/// and exports).
pub fn opencv_camera_to_opengl_c2w(cam: &Camera) -> DMat4 {
    let mut c2w = DMat4::from_mat3(cam.rotation.transpose());
    c2w.w_axis = cam.center().extend(1.0);
    c2w * DMat4::from_diagonal(DVec4::new(1.0, -1.0, -1.0, 1.0))
}

/// The JSON files an input names (see the module documentation).
fn input_files(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    if input.join("transforms.json").is_file() {
        return Ok(vec![input.join("transforms.json")]);
    }
    let split: Vec<PathBuf> = ["train", "val", "test"]
        .iter()
        .map(|s| input.join(format!("transforms_{s}.json")))
        .filter(|p| p.is_file())
        .collect();
    if split.is_empty() {
        bail!(
            "{}: neither a transforms.json file nor a folder holding transforms*.json",
            input.display()
        );
    }
    Ok(split)
}

/// Reads NeRF/instant-ngp cameras (see the module documentation) with photos found relative to
/// `images_dir` or the JSON's folder.
pub fn source_scene(input: &Path, images_dir: Option<&Path>) -> Result<SourceScene> {
    let files = input_files(input)?;
    let mut views = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file)
            .map_err(|e| anyhow!("cannot read {}: {e}", file.display()))?;
        let top: Value =
            serde_json::from_str(&text).map_err(|e| anyhow!("{}: {e}", file.display()))?;
        let base = images_dir.map_or_else(
            || file.parent().unwrap_or(Path::new(".")).to_path_buf(),
            Path::to_path_buf,
        );
        let frames = top
            .get("frames")
            .and_then(Value::as_array)
            .ok_or_else(|| anyhow!("{}: no \"frames\" array", file.display()))?;
        for (i, f) in frames.iter().enumerate() {
            let ctx = |m: String| anyhow!("{}: frame {i}: {m}", file.display());
            let fp = f
                .get("file_path")
                .and_then(Value::as_str)
                .ok_or_else(|| ctx("no \"file_path\"".into()))?;
            let path = resolve(&base, fp)
                .map_err(|e| ctx(format!("{e:#}")))?
                .ok_or_else(|| {
                    ctx(format!(
                        "image \"{fp}\" not found under {} (with or without .png/.jpg/.exr)",
                        base.display()
                    ))
                })?;
            let rows = f
                .get("transform_matrix")
                .and_then(Value::as_array)
                .filter(|r| r.len() == 4 || r.len() == 3)
                .ok_or_else(|| ctx("\"transform_matrix\" must be a 4x4 (or 3x4) array".into()))?;
            let mut m = [[0.0; 4]; 4];
            m[3] = [0.0, 0.0, 0.0, 1.0];
            for (r, row) in rows.iter().enumerate() {
                let vals = row
                    .as_array()
                    .filter(|v| v.len() == 4)
                    .ok_or_else(|| ctx(format!("transform_matrix row {r} must have 4 numbers")))?;
                for (c, v) in vals.iter().enumerate() {
                    m[r][c] = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                        ctx(format!("transform_matrix[{r}][{c}] is not a finite number"))
                    })?;
                }
            }
            let c2w = DMat4::from_cols_array_2d(&m).transpose();
            let rot = DMat3::from_mat4(c2w);
            let ortho = (rot * rot.transpose() - DMat3::IDENTITY)
                .to_cols_array()
                .iter()
                .fold(0.0f64, |a, v| a.max(v.abs()));
            if ortho > 1e-4 || (rot.determinant() - 1.0).abs() > 1e-4 {
                bail!(ctx(format!(
                    "transform_matrix is not a rigid camera-to-world transform (|R Rᵀ − I| = {ortho:.2e}, det {:.4})",
                    rot.determinant()
                )));
            }
            let (r, t) = opengl_c2w_to_opencv_w2c(c2w);
            let (w, h) = match (get(f, &top, "w"), get(f, &top, "h")) {
                (Some(w), Some(h)) => (w.round() as u32, h.round() as u32),
                _ => image::image_dimensions(&path)
                    .or_else(|_| {
                        crate::image::read_image(&path, crate::image::ChannelMode::Rgb)
                            .map(|im| (im.width as u32, im.height as u32))
                    })
                    .map_err(|e| ctx(format!("cannot read the size of {}: {e}", path.display())))?,
            };
            let fl = |fl: &str, angle: &str, size: u32| {
                get(f, &top, fl)
                    .or_else(|| get(f, &top, angle).map(|a| 0.5 * size as f64 / (0.5 * a).tan()))
            };
            let fx = fl("fl_x", "camera_angle_x", w);
            let fy = fl("fl_y", "camera_angle_y", h);
            let (fx, fy) = match (fx, fy) {
                (Some(x), Some(y)) => (x, y),
                (Some(x), None) => (x, x),
                (None, Some(y)) => (y, y),
                (None, None) => bail!(ctx(
                    "no focal length: expected fl_x/fl_y or camera_angle_x".into()
                )),
            };
            if !(fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite()) {
                bail!(ctx(format!("focal lengths must be positive ({fx}, {fy})")));
            }
            let cx = get(f, &top, "cx").unwrap_or(0.5 * w as f64);
            let cy = get(f, &top, "cy").unwrap_or(0.5 * h as f64);
            let k = DMat3::from_cols(
                DVec3::new(fx, 0.0, 0.0),
                DVec3::new(0.0, fy, 0.0),
                DVec3::new(cx, cy, 1.0),
            );
            let d = |key| get(f, &top, key).unwrap_or(0.0);
            let distortion = Distortion::OpenCv {
                k: [d("k1"), d("k2"), d("k3"), 0.0, 0.0, 0.0],
                p: [d("p1"), d("p2")],
            };
            let distortion = if distortion.is_none() {
                Distortion::None
            } else {
                distortion
            };
            let name = path
                .strip_prefix(&base)
                .unwrap_or(&path)
                .to_string_lossy()
                .to_string();
            views.push(SourceView {
                name,
                image: path,
                camera: Camera {
                    width: w,
                    height: h,
                    k,
                    rotation: r,
                    translation: t,
                },
                distortion,
            });
        }
    }
    Ok(SourceScene {
        description: format!(
            "NeRF transforms {}",
            files
                .iter()
                .map(|f| f.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        views,
        points: Vec::new(),
        format_sphere: None,
    })
}
