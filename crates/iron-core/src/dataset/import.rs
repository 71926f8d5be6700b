//! Writing an IRON dataset from imported cameras (COLMAP, IDR/NeuS, NeRF): normalization,
//! undistortion, downscaling, train/test split, `normalization.json`.
//!
//! Importers ([`super::colmap`], [`super::idr`], [`super::nerf`]) produce a [`SourceScene`]:
//! cameras in the source's world frame (OpenCV axes, world to camera), each with its photo and
//! distortion, plus the sparse points when there are any. [`write_import`] then streams the
//! views (photos are read, resampled and written one per thread, never all in memory).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use glam::DVec3;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::image::{ChannelMode, Image, PngDepth};

use super::lens::{Distortion, fit_size, resize_area, scale_intrinsics, undistort};
use super::natural::natural_cmp;
use super::normalize::{
    Normalization, NormalizationFile, ReprojectionSpread, Sphere, SphereOptions, robust_sphere,
    sphere_from_cameras,
};
use super::{CAM_DICT, write_cam_dict};

/// One imported view in the source frame.
#[derive(Clone, Debug)]
pub struct SourceView {
    /// The image's name in the source (e.g. COLMAP's `NAME`, possibly with `/`).
    pub name: String,
    /// The photo on disk.
    pub image: PathBuf,
    /// Pinhole part of the camera, world → camera in OpenCV axes, in the source frame; its size
    /// is the photo's.
    pub camera: Camera,
    /// Lens distortion to remove.
    pub distortion: Distortion,
}

/// What an importer read: views, optional sparse points and an optional own normalization.
#[derive(Clone, Debug, Default)]
pub struct SourceScene {
    /// E.g. `"colmap binary model sparse/0"`, for `normalization.json`.
    pub description: String,
    pub views: Vec<SourceView>,
    /// Sparse points `(position, track length, reprojection error)`.
    pub points: Vec<(DVec3, usize, f64)>,
    /// A bounding sphere the format itself provides (IDR's scale_mat), used when the user
    /// gives none and there are no points.
    pub format_sphere: Option<Sphere>,
}

/// How the object's bounding sphere is chosen.
#[derive(Clone, Copy, Debug)]
pub enum SphereChoice {
    /// Given by the user, in the source frame (no margin applied).
    Given(Sphere),
    /// Automatic: from the sparse points if there are any, else the format's own, else the cameras.
    Auto(SphereOptions),
}

/// Options shared by every `iron import`.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Output dataset folder.
    pub out: PathBuf,
    /// Optional folder of masks: `<stem>.png` or `<name>.png` (COLMAP's convention) per image.
    pub masks: Option<PathBuf>,
    /// Every N-th view (0-based index in natural order of names, `i % N == N - 1`) goes to
    /// `test/`; 0 = no test split.
    pub test_every: usize,
    /// Longer image side at most this many pixels (area downscaling, K scaled accordingly).
    pub max_size: Option<u32>,
    pub sphere: SphereChoice,
    /// Replace the output folder when it holds a dataset iron made (never another folder).
    pub force: bool,
    /// The folders and files the import reads (`--images`, the camera files...), each named by
    /// its option, besides the photos and masks themselves: the output may not overlap them.
    pub inputs: Vec<(String, PathBuf)>,
}

/// What [`write_import`] did.
#[derive(Clone, Debug)]
pub struct ImportReport {
    pub train: usize,
    pub test: usize,
    pub normalization: Normalization,
    pub sphere_source: String,
    /// Non-fatal remarks (undistorted views, cameras inside the sphere...).
    pub notes: Vec<String>,
}

/// A file stem for the output: the source name without extension, `/` and `\` replaced by `_`.
fn output_stem(name: &str) -> String {
    let base = match name.rsplit_once('.') {
        Some((s, ext)) if !s.is_empty() && !ext.contains(['/', '\\']) => s,
        _ => name,
    };
    base.replace(['/', '\\'], "_")
}

/// Reads a photo (PNG, JPEG or EXR) as linear RGB: 8/16-bit files are decoded with IRON's
/// gamma 2.2, EXR is taken as linear.
pub fn read_photo(path: &Path) -> Result<Image> {
    let ext = crate::image::extension_lower(path).unwrap_or_default();
    // PNG and EXR by their decoders (16-bit PNG kept); anything else, JPEG included, by the
    // format its content says (a photo named .jpg that holds a PNG still imports).
    let samples = if matches!(ext.as_str(), "png" | "exr") {
        crate::samples::read_samples(path, ChannelMode::Rgb)?
    } else {
        crate::samples::read_any_as_rgb8(path)?
    };
    Ok(samples.to_image())
}

/// The mask of a view in `dir`: `<stem>.png` or `<name>.png`, names kept inside `dir`.
fn find_mask(dir: &Path, view: &SourceView) -> Result<Option<PathBuf>> {
    let base = Path::new(&view.name)
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let stem = Path::new(&base)
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    for name in [
        format!("{stem}.png"),
        format!("{base}.png"),
        view.name.clone() + ".png",
    ] {
        let p = crate::paths::join_inside(dir, &name)
            .with_context(|| format!("the mask of \"{}\"", view.name))?;
        if p.is_file() {
            return Ok(Some(p));
        }
    }
    Ok(None)
}

/// Fails unless `cam` is a camera a dataset may hold ([`Camera::from_iron`]'s checks: the size
/// bound, sensible focal lengths, a rigid pose).
fn check_camera(cam: &Camera, what: &str) -> Result<()> {
    Camera::from_iron(
        &cam.k_row_major(),
        &cam.w2c_row_major(),
        cam.width,
        cam.height,
    )
    .map(drop)
    .with_context(|| what.to_owned())
}

/// Refuses an output that overlaps what the import reads: the named inputs, the photos'
/// folders and the mask folder.
fn check_output(scene: &SourceScene, o: &ImportOptions) -> Result<()> {
    let mut folders: Vec<(String, PathBuf)> = o.inputs.clone();
    let mut parents: Vec<PathBuf> = scene
        .views
        .iter()
        .filter_map(|v| v.image.parent().map(Path::to_path_buf))
        .collect();
    parents.sort();
    parents.dedup();
    folders.extend(
        parents
            .into_iter()
            .map(|p| ("the photos' folder".to_owned(), p)),
    );
    if let Some(m) = &o.masks {
        folders.push(("--masks".into(), m.clone()));
    }
    let named: Vec<crate::paths::NamedPath<'_>> = folders
        .iter()
        .map(|(role, p)| crate::paths::NamedPath::new(role, p))
        .collect();
    crate::paths::ensure_disjoint(crate::paths::NamedPath::new("--out", &o.out), &named)
}

/// The cameras of the output: normalized, scaled to the output size.
fn output_cameras(
    views: &[&SourceView],
    norm: &Normalization,
    max_size: Option<u32>,
) -> Vec<Camera> {
    views
        .iter()
        .map(|v| {
            let c = &v.camera;
            let to = fit_size(c.width, c.height, max_size);
            let mut n = norm.apply_camera(c);
            n.k = scale_intrinsics(c.k, (c.width, c.height), to);
            (n.width, n.height) = to;
            n
        })
        .collect()
}

/// Chooses the normalization of a scene (see [`SphereChoice`]).
pub fn choose_normalization(
    scene: &SourceScene,
    choice: &SphereChoice,
) -> Result<(Normalization, String)> {
    let (sphere, note) = match choice {
        SphereChoice::Given(s) => (*s, "given by the user (--sphere)".to_owned()),
        SphereChoice::Auto(o) => {
            if !scene.points.is_empty() {
                robust_sphere(&scene.points, o)?
            } else if let Some(s) = scene.format_sphere {
                (
                    s,
                    "the input's own normalization (IDR/NeuS scale_mat)".to_owned(),
                )
            } else {
                let cams: Vec<Camera> = scene.views.iter().map(|v| v.camera.clone()).collect();
                sphere_from_cameras(&cams, o.radius_scale.min(1.0))?
            }
        }
    };
    Ok((Normalization::from_sphere(&sphere), note))
}

/// Writes the IRON dataset of `scene` (see the module documentation): `OUT/{train,test}/
/// cam_dict_norm.json`, `image/<stem>.png` (8-bit, gamma 2.2), `mask/<stem>.png` when masks are
/// given, and `OUT/normalization.json`.
pub fn write_import(scene: &SourceScene, o: &ImportOptions) -> Result<ImportReport> {
    if scene.views.is_empty() {
        bail!("{}: no registered images to import", scene.description);
    }
    let mut views: Vec<&SourceView> = scene.views.iter().collect();
    views.sort_by(|a, b| natural_cmp(&a.name, &b.name));
    let mut stems: Vec<String> = views.iter().map(|v| output_stem(&v.name)).collect();
    {
        let mut seen = std::collections::BTreeSet::new();
        for s in &stems {
            if !seen.insert(s.clone()) {
                bail!(
                    "two images map to the same output name \"{s}.png\" (names differing only by extension?)"
                );
            }
        }
    }
    check_output(scene, o)?;
    for v in &views {
        check_camera(&v.camera, &format!("the camera of \"{}\"", v.name))?;
        if !v.image.is_file() {
            bail!("image \"{}\" not found at {}", v.name, v.image.display());
        }
    }
    let masks: Vec<Option<PathBuf>> = match &o.masks {
        None => vec![None; views.len()],
        Some(d) => {
            if !d.is_dir() {
                bail!("mask folder {} does not exist", d.display());
            }
            views
                .iter()
                .map(|v| find_mask(d, v))
                .collect::<Result<_>>()?
        }
    };
    let (norm, sphere_source) = choose_normalization(scene, &o.sphere)?;
    for (v, c) in views.iter().zip(&output_cameras(&views, &norm, o.max_size)) {
        check_camera(c, &format!("the imported camera of \"{}\"", v.name))?;
    }
    crate::paths::prepare_output_folder(&o.out, crate::paths::Made::Dataset, o.force)?;

    let mut notes = Vec::new();
    let undistorted = views.iter().filter(|v| !v.distortion.is_none()).count();
    if undistorted > 0 {
        notes.push(format!(
            "{undistorted} view(s) undistorted to pinhole images (same K and size)"
        ));
    }
    if o.masks.is_some() {
        let missing = masks.iter().filter(|m| m.is_none()).count();
        if missing > 0 {
            bail!(
                "{} of {} images have no mask in {} (expected <stem>.png or <name>.png)",
                missing,
                views.len(),
                o.masks
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default()
            );
        }
    }

    let is_test = |i: usize| o.test_every > 0 && i % o.test_every == o.test_every - 1;
    let splits: Vec<&str> = (0..views.len())
        .map(|i| if is_test(i) { "test" } else { "train" })
        .collect();
    if !splits.contains(&"train") {
        bail!("--test-every {} leaves no training view", o.test_every);
    }
    for s in ["train", "test"] {
        if splits.contains(&s) {
            for sub in ["image", "mask"] {
                if sub == "image" || o.masks.is_some() {
                    let d = o.out.join(s).join(sub);
                    std::fs::create_dir_all(&d)
                        .map_err(|e| anyhow!("cannot create {}: {e}", d.display()))?;
                }
            }
        }
    }
    let cams = output_cameras(&views, &norm, o.max_size);
    views
        .par_iter()
        .enumerate()
        .try_for_each(|(i, v)| -> Result<()> {
            let img = read_photo(&v.image)?;
            if img.size() != (v.camera.width as usize, v.camera.height as usize) {
                bail!(
                    "{}: the photo is {}x{} but its camera says {}x{} (downscaled images? import \
                     the originals or fix the camera)",
                    v.image.display(),
                    img.width,
                    img.height,
                    v.camera.width,
                    v.camera.height
                );
            }
            let to = (cams[i].width as usize, cams[i].height as usize);
            let img = resize_area(&undistort(&img, v.camera.k, &v.distortion), to.0, to.1);
            let dir = o.out.join(splits[i]);
            crate::image::write_png(
                dir.join("image").join(format!("{}.png", stems[i])),
                &img,
                PngDepth::Eight,
            )?;
            if let Some(mp) = &masks[i] {
                let m = crate::image::read_mask(mp)?;
                if m.size() != (v.camera.width as usize, v.camera.height as usize) {
                    bail!(
                        "{}: mask is {}x{}, its photo {}x{}",
                        mp.display(),
                        m.width,
                        m.height,
                        v.camera.width,
                        v.camera.height
                    );
                }
                let m = resize_area(&undistort(&m, v.camera.k, &v.distortion), to.0, to.1)
                    .map(|x| if x > 0.5 { 1.0 } else { 0.0 });
                crate::image::write_mask(dir.join("mask").join(format!("{}.png", stems[i])), &m)?;
            }
            Ok(())
        })?;
    for s in ["train", "test"] {
        let entries: Vec<(String, &Camera)> = (0..views.len())
            .filter(|&i| splits[i] == s)
            .map(|i| (format!("{}.png", stems[i]), &cams[i]))
            .collect();
        if !entries.is_empty() {
            write_cam_dict(
                o.out.join(s).join(CAM_DICT),
                entries.iter().map(|(k, c)| (k.as_str(), *c)),
            )?;
        }
    }
    for (i, c) in cams.iter().enumerate() {
        let d = c.center().length();
        if d <= 1.0 {
            notes.push(format!(
                "camera \"{}\" lies inside the unit sphere (distance {d:.3}); check the sphere",
                views[i].name
            ));
        }
    }
    let mut file = NormalizationFile::new(&norm, &sphere_source, &scene.description);
    file.reprojection_error_px = ReprojectionSpread::of(scene.points.iter().map(|p| p.2));
    file.write(o.out.join("normalization.json"))
        .context("writing normalization.json")?;
    stems.clear();
    let test = splits.iter().filter(|s| **s == "test").count();
    Ok(ImportReport {
        train: views.len() - test,
        test,
        normalization: norm,
        sphere_source,
        notes,
    })
}
