//! Training-batch samplers: which pixels of which image each iteration trains on.
//!
//! - [`PixelSampler`] (stage 1, NeuS): `batch` uniformly random pixels (with replacement, as
//!   NeuS's `torch.randint`) of **one** image per iteration, the images taken in a shuffled
//!   order that is reshuffled at every cycle, so each cycle of `n` iterations uses every
//!   training image exactly once.
//! - [`PatchSampler`] (stage 2, IRON): a uniformly random `patch x patch` window of a
//!   uniformly random image per iteration.
//!
//! # Determinism and resuming
//! Both are counter-based: the random numbers of draw `k` come from a PCG-64 generator seeded
//! with a hash of `(seed, stream, k)`, and the order of cycle `c` from one seeded with
//! `(seed, stream, c)`. The whole state is therefore `(seed, draws)`: [`PixelSamplerState`]
//! and [`PatchSamplerState`] (serde, for the checkpoint metadata) also carry the derived cycle
//! and position and the sampler's sizes, which [`PixelSampler::restore`] checks, so a resumed
//! run draws exactly what the uninterrupted one would have, and resuming on another dataset
//! or batch size fails clearly instead of silently diverging. The generator algorithms are
//! those of `rand_pcg` 0.9 / `rand` 0.9 (pinned by the lock file); another version may draw
//! other numbers for the same seed.
//!
//! # Targets
//! Pixels are `[column, row]` (`[i, j]`, OpenCV: row 0 at the top), the same as
//! [`Camera::pixel_ray`]'s arguments. Target colours are read from the training photos' linear
//! RGB in the [`ImageStore`] (which pixels are drawn depends on the photos' sizes only, never on
//! where the store keeps them) and converted by [`TargetEncoding`]: stage 1 and stage 2 compare in gamma space,
//! target = `clip(linear, 0, 1)^(1/2.2)` ([`iron_core::image::encode_gamma`]), which for
//! IRON's 8-bit PNG inputs is exactly IRON's `image / 255`.

use anyhow::{Result, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::camera::{Camera, Ray};
use iron_core::dataset::store::ImageStore;
use iron_core::image::{Image, encode_gamma};
use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::rng::{STREAM_ORDER, STREAM_PATCH, STREAM_PIXELS, stream_rng};

/// How target colours are derived from the linear images.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetEncoding {
    /// Gamma 2.2: `clip(linear, 0, 1)^(1/2.2)` (IRON's stage 1 and stage 2 targets).
    #[default]
    Gamma,
    /// The linear values as stored.
    Linear,
}

impl TargetEncoding {
    /// Converts one linear value.
    pub fn encode(self, linear: f32) -> f32 {
        match self {
            Self::Gamma => encode_gamma(linear),
            Self::Linear => linear,
        }
    }
}

/// The order in which cycle `cycle` visits the `n` images: a permutation of `0..n`.
fn cycle_order(seed: u64, n: usize, cycle: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut stream_rng(seed, STREAM_ORDER, cycle));
    order
}

/// Converts linear values in place by `encoding`.
fn encode_all(values: &mut [f32], encoding: TargetEncoding) {
    if encoding != TargetEncoding::Linear {
        for v in values {
            *v = encoding.encode(*v);
        }
    }
}

/// The rays through the centres of `pixels` (`[column, row]`) of `camera`.
pub fn pixel_rays(camera: &Camera, pixels: &[[u32; 2]]) -> Vec<Ray> {
    pixels
        .iter()
        .map(|&[i, j]| camera.pixel_ray(i, j))
        .collect()
}

/// Ray origins and unit directions as two `[n, 3]` tensors of `dtype` on `device`.
pub fn ray_tensors(rays: &[Ray], device: &Device, dtype: DType) -> Result<(Tensor, Tensor)> {
    let n = rays.len();
    let mut o = Vec::with_capacity(3 * n);
    let mut d = Vec::with_capacity(3 * n);
    for r in rays {
        o.extend(r.origin.to_array());
        d.extend(r.dir.to_array());
    }
    let o = Tensor::from_vec(o, (n, 3), device)?.to_dtype(dtype)?;
    let d = Tensor::from_vec(d, (n, 3), device)?.to_dtype(dtype)?;
    Ok((o, d))
}

/// One stage-1 batch: pixels of one image and their targets.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelBatch {
    /// Index of the image (into the views the sampler was made for).
    pub image: usize,
    /// `[column, row]` of each sampled pixel (may repeat).
    pub pixels: Vec<[u32; 2]>,
    /// RGB targets, `3 * pixels.len()` values, pixel-major, encoded as asked.
    pub target: Vec<f32>,
}

impl PixelBatch {
    /// The targets as an `[n, 3]` tensor.
    pub fn target_tensor(&self, device: &Device, dtype: DType) -> Result<Tensor> {
        Ok(Tensor::from_slice(&self.target, (self.pixels.len(), 3), device)?.to_dtype(dtype)?)
    }

    /// The rays through the pixel centres (`camera` must be the camera of image `self.image`).
    pub fn rays(&self, camera: &Camera) -> Vec<Ray> {
        pixel_rays(camera, &self.pixels)
    }
}

/// Exported state of a [`PixelSampler`] (stored as JSON in checkpoint metadata).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelSamplerState {
    /// The seed.
    pub seed: u64,
    /// Batches drawn so far.
    pub draws: u64,
    /// Current cycle through the images (`draws / images`), for readers; checked on restore.
    pub cycle: u64,
    /// Position inside the cycle (`draws % images`), for readers; checked on restore.
    pub position: u64,
    /// Number of images the sampler cycles through; must match on restore.
    pub images: usize,
    /// Pixels per batch; must match on restore.
    pub batch: usize,
}

/// Stage-1 sampler: `batch` random pixels of one image per draw, cycling through a list of
/// the images reshuffled every cycle (module documentation).
#[derive(Clone, Debug)]
pub struct PixelSampler {
    seed: u64,
    batch: usize,
    /// `(width, height)` of every image.
    sizes: Vec<(u32, u32)>,
    draws: u64,
    /// The order of cycle `order.0` (cached).
    order: (u64, Vec<usize>),
}

impl PixelSampler {
    /// A sampler over images of the given `(width, height)` drawing `batch` pixels per draw.
    /// Fails when there are no images, `batch` is 0 or an image is empty.
    pub fn new(sizes: Vec<(u32, u32)>, batch: usize, seed: u64) -> Result<Self> {
        ensure!(!sizes.is_empty(), "pixel sampler: no training images");
        ensure!(batch > 0, "pixel sampler: batch must be at least 1");
        if let Some(k) = sizes.iter().position(|&(w, h)| w == 0 || h == 0) {
            bail!("pixel sampler: image {k} is empty ({:?})", sizes[k]);
        }
        let order = (0, cycle_order(seed, sizes.len(), 0));
        Ok(Self {
            seed,
            batch,
            sizes,
            draws: 0,
            order,
        })
    }

    /// A sampler over the photos of `store` (in their order).
    pub fn for_store(store: &ImageStore, batch: usize, seed: u64) -> Result<Self> {
        Self::new(store.sizes(), batch, seed)
    }

    /// Pixels per draw.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Number of images.
    pub fn images(&self) -> usize {
        self.sizes.len()
    }

    /// Batches drawn so far.
    pub fn draws(&self) -> u64 {
        self.draws
    }

    /// The image order of cycle `cycle` (a permutation of `0..images`).
    pub fn cycle_order(&self, cycle: u64) -> Vec<usize> {
        cycle_order(self.seed, self.sizes.len(), cycle)
    }

    /// The next image index and its pixels, without gathering colours.
    pub fn next_pixels(&mut self) -> (usize, Vec<[u32; 2]>) {
        let n = self.sizes.len() as u64;
        let (cycle, position) = (self.draws / n, (self.draws % n) as usize);
        if self.order.0 != cycle {
            self.order = (cycle, self.cycle_order(cycle));
        }
        let image = self.order.1[position];
        let (w, h) = self.sizes[image];
        let mut rng = stream_rng(self.seed, STREAM_PIXELS, self.draws);
        let pixels = (0..self.batch)
            .map(|_| [rng.random_range(0..w), rng.random_range(0..h)])
            .collect();
        self.draws += 1;
        (image, pixels)
    }

    /// The next batch with its targets read from photo `image` of `store` (the store the
    /// sampler was made for). Fails when `store` does not match the sampler's images.
    pub fn next_batch(
        &mut self,
        store: &ImageStore,
        encoding: TargetEncoding,
    ) -> Result<PixelBatch> {
        ensure!(
            store.has_sizes(&self.sizes),
            "pixel sampler: made for {} images, given a store of {} other ones",
            self.sizes.len(),
            store.len()
        );
        let (image, pixels) = self.next_pixels();
        let mut target = store
            .gather(image, &pixels)
            .map_err(|e| anyhow::anyhow!("pixel sampler: {e:#}"))?;
        encode_all(&mut target, encoding);
        Ok(PixelBatch {
            image,
            pixels,
            target,
        })
    }

    /// The state to store in a checkpoint.
    pub fn state(&self) -> PixelSamplerState {
        let n = self.sizes.len() as u64;
        PixelSamplerState {
            seed: self.seed,
            draws: self.draws,
            cycle: self.draws / n,
            position: self.draws % n,
            images: self.sizes.len(),
            batch: self.batch,
        }
    }

    /// Continues from a stored state: the next draw is the one the stored sampler would have
    /// made. Fails when the state was made for another number of images or batch size, or is
    /// inconsistent.
    pub fn restore(&mut self, state: &PixelSamplerState) -> Result<()> {
        ensure!(
            state.images == self.sizes.len() && state.batch == self.batch,
            "pixel sampler: the saved state is for {} images and batch {}, this run has {} images and batch {}",
            state.images,
            state.batch,
            self.sizes.len(),
            self.batch
        );
        let n = self.sizes.len() as u64;
        ensure!(
            state.cycle == state.draws / n && state.position == state.draws % n,
            "pixel sampler: inconsistent saved state {state:?}"
        );
        self.seed = state.seed;
        self.draws = state.draws;
        self.order = (state.cycle, self.cycle_order(state.cycle));
        Ok(())
    }
}

/// One stage-2 window: `size x size` pixels of image `image` with top-left pixel `(x0, y0)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PatchDraw {
    /// Index of the image.
    pub image: usize,
    /// Column of the top-left pixel.
    pub x0: u32,
    /// Row of the top-left pixel.
    pub y0: u32,
    /// Side in pixels.
    pub size: u32,
}

impl PatchDraw {
    /// The window's pixels `[column, row]`, row-major (row `y0` first, left to right).
    pub fn pixels(&self) -> Vec<[u32; 2]> {
        let mut out = Vec::with_capacity((self.size * self.size) as usize);
        for j in self.y0..self.y0 + self.size {
            for i in self.x0..self.x0 + self.size {
                out.push([i, j]);
            }
        }
        out
    }

    /// The window of photo `self.image` of `store` as a `size x size` RGB image, converted by
    /// `encoding`.
    pub fn crop(&self, store: &ImageStore, encoding: TargetEncoding) -> Result<Image> {
        let s = self.size as usize;
        let mut window = store.window(self.image, self.x0 as usize, self.y0 as usize, s, s)?;
        encode_all(&mut window.data, encoding);
        Ok(window)
    }
}

/// Exported state of a [`PatchSampler`] (stored as JSON in checkpoint metadata).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchSamplerState {
    /// The seed.
    pub seed: u64,
    /// Patches drawn so far.
    pub draws: u64,
    /// Number of images; must match on restore.
    pub images: usize,
    /// Patch side in pixels; must match on restore.
    pub patch: u32,
}

/// Stage-2 sampler: a random `patch x patch` window of a random image per draw.
#[derive(Clone, Debug)]
pub struct PatchSampler {
    seed: u64,
    patch: u32,
    sizes: Vec<(u32, u32)>,
    draws: u64,
}

impl PatchSampler {
    /// A sampler over images of the given `(width, height)`. Fails when there are no images,
    /// `patch` is 0, or an image is smaller than the patch (naming it).
    pub fn new(sizes: Vec<(u32, u32)>, patch: u32, seed: u64) -> Result<Self> {
        ensure!(!sizes.is_empty(), "patch sampler: no training images");
        ensure!(patch > 0, "patch sampler: patch must be at least 1 pixel");
        if let Some(k) = sizes.iter().position(|&(w, h)| w < patch || h < patch) {
            bail!(
                "patch sampler: image {k} ({}x{}) is smaller than the {patch}x{patch} patch",
                sizes[k].0,
                sizes[k].1
            );
        }
        Ok(Self {
            seed,
            patch,
            sizes,
            draws: 0,
        })
    }

    /// A sampler over the photos of `store` (in their order).
    pub fn for_store(store: &ImageStore, patch: u32, seed: u64) -> Result<Self> {
        Self::new(store.sizes(), patch, seed)
    }

    /// Patches drawn so far.
    pub fn draws(&self) -> u64 {
        self.draws
    }

    /// The next window: image uniform in `0..images`, top-left uniform over the positions
    /// where the window fits.
    pub fn next_patch(&mut self) -> PatchDraw {
        let mut rng = stream_rng(self.seed, STREAM_PATCH, self.draws);
        let image = rng.random_range(0..self.sizes.len());
        let (w, h) = self.sizes[image];
        let x0 = rng.random_range(0..=w - self.patch);
        let y0 = rng.random_range(0..=h - self.patch);
        self.draws += 1;
        PatchDraw {
            image,
            x0,
            y0,
            size: self.patch,
        }
    }

    /// The next window and its target crop from photo `image` of `store`.
    pub fn next_batch(
        &mut self,
        store: &ImageStore,
        encoding: TargetEncoding,
    ) -> Result<(PatchDraw, Image)> {
        ensure!(
            store.has_sizes(&self.sizes),
            "patch sampler: made for {} images, given a store of {} other ones",
            self.sizes.len(),
            store.len()
        );
        let p = self.next_patch();
        let crop = p
            .crop(store, encoding)
            .map_err(|e| anyhow::anyhow!("patch sampler: {e:#}"))?;
        Ok((p, crop))
    }

    /// The state to store in a checkpoint.
    pub fn state(&self) -> PatchSamplerState {
        PatchSamplerState {
            seed: self.seed,
            draws: self.draws,
            images: self.sizes.len(),
            patch: self.patch,
        }
    }

    /// Continues from a stored state; fails when it was made for another number of images
    /// or patch size.
    pub fn restore(&mut self, state: &PatchSamplerState) -> Result<()> {
        ensure!(
            state.images == self.sizes.len() && state.patch == self.patch,
            "patch sampler: the saved state is for {} images and patch {}, this run has {} images and patch {}",
            state.images,
            state.patch,
            self.sizes.len(),
            self.patch
        );
        self.seed = state.seed;
        self.draws = state.draws;
        Ok(())
    }
}
