//! Memory figures: the process's peak (`iron export`, `iron bench`) and the estimate of a
//! training run with the time its image store adds (`iron check`).

use std::time::Instant;

use anyhow::{Result, ensure};
use iron_core::dataset::check::ViewCheck;
use iron_core::dataset::store::{
    ImageStore, StoreOptions, StoreSource, load_samples, resident_share,
};
use iron_neural::config::RunConfig;
use iron_neural::config::bounds::{render_memory, table_memory, training_memory};

/// Peak resident set size of this process in MiB (`VmHWM` of /proc/self/status; 0 where that
/// file does not exist).
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Resident memory of the process besides the photos, the validation view and the activations:
/// code, thread pools, the networks' parameters and Adam moments, the BRDF tables, allocator
/// slack. Measured: `iron train --stage 1 --iters 1 --image-memory 0 --set
/// stage1.output.chunk_rays=256` on 1024² photos peaks at 424 MiB, of which the validation view
/// is 16 MiB and the render chunk's estimate 171 MiB.
const BASE_BYTES: u64 = 240 << 20;

/// What a training run will take, estimated before it starts (`iron check`).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TrainingMemory {
    /// Compact samples of every training photo.
    pub photos_bytes: u64,
    /// Training photos kept in memory under the budget.
    pub resident_images: usize,
    /// Their bytes.
    pub resident_bytes: u64,
    /// Bytes in the spill file.
    pub spilled_bytes: u64,
    /// The decoded validation view (linear f32 RGB and mask).
    pub validation_bytes: u64,
    /// The activations of one training iteration of stage 1 and of stage 2
    /// ([`training_memory`]).
    pub stage_bytes: [u64; 2],
    /// The activations of one chunk of a validation render of each stage ([`render_memory`]).
    pub render_bytes: [u64; 2],
    /// The hash tables of each stage with their gradients and Adam moments ([`table_memory`]).
    pub table_bytes: [u64; 2],
    /// Everything at the peak: base, resident photos, validation view, and the largest of the
    /// stages' tables plus their iterations or renders.
    pub peak_bytes: u64,
}

/// The memory of training on the checked views `views` (those of the training split are used,
/// in order) with `config`, keeping `budget` bytes of photos in memory. `validation` is the
/// validation view's `(width, height)`.
pub fn training_memory_estimate(
    views: &[&ViewCheck],
    validation: (u32, u32),
    config: &RunConfig,
    budget: u64,
) -> TrainingMemory {
    let bytes: Vec<u64> = views.iter().map(|v| v.store_bytes()).collect();
    let photos_bytes: u64 = bytes.iter().sum();
    let (resident_images, resident_bytes) = resident_share(bytes.iter().copied(), budget);
    let validation_bytes = u64::from(validation.0) * u64::from(validation.1) * 16;
    let stage_bytes = [training_memory(config, 1), training_memory(config, 2)];
    let render_bytes = [render_memory(config, 1), render_memory(config, 2)];
    let table_bytes = [table_memory(config, 1), table_memory(config, 2)];
    let stage_peak = |s: usize| table_bytes[s] + stage_bytes[s].max(render_bytes[s]);
    let activations = stage_peak(0).max(stage_peak(1));
    TrainingMemory {
        photos_bytes,
        resident_images,
        resident_bytes,
        spilled_bytes: photos_bytes - resident_bytes,
        validation_bytes,
        stage_bytes,
        render_bytes,
        table_bytes,
        peak_bytes: BASE_BYTES + resident_bytes + validation_bytes + activations,
    }
}

/// Seconds the image store takes to read one batch of each stage, measured on one photo.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct StoreTiming {
    /// Stage 1's `rays_per_batch` pixels from a photo in memory.
    pub pixels_resident: f64,
    /// The same from the spill file.
    pub pixels_spilled: f64,
    /// Stage 2's `patch_size`² window from a photo in memory.
    pub patch_resident: f64,
    /// The same from the spill file.
    pub patch_spilled: f64,
}

impl StoreTiming {
    /// Expected seconds per iteration when `resident` of `images` photos are in memory (stage 1
    /// visits every photo equally often, stage 2 draws them uniformly): `[stage 1, stage 2]`.
    pub fn per_iteration(&self, resident: usize, images: usize) -> [f64; 2] {
        let f = resident as f64 / images.max(1) as f64;
        [
            f * self.pixels_resident + (1.0 - f) * self.pixels_spilled,
            f * self.patch_resident + (1.0 - f) * self.patch_spilled,
        ]
    }
}

/// Times the store's reads of `config`'s batches on the photo `source`: decoded once, then
/// placed in a store in memory and in one whose spill file is in the system's temporary folder
/// (an anonymous file, gone when the call returns); the median of 21 reads each.
pub fn time_store(source: &StoreSource, config: &RunConfig) -> Result<StoreTiming> {
    let (w, h) = source.size;
    let batch = config.stage1.train.rays_per_batch;
    let patch = config.stage2.train.patch_size as usize;
    ensure!(
        w > 0 && h > 0,
        "the photo {} is empty",
        source.path.display()
    );
    // A fixed scatter of pixels over the photo (the samplers' draws are uniform too).
    let pixels: Vec<[u32; 2]> = (0..batch as u64)
        .map(|k| {
            let x = (k.wrapping_mul(2_654_435_761) >> 7) % w as u64;
            let y = (k.wrapping_mul(40_503).wrapping_add(12_345) >> 3) % h as u64;
            [x as u32, y as u32]
        })
        .collect();
    let median = |mut f: Box<dyn FnMut() -> Result<()> + '_>| -> Result<f64> {
        let mut t = Vec::with_capacity(21);
        for _ in 0..21 {
            let start = Instant::now();
            f()?;
            t.push(start.elapsed().as_secs_f64());
        }
        t.sort_by(f64::total_cmp);
        Ok(t[10])
    };
    // Decoded once, placed in both stores.
    let samples = load_samples(source)?;
    let mut out = [0.0; 4];
    for (k, budget) in [u64::MAX, 0].into_iter().enumerate() {
        let options = StoreOptions {
            memory_budget: budget,
            spill_dir: None,
        };
        let store = ImageStore::from_samples([(source.key.clone(), samples.clone())], &options)?;
        out[k] = median(Box::new(|| store.gather(0, &pixels).map(drop)))?;
        let (pw, ph) = (patch.min(w), patch.min(h));
        out[2 + k] = median(Box::new(|| store.window(0, 0, 0, pw, ph).map(drop)))?;
    }
    Ok(StoreTiming {
        pixels_resident: out[0],
        pixels_spilled: out[1],
        patch_resident: out[2],
        patch_spilled: out[3],
    })
}
