//! The one validation of an IRON dataset, shared by `iron train` (through
//! [`super::training::TrainingViews::open`]), [`super::IronDataset::load`] and `iron check`
//! ([`super::check`]), so that check passes
//! exactly when train accepts: the layout of the root ([`dataset_layout`]), each split's cameras
//! and files ([`scan_split`]), each view's image and mask ([`load_view`]) and each camera's
//! geometry ([`camera_error`], [`camera_warnings`]).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use glam::DVec3;
use rayon::prelude::*;

use crate::camera::Camera;
use crate::image::{ChannelMode, Image, extension_lower};
use crate::samples::{SampleData, Samples};

use super::normalize::frustum_inradius;
use super::{CAM_DICT, LIGHT_FILE, Split, View, read_cam_dict};

/// Where a dataset's parts are: its splits and its light file.
#[derive(Clone, Debug)]
pub struct Layout {
    /// `("train", dir)` and, when present, `("test", dir)`.
    pub splits: Vec<(String, PathBuf)>,
    /// `light.txt`, when there is one.
    pub light: Option<PathBuf>,
    /// Non-fatal findings (a `test/` folder without cameras).
    pub warnings: Vec<String>,
}

/// The layout of a scene root (`train/` required, `test/` and `light.txt` optional) or of a
/// single split folder (one holding `cam_dict_norm.json`: it is the training split, and
/// `light.txt` is looked up in it and then in its parent).
pub fn dataset_layout(root: &Path) -> Result<Layout> {
    if !root.is_dir() {
        bail!("dataset {} is not a folder", root.display());
    }
    if root.join(CAM_DICT).is_file() {
        let light = [root.join(LIGHT_FILE), root.join("..").join(LIGHT_FILE)]
            .into_iter()
            .find(|p| p.is_file());
        return Ok(Layout {
            splits: vec![("train".into(), root.to_path_buf())],
            light,
            warnings: Vec::new(),
        });
    }
    let train_dir = root.join("train");
    if !train_dir.join(CAM_DICT).is_file() {
        bail!(
            "{} is not an IRON dataset: neither {} nor {} exists",
            root.display(),
            root.join(CAM_DICT).display(),
            train_dir.join(CAM_DICT).display()
        );
    }
    let mut splits = vec![("train".to_owned(), train_dir)];
    let mut warnings = Vec::new();
    let test_dir = root.join("test");
    if test_dir.join(CAM_DICT).is_file() {
        splits.push(("test".into(), test_dir));
    } else if test_dir.is_dir() {
        warnings.push(format!(
            "{}: folder without {CAM_DICT}; no test split loaded",
            test_dir.display()
        ));
    }
    let light = Some(root.join(LIGHT_FILE)).filter(|p| p.exists());
    Ok(Layout {
        splits,
        light,
        warnings,
    })
}

/// How much of the unit sphere a camera sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Visibility {
    /// The whole sphere is inside the view frustum.
    Full,
    /// Part of it.
    Partial,
    /// None of it (or the camera is inside it).
    None,
}

/// Where the unit sphere (the object's bound) lands in a camera's image.
#[derive(Clone, Debug)]
pub struct Footprint {
    /// How much of the sphere the camera sees.
    pub visibility: Visibility,
    /// Fraction of the sampled pixel centres whose ray hits the sphere.
    pub coverage: f64,
    /// The sampled pixels `(x, y)` whose ray hits the sphere (every pixel up to 256 a side, a
    /// regular subset beyond).
    pub pixels: Vec<(usize, usize)>,
}

/// Whether the ray from `o` along unit `d` hits the unit sphere at the origin in front of `o`.
fn hits_unit_sphere(o: DVec3, d: DVec3) -> bool {
    let m = -o.dot(d);
    let closest2 = (o + d * m).length_squared();
    closest2 < 1.0 && (m > 0.0 || o.length_squared() < 1.0)
}

/// The footprint of the unit sphere in `cam`'s image, from at most about 256 x 256 pixel rays.
pub fn sphere_footprint(cam: &Camera) -> Footprint {
    let distance = cam.center().length();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let stride = (w.max(h) / 256).max(1);
    let mut pixels = Vec::new();
    let mut samples = 0usize;
    for j in (0..h).step_by(stride) {
        for i in (0..w).step_by(stride) {
            samples += 1;
            if hits_unit_sphere(cam.center(), cam.pixel_ray(i as u32, j as u32).dir) {
                pixels.push((i, j));
            }
        }
    }
    let coverage = pixels.len() as f64 / samples.max(1) as f64;
    let visibility = if distance > 1.0 && frustum_inradius(cam, DVec3::ZERO) >= 1.0 {
        Visibility::Full
    } else if coverage > 0.0 && distance > 1.0 {
        Visibility::Partial
    } else {
        Visibility::None
    };
    Footprint {
        visibility,
        coverage,
        pixels,
    }
}

/// Why a camera cannot be trained on, if it cannot: its centre inside the unit sphere (the
/// object's bound: NeuS samples would start behind the camera), or a view that misses the unit
/// sphere entirely (no pixel of it sees the object).
pub fn camera_error(cam: &Camera) -> Option<String> {
    camera_error_in(cam, &sphere_footprint(cam))
}

/// [`camera_error`] of `cam` with its already computed [`sphere_footprint`].
pub fn camera_error_in(cam: &Camera, footprint: &Footprint) -> Option<String> {
    let d = cam.center().length();
    if d <= 1.0 {
        return Some(format!(
            "the camera is inside the unit sphere (distance {d:.3} from the origin); the \
             object's bounding sphere must leave every camera outside (re-import with a smaller \
             --radius-scale or --sphere)"
        ));
    }
    if footprint.visibility == Visibility::None {
        return Some("the camera does not see the unit sphere (the object's bound) at all".into());
    }
    None
}

/// `<stem>` of a key `<stem>.png` / `<stem>.exr` (extension case-insensitive).
pub(super) fn key_stem(key: &str) -> Option<&str> {
    let (stem, ext) = key.rsplit_once('.')?;
    (matches!(ext.to_ascii_lowercase().as_str(), "png" | "exr") && !stem.is_empty()).then_some(stem)
}

pub(super) fn check_key(key: &str) -> Result<&str> {
    let stem = key_stem(key)
        .ok_or_else(|| anyhow!("key \"{key}\" must be an image name ending in .png (or .exr)"))?;
    if key.contains(['/', '\\']) || stem == "." || stem == ".." {
        bail!("key \"{key}\" must be a plain file name, not a path");
    }
    Ok(stem)
}

/// Files of a folder by stem: stem → file names with a png/jpg/jpeg/exr extension; plus other
/// files.
pub(super) struct Listing {
    pub(super) by_stem: BTreeMap<String, Vec<String>>,
    pub(super) others: Vec<String>,
}

pub(super) fn list_images(dir: &Path) -> Result<Listing> {
    let mut by_stem: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut others = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(|e| anyhow!("cannot list {}: {e}", dir.display()))?;
    for entry in rd {
        let entry = entry.map_err(|e| anyhow!("cannot list {}: {e}", dir.display()))?;
        let path = entry.path();
        if !path.is_file() {
            continue;
        }
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_owned) else {
            others.push(path.display().to_string());
            continue;
        };
        if name.starts_with('.') {
            continue;
        }
        match (
            extension_lower(&path).as_deref(),
            path.file_stem().and_then(|s| s.to_str()),
        ) {
            (Some("png" | "exr" | "jpg" | "jpeg"), Some(stem)) => {
                by_stem.entry(stem.to_owned()).or_default().push(name);
            }
            _ => others.push(name),
        }
    }
    Ok(Listing { by_stem, others })
}

impl Listing {
    /// File names whose stem is not among `stems` (files without a camera).
    fn without_camera(&self, stems: &BTreeSet<String>) -> Vec<String> {
        self.by_stem
            .iter()
            .filter(|(s, _)| !stems.contains(*s))
            .flat_map(|(_, v)| v.iter().cloned())
            .collect()
    }
}

pub(super) fn list_names(v: &[String]) -> String {
    const SHOWN: usize = 5;
    let mut s = v
        .iter()
        .take(SHOWN)
        .map(|n| format!("\"{n}\""))
        .collect::<Vec<_>>()
        .join(", ");
    if v.len() > SHOWN {
        s.push_str(&format!(" and {} more", v.len() - SHOWN));
    }
    s
}

/// The files of one view, found and matched to its camera by [`scan_split`].
#[derive(Clone, Debug)]
pub struct ViewFiles {
    /// The cam_dict key, e.g. `"12.png"`.
    pub key: String,
    /// Its camera.
    pub camera: Camera,
    /// Its image, `image/<stem>.png`, `.jpg` / `.jpeg` or `.exr`.
    pub image: PathBuf,
    /// Its mask, `mask/<stem>.png`, when the split has masks.
    pub mask: Option<PathBuf>,
    /// Its no-flash photo, `image_noflash/<stem>.png`, `.jpg` / `.jpeg` or `.exr`, when the
    /// split has that folder (then every view has one): subtracted from the photo
    /// ([`load_flash_photo`]).
    pub noflash: Option<PathBuf>,
}

/// One split folder with every view's files found and its cameras validated; images not read.
#[derive(Clone, Debug)]
pub struct SplitFiles {
    /// The split's `cam_dict_norm.json`.
    pub dict_path: PathBuf,
    /// The views in natural order of their keys.
    pub views: Vec<ViewFiles>,
    /// Non-fatal findings (ignored files, missing masks, cameras that do not see the origin).
    pub warnings: Vec<String>,
}

impl SplitFiles {
    /// Whether the split's views have no-flash photos (`image_noflash/`).
    pub fn has_noflash(&self) -> bool {
        self.views.iter().any(|v| v.noflash.is_some())
    }

    /// The split as [`NoFlash`] says to read it: with [`NoFlash::Ignore`] the no-flash photos
    /// are forgotten (neither read nor subtracted).
    pub fn with_noflash(mut self, policy: NoFlash) -> Self {
        if policy == NoFlash::Ignore {
            for v in &mut self.views {
                v.noflash = None;
            }
        }
        self
    }
}

/// What to do with a split's no-flash photos (`image_noflash/`, docs/method.md §1): the config
/// key `noflash`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoFlash {
    /// Each photo minus its no-flash photo, in linear values: the flash's light alone.
    #[default]
    Subtract,
    /// The photos as they are; the no-flash photos are not read.
    Ignore,
}

/// The folder of a split's no-flash photos.
pub const NOFLASH_DIR: &str = "image_noflash";

/// The image of `stem` in a folder listing: none, the one file, or several (ambiguous).
enum Found {
    Missing,
    One(PathBuf),
    Ambiguous,
}

fn find_image(listing: &Listing, dir: &Path, stem: &str) -> Found {
    let candidates: Vec<&String> = listing
        .by_stem
        .get(stem)
        .map(|v| {
            v.iter()
                .filter(|n| matches!(ext_of(n).as_str(), "png" | "exr" | "jpg" | "jpeg"))
                .collect()
        })
        .unwrap_or_default();
    match candidates.as_slice() {
        [] => Found::Missing,
        [one] => Found::One(dir.join(one)),
        _ => Found::Ambiguous,
    }
}

/// The no-flash photo of view `stem` of the split folder `split_dir` (the file rule of the
/// module docs), for readers of one view: None when the split has no `image_noflash/`; an
/// error when the folder lacks the view's one or holds several.
pub fn find_noflash_photo(split_dir: &Path, stem: &str) -> Result<Option<PathBuf>> {
    let dir = split_dir.join(NOFLASH_DIR);
    if !dir.is_dir() {
        return Ok(None);
    }
    match find_image(&list_images(&dir)?, &dir, stem) {
        Found::One(path) => Ok(Some(path)),
        Found::Missing => bail!(
            "{} has no no-flash photo of view `{stem}`: every view needs one there, or set \
             noflash = \"ignore\"",
            dir.display()
        ),
        Found::Ambiguous => bail!(
            "{} has more than one no-flash photo of view `{stem}`; keep one",
            dir.display()
        ),
    }
}

/// Reads a split's cameras and finds each view's files (the file rule of the module docs),
/// without reading an image: fails on bad keys, images without a camera or cameras without an
/// image, ambiguous files. The cameras' geometry is checked apart ([`check_cameras`]).
pub fn scan_split(dir: &Path) -> Result<SplitFiles> {
    let dict_path = dir.join(CAM_DICT);
    let cams = read_cam_dict(&dict_path)?;
    let mut warnings = Vec::new();

    let image_dir = dir.join("image");
    if !image_dir.is_dir() {
        bail!(
            "{}: missing image folder {}",
            dir.display(),
            image_dir.display()
        );
    }
    let images = list_images(&image_dir)?;
    for o in &images.others {
        warnings.push(format!(
            "{}: ignored file \"{o}\" (not .png, .jpg or .exr)",
            image_dir.display()
        ));
    }
    let mask_dir = dir.join("mask");
    let masks = if mask_dir.is_dir() {
        Some(list_images(&mask_dir)?)
    } else {
        None
    };

    let mut stems = BTreeSet::new();
    let mut missing = Vec::new();
    let mut ambiguous = Vec::new();
    let mut missing_masks = Vec::new();
    let mut missing_noflash = Vec::new();
    let noflash_dir = dir.join(NOFLASH_DIR);
    let noflash_images = if noflash_dir.is_dir() {
        Some(list_images(&noflash_dir)?)
    } else {
        None
    };
    let mut pending = Vec::with_capacity(cams.len());
    for (key, camera) in cams {
        let stem = check_key(&key)
            .with_context(|| format!("{}", dict_path.display()))?
            .to_owned();
        if !stems.insert(stem.clone()) {
            bail!(
                "{}: two keys have the same file stem \"{stem}\"",
                dict_path.display()
            );
        }
        let image = match find_image(&images, &image_dir, &stem) {
            Found::Missing => {
                missing.push(key.clone());
                continue;
            }
            Found::One(path) => path,
            Found::Ambiguous => {
                ambiguous.push(key.clone());
                continue;
            }
        };
        let noflash = match &noflash_images {
            None => None,
            Some(listing) => match find_image(listing, &noflash_dir, &stem) {
                Found::One(path) => Some(path),
                Found::Missing => {
                    missing_noflash.push(key.clone());
                    None
                }
                Found::Ambiguous => {
                    ambiguous.push(format!("{NOFLASH_DIR}/{stem}"));
                    None
                }
            },
        };
        let mask = match &masks {
            None => None,
            Some(m) => {
                let file = m
                    .by_stem
                    .get(&stem)
                    .and_then(|v| v.iter().find(|n| ext_of(n) == "png"))
                    .map(|n| mask_dir.join(n));
                if file.is_none() {
                    missing_masks.push(key.clone());
                }
                file
            }
        };
        pending.push(ViewFiles {
            key,
            camera,
            image,
            mask,
            noflash,
        });
    }
    if !missing.is_empty() {
        bail!(
            "{}: {} camera key(s) without an image in {} (expected <name>.png, <name>.jpg or <name>.exr): {}",
            dict_path.display(),
            missing.len(),
            image_dir.display(),
            list_names(&missing)
        );
    }
    if !ambiguous.is_empty() {
        bail!(
            "{}: more than one image (.png, .jpg, .exr) exists for key(s) {}; keep one",
            image_dir.display(),
            list_names(&ambiguous)
        );
    }
    if !missing_noflash.is_empty() {
        bail!(
            "{}: {} of {} views have no no-flash photo (expected <name>.png, <name>.jpg or \
             <name>.exr): {}; give every view one, or move the folder away to train on the \
             photos as they are",
            noflash_dir.display(),
            missing_noflash.len(),
            missing_noflash.len() + pending.len(),
            list_names(&missing_noflash)
        );
    }
    for (dir, listing) in std::iter::once((&image_dir, &images))
        .chain(noflash_images.as_ref().map(|l| (&noflash_dir, l)))
    {
        let extra = listing.without_camera(&stems);
        if !extra.is_empty() {
            bail!(
                "{}: {} image(s) without a camera in {}: {}",
                dir.display(),
                extra.len(),
                dict_path.display(),
                list_names(&extra)
            );
        }
    }
    if let Some(m) = &masks {
        if !missing_masks.is_empty() {
            warnings.push(format!(
                "{}: no mask for {} of {} views: {}",
                mask_dir.display(),
                missing_masks.len(),
                pending.len(),
                list_names(&missing_masks)
            ));
        }
        let extra = m.without_camera(&stems);
        if !extra.is_empty() {
            warnings.push(format!(
                "{}: ignored {} mask(s) without a camera: {}",
                mask_dir.display(),
                extra.len(),
                list_names(&extra)
            ));
        }
    }

    for v in &pending {
        warnings.extend(camera_warnings(&dict_path, &v.key, &v.camera));
    }
    Ok(SplitFiles {
        dict_path,
        views: pending,
        warnings,
    })
}

/// Fails when a camera of `files` cannot be trained on ([`camera_error`]), listing them all.
pub fn check_cameras(files: &SplitFiles) -> Result<()> {
    let bad: Vec<String> = files
        .views
        .iter()
        .filter_map(|v| camera_error(&v.camera).map(|e| format!("camera \"{}\": {e}", v.key)))
        .collect();
    if let Some(first) = bad.first() {
        let more = if bad.len() > 1 {
            format!(" (and {} more camera(s) like it)", bad.len() - 1)
        } else {
            String::new()
        };
        bail!("{}: {first}{more}", files.dict_path.display());
    }
    Ok(())
}

/// Loads every view of `files` ([`load_view`], in parallel) after [`check_cameras`]; fails
/// with the first failure and the count of the others.
pub fn load_split_files(files: SplitFiles) -> Result<(Split, Vec<String>)> {
    check_cameras(&files)?;
    let loaded: Vec<Result<View>> = files.views.par_iter().map(load_view).collect();
    let mut views = Vec::with_capacity(loaded.len());
    let mut errors = Vec::new();
    for r in loaded {
        match r {
            Ok(v) => views.push(v),
            Err(e) => errors.push(e),
        }
    }
    first_failure(&errors)?;
    Ok((Split { views }, files.warnings))
}

/// Fails with the first of the views' `errors` and the count of the others; `Ok` without any.
pub(super) fn first_failure(errors: &[anyhow::Error]) -> Result<()> {
    if let Some(first) = errors.first() {
        let more = if errors.len() > 1 {
            format!(" (and {} more view(s) failed)", errors.len() - 1)
        } else {
            String::new()
        };
        bail!("{first:#}{more}");
    }
    Ok(())
}

/// Loads and validates a split folder: [`scan_split`], then [`load_split_files`] (which checks
/// the cameras).
pub fn load_split(dir: &Path) -> Result<(Split, Vec<String>)> {
    load_split_files(scan_split(dir)?)
}

fn ext_of(name: &str) -> String {
    extension_lower(Path::new(name)).unwrap_or_default()
}

/// Reads one view's image and mask and checks them against its camera: the size, finite
/// values, a readable (not truncated) mask of the same size.
pub fn load_view(p: &ViewFiles) -> Result<View> {
    let size = (p.camera.width as usize, p.camera.height as usize);
    let image = load_flash_photo(&p.image, p.noflash.as_deref(), size, &p.key)?.to_image();
    let mask = p
        .mask
        .as_deref()
        .map(|m| read_view_mask(m, size, &p.key))
        .transpose()?;
    Ok(View {
        name: p.key.clone(),
        camera: p.camera.clone(),
        image,
        mask,
    })
}

/// Reads the photo of view `key` as RGB in its file's sample type and checks it: `size` pixels,
/// finite values.
pub fn load_photo(path: &Path, size: (usize, usize), key: &str) -> Result<Samples> {
    let samples = crate::samples::read_samples(path, ChannelMode::Rgb)?;
    let (w, h) = size;
    if (samples.width, samples.height) != size {
        bail!(
            "{}: image is {}x{} but img_size of \"{key}\" is {w}x{h}",
            path.display(),
            samples.width,
            samples.height
        );
    }
    if let Some((x, y, c, v)) = samples.first_non_finite() {
        bail!(
            "{}: non-finite value {v} at pixel ({x}, {y}) channel {c}",
            path.display()
        );
    }
    Ok(samples)
}

/// Reads the photo of view `key` as [`load_photo`] does and, when it has a no-flash photo,
/// subtracts that one from it ([`subtract_noflash`]): the light of the flash alone, as float
/// samples.
pub fn load_flash_photo(
    path: &Path,
    noflash: Option<&Path>,
    size: (usize, usize),
    key: &str,
) -> Result<Samples> {
    let photo = load_photo(path, size, key)?;
    match noflash {
        None => Ok(photo),
        Some(n) => {
            let dark = load_photo(n, size, key)?.to_image();
            let image = subtract_noflash(&photo.to_image(), &dark)
                .with_context(|| format!("{}", n.display()))?;
            Samples::new(image.width, image.height, 3, SampleData::F32(image.data))
        }
    }
}

/// `photo − noflash`, linear RGB images of one size. Negative differences are kept: where the
/// flash adds nothing the two photos differ by their noise only, and clipping it at 0 would
/// brighten the dark parts on average (stage 2 compares gamma-encoded values, which clamp at 0
/// anyway).
pub fn subtract_noflash(photo: &Image, noflash: &Image) -> Result<Image> {
    anyhow::ensure!(
        photo.size() == noflash.size() && photo.channels == noflash.channels,
        "the no-flash photo is {}x{} with {} channels, the photo {}x{} with {}",
        noflash.width,
        noflash.height,
        noflash.channels,
        photo.width,
        photo.height,
        photo.channels
    );
    let data = photo
        .data
        .iter()
        .zip(&noflash.data)
        .map(|(a, b)| a - b)
        .collect();
    Image::from_data(photo.width, photo.height, photo.channels, data)
}

/// Reads the mask of view `key` and checks that it is readable and `size` pixels.
pub fn read_view_mask(path: &Path, size: (usize, usize), key: &str) -> Result<Image> {
    let m = crate::image::read_mask(path)?;
    if m.size() != size {
        bail!(
            "{}: mask is {}x{} but img_size of \"{key}\" is {}x{}",
            path.display(),
            m.width,
            m.height,
            size.0,
            size.1
        );
    }
    Ok(m)
}

/// Geometry warnings for one camera: the origin (the object's centre) behind it or projecting
/// outside the image.
pub fn camera_warnings(file: &Path, key: &str, cam: &Camera) -> Vec<String> {
    let mut w = Vec::new();
    match cam.project(glam::DVec3::ZERO) {
        None => w.push(format!(
            "{}: camera \"{key}\" does not see the origin (it lies behind the camera)",
            file.display()
        )),
        Some((q, _)) => {
            if !(q.x >= 0.0 && q.y >= 0.0 && q.x < cam.width as f64 && q.y < cam.height as f64) {
                w.push(format!(
                    "{}: camera \"{key}\" does not see the origin (it projects to ({:.1}, {:.1}), \
                     outside the {}x{} image)",
                    file.display(),
                    q.x,
                    q.y,
                    cam.width,
                    cam.height
                ));
            }
        }
    }
    w
}

/// The file stems of camera keys that are to name output files (`iron render`): every key
/// must follow the dataset's key rule (a plain `<stem>.png` / `.exr` name, no folder) and no
/// two keys may share a stem, so that distinct cameras never write one file.
pub fn output_stems<'a>(keys: impl IntoIterator<Item = &'a str>) -> Result<Vec<String>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for key in keys {
        let stem = check_key(key)?.to_owned();
        if !seen.insert(stem.clone()) {
            bail!("two cameras have the file stem \"{stem}\": their outputs would collide");
        }
        out.push(stem);
    }
    Ok(out)
}
