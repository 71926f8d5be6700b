//! The training image store: the photos of a split kept compact, in bounded memory.
//!
//! Training reads a few hundred pixels (stage 1) or one patch (stage 2) of one photo per
//! iteration, so nothing forces a capture to live in memory as floats. The store keeps each
//! photo in its file's sample type ([`crate::samples`]: 3 bytes a pixel for 8-bit PNG and JPEG,
//! 6 for 16-bit PNG and half EXR, 12 for float EXR) and turns into linear f32 only the values a
//! batch reads, with the decoder's own function, so every value is bit for bit that of a full
//! decode ([`crate::image::read_image`]).
//!
//! # Memory
//! Photos are placed in view order: in memory while their total stays within
//! [`StoreOptions::memory_budget`], the rest in a spill file of the same compact samples, read
//! with positioned reads of exactly the bytes a batch needs (one read per pixel in stage 1, one
//! per row of a patch in stage 2). The resident set is therefore bounded by the budget whatever
//! the number and size of the photos; the spill file is an anonymous temporary file
//! ([`tempfile::tempfile_in`]) in [`StoreOptions::spill_dir`], which the system removes when the
//! process ends, even when it is killed. The OS caches its pages as it can (that memory is the
//! system's to reclaim, not the process's).
//!
//! Why a fixed placement rather than a cache that evicts: stage 1 visits every photo once per
//! cycle in a fresh random order (the samplers of `iron_neural::pixel_sampler`), a pattern for
//! which a least-recently-used cache smaller than the capture hits far less often than a
//! fixed resident share (which hits a fraction `budget / capture` of the draws, the best any
//! cache can do without knowing the order), and a resident photo never moves, so reads need no
//! locking and no bookkeeping.
//!
//! Which pixels are drawn is the samplers' business and depends on the image sizes only: the
//! budget changes where the bytes are, never which pixels are read or their values.

use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, ensure};
use rayon::prelude::*;

use super::validate::{ViewFiles, first_failure, load_flash_photo, read_view_mask};
use crate::image::Image;
use crate::samples::{SampleData, SampleKind, Samples, extend_linear_le};

/// The default [`StoreOptions::memory_budget`]: 512 MiB, which fits a laptop next to the
/// networks (170 photos of 1 MP at 3 bytes a pixel).
pub const DEFAULT_MEMORY_BUDGET: u64 = 512 << 20;

/// How an [`ImageStore`] keeps its photos.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StoreOptions {
    /// Bytes of compact samples kept in memory; photos beyond it are read from the spill file.
    pub memory_budget: u64,
    /// Folder of the anonymous spill file, created when a photo first goes there (default: the
    /// system's temporary folder).
    pub spill_dir: Option<PathBuf>,
}

impl StoreOptions {
    /// Options keeping `mib` MiB of photos in memory (`--image-memory`, at most
    /// [`crate::limits::MAX_IMAGE_MEMORY_MIB`]) with the spill file in `spill_dir`.
    pub fn with_budget_mib(mib: usize, spill_dir: Option<PathBuf>) -> Result<Self> {
        crate::limits::check_range(
            "--image-memory",
            mib,
            0,
            crate::limits::MAX_IMAGE_MEMORY_MIB,
        )?;
        Ok(Self {
            memory_budget: (mib as u64) << 20,
            spill_dir,
        })
    }
}

impl Default for StoreOptions {
    fn default() -> Self {
        Self {
            memory_budget: DEFAULT_MEMORY_BUDGET,
            spill_dir: None,
        }
    }
}

/// Where a photo's samples are.
#[derive(Debug)]
enum Place {
    /// In memory.
    Resident(SampleData),
    /// In the spill file, from this byte on.
    Spilled { offset: u64 },
}

/// One photo of the store.
#[derive(Debug)]
struct Entry {
    /// How messages name the photo (its cam_dict key, or `image <k>`).
    name: String,
    width: usize,
    height: usize,
    kind: SampleKind,
    place: Place,
}

impl Entry {
    fn bytes(&self) -> u64 {
        self.kind.rgb_bytes(self.width, self.height)
    }
}

/// What the store holds, for `iron check`, the benchmarks and the training log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct StoreStats {
    /// Photos.
    pub images: usize,
    /// Photos in memory.
    pub resident_images: usize,
    /// Bytes of samples in memory.
    pub resident_bytes: u64,
    /// Bytes of samples in the spill file.
    pub spilled_bytes: u64,
}

/// One photo to put in a store: its file and the size its camera says it has.
#[derive(Clone, Debug)]
pub struct StoreSource {
    /// The image file (`.png`, `.jpg`, `.exr`).
    pub path: PathBuf,
    /// `(width, height)` the file must have.
    pub size: (usize, usize),
    /// How messages name the photo (its cam_dict key).
    pub key: String,
    /// Its mask, read to check it (readable, the camera's size) and not kept: training never
    /// uses masks.
    pub mask: Option<PathBuf>,
    /// Its no-flash photo, subtracted from it (the store then keeps float samples).
    pub noflash: Option<PathBuf>,
}

/// Compact RGB photos read by pixel, window or whole image (module docs).
#[derive(Debug)]
pub struct ImageStore {
    entries: Vec<Entry>,
    spill: Option<File>,
}

/// Builds a store's placement: entries in order, resident while the budget lasts.
struct Builder {
    budget: u64,
    resident: u64,
    spill_dir: Option<PathBuf>,
    spill: Option<(BufWriter<File>, u64)>,
    entries: Vec<Entry>,
}

impl Builder {
    fn new(options: &StoreOptions, capacity: usize) -> Self {
        Self {
            budget: options.memory_budget,
            resident: 0,
            spill_dir: options.spill_dir.clone(),
            spill: None,
            entries: Vec::with_capacity(capacity),
        }
    }

    fn push(&mut self, name: String, samples: Samples) -> Result<()> {
        debug_assert_eq!(samples.channels, 3);
        let bytes = samples.bytes();
        let (width, height, kind) = (samples.width, samples.height, samples.kind());
        let place = if stays_resident(self.spill.is_some(), self.resident, bytes, self.budget) {
            self.resident += bytes;
            Place::Resident(samples.data)
        } else {
            if self.spill.is_none() {
                let file = self.create_spill()?;
                self.spill = Some((BufWriter::with_capacity(1 << 20, file), 0));
            }
            let (writer, end) = self.spill.as_mut().expect("created above");
            let offset = *end;
            samples
                .data
                .write_le(writer)
                .map_err(|e| spill_error(self.spill_dir.as_deref(), &e))?;
            *end += bytes;
            Place::Spilled { offset }
        };
        self.entries.push(Entry {
            name,
            width,
            height,
            kind,
            place,
        });
        Ok(())
    }

    fn create_spill(&self) -> Result<File> {
        match &self.spill_dir {
            Some(dir) => std::fs::create_dir_all(dir).and_then(|()| tempfile::tempfile_in(dir)),
            None => tempfile::tempfile(),
        }
        .map_err(|e| spill_error(self.spill_dir.as_deref(), &e))
    }

    fn finish(self) -> Result<ImageStore> {
        let spill = match self.spill {
            None => None,
            Some((writer, _)) => {
                let mut file = writer
                    .into_inner()
                    .map_err(|e| spill_error(self.spill_dir.as_deref(), e.error()))?;
                file.flush()
                    .and_then(|()| file.rewind())
                    .map_err(|e| spill_error(self.spill_dir.as_deref(), &e))?;
                Some(file)
            }
        };
        Ok(ImageStore {
            entries: self.entries,
            spill,
        })
    }
}

/// The placement rule (module docs): a photo of `bytes` stays in memory when no photo has gone
/// to the spill file yet (`spilling` false) and the `resident` bytes so far plus its own are
/// within `budget`. [`resident_share`] applies it to sizes known in advance.
fn stays_resident(spilling: bool, resident: u64, bytes: u64, budget: u64) -> bool {
    !spilling && resident.saturating_add(bytes) <= budget
}

/// How many photos of the given compact sizes (in view order) a store with `budget` keeps in
/// memory, and their bytes: the placement [`ImageStore::from_files`] makes.
pub fn resident_share(bytes: impl IntoIterator<Item = u64>, budget: u64) -> (usize, u64) {
    let (mut count, mut resident) = (0, 0u64);
    for b in bytes {
        if !stays_resident(false, resident, b, budget) {
            break;
        }
        count += 1;
        resident += b;
    }
    (count, resident)
}

fn spill_error(dir: Option<&Path>, e: &std::io::Error) -> anyhow::Error {
    let dir = dir.map_or_else(std::env::temp_dir, Path::to_path_buf);
    anyhow!(
        "cannot write the image store's spill file in {}: {e} (free disk space there, or keep \
         more photos in memory with a larger --image-memory)",
        dir.display()
    )
}

impl ImageStore {
    /// Decodes `sources` (a few at a time, in parallel) and places them (module docs). Fails,
    /// naming the file, when a photo cannot be read, has another size than its camera, or holds
    /// a non-finite value; with the first failure and the count of the others.
    pub fn from_files(sources: &[StoreSource], options: &StoreOptions) -> Result<Self> {
        let mut builder = Builder::new(options, sources.len());
        let mut errors = Vec::new();
        // Decoded photos wait for their placement in groups of one per thread: memory stays
        // that of a few decoded photos whatever the capture.
        for group in sources.chunks(rayon::current_num_threads().max(1)) {
            let decoded: Vec<Result<Samples>> = group.par_iter().map(load_samples).collect();
            for (source, d) in group.iter().zip(decoded) {
                match d {
                    Ok(s) if errors.is_empty() => builder.push(source.key.clone(), s)?,
                    Ok(_) => {}
                    Err(e) => errors.push(e),
                }
            }
        }
        first_failure(&errors)?;
        builder.finish()
    }

    /// A store of images already in memory (linear RGB), kept as f32: the values are exactly
    /// those given.
    pub fn from_images<'a>(
        images: impl IntoIterator<Item = &'a Image>,
        options: &StoreOptions,
    ) -> Result<Self> {
        let mut photos = Vec::new();
        for (k, img) in images.into_iter().enumerate() {
            let data = SampleData::F32(img.data.clone());
            photos.push((
                format!("image {k}"),
                Samples::new(img.width, img.height, img.channels, data)?,
            ));
        }
        Self::from_samples(photos, options)
    }

    /// A store of photos already decoded (`(name, samples)`, RGB), placed in their order.
    pub fn from_samples(
        photos: impl IntoIterator<Item = (String, Samples)>,
        options: &StoreOptions,
    ) -> Result<Self> {
        let mut builder = Builder::new(options, 0);
        for (name, samples) in photos {
            ensure!(
                samples.channels == 3,
                "{name} has {} channels, expected RGB",
                samples.channels
            );
            builder.push(name, samples)?;
        }
        builder.finish()
    }

    /// Number of photos.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the store is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// `(width, height)` of photo `k`.
    pub fn size(&self, k: usize) -> (usize, usize) {
        let e = &self.entries[k];
        (e.width, e.height)
    }

    /// The sizes of every photo, in order (what the samplers draw from).
    pub fn sizes(&self) -> Vec<(u32, u32)> {
        self.entries
            .iter()
            .map(|e| (e.width as u32, e.height as u32))
            .collect()
    }

    /// Whether the store holds photos of exactly these `(width, height)`, in order (what a
    /// sampler was made for).
    pub fn has_sizes(&self, sizes: &[(u32, u32)]) -> bool {
        self.entries.len() == sizes.len()
            && self
                .entries
                .iter()
                .zip(sizes)
                .all(|(e, &(w, h))| (e.width, e.height) == (w as usize, h as usize))
    }

    /// The sample type of photo `k`.
    pub fn kind(&self, k: usize) -> SampleKind {
        self.entries[k].kind
    }

    /// What is where.
    pub fn stats(&self) -> StoreStats {
        let mut s = StoreStats {
            images: self.entries.len(),
            ..StoreStats::default()
        };
        for e in &self.entries {
            match e.place {
                Place::Resident(_) => {
                    s.resident_images += 1;
                    s.resident_bytes += e.bytes();
                }
                Place::Spilled { .. } => s.spilled_bytes += e.bytes(),
            }
        }
        s
    }

    fn entry(&self, k: usize) -> Result<&Entry> {
        self.entries.get(k).ok_or_else(|| {
            anyhow!(
                "image {k} is not in the store ({} images)",
                self.entries.len()
            )
        })
    }

    /// Appends the linear RGB of `count` consecutive pixels of photo `k` from pixel index
    /// `first` (`y * width + x`) to `out`.
    fn read_run(&self, e: &Entry, first: usize, count: usize, out: &mut Vec<f32>) -> Result<()> {
        let (a, n) = (3 * first, 3 * count);
        match &e.place {
            Place::Resident(data) => data.extend_linear(a..a + n, out),
            Place::Spilled { offset } => {
                let b = e.kind.bytes();
                // One pixel (stage 1 reads them one by one) needs no allocation.
                let mut one = [0u8; 12];
                let mut many = Vec::new();
                let buf = if n * b <= one.len() {
                    &mut one[..n * b]
                } else {
                    many.resize(n * b, 0);
                    &mut many[..]
                };
                let file = self
                    .spill
                    .as_ref()
                    .expect("spilled entries have a spill file");
                read_exact_at(file, buf, offset + (a * b) as u64).with_context(|| {
                    format!(
                        "reading photo `{}` from the image store's spill file",
                        e.name
                    )
                })?;
                extend_linear_le(e.kind, buf, out);
            }
        }
        Ok(())
    }

    /// The linear RGB of `pixels` (`[column, row]`) of photo `k`: `3 * pixels.len()` values,
    /// pixel-major. Fails for a pixel outside the photo.
    pub fn gather(&self, k: usize, pixels: &[[u32; 2]]) -> Result<Vec<f32>> {
        let e = self.entry(k)?;
        let mut out = Vec::with_capacity(3 * pixels.len());
        for &[i, j] in pixels {
            let (i, j) = (i as usize, j as usize);
            ensure!(
                i < e.width && j < e.height,
                "pixel ({i}, {j}) is outside the {}x{} photo `{}`",
                e.width,
                e.height,
                e.name
            );
            self.read_run(e, j * e.width + i, 1, &mut out)?;
        }
        Ok(out)
    }

    /// The `width x height` window of photo `k` with top-left pixel `(x0, y0)`, linear RGB.
    /// Fails when it does not fit in the photo.
    pub fn window(
        &self,
        k: usize,
        x0: usize,
        y0: usize,
        width: usize,
        height: usize,
    ) -> Result<Image> {
        let e = self.entry(k)?;
        ensure!(
            x0.checked_add(width).is_some_and(|x| x <= e.width)
                && y0.checked_add(height).is_some_and(|y| y <= e.height),
            "the {width}x{height} window at ({x0}, {y0}) is outside the {}x{} photo `{}`",
            e.width,
            e.height,
            e.name
        );
        let mut data = Vec::with_capacity(3 * width * height);
        for y in y0..y0 + height {
            self.read_run(e, y * e.width + x0, width, &mut data)?;
        }
        Image::from_data(width, height, 3, data)
    }

    /// Photo `k` whole, linear RGB.
    pub fn image(&self, k: usize) -> Result<Image> {
        let (w, h) = self.size(k);
        self.window(k, 0, 0, w, h)
    }
}

impl StoreSource {
    /// The photo (and mask) of a view found by [`super::scan_split`].
    pub fn of_view(v: &ViewFiles) -> Self {
        Self {
            path: v.image.clone(),
            size: (v.camera.width as usize, v.camera.height as usize),
            key: v.key.clone(),
            mask: v.mask.clone(),
            noflash: v.noflash.clone(),
        }
    }
}

/// Checks every view's photo and mask as [`load_samples`] does, one view per thread at a time,
/// keeping nothing: fails with the first failure and the count of the others.
pub fn check_photos(views: &[ViewFiles]) -> Result<()> {
    let errors: Vec<anyhow::Error> = views
        .par_iter()
        .filter_map(|v| load_samples(&StoreSource::of_view(v)).err())
        .collect();
    first_failure(&errors)
}

/// Decodes one photo as RGB samples and checks it as [`super::load_view`] checks a view: its
/// size against its camera's, finite values, a readable mask of the same size; minus its
/// no-flash photo when it has one ([`load_flash_photo`]).
pub fn load_samples(s: &StoreSource) -> Result<Samples> {
    let samples = load_flash_photo(&s.path, s.noflash.as_deref(), s.size, &s.key)?;
    if let Some(mask) = &s.mask {
        read_view_mask(mask, s.size, &s.key)?;
    }
    Ok(samples)
}

#[cfg(unix)]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(windows)]
fn read_exact_at(file: &File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    while !buf.is_empty() {
        match std::os::windows::fs::FileExt::seek_read(file, buf, offset) {
            Ok(0) => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "the spill file is shorter than expected",
                ));
            }
            Ok(n) => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}
