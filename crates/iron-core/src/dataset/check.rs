//! `iron check`: what can be told about a dataset before hours of training.
//!
//! **Errors** are exactly what `iron train` refuses: check runs the same validation
//! ([`super::validate`]: the layout, each split's cameras and files, each view's image and mask,
//! each camera's geometry, `light.txt`), but reports every problem instead of stopping at the
//! first, so the dataset passes check if and only if train accepts it.
//!
//! **Analysis** per view on top: image size, intrinsics, camera distance, whether the camera
//! sees the unit sphere (whole, partly), the fraction of the image the sphere covers, the median
//! linear luminance inside the sphere's footprint (scaled by the squared camera distance, since
//! a collocated flash falls off as 1/d²: what remains should be constant when exposure, ISO and
//! white balance were fixed), the fraction of saturated pixels and, with no-flash photos, the
//! share of the object's light that the room gives. The brightness and the background are
//! measured on what training reads (each photo minus its no-flash photo), the saturation on
//! the photo as taken. **Warnings**: those of the
//! validation, the sphere only partly in view, a tiny footprint, exposure outliers (a factor 2
//! from the median: auto-exposure was probably on), saturation, a room giving most of the
//! light, few views. Images are read one
//! at a time per thread.

use std::path::Path;

use anyhow::{Result, anyhow};
use glam::{DVec2, DVec3};
use rayon::prelude::*;

use crate::camera::Camera;

use super::normalize::{NormalizationFile, ReprojectionSpread};
use super::read_light;
use super::store::{StoreSource, load_samples};
pub use super::validate::Visibility;
use super::validate::{
    ViewFiles, camera_error_in, dataset_layout, load_photo, scan_split, sphere_footprint,
};
use crate::image::Image;
use crate::samples::SampleKind;

/// The findings for one view.
#[derive(Clone, Debug)]
pub struct ViewCheck {
    /// `"train"` or `"test"`.
    pub split: String,
    /// The cam_dict key.
    pub name: String,
    pub camera: Camera,
    /// Distance of the camera centre from the origin.
    pub distance: f64,
    pub visibility: Visibility,
    /// Fraction of pixel centres whose ray hits the unit sphere.
    pub coverage: f64,
    /// Median linear luminance of the lit pixels (luminance above 1e-3 and above twice the
    /// 99th percentile of the background outside the footprint, at most [`LIT_FLOOR_MAX`]: the
    /// dark room's background is black but for the sensor's noise) inside the sphere's
    /// footprint (None without a readable image or such pixels).
    pub median: Option<f64>,
    /// `median · distance²`, the flash-falloff-corrected brightness.
    pub exposure: Option<f64>,
    /// Fraction of pixels with a channel at or above 0.999 (8-bit 255), in the photo as taken
    /// (before a no-flash photo is subtracted).
    pub saturated: f64,
    /// With a no-flash photo: the share of the light on the object (the sphere's footprint)
    /// that the room gives, the no-flash photo's mean luminance there over the photo's.
    pub ambient_share: Option<f64>,
    /// Mean linear luminance of the pixels outside the unit sphere's footprint, which only the
    /// room can light (None without a readable image or such pixels).
    pub background: Option<f64>,
    /// The photo's noise on the object in the gamma-encoded values the losses compare
    /// ([`noise_sigma`]; 0–1 units, one 8-bit step is 1/255).
    pub noise: Option<f64>,
    /// The sample type of its photo (None without a readable one): what the training image
    /// store keeps of it.
    pub sample_kind: Option<SampleKind>,
    /// Its photo and mask as the image store reads them.
    pub source: StoreSource,
}

impl ViewCheck {
    /// Bytes the training image store keeps of the photo (0 without a readable one).
    pub fn store_bytes(&self) -> u64 {
        self.sample_kind.map_or(0, |k| {
            k.rgb_bytes(self.camera.width as usize, self.camera.height as usize)
        })
    }
}

/// The whole report.
#[derive(Clone, Debug, Default)]
pub struct CheckReport {
    pub views: Vec<ViewCheck>,
    /// Reasons the dataset cannot work (non-empty: `iron check` fails, and `iron train` would).
    pub errors: Vec<String>,
    /// Things to look at.
    pub warnings: Vec<String>,
    /// The spread of the training photos' exposure, in stops ([`exposure_spread_stops`]).
    pub exposure_spread: Option<f64>,
    /// The sparse points' reprojection errors of an imported dataset (`normalization.json`).
    pub reprojection: Option<ReprojectionSpread>,
    /// The median over the training photos of their noise ([`ViewCheck::noise`]).
    pub noise: Option<f64>,
}

/// Above this median reprojection error of an import's sparse points (pixels), `iron check`
/// warns: the poses are then off by more than the sub-pixel errors IRON's method assumes.
pub const REPROJECTION_WARNING_PX: f64 = 1.0;

/// Spread of the exposure across training views, in stops, from each view's camera centre and
/// flash-corrected brightness (`median · d²`): for each view, the log2 ratio of its
/// flash-corrected brightness (`median · d²`) to that of the view nearest in direction, which
/// sees nearly the same surface; the spread is the robust deviation (1.4826 · median |ratio|)
/// divided by √2 (a ratio holds two views' errors). The object's own look changes between views
/// too: the built-in blob with a locked exposure measures 0.18 stops (64 views), and 0.31 with
/// 0.2 stops of jitter and sensor noise. `None` under 3 views.
pub fn exposure_spread_stops(views: &[(DVec3, f64)]) -> Option<f64> {
    let v: Vec<(DVec3, f64)> = views
        .iter()
        .filter(|(_, e)| *e > 0.0)
        .map(|(c, e)| (c.normalize_or_zero(), e.log2()))
        .collect();
    if v.len() < 3 {
        return None;
    }
    let mut ratios: Vec<f64> = v
        .iter()
        .enumerate()
        .map(|(i, (d, e))| {
            let (_, near) = v
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, (d2, e2))| (d.dot(*d2), *e2))
                .fold((f64::NEG_INFINITY, 0.0), |best, c| {
                    if c.0 > best.0 { c } else { best }
                });
            (e - near).abs()
        })
        .collect();
    ratios.sort_by(f64::total_cmp);
    Some(1.4826 * ratios[ratios.len() / 2] / std::f64::consts::SQRT_2)
}

/// Largest floor of the linear luminance that counts as lit: twice the background's noise,
/// but never above this (a 0.005 read noise puts the floor near 0.03).
pub const LIT_FLOOR_MAX: f64 = 0.05;

/// Above this spread of the training photos' exposure (stops), `iron check` warns.
pub const EXPOSURE_SPREAD_WARNING: f64 = 0.25;
/// Above this share of the object's light coming from the room (no-flash photos), `iron check`
/// warns.
pub const AMBIENT_SHARE_WARNING: f64 = 0.5;
/// Above this background brightness, as a fraction of the object's median, `iron check` warns.
pub const BACKGROUND_WARNING: f64 = 0.05;
/// Above this median noise of the training photos ([`noise_sigma`], gamma-encoded 0–1 units:
/// 2.5 8-bit steps), `iron check` warns.
pub const NOISE_WARNING: f64 = 2.5 / 255.0;

/// The noise of a photo where it shows the object, in gamma-encoded values (0–1; what the
/// losses compare): the responses of the 3×3 kernel `[1 −2 1]ᵀ[1 −2 1]` at `pixels` whose
/// 3×3 neighbourhood is lit (linear luminance above `floor`), each channel, give
/// `1.4826 · median|response| / 6` (independent noise of deviation σ gives responses of
/// deviation 6σ; the kernel cancels shading that varies linearly along either image axis, and
/// the median ignores the minority of responses on texture edges and silhouettes). `None` under
/// 64 responses.
pub fn noise_sigma(img: &Image, pixels: &[(usize, usize)], floor: f64) -> Option<f64> {
    const K: [f64; 3] = [1.0, -2.0, 1.0];
    let (w, h) = img.size();
    let c = img.channels;
    let mut responses = Vec::new();
    for &(x, y) in pixels {
        if x == 0 || y == 0 || x + 1 >= w || y + 1 >= h {
            continue;
        }
        let lit = (0..9).all(|k| luminance(img, x + k % 3 - 1, y + k / 3 - 1) > floor);
        if !lit {
            continue;
        }
        for ch in 0..c {
            let mut r = 0.0;
            for (j, ky) in K.iter().enumerate() {
                for (i, kx) in K.iter().enumerate() {
                    let v = img.data[((y + j - 1) * w + x + i - 1) * c + ch];
                    r += ky * kx * f64::from(crate::image::encode_gamma(v));
                }
            }
            responses.push(r.abs());
        }
    }
    if responses.len() < 64 {
        return None;
    }
    responses.sort_by(f64::total_cmp);
    Some(1.4826 * responses[responses.len() / 2] / 6.0)
}

impl CheckReport {
    /// Whether the dataset can be trained on.
    pub fn ok(&self) -> bool {
        self.errors.is_empty()
    }
}

/// Linear luminance (Rec. 709) of pixel `(x, y)` of an RGB image.
fn luminance(img: &Image, x: usize, y: usize) -> f64 {
    let p = img.pixel(x, y);
    0.2126 * f64::from(p[0]) + 0.7152 * f64::from(p[1]) + 0.0722 * f64::from(p[2])
}

/// Fraction of the pixels with a channel at or above 0.999 (8-bit 255).
fn saturated_fraction(img: &Image) -> f64 {
    let (w, h) = img.size();
    let sat = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .filter(|&(x, y)| img.pixel(x, y).iter().any(|&v| v >= 0.999))
        .count();
    sat as f64 / (w * h) as f64
}

/// Validates one view as training does ([`load_samples`], [`camera_error_in`]) and analyses it;
/// returns its findings and its errors, each starting with `split/key:`.
fn check_view(split: &str, files: &ViewFiles) -> (ViewCheck, Vec<String>) {
    let cam = &files.camera;
    let id = format!("{split}/{}", files.key);
    let mut errors = Vec::new();
    let footprint = sphere_footprint(cam);
    if let Some(e) = camera_error_in(cam, &footprint) {
        errors.push(format!("{id}: {e}"));
    }
    let distance = cam.center().length();
    let (mut median, mut saturated, mut sample_kind) = (None, 0.0, None);
    let (mut background, mut ambient_share, mut noise) = (None, None, None);
    let source = StoreSource::of_view(files);
    match load_samples(&source) {
        Err(e) => errors.push(format!("{id}: {e:#}")),
        Ok(samples) => {
            sample_kind = Some(samples.kind());
            let img = &samples.to_image();
            let (w, h) = img.size();
            let size = (w, h);
            // Saturation is the photo's as taken; the room's share compares the two photos.
            let taken = match &files.noflash {
                None => None,
                Some(_) => match load_photo(&files.image, size, &files.key) {
                    Ok(p) => Some(p.to_image()),
                    Err(e) => {
                        errors.push(format!("{id}: {e:#}"));
                        None
                    }
                },
            };
            saturated = saturated_fraction(taken.as_ref().unwrap_or(img));
            if let Some(t) = &taken {
                let on_object = |i: &Image| {
                    footprint
                        .pixels
                        .iter()
                        .map(|&(x, y)| luminance(i, x, y))
                        .sum::<f64>()
                };
                let (all, flash) = (on_object(t), on_object(img));
                ambient_share = (all > 0.0).then(|| ((all - flash) / all).clamp(0.0, 1.0));
            }
            let luminance = |x: usize, y: usize| luminance(img, x, y);
            let mut inside = vec![false; w * h];
            for &(x, y) in &footprint.pixels {
                inside[y * w + x] = true;
            }
            let outside: Vec<f64> = (0..w * h)
                .filter(|&k| !inside[k])
                .map(|k| luminance(k % w, k / w))
                .collect();
            // The floor of what counts as lit: above the background's noise (its 99th
            // percentile, twice), since sensor noise lifts the black room above 0; at most
            // LIT_FLOOR_MAX, so that a lit background does not hide the object.
            let mut floor = 1e-3f64;
            if !outside.is_empty() {
                background = Some(outside.iter().sum::<f64>() / outside.len() as f64);
                let mut sorted = outside;
                sorted.sort_by(f64::total_cmp);
                floor = floor.max((2.0 * sorted[(sorted.len() - 1) * 99 / 100]).min(LIT_FLOOR_MAX));
            }
            let mut lum: Vec<f64> = footprint
                .pixels
                .iter()
                .map(|&(x, y)| luminance(x, y))
                // The dark room's background is black: the object is what the flash lit.
                .filter(|&l| l > floor)
                .collect();
            if !lum.is_empty() {
                lum.sort_by(f64::total_cmp);
                median = Some(lum[lum.len() / 2]);
            }
            noise = noise_sigma(img, &footprint.pixels, floor);
        }
    }
    let v = ViewCheck {
        split: split.into(),
        name: files.key.clone(),
        camera: cam.clone(),
        distance,
        visibility: footprint.visibility,
        coverage: footprint.coverage,
        median,
        exposure: median.map(|m| m * distance * distance),
        saturated,
        ambient_share,
        background,
        noise,
        sample_kind,
        source,
    };
    (v, errors)
}

/// Checks the dataset at `root` (a scene root with `train/` and optional `test/`, or one split
/// folder). Returns `Err` only when `root` is not a folder; everything else is in the report.
pub fn check_dataset(root: impl AsRef<Path>) -> Result<CheckReport> {
    let root = root.as_ref();
    if !root.is_dir() {
        return Err(anyhow!("{} is not a folder", root.display()));
    }
    let mut rep = CheckReport::default();
    let layout = match dataset_layout(root) {
        Ok(l) => l,
        Err(e) => {
            rep.errors.push(format!("{e:#}"));
            return Ok(rep);
        }
    };
    rep.warnings.extend(layout.warnings);
    if let Some(light) = &layout.light
        && let Err(e) = read_light(light)
    {
        rep.errors.push(format!("{e:#}"));
    }
    let mut jobs = Vec::new();
    for (split, dir) in &layout.splits {
        match scan_split(dir) {
            Err(e) => rep.errors.push(format!("{e:#}")),
            Ok(files) => {
                rep.warnings.extend(files.warnings);
                jobs.extend(files.views.into_iter().map(|v| (split.clone(), v)));
            }
        }
    }
    let results: Vec<(ViewCheck, Vec<String>)> = jobs
        .par_iter()
        .map(|(s, files)| check_view(s, files))
        .collect();
    for (v, e) in results {
        rep.errors.extend(e);
        rep.views.push(v);
    }
    let train = rep.views.iter().filter(|v| v.split == "train").count();
    if train == 0 && rep.errors.is_empty() {
        rep.errors.push("no training views".into());
    } else if train < 20 {
        rep.warnings.push(format!(
            "only {train} training views (IRON's captures have 100-400)"
        ));
    }
    for v in &rep.views {
        let id = format!("{}/{}", v.split, v.name);
        if v.visibility != Visibility::None && v.coverage < 0.02 {
            rep.warnings.push(format!(
                "{id}: the sphere covers only {:.2}% of the image",
                v.coverage * 100.0
            ));
        }
    }
    let partial: Vec<String> = rep
        .views
        .iter()
        .filter(|v| v.visibility == Visibility::Partial && v.distance > 1.0)
        .map(|v| format!("{}/{}", v.split, v.name))
        .collect();
    if !partial.is_empty() {
        rep.warnings.push(format!(
            "{} view(s) see only part of the unit sphere (fine when the object itself is in view, \
             it usually is smaller than its bound): {}",
            partial.len(),
            partial
                .iter()
                .take(8)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    let sat: Vec<String> = rep
        .views
        .iter()
        .filter(|v| v.saturated > 0.02)
        .map(|v| format!("{}/{} ({:.1}%)", v.split, v.name, v.saturated * 100.0))
        .collect();
    if !sat.is_empty() {
        rep.warnings.push(format!(
            "{} view(s) have more than 2% saturated pixels (lower the exposure or the flash, or train with --set stage1.train.saturation_bound=true --set stage2.train.saturation_bound=true): {}",
            sat.len(),
            sat.iter().take(8).cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    let mut ex: Vec<f64> = rep
        .views
        .iter()
        .filter_map(|v| v.exposure)
        .filter(|e| *e > 0.0)
        .collect();
    if ex.len() >= 3 {
        ex.sort_by(f64::total_cmp);
        let med = ex[ex.len() / 2];
        let outliers: Vec<String> = rep
            .views
            .iter()
            .filter(|v| {
                v.exposure
                    .is_some_and(|e| !(e > 0.5 * med && e < 2.0 * med))
            })
            .map(|v| {
                format!(
                    "{}/{} ({:.2}x)",
                    v.split,
                    v.name,
                    v.exposure.unwrap_or(0.0) / med
                )
            })
            .collect();
        if !outliers.is_empty() {
            rep.warnings.push(format!(
                "{} view(s) differ from the median brightness by more than 2x after the 1/d² flash \
                 falloff (auto-exposure or auto white balance on?): {}",
                outliers.len(),
                outliers
                    .iter()
                    .take(8)
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
    }
    let train_views: Vec<(DVec3, f64)> = rep
        .views
        .iter()
        .filter(|v| v.split == "train")
        .filter_map(|v| Some((v.camera.center(), v.exposure?)))
        .collect();
    rep.exposure_spread = exposure_spread_stops(&train_views);
    if let Some(s) = rep.exposure_spread.filter(|s| *s > EXPOSURE_SPREAD_WARNING) {
        rep.warnings.push(format!(
            "the training photos' exposure varies by about {s:.2} stops between neighbouring \
             views (after the 1/d² flash falloff; the object's own look changes between views \
             too: a locked exposure measures about 0.18 on the built-in blob): lock exposure, \
             ISO and white balance when capturing, or learn a gain per photo (--set \
             stage1.exposure.enabled=true --set stage2.exposure.enabled=true)"
        ));
    }
    let bright: Vec<String> = rep
        .views
        .iter()
        .filter_map(|v| {
            let ratio = v.background? / v.median.filter(|m| *m > 0.0)?;
            (ratio > BACKGROUND_WARNING)
                .then(|| format!("{}/{} ({:.0}%)", v.split, v.name, 100.0 * ratio))
        })
        .collect();
    if !bright.is_empty() {
        rep.warnings.push(format!(
            "{} view(s) have a background brighter than {:.0}% of the object (outside the unit \
             sphere, where only the room's light can come from): darken the room and keep walls \
             away from the flash, or the model will take room light for the object's: {}",
            bright.len(),
            100.0 * BACKGROUND_WARNING,
            bright
                .iter()
                .take(8)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    let mut noise: Vec<f64> = rep
        .views
        .iter()
        .filter(|v| v.split == "train")
        .filter_map(|v| v.noise)
        .collect();
    if !noise.is_empty() {
        noise.sort_by(f64::total_cmp);
        rep.noise = Some(noise[noise.len() / 2]);
    }
    if let Some(n) = rep.noise.filter(|n| *n > NOISE_WARNING) {
        rep.warnings.push(format!(
            "the training photos are noisy: about {:.1} 8-bit steps on the object (median over \
             the photos; warned above {:.1}); noise slows the sharpening of the surface in \
             stage 1 and costs albedo (on the built-in blob, noise of about 9 steps cost 1.7 dB \
             of albedo and 1.2x the surface error): lower the ISO, bring the flash \
             closer, or average a burst of photos per view",
            255.0 * n,
            255.0 * NOISE_WARNING
        ));
    }
    let roomy: Vec<String> = rep
        .views
        .iter()
        .filter_map(|v| {
            let share = v.ambient_share?;
            (share > AMBIENT_SHARE_WARNING)
                .then(|| format!("{}/{} ({:.0}%)", v.split, v.name, 100.0 * share))
        })
        .collect();
    if !roomy.is_empty() {
        rep.warnings.push(format!(
            "in {} view(s) the room gives more than {:.0}% of the light on the object (the \
             no-flash photo against the photo): what is left after the subtraction is the \
             flash's light with both photos' noise and 8-bit steps; darken the room or bring \
             the flash closer: {}",
            roomy.len(),
            100.0 * AMBIENT_SHARE_WARNING,
            roomy.iter().take(8).cloned().collect::<Vec<_>>().join(", ")
        ));
    }
    let norm = root.join("normalization.json");
    if norm.is_file() {
        match NormalizationFile::read(&norm) {
            Ok(f) => rep.reprojection = f.reprojection_error_px,
            Err(e) => rep.warnings.push(format!("{e:#}")),
        }
    }
    if let Some(r) = rep
        .reprojection
        .filter(|r| r.median > REPROJECTION_WARNING_PX)
    {
        rep.warnings.push(format!(
            "the imported cameras reproject their {} sparse points with a median error of \
             {:.2} px (90%: {:.2} px): the poses are probably off by more than the method \
             tolerates; rerun the reconstruction with more overlapping, sharper photos (locked \
             focus, a textured surface under the object) before training",
            r.points, r.median, r.p90
        ));
    }
    let sizes: std::collections::BTreeSet<(u32, u32)> = rep
        .views
        .iter()
        .map(|v| (v.camera.width, v.camera.height))
        .collect();
    if sizes.len() > 1 {
        rep.warnings
            .push(format!("{} different image sizes: {sizes:?}", sizes.len()));
    }
    Ok(rep)
}

/// The `Software` text of the camera picture: what marks a PNG as one `iron check` wrote
/// (and may overwrite, [`is_camera_picture`]).
pub const PICTURE_SOFTWARE: &str = "iron check: camera picture";

/// Whether `path` is a camera picture written by [`draw_frusta`].
pub fn is_camera_picture(path: &Path) -> bool {
    crate::image::png_software(path).as_deref() == Some(PICTURE_SOFTWARE)
}

/// Draws the camera frusta around the unit sphere from two orthographic views side by side
/// (left: from above, along the mean camera up direction; right: from the side), 480x480 each,
/// train cameras blue, test orange, cameras with errors red; writes a PNG.
pub fn draw_frusta(rep: &CheckReport, path: impl AsRef<Path>) -> Result<()> {
    const S: usize = 480;
    let mut px = vec![255u8; 2 * S * S * 3];
    let mut up = rep
        .views
        .iter()
        .map(|v| -v.camera.rotation.row(1))
        .sum::<DVec3>();
    if up.length() < 1e-6 * rep.views.len().max(1) as f64 {
        up = DVec3::Y;
    }
    let up = up.normalize();
    let e1 = up.any_orthonormal_vector();
    let e2 = up.cross(e1);
    let extent = rep.views.iter().map(|v| v.distance).fold(1.0f64, f64::max) * 1.15;
    let depth = 0.25 * {
        let mut d: Vec<f64> = rep.views.iter().map(|v| v.distance).collect();
        d.sort_by(f64::total_cmp);
        d.get(d.len() / 2).copied().unwrap_or(2.0)
    };
    // Panel p: screen (x right, y up) axes.
    let axes = [(e1, e2), (e1, up)];
    let to_px = |p: usize, q: DVec3| -> DVec2 {
        let (ax, ay) = axes[p];
        let s = 0.5 * S as f64 / extent;
        DVec2::new(
            p as f64 * S as f64 + 0.5 * S as f64 + q.dot(ax) * s,
            0.5 * S as f64 - q.dot(ay) * s,
        )
    };
    let mut line = |p: usize, a: DVec3, b: DVec3, c: [u8; 3]| {
        let (pa, pb) = (to_px(p, a), to_px(p, b));
        let n = ((pb - pa).abs().max_element().ceil() as usize).max(1);
        for k in 0..=n {
            let q = pa + (pb - pa) * (k as f64 / n as f64);
            let (x, y) = (q.x.floor(), q.y.floor());
            let lo = p as f64 * S as f64;
            if x >= lo && x < lo + S as f64 && y >= 0.0 && y < S as f64 {
                let i = (y as usize * 2 * S + x as usize) * 3;
                px[i..i + 3].copy_from_slice(&c);
            }
        }
    };
    for p in 0..2 {
        // Unit sphere: outline and great circles.
        let (ax, ay) = axes[p];
        let az = ax.cross(ay);
        let circles = [
            (ax, ay, [40, 40, 40]),
            (ax, az, [170, 170, 170]),
            (ay, az, [170, 170, 170]),
        ];
        for (u, v, c) in circles {
            for k in 0..96 {
                let (t0, t1) = (
                    k as f64 / 96.0 * std::f64::consts::TAU,
                    (k + 1) as f64 / 96.0 * std::f64::consts::TAU,
                );
                line(
                    p,
                    u * t0.cos() + v * t0.sin(),
                    u * t1.cos() + v * t1.sin(),
                    c,
                );
            }
        }
        let bad: std::collections::BTreeSet<String> = rep
            .errors
            .iter()
            .filter_map(|e| e.split(':').next().map(str::to_owned))
            .collect();
        for v in &rep.views {
            let cam = &v.camera;
            let colour = if bad.contains(&format!("{}/{}", v.split, v.name)) {
                [220, 30, 30]
            } else if v.split == "test" {
                [240, 150, 0]
            } else {
                [40, 100, 230]
            };
            let (w, h) = (cam.width as f64, cam.height as f64);
            let o = cam.center();
            let corners: Vec<DVec3> = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
                .iter()
                .map(|&(u, vv)| {
                    let d = cam.ray(u, vv).dir;
                    o + d * (depth / d.dot(cam.forward()))
                })
                .collect();
            for i in 0..4 {
                line(p, o, corners[i], colour);
                line(p, corners[i], corners[(i + 1) % 4], colour);
            }
            // Image top edge marked twice so that the camera's up is visible.
            let top = (corners[0] + corners[1]) * 0.5;
            line(p, top, top + (corners[0] - corners[3]) * 0.2, colour);
        }
    }
    for y in 0..S {
        let i = (y * 2 * S + S) * 3;
        px[i..i + 3].copy_from_slice(&[0, 0, 0]);
    }
    crate::image::write_tagged_rgb8_png(
        path.as_ref(),
        2 * S as u32,
        S as u32,
        &px,
        PICTURE_SOFTWARE,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` directions spread over the sphere (a Fibonacci lattice).
    fn directions(n: usize) -> Vec<DVec3> {
        (0..n)
            .map(|k| {
                let z = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
                let phi = k as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let r = (1.0 - z * z).sqrt();
                3.0 * DVec3::new(r * phi.cos(), r * phi.sin(), z)
            })
            .collect()
    }

    /// A gamma-encoded ramp with a texture step, plus noise of deviation `sigma` in the encoded
    /// values, as a linear image.
    fn noisy_ramp(sigma: f64) -> Image {
        let mut rng = crate::rng::stream_rng(7, 0, 0);
        Image::from_fn(96, 96, 3, |x, y, _| {
            let step = if x >= 48 { 0.2 } else { 0.0 };
            let g = 0.3 + 0.002 * x as f64 + 0.001 * y as f64 + step;
            let g = g + sigma * crate::synth::capture::normal(&mut rng);
            (g.max(0.0) as f32).powf(crate::image::GAMMA)
        })
    }

    #[test]
    fn the_noise_estimate_finds_the_encoded_noise_not_the_shading_or_texture() {
        let pixels: Vec<(usize, usize)> =
            (0..96).flat_map(|y| (0..96).map(move |x| (x, y))).collect();
        let clean = noise_sigma(&noisy_ramp(0.0), &pixels, 1e-3).unwrap();
        assert!(clean < 1e-4, "{clean}");
        for sigma in [0.005, 0.02] {
            let n = noise_sigma(&noisy_ramp(sigma), &pixels, 1e-3).unwrap();
            assert!((n / sigma - 1.0).abs() < 0.08, "{n} for {sigma}");
        }
        // Unlit pixels do not count: nothing is lit above 1.
        assert!(noise_sigma(&noisy_ramp(0.02), &pixels, 1.0).is_none());
    }

    #[test]
    fn the_exposure_spread_measures_per_view_gains_not_smooth_changes() {
        let dirs = directions(200);
        // Brightness that changes smoothly with the view (the object's look): little spread.
        let smooth: Vec<(DVec3, f64)> = dirs.iter().map(|d| (*d, 1.0 + 0.1 * d.x / 3.0)).collect();
        let s = exposure_spread_stops(&smooth).unwrap();
        assert!(s < 0.05, "{s}");
        // Gains of ±0.3 stops alternating between views: each neighbour pair differs by 0 or
        // 0.6 stops.
        let jitter: Vec<(DVec3, f64)> = dirs
            .iter()
            .enumerate()
            .map(|(k, d)| (*d, 2f64.powf(if k % 2 == 0 { 0.3 } else { -0.3 })))
            .collect();
        let s = exposure_spread_stops(&jitter).unwrap();
        assert!(s > 0.2, "{s}");
        assert!(exposure_spread_stops(&smooth[..2]).is_none());
    }
}
