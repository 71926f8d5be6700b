//! IRON datasets: reading, validating and writing the layout of docs/method.md §1.
//!
//! ```text
//! SCENE/light.txt                         optional: one float, the flash intensity
//! SCENE/{train,test}/cam_dict_norm.json   {"<name>.png": {"K": [16], "W2C": [16], "img_size": [W, H]}}
//! SCENE/{train,test}/image/<name>.png     8- or 16-bit, gamma 2.2 (linear = (v/max)^2.2)
//! SCENE/{train,test}/image/<name>.exr     or: linear EXR (half or float)
//! SCENE/{train,test}/image/<name>.jpg     or: 8-bit JPEG (.jpeg too), gamma 2.2 like PNG
//! SCENE/{train,test}/mask/<name>.png      optional: 255 = object
//! SCENE/{train,test}/image_noflash/<name>.png   optional: the same view without the flash
//! ```
//!
//! **File rule.** A cam_dict key is `<name>.png` (or `<name>.exr`); its image is
//! `image/<name>.png`, `.jpg`, `.jpeg` or `.exr`, exactly one of them must exist. Its mask, if the
//! split has a `mask/` folder, is `mask/<name>.png`. When the split has an `image_noflash/`
//! folder, every view has a no-flash photo there (same stem, any image extension, taken with
//! the same exposure), and the view's image is its photo minus that one in linear values: the
//! flash's light alone, without the room's (config key `noflash`, [`NoFlash`]). Other folders (e.g. the reference data's
//! `image_linear/`) are ignored. The key, unchanged, is the view's [`View::name`].
//!
//! K and W2C are row-major; W2C maps world to camera in the OpenCV convention (x right, y down,
//! z forward); see [`crate::camera`]. Images in memory are linear RGB.
//!
//! Loading is strict: anything that would silently train on wrong data is an error whose message
//! names the file and the problem; suspicious but usable geometry (a camera inside the unit
//! sphere, a camera that does not see the origin) is returned in `warnings` for the caller to
//! print. The library never prints. Errors carry context: print them with `{:#}` (anyhow's
//! alternate format) to get the whole chain, e.g. `train/cam_dict_norm.json: camera "3.png":
//! W2C is not rigid: ...`.
//!
//! **Importing** other tools' cameras: [`colmap`] (sparse models, text and binary), [`idr`]
//! (NeuS/IDR `cameras_sphere.npz`, through the small [`npy`] reader), [`nerf`]
//! (`transforms.json`, OpenGL axes) each produce an [`import::SourceScene`];
//! [`import::write_import`] normalizes it into the unit sphere ([`normalize`]), undistorts and
//! downscales the photos ([`lens`]) and writes this layout plus `normalization.json`.
//! [`check`] reports whether a dataset can work before training.

mod cam_dict;
pub mod check;
pub mod colmap;
pub mod idr;
pub mod import;
pub mod lens;
mod natural;
pub mod nerf;
pub mod normalize;
pub mod npy;
pub mod store;
pub mod training;
pub mod validate;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use rayon::prelude::*;

pub use cam_dict::{format_cam_dict, parse_cam_dict, read_cam_dict, write_cam_dict};
pub use natural::natural_cmp;
pub use validate::{
    NOFLASH_DIR, NoFlash, SplitFiles, ViewFiles, camera_error, camera_warnings, check_cameras,
    dataset_layout, find_noflash_photo, load_flash_photo, load_split, load_view, output_stems,
    scan_split, subtract_noflash,
};
use validate::{check_key, key_stem, list_images, list_names};

use crate::camera::Camera;
use crate::image::{ExrPrecision, Image, PngDepth};

/// File name of the camera dictionary inside a split folder.
pub const CAM_DICT: &str = "cam_dict_norm.json";
/// File name of the light intensity inside a scene root.
pub const LIGHT_FILE: &str = "light.txt";

/// One view: the cam_dict key, its camera, its linear RGB image and optional mask.
#[derive(Clone, Debug)]
pub struct View {
    /// The cam_dict key, e.g. `"12.png"` (also for an EXR image).
    pub name: String,
    /// The camera (OpenCV axes, K in pixels).
    pub camera: Camera,
    /// Linear RGB radiance, `camera.width` x `camera.height`, 3 channels.
    pub image: Image,
    /// One channel, 1.0 = object, 0.0 = background (read as v/255, no gamma).
    pub mask: Option<Image>,
}

impl View {
    /// The name without its `.png` / `.exr` extension: the file stem used in `image/` and `mask/`.
    pub fn stem(&self) -> &str {
        key_stem(&self.name).unwrap_or(&self.name)
    }
}

/// The views of one split, in natural order of their names ("2.png" before "10.png").
#[derive(Clone, Debug, Default)]
pub struct Split {
    /// The views, sorted with [`natural_cmp`] on their names.
    pub views: Vec<View>,
}

impl Split {
    /// Number of views.
    pub fn len(&self) -> usize {
        self.views.len()
    }

    /// Whether there are no views.
    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// The view with the given cam_dict key.
    pub fn get(&self, name: &str) -> Option<&View> {
        self.views.iter().find(|v| v.name == name)
    }

    /// Loads and validates a split folder (`cam_dict_norm.json`, `image/`, optional `mask/`).
    /// Returns the split and its warnings (see the module documentation).
    pub fn load(dir: impl AsRef<Path>) -> Result<(Self, Vec<String>)> {
        load_split(dir.as_ref())
    }
}

/// An IRON scene: both splits and the optional light intensity.
#[derive(Clone, Debug)]
pub struct IronDataset {
    /// The folder that was loaded (a scene root, or a split folder when loaded as one).
    pub root: PathBuf,
    /// The flash intensity of `light.txt`, when present.
    pub light: Option<f64>,
    /// The training views.
    pub train: Split,
    /// The test views, when the scene has a `test/` split.
    pub test: Option<Split>,
    /// Non-fatal problems found while loading, each naming its file (for the CLI to print).
    pub warnings: Vec<String>,
}

impl IronDataset {
    /// Loads a scene root (`train/` required, `test/` and `light.txt` optional) or a single split
    /// folder (one containing `cam_dict_norm.json`: it becomes `train`, `test` is `None`, and
    /// `light.txt` is looked up in the folder and then in its parent).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let root = path.as_ref();
        let layout = dataset_layout(root)?;
        let mut warnings = layout.warnings;
        let mut splits = Vec::with_capacity(layout.splits.len());
        for (_, dir) in &layout.splits {
            let (split, w) = load_split(dir)?;
            warnings.extend(w);
            splits.push(split);
        }
        let light = layout.light.map(read_light).transpose()?;
        let mut splits = splits.into_iter();
        let train = splits.next().unwrap_or_default();
        Ok(Self {
            root: root.to_path_buf(),
            light,
            train,
            test: splits.next(),
            warnings,
        })
    }

    /// Writes the scene to `root` in IRON's layout: `train/`, `test/` (if any) and `light.txt`
    /// (if any), see [`write_split`].
    pub fn write(&self, root: impl AsRef<Path>, options: &WriteOptions) -> Result<()> {
        let root = root.as_ref();
        write_split(root.join("train"), &self.train.views, options)?;
        if let Some(test) = &self.test {
            write_split(root.join("test"), &test.views, options)?;
        }
        if let Some(l) = self.light {
            write_light(root, l)?;
        }
        Ok(())
    }
}

/// Reads `light.txt`: exactly one finite, positive number (surrounding whitespace allowed).
pub fn read_light(path: impl AsRef<Path>) -> Result<f64> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow!("cannot read light intensity {}: {e}", path.display()))?;
    let words: Vec<&str> = text.split_whitespace().collect();
    if words.len() != 1 {
        bail!(
            "{}: expected one number, found {} words",
            path.display(),
            words.len()
        );
    }
    let v: f64 = words[0]
        .parse()
        .map_err(|e| anyhow!("{}: `{}` is not a number ({e})", path.display(), words[0]))?;
    if !(v.is_finite() && v > 0.0) {
        bail!(
            "{}: light intensity must be finite and positive, found {v}",
            path.display()
        );
    }
    Ok(v)
}

/// Writes `root/light.txt` (creating `root`), the flash intensity as one float.
pub fn write_light(root: impl AsRef<Path>, light: f64) -> Result<()> {
    let root = root.as_ref();
    if !(light.is_finite() && light > 0.0) {
        bail!("light intensity must be finite and positive, got {light}");
    }
    std::fs::create_dir_all(root).map_err(|e| anyhow!("cannot create {}: {e}", root.display()))?;
    let path = root.join(LIGHT_FILE);
    std::fs::write(&path, format!("{light}\n"))
        .map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
}

/// How [`write_split`] stores images.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFileFormat {
    /// `image/<name>.png`, gamma 2.2 at the given depth.
    Png(PngDepth),
    /// `image/<name>.exr`, linear.
    Exr(ExrPrecision),
    /// `image/<name>.jpg`, 8-bit gamma 2.2 of the given quality (1-100).
    Jpeg(u8),
}

/// Options of [`write_split`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WriteOptions {
    /// Format of the training input in `image/` (default: 8-bit PNG, like IRON's data).
    pub image: ImageFileFormat,
    /// Also write linear copies `image_linear/<name>.exr` (the reference data's convention; the
    /// loader ignores that folder). Default: none.
    pub linear_copy: Option<ExrPrecision>,
    /// Whether the split has no-flash photos, `image_noflash/<name>.<ext>` in the format of
    /// `image` ([`SplitWriter::write_noflash`]). Default: no.
    pub noflash: bool,
}

impl Default for WriteOptions {
    fn default() -> Self {
        Self {
            image: ImageFileFormat::Png(PngDepth::Eight),
            linear_copy: None,
            noflash: false,
        }
    }
}

/// Writes one split folder in IRON's layout: `cam_dict_norm.json` (views in the given order),
/// `image/<stem>.png|exr|jpg`, `mask/<stem>.png` for views that have a mask, and optional
/// `image_linear/<stem>.exr`. Creates the folders; files are written in parallel.
///
/// A view's name is its cam_dict key: `"<stem>.png"` (a name without `.png`/`.exr` gets `.png`
/// appended). Fails before writing anything when names are invalid or repeated, an image or
/// mask does not match its camera's size, an image has other than 1 or 3 channels, an EXR would
/// store non-finite values, or `image/` / `mask/` already hold image files that are not
/// overwritten (they would make the dataset invalid: remove them first).
pub fn write_split(dir: impl AsRef<Path>, views: &[View], options: &WriteOptions) -> Result<()> {
    let dir = dir.as_ref();
    if views.is_empty() {
        bail!("cannot write {}: no views", dir.display());
    }
    let cameras: Vec<(String, Camera)> = views
        .iter()
        .map(|v| (v.name.clone(), v.camera.clone()))
        .collect();
    let masks = views.iter().any(|v| v.mask.is_some());
    let writer = SplitWriter::plan(dir, &cameras, masks, options)?;
    for (k, v) in views.iter().enumerate() {
        writer.check_view(k, &v.image, v.mask.as_ref())?;
    }
    writer.create()?;
    views
        .par_iter()
        .enumerate()
        .try_for_each(|(k, v)| writer.write_view(k, &v.image, v.mask.as_ref()))?;
    writer.finish()
}

/// A split folder written view by view ([`write_split`]'s rules), so that a split of any size
/// is written with one view's images in memory at a time: [`SplitWriter::plan`] checks the
/// names and the folder, [`SplitWriter::create`] makes the folders, [`SplitWriter::write_view`]
/// writes one view's files and [`SplitWriter::finish`] the camera dictionary.
#[derive(Debug)]
pub struct SplitWriter {
    dir: PathBuf,
    keys: Vec<String>,
    stems: Vec<String>,
    cameras: Vec<Camera>,
    masks: bool,
    options: WriteOptions,
}

impl SplitWriter {
    /// Checks the view names (`"<stem>.png"`; a name without `.png`/`.exr` gets `.png`
    /// appended) and that `image/` and `mask/` hold no image file this split would not
    /// overwrite. Writes nothing.
    pub fn plan(
        dir: &Path,
        cameras: &[(String, Camera)],
        masks: bool,
        options: &WriteOptions,
    ) -> Result<Self> {
        let mut keys = Vec::with_capacity(cameras.len());
        let mut stems = Vec::with_capacity(cameras.len());
        let mut seen = BTreeSet::new();
        for (name, _) in cameras {
            let key = if key_stem(name).is_some() {
                name.clone()
            } else {
                format!("{name}.png")
            };
            let stem = check_key(&key)
                .with_context(|| format!("cannot write {}", dir.display()))?
                .to_owned();
            if !seen.insert(stem.clone()) {
                bail!("cannot write {}: two views named \"{stem}\"", dir.display());
            }
            keys.push(key);
            stems.push(stem);
        }
        if cameras.is_empty() {
            bail!("cannot write {}: no views", dir.display());
        }
        let writer = Self {
            dir: dir.to_path_buf(),
            keys,
            stems,
            cameras: cameras.iter().map(|(_, c)| c.clone()).collect(),
            masks,
            options: *options,
        };
        writer.refuse_stray_files(&seen)?;
        Ok(writer)
    }

    fn image_ext(&self) -> &'static str {
        match self.options.image {
            ImageFileFormat::Png(_) => "png",
            ImageFileFormat::Exr(_) => "exr",
            ImageFileFormat::Jpeg(_) => "jpg",
        }
    }

    fn refuse_stray_files(&self, stems: &BTreeSet<String>) -> Result<()> {
        for (folder, ext, wanted) in [
            (self.dir.join("image"), self.image_ext(), true),
            (self.dir.join("mask"), "png", self.masks),
            (
                self.dir.join(NOFLASH_DIR),
                self.image_ext(),
                self.options.noflash,
            ),
        ] {
            if !folder.is_dir() {
                continue;
            }
            let listing = list_images(&folder)?;
            let stray: Vec<String> = listing
                .by_stem
                .iter()
                .flat_map(|(s, names)| {
                    names
                        .iter()
                        .filter(|n| !(wanted && stems.contains(s) && **n == format!("{s}.{ext}")))
                        .cloned()
                        .collect::<Vec<_>>()
                })
                .collect();
            if !stray.is_empty() {
                bail!(
                    "cannot write {}: {} already holds image file(s) this split would not \
                     overwrite: {}",
                    self.dir.display(),
                    folder.display(),
                    list_names(&stray)
                );
            }
        }
        Ok(())
    }

    /// Makes the folders.
    pub fn create(&self) -> Result<()> {
        let mut folders = vec![self.dir.join("image")];
        if self.masks {
            folders.push(self.dir.join("mask"));
        }
        if self.options.linear_copy.is_some() {
            folders.push(self.dir.join("image_linear"));
        }
        if self.options.noflash {
            folders.push(self.dir.join(NOFLASH_DIR));
        }
        for f in &folders {
            std::fs::create_dir_all(f)
                .map_err(|e| anyhow!("cannot create {}: {e}", f.display()))?;
        }
        Ok(())
    }

    /// Writes `cam_dict_norm.json`, after every view's files: a split whose writing stopped
    /// midway has no camera dictionary, so it is never taken for a complete one.
    pub fn finish(&self) -> Result<()> {
        write_cam_dict(
            self.dir.join(CAM_DICT),
            self.keys.iter().map(String::as_str).zip(&self.cameras),
        )
    }

    /// Checks view `k`'s image and mask against its camera: the size, 1 or 3 channels, finite
    /// values where an EXR is written, a mask only when the split has masks.
    pub fn check_view(&self, k: usize, image: &Image, mask: Option<&Image>) -> Result<()> {
        let dir = self.dir.display();
        let (Some(key), Some(camera)) = (self.keys.get(k), self.cameras.get(k)) else {
            bail!(
                "cannot write {dir}: view {k} of a split of {} views",
                self.keys.len()
            );
        };
        let size = (camera.width as usize, camera.height as usize);
        if image.size() != size {
            bail!(
                "cannot write {dir}: view \"{key}\" has a {}x{} image for a {}x{} camera",
                image.width,
                image.height,
                size.0,
                size.1
            );
        }
        if !matches!(image.channels, 1 | 3) {
            bail!(
                "cannot write {dir}: view \"{key}\" has {} channels (expected 1 or 3)",
                image.channels
            );
        }
        if let Some(m) = mask {
            if !self.masks {
                bail!("cannot write {dir}: view \"{key}\" has a mask, the split has none");
            }
            if m.size() != size {
                bail!(
                    "cannot write {dir}: view \"{key}\" has a {}x{} mask for a {}x{} camera",
                    m.width,
                    m.height,
                    size.0,
                    size.1
                );
            }
        }
        let needs_finite = matches!(self.options.image, ImageFileFormat::Exr(_))
            || self.options.linear_copy.is_some();
        if needs_finite && let Some((x, y, c, val)) = image.first_non_finite() {
            bail!(
                "cannot write {dir}: view \"{key}\" has non-finite value {val} at ({x}, {y}) \
                 channel {c}"
            );
        }
        Ok(())
    }

    /// Writes view `k`'s files (after [`Self::check_view`]): its image, its mask, its linear
    /// copy.
    pub fn write_view(&self, k: usize, image: &Image, mask: Option<&Image>) -> Result<()> {
        self.check_view(k, image, mask)?;
        let stem = &self.stems[k];
        let rgb;
        let img = if image.channels == 3 {
            image
        } else {
            rgb = image.to_rgb();
            &rgb
        };
        self.write_photo("image", stem, img)?;
        if let Some(m) = mask {
            crate::image::write_mask(self.dir.join("mask").join(format!("{stem}.png")), m)?;
        }
        if let Some(p) = self.options.linear_copy {
            crate::image::write_exr(
                self.dir.join("image_linear").join(format!("{stem}.exr")),
                img,
                p,
            )?;
        }
        Ok(())
    }

    /// Writes view `k`'s no-flash photo, `image_noflash/<stem>.<ext>` (a split planned with
    /// [`WriteOptions::noflash`]), checked as [`Self::check_view`] checks its image.
    pub fn write_noflash(&self, k: usize, image: &Image) -> Result<()> {
        if !self.options.noflash {
            bail!(
                "cannot write {}: the split has no no-flash photos",
                self.dir.display()
            );
        }
        self.check_view(k, image, None)?;
        self.write_photo(NOFLASH_DIR, &self.stems[k], &image.to_rgb())
    }

    /// Writes `folder/<stem>.<ext>` in the split's image format.
    fn write_photo(&self, folder: &str, stem: &str, img: &Image) -> Result<()> {
        let path = self
            .dir
            .join(folder)
            .join(format!("{stem}.{}", self.image_ext()));
        match self.options.image {
            ImageFileFormat::Png(depth) => crate::image::write_png(&path, img, depth),
            ImageFileFormat::Exr(p) => crate::image::write_exr(&path, img, p),
            ImageFileFormat::Jpeg(q) => crate::image::write_jpeg(&path, img, q),
        }
    }
}
