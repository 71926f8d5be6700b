//! `iron bench`: timings of the training loops (never measured by tests, docs/architecture.md), and
//! the UV unwrapper against xatlas (`bench_unwrap.rs`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use std::sync::Arc;

use iron_core::dataset::NoFlash;
use iron_core::dataset::store::{StoreOptions, StoreStats};
use iron_core::dataset::training::TrainingViews;
use iron_core::limits::{MAX_IMAGE_SIDE, check_range, check_size};
use iron_core::synth::Layout;
use iron_neural::checkpoint::Checkpoint;
use iron_neural::config::RunConfig;
use iron_neural::engine::RunFolder;
use iron_neural::engine::run_folder::checkpoint_config;
use iron_neural::renderers::surface::IntersectQueries;
use iron_neural::stage1::Stage1Trainer;
use iron_neural::stage2::Stage2Trainer;
use iron_pipeline::memory::peak_rss_mb;
use serde::Serialize;

use super::synth::{SynthArgs, run as synth};

/// Arguments of `iron bench`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchCommand,
}

/// What to benchmark.
#[derive(clap::Subcommand, Clone, Debug)]
pub enum BenchCommand {
    /// Seconds per stage-1 training iteration and peak memory.
    Stage1(BenchStage1Args),
    /// Seconds per stage-2 training iteration, the fraction of patch pixels that hit the
    /// object, and peak memory.
    Stage2(BenchStage2Args),
    /// UV unwrapping of meshes by iron and, when built with `--features xatlas-compare`, by
    /// xatlas: charts, packing efficiency, stretch, gutter, time.
    Unwrap(super::bench_unwrap::BenchUnwrapArgs),
    /// GFLOP/s of the SDF network's forward, normals (∇ₓS sweep) and backward, fused and
    /// unfused, next to the measured single-precision matmul peak.
    Mlp(BenchMlpArgs),
    /// The hash encoding alone (forward, table gradient) against the bytes it moves and the
    /// machine's copy bandwidth.
    Encoding(super::bench_encoding::BenchEncodingArgs),
}

/// Arguments of `iron bench mlp`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchMlpArgs {
    /// Network shapes: the stage-1 SDF network of the preset `cpu`, `paper` or a TOML file.
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// Points per evaluation.
    #[arg(long, default_value_t = 65536)]
    pub points: usize,
    /// Repetitions (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Skip the unfused (generic candle ops) timings.
    #[arg(long)]
    pub fused_only: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Timings of one path in `iron bench mlp`.
#[derive(Debug, Serialize)]
pub struct MlpPathBench {
    /// Seconds of y = MLP(x).
    pub forward_s: f64,
    /// Seconds of y and ∇ₓS (forward + sweep).
    pub normals_s: f64,
    /// Seconds of the backward of a loss on y and ∇ₓS (every parameter and input gradient,
    /// second-order terms included).
    pub backward_s: f64,
    /// GFLOP/s of the forward (2 · Σ in·out per point).
    pub forward_gflops: f64,
    /// GFLOP/s of forward + sweep.
    pub normals_gflops: f64,
    /// GFLOP/s of the backward, counting the algorithm's FLOPs without recomputation (4 · the
    /// forward + sweep FLOPs: two products per product of the forward and of the sweep).
    pub backward_gflops: f64,
    /// Algorithmic FLOPs of normals + backward over their total time (a training step of the
    /// network) as GFLOP/s.
    pub step_gflops: f64,
    /// Seconds of a no-gradient query of the first output alone (S, as sphere tracing, the dense
    /// search and meshing ask for it), with the parameters frozen once as those callers do.
    pub query_s: f64,
    /// GFLOP/s of the query (2 · in·out per point, the last layer for one output).
    pub query_gflops: f64,
}

/// The result of `iron bench mlp --json`.
#[derive(Debug, Serialize)]
pub struct MlpBench {
    /// Preset whose SDF network was timed.
    pub preset: String,
    /// Points per evaluation.
    pub points: usize,
    /// Layer shapes `(in, out)`.
    pub layers: Vec<(usize, usize)>,
    /// Measured single-precision matmul peak: the best of one 1024³ (8 tries) or 2048³ (3 tries)
    /// product per thread through the same `gemm` kernel, all threads at once, measured before
    /// and after the fused timings.
    pub sgemm_peak_gflops: f64,
    /// The fused kernels.
    pub fused: MlpPathBench,
    /// Generic candle ops (absent with `--fused-only`).
    pub unfused: Option<MlpPathBench>,
    /// Threads of the compute pool.
    pub threads: usize,
}

/// Arguments of `iron bench stage2`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchStage2Args {
    /// Config of both stages: `cpu`, `paper` or a TOML file (stage 1's only gives the network
    /// shapes).
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// Override one config key (repeatable), as for `iron train` (`stage2.train.patch_size=32`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Timed iterations (after the warm-up ones).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Untimed iterations first.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Dataset to train on (default: a synthetic blob dataset, `--width` pixels wide with the
    /// cameras at `--distance`, in a temporary folder).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Image width of the synthetic dataset. `--width 128 --distance 2.2` makes the patch the
    /// whole image with ~17% of its pixels (~2,800) on the initial SDF: the content of the
    /// original implementation's reference patch (128x128, ~2,750 surface pixels).
    #[arg(long, default_value_t = 256)]
    pub width: u32,
    /// Camera distance of the synthetic dataset (scene units; the initial SDF is a sphere of
    /// radius 0.5 at the origin).
    #[arg(long, default_value_t = 2.5)]
    pub distance: f64,
    /// A run folder with a finished stage 1 to start from (its networks and their shapes);
    /// default: the preset's stage-1 networks at their initialization (the SDF a sphere of
    /// radius 0.5).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// MiB of training photos kept in memory, as `iron train --image-memory` (the others are
    /// read from a spill file in the system's temporary folder).
    #[arg(long, value_name = "MIB", default_value_t = super::train::DEFAULT_IMAGE_MEMORY_MIB)]
    pub image_memory: usize,
    /// Time only the path the config chooses (`nn.fused`), not both.
    #[arg(long)]
    pub no_compare: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The result of `iron bench stage2 --json`.
#[derive(Debug, Serialize)]
pub struct Stage2Bench {
    /// Preset (or file) benchmarked.
    pub preset: String,
    /// Median seconds per training iteration over the timed ones.
    pub seconds_per_iter_median: f64,
    /// Mean of the timed iterations.
    pub seconds_per_iter_mean: f64,
    /// Every timed iteration.
    pub seconds_per_iter: Vec<f64>,
    /// Fraction of patch pixels hitting the object, per timed iteration.
    pub hit_fraction: Vec<f64>,
    /// Mean of `hit_fraction`.
    pub hit_fraction_mean: f64,
    /// Mean seconds per phase (intersection+edges, forward, backward, optimizer).
    pub phase_seconds_mean: BTreeMap<&'static str, f64>,
    /// The intersection's SDF evaluations of the patch rays, per timed iteration (the batches
    /// `scripts/pytorch_reference.py stage2 --queries` replays).
    pub intersect_queries: Vec<IntersectQueries>,
    /// The same for the edge pixels' inside/outside rays.
    pub edge_ray_queries: Vec<IntersectQueries>,
    /// Patch side in pixels.
    pub patch_size: u32,
    /// Peak resident memory of the process (VmHWM) in MiB.
    pub peak_rss_mb: f64,
    /// Mean seconds per timed iteration reading the batch from the image store.
    pub store_seconds_mean: f64,
    /// The store's share of the timed iterations' seconds.
    pub store_share: f64,
    /// What the image store holds (photos in memory and in the spill file).
    pub store: StoreStats,
    /// Threads of the compute pool.
    pub threads: usize,
    /// Whether the MLPs ran through the fused kernels (`nn.fused`).
    pub fused: bool,
    /// The same benchmark with the other path (`nn.fused` flipped), unless `--no-compare`.
    pub other_path: Option<Box<Self>>,
}

/// Arguments of `iron bench stage1`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchStage1Args {
    /// Config: `cpu`, `paper` or a TOML file.
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// Override one config key (repeatable), as for `iron train` (`stage1.sdf.width=48`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Timed iterations (after the warm-up ones).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Untimed iterations first (allocator and caches warm up).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Dataset to train on (default: a small synthetic blob dataset made in a temporary folder;
    /// the cost of an iteration does not depend on the image size).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// A run folder whose newest stage-1 checkpoint to start from (its config's stage 1, its
    /// networks, optimizer and occupancy grid): an iteration of a trained model, where empty
    /// space skipping skips (with `--data`, the run's dataset). Default: the preset's networks
    /// at their initialization.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// MiB of training photos kept in memory, as `iron train --image-memory` (the others are
    /// read from a spill file in the system's temporary folder).
    #[arg(long, value_name = "MIB", default_value_t = super::train::DEFAULT_IMAGE_MEMORY_MIB)]
    pub image_memory: usize,
    /// Time only the path the config chooses (`nn.fused`), not both.
    #[arg(long)]
    pub no_compare: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The result of `iron bench stage1 --json`.
#[derive(Debug, Serialize)]
pub struct Stage1Bench {
    /// Preset (or file) benchmarked.
    pub preset: String,
    /// Median seconds per training iteration over the timed ones.
    pub seconds_per_iter_median: f64,
    /// Fastest timed iteration.
    pub seconds_per_iter_min: f64,
    /// Mean of the timed iterations.
    pub seconds_per_iter_mean: f64,
    /// Every timed iteration.
    pub seconds_per_iter: Vec<f64>,
    /// Mean seconds per phase of an iteration (sampling, forward, backward, optimizer).
    pub phase_seconds_mean: BTreeMap<&'static str, f64>,
    /// Peak resident memory of the process (VmHWM) in MiB.
    pub peak_rss_mb: f64,
    /// Mean seconds per timed iteration reading the batch from the image store.
    pub store_seconds_mean: f64,
    /// The store's share of the timed iterations' seconds.
    pub store_share: f64,
    /// What the image store holds (photos in memory and in the spill file).
    pub store: StoreStats,
    /// Rays per iteration.
    pub rays_per_batch: usize,
    /// Samples per ray: inside (stratified + importance) + background.
    pub samples_per_ray: usize,
    /// Threads of the compute pool.
    pub threads: usize,
    /// Whether the MLPs ran through the fused kernels (`nn.fused`).
    pub fused: bool,
    /// Per timed iteration, how many samples each field shaded (colour and SDF in the unit
    /// sphere, ∇ₓS alone in the eikonal shell, the background field elsewhere).
    pub shaded_samples: Vec<iron_neural::renderers::ShadedSamples>,
    /// SDF samples (unit sphere and eikonal shell, each with forward, ∇ₓS and backward) per
    /// second of a median iteration.
    pub field_samples_per_second: f64,
    /// Mean samples per ray in the unit sphere shaded, and skipped in empty cells.
    pub shaded_per_ray: f64,
    pub skipped_per_ray: f64,
    /// The stage-1 iteration the benchmark started from (`--run`), else 0.
    pub start_iteration: u64,
    /// The same benchmark with the other path (`nn.fused` flipped), unless `--no-compare`.
    pub other_path: Option<Box<Self>>,
}

/// Median of a non-empty slice.
/// Most timed (and warm-up) iterations or repetitions of a benchmark.
pub(super) const MAX_BENCH_ITERS: usize = 100_000;
/// Most points of `iron bench mlp` (16M points of the paper's SDF network: about 17 GB of
/// activations).
pub(super) const MAX_BENCH_POINTS: usize = 1 << 24;

/// Checks the iteration counts of a training benchmark.
fn check_loop(iters: usize, warmup: usize) -> Result<()> {
    check_size("--iters", iters, MAX_BENCH_ITERS)?;
    check_range("--warmup", warmup, 0, MAX_BENCH_ITERS)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Runs `iron bench`.
pub fn run(a: &BenchArgs) -> Result<()> {
    match &a.what {
        BenchCommand::Stage1(b) => bench_stage1(b),
        BenchCommand::Stage2(b) => bench_stage2(b),
        BenchCommand::Unwrap(b) => super::bench_unwrap::run(b),
        BenchCommand::Mlp(b) => bench_mlp(b),
        BenchCommand::Encoding(b) => super::bench_encoding::run(b),
    }
}

/// The training views of a benchmark, with the temporary folder of a generated dataset (kept
/// while the views are: the validation view is read from it when a trainer starts).
struct BenchData {
    views: Arc<TrainingViews>,
    _folder: Option<tempfile::TempDir>,
}

/// The training views a benchmark runs on: those of `data`, or of a synthetic blob of 4 + 1
/// views, `width` pixels wide with the cameras at `distance`, written to a temporary folder;
/// the photos in a store keeping `image_memory_mib` MiB in memory.
fn bench_dataset(
    data: Option<&Path>,
    width: u32,
    distance: f64,
    image_memory_mib: usize,
) -> Result<BenchData> {
    let options = StoreOptions::with_budget_mib(image_memory_mib, None)?;
    let mut folder = None;
    let data = if let Some(d) = data {
        d.to_path_buf()
    } else {
        let tmp = folder.insert(tempfile::tempdir().context("creating a temporary folder")?);
        synth(&SynthArgs {
            scene: "blob".into(),
            mesh: None,
            diffuse: None,
            specular: None,
            roughness: None,
            cameras: None,
            out: tmp.path().join("blob"),
            train_views: 4,
            test_views: 1,
            width,
            height: None,
            fov: 40.0,
            distance,
            layout: Layout::Sphere,
            light: 20.0,
            supersample: 1,
            force: false,
            capture: super::synth::CaptureArgs::default(),
        })?
    };
    let views = TrainingViews::open(&data, &options, NoFlash::Subtract)
        .with_context(|| format!("loading the dataset {}", data.display()))?;
    Ok(BenchData {
        views: Arc::new(views),
        _folder: folder,
    })
}

/// Mean store seconds and their share of the iterations' seconds.
fn store_share(store_seconds: &[f64], times: &[f64]) -> (f64, f64) {
    let total: f64 = store_seconds.iter().sum();
    let n = store_seconds.len().max(1) as f64;
    (total / n, total / times.iter().sum::<f64>().max(1e-12))
}

fn bench_stage1(a: &BenchStage1Args) -> Result<()> {
    check_loop(a.iters, a.warmup)?;
    let mut config = RunConfig::resolve(RunConfig::preset(&a.preset)?, &a.overrides)?;
    let start = match &a.run {
        Some(run) => {
            let dir = RunFolder::new(run).stage_dir(1);
            let (_, path) = iron_neural::checkpoint::latest_checkpoint(&dir)?
                .with_context(|| format!("no stage-1 checkpoint in {}", dir.display()))?;
            let ck = Checkpoint::load(path, &candle_core::Device::Cpu)?;
            let trained = checkpoint_config(&ck)?;
            (config.stage1, config.seed) = (trained.stage1, trained.seed);
            Some(ck)
        }
        None => None,
    };
    // `_folder` keeps a generated dataset until the end of the benchmark.
    let BenchData {
        views: dataset,
        _folder,
    } = bench_dataset(a.data.as_deref(), 128, 2.5, a.image_memory)?;
    let mut report = time_stage1(a, config.clone(), start.as_ref(), dataset.clone())?;
    if !a.no_compare {
        let mut other = config;
        other.stage1.nn.fused = !other.stage1.nn.fused;
        report.other_path = Some(Box::new(time_stage1(a, other, start.as_ref(), dataset)?));
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        for r in std::iter::once(&report).chain(report.other_path.as_deref()) {
            println!(
                "stage 1 ({} preset, {} rays x {} samples, {} threads, {}, from iteration {}): {:.3} s/iteration (median of {}, min {:.3}), {:.0} SDF samples/s (forward, ∇S, backward), {:.1} samples a ray shaded in the unit sphere and {:.1} skipped, peak RSS {:.0} MiB; {}",
                r.preset,
                r.rays_per_batch,
                r.samples_per_ray,
                r.threads,
                if r.fused { "fused" } else { "unfused" },
                r.start_iteration,
                r.seconds_per_iter_median,
                r.seconds_per_iter.len(),
                r.seconds_per_iter_min,
                r.field_samples_per_second,
                r.shaded_per_ray,
                r.skipped_per_ray,
                r.peak_rss_mb,
                describe_store(&r.store, r.store_seconds_mean, r.store_share)
            );
        }
    }
    Ok(())
}

fn time_stage1(
    a: &BenchStage1Args,
    config: RunConfig,
    start: Option<&Checkpoint>,
    dataset: Arc<TrainingViews>,
) -> Result<Stage1Bench> {
    let c = &config.stage1;
    let fused = c.nn.fused;
    let rays = c.train.rays_per_batch;
    let samples = c.renderer.n_inside() + c.renderer.n_outside;
    let store = dataset.store.stats();
    let mut trainer = Stage1Trainer::new(config, dataset)?;
    if let Some(ck) = start {
        trainer
            .restore(ck)
            .context("the run's stage 1 does not fit this dataset")?;
    }
    let start_iteration = trainer.iteration();
    for _ in 0..a.warmup {
        trainer.step()?;
    }
    let mut times = Vec::with_capacity(a.iters);
    let mut phases = [0.0; 4];
    let mut shaded = Vec::with_capacity(a.iters);
    let mut store_seconds = Vec::with_capacity(a.iters);
    for k in 0..a.iters {
        let t = Instant::now();
        let s = trainer.step()?;
        times.push(t.elapsed().as_secs_f64());
        store_seconds.push(s.store_seconds);
        for (acc, p) in phases.iter_mut().zip(s.phases) {
            *acc += p / a.iters as f64;
        }
        shaded.push(s.shaded);
        if !a.json {
            let (hits, misses, pooled) = iron_neural::fused::pool_stats();
            eprintln!(
                "fused workspaces: {hits} reused, {misses} allocated, {:.0} MiB pooled",
                pooled as f64 / 1048576.0
            );
            eprintln!(
                "{} iteration {}: {:.3} s (sampling {:.3}, forward {:.3}, backward {:.3}, Adam {:.3})",
                if fused { "fused" } else { "unfused" },
                k + 1,
                times[k],
                s.phases[0],
                s.phases[1],
                s.phases[2],
                s.phases[3]
            );
            let n = s.shaded;
            eprintln!(
                "  shaded samples: {} in the unit sphere (SDF + colour), {} in the eikonal shell (∇S only), {} by the background field; {} skipped in empty cells ({:.1} a ray)",
                n.foreground,
                n.shell,
                n.background,
                n.skipped,
                n.skipped as f64 / s.rays.max(1) as f64
            );
        }
    }
    let (store_seconds_mean, store_share) = store_share(&store_seconds, &times);
    let per_iter = |f: fn(&iron_neural::renderers::ShadedSamples) -> usize| {
        shaded.iter().map(|s| f(s) as f64).sum::<f64>() / shaded.len().max(1) as f64
    };
    let field_samples = per_iter(|s| s.foreground + s.shell);
    let (shaded_in, skipped) = (per_iter(|s| s.foreground), per_iter(|s| s.skipped));
    Ok(Stage1Bench {
        field_samples_per_second: field_samples / median(&times).max(1e-12),
        shaded_per_ray: shaded_in / rays.max(1) as f64,
        skipped_per_ray: skipped / rays.max(1) as f64,
        start_iteration,
        preset: a.preset.clone(),
        seconds_per_iter_median: median(&times),
        seconds_per_iter_min: times.iter().copied().fold(f64::INFINITY, f64::min),
        seconds_per_iter_mean: times.iter().sum::<f64>() / times.len() as f64,
        seconds_per_iter: times,
        phase_seconds_mean: BTreeMap::from([
            ("sampling", phases[0]),
            ("forward", phases[1]),
            ("backward", phases[2]),
            ("optimizer", phases[3]),
        ]),
        peak_rss_mb: peak_rss_mb(),
        store_seconds_mean,
        store_share,
        store,
        rays_per_batch: rays,
        samples_per_ray: samples,
        threads: rayon::current_num_threads(),
        fused,
        shaded_samples: shaded,
        other_path: None,
    })
}

fn bench_stage2(a: &BenchStage2Args) -> Result<()> {
    check_loop(a.iters, a.warmup)?;
    check_size("--width", a.width as usize, MAX_IMAGE_SIDE as usize)?;
    let mut config = RunConfig::resolve(RunConfig::preset(&a.preset)?, &a.overrides)?;
    // With --run, the networks (and their shapes) of that run's finished stage 1.
    let stage1 = match &a.run {
        Some(run) => {
            let ck = Checkpoint::load(
                RunFolder::new(run).finished_stage1()?,
                &candle_core::Device::Cpu,
            )?;
            let trained = checkpoint_config(&ck)?;
            (config.stage1, config.seed) = (trained.stage1, trained.seed);
            Some(ck)
        }
        None => None,
    };
    // `_folder` keeps a generated dataset until the end of the benchmark.
    let BenchData {
        views: dataset,
        _folder,
    } = bench_dataset(a.data.as_deref(), a.width, a.distance, a.image_memory)?;
    let mut report = time_stage2(a, config.clone(), stage1.as_ref(), dataset.clone())?;
    if !a.no_compare {
        let mut other = config;
        other.stage2.nn.fused = !other.stage2.nn.fused;
        report.other_path = Some(Box::new(time_stage2(a, other, stage1.as_ref(), dataset)?));
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        for r in std::iter::once(&report).chain(report.other_path.as_deref()) {
            println!(
                "stage 2 ({} preset, {p}x{p} patches, {} threads, {}): {:.3} s/iteration (median of {}, mean {:.3}), {:.0}% of patch pixels hit the object, peak RSS {:.0} MiB; {}",
                r.preset,
                r.threads,
                if r.fused { "fused" } else { "unfused" },
                r.seconds_per_iter_median,
                r.seconds_per_iter.len(),
                r.seconds_per_iter_mean,
                100.0 * r.hit_fraction_mean,
                r.peak_rss_mb,
                describe_store(&r.store, r.store_seconds_mean, r.store_share),
                p = r.patch_size,
            );
        }
    }
    Ok(())
}

/// Times stage 2 of `config`, starting from the stage-1 checkpoint `stage1` when given.
fn time_stage2(
    a: &BenchStage2Args,
    config: RunConfig,
    stage1: Option<&Checkpoint>,
    dataset: Arc<TrainingViews>,
) -> Result<Stage2Bench> {
    let fused = config.stage2.nn.fused;
    let patch = config.stage2.train.patch_size;
    let store = dataset.store.stats();
    let mut trainer = Stage2Trainer::new(config, dataset)?;
    if let Some(ck) = stage1 {
        trainer.init_from_stage1(ck)?;
    }
    for _ in 0..a.warmup {
        trainer.step()?;
    }
    let mut times = Vec::with_capacity(a.iters);
    let mut hits = Vec::with_capacity(a.iters);
    let mut phases = [0.0; 4];
    let (mut queries, mut edge_queries) = (Vec::new(), Vec::new());
    let mut store_seconds = Vec::with_capacity(a.iters);
    for k in 0..a.iters {
        let t = Instant::now();
        let s = trainer.step()?;
        times.push(t.elapsed().as_secs_f64());
        store_seconds.push(s.store_seconds);
        hits.push(s.hit_fraction);
        for (acc, p) in phases.iter_mut().zip(s.phases) {
            *acc += p / a.iters as f64;
        }
        if !a.json {
            eprintln!(
                "{} iteration {}: {:.3} s, {:.0}% of the patch hits, {} edge pixels (intersection+edges {:.3}, forward {:.3}, backward {:.3}, Adam {:.3})",
                if fused { "fused" } else { "unfused" },
                k + 1,
                times[k],
                100.0 * s.hit_fraction,
                s.edge_pixels,
                s.phases[0],
                s.phases[1],
                s.phases[2],
                s.phases[3]
            );
            eprintln!(
                "  SDF queries: {}",
                describe_queries(&s.queries, &s.edge_ray_queries)
            );
        }
        queries.push(s.queries);
        edge_queries.push(s.edge_ray_queries);
    }
    let (store_seconds_mean, store_share) = store_share(&store_seconds, &times);
    Ok(Stage2Bench {
        preset: a.preset.clone(),
        seconds_per_iter_median: median(&times),
        seconds_per_iter_mean: times.iter().sum::<f64>() / times.len() as f64,
        seconds_per_iter: times,
        hit_fraction_mean: hits.iter().sum::<f64>() / hits.len() as f64,
        hit_fraction: hits,
        phase_seconds_mean: BTreeMap::from([
            ("intersection", phases[0]),
            ("forward", phases[1]),
            ("backward", phases[2]),
            ("optimizer", phases[3]),
        ]),
        intersect_queries: queries,
        edge_ray_queries: edge_queries,
        patch_size: patch,
        peak_rss_mb: peak_rss_mb(),
        store_seconds_mean,
        store_share,
        store,
        threads: rayon::current_num_threads(),
        fused,
        other_path: None,
    })
}

/// The image store of a benchmark in words: what is where, and its share of an iteration.
fn describe_store(store: &StoreStats, seconds: f64, share: f64) -> String {
    let mib = |b: u64| b as f64 / 1048576.0;
    format!(
        "image store: {} of {} photos in memory ({:.0} MiB), {:.0} MiB in the spill file, {:.2} ms \
         ({:.2}%) of an iteration",
        store.resident_images,
        store.images,
        mib(store.resident_bytes),
        mib(store.spilled_bytes),
        1e3 * seconds,
        100.0 * share
    )
}

/// One line on an iteration's intersection queries: `patch` for the pixel-centre rays, `edges`
/// for the edge pixels' rays.
fn describe_queries(patch: &IntersectQueries, edges: &IntersectQueries) -> String {
    format!(
        "{} points: sphere tracing {} in {} steps, dense search {} points on {} rays, bisection {} in {} steps; edge rays {} points",
        patch.total(),
        patch.tracing_points(),
        patch.tracing.len(),
        patch.dense_points,
        patch.dense_rays,
        patch.bisection_points(),
        patch.bisection.len(),
        edges.total(),
    )
}

/// Best wall time of `reps` runs of `f`.
pub(super) fn best_of(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

fn time_mlp_path(
    mlp: &iron_neural::Mlp,
    x: &candle_core::Tensor,
    cy: &candle_core::Tensor,
    cg: &candle_core::Tensor,
    reps: usize,
    flops: (f64, f64, f64),
) -> Result<MlpPathBench> {
    use iron_neural::MlpRequest;
    // Forward, normals and backward time a training step's evaluation: its parameter values
    // are built (the weight normalization) inside, as a step does once.
    let forward_s = best_of(reps, || {
        std::hint::black_box(mlp.eval(&mlp.params()?, x, MlpRequest::all(mlp))?);
        Ok(())
    })?;
    let normals = MlpRequest::with_input_grad(mlp, 0);
    let normals_s = best_of(reps, || {
        std::hint::black_box(mlp.eval(&mlp.params()?, x, normals)?);
        Ok(())
    })?;
    let mut backward_s = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let out = mlp.eval(&mlp.params()?, x, normals)?;
        let g = out.input_grad.context("the input gradient was requested")?;
        let loss = ((&out.y * cy)?.sum_all()? + (&g * cg)?.sum_all()?)?;
        let t = Instant::now();
        std::hint::black_box(loss.backward()?);
        backward_s = backward_s.min(t.elapsed().as_secs_f64());
    }
    // The query is sphere tracing's: S alone, with a detached snapshot taken once.
    let frozen = mlp.params_detached()?;
    let query = MlpRequest {
        outputs: 1,
        input_grad: None,
    };
    let query_s = best_of(reps, || {
        std::hint::black_box(mlp.eval(&frozen, x, query)?);
        Ok(())
    })?;
    let (fwd, sweep, query) = flops;
    let normals = fwd + sweep;
    let backward = 2.0 * normals;
    Ok(MlpPathBench {
        forward_s,
        normals_s,
        backward_s,
        forward_gflops: fwd / forward_s / 1e9,
        normals_gflops: normals / normals_s / 1e9,
        backward_gflops: backward / backward_s / 1e9,
        step_gflops: (normals + backward) / (normals_s + backward_s) / 1e9,
        query_s,
        query_gflops: query / query_s / 1e9,
    })
}

fn bench_mlp(a: &BenchMlpArgs) -> Result<()> {
    use candle_core::{DType, Device};
    use iron_neural::params::HostRng;
    check_size("--points", a.points, MAX_BENCH_POINTS)?;
    check_size("--reps", a.reps, MAX_BENCH_ITERS)?;
    let config = RunConfig::resolve(RunConfig::preset(&a.preset)?, &[] as &[&str])?;
    let cfg = config.stage1.sdf.mlp_config();
    let dev = Device::Cpu;
    let build = |backend| {
        iron_neural::Mlp::new(
            "sdf",
            &cfg,
            iron_neural::MlpInit::Geometric {
                radius: 0.5,
                xyz_dims: 3,
            },
            backend,
            0,
            DType::F32,
            &dev,
        )
    };
    let n = a.points;
    let x =
        HostRng::for_param(1, "x").uniform_tensor(&[n, cfg.d_in], -1.0, 1.0, DType::F32, &dev)?;
    let cy =
        HostRng::for_param(2, "cy").normal_tensor(&[n, cfg.d_out], 0.0, 1.0, DType::F32, &dev)?;
    let cg =
        HostRng::for_param(3, "cg").normal_tensor(&[n, cfg.d_in], 0.0, 1.0, DType::F32, &dev)?;
    let layers = cfg.layer_dims();
    let macs: f64 = layers.iter().map(|&(i, o)| (i * o) as f64).sum();
    let (last, last_in) = layers
        .last()
        .map_or((0.0, 0.0), |&(i, o)| ((i * o) as f64, i as f64));
    // Forward: 2 · Σ in·out per point; sweep: the same without the output layer; the query:
    // the forward with one output.
    let flops = (
        2.0 * macs * n as f64,
        2.0 * (macs - last) * n as f64,
        2.0 * (macs - last + last_in) * n as f64,
    );
    // The peak is the best the kernel reaches, measured before and after the fused timings and
    // at two sizes: on a shared machine a single measurement is often far below it.
    let peak =
        || iron_neural::fused::sgemm_gflops(1024, 8).max(iron_neural::fused::sgemm_gflops(2048, 3));
    let peak_before = peak();
    let mlp = build(iron_neural::MlpBackend::Fused)?;
    let fused = time_mlp_path(&mlp, &x, &cy, &cg, a.reps, flops)?;
    let sgemm_peak_gflops = peak_before.max(peak());
    let unfused = if a.fused_only {
        None
    } else {
        iron_neural::fused::clear_pool();
        let mlp = build(iron_neural::MlpBackend::Candle)?;
        Some(time_mlp_path(&mlp, &x, &cy, &cg, a.reps, flops)?)
    };
    let report = MlpBench {
        preset: a.preset.clone(),
        points: n,
        layers,
        sgemm_peak_gflops,
        fused,
        unfused,
        threads: rayon::current_num_threads(),
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "SDF network of `{}` ({} layers, {} points, {} threads); sgemm peak {:.1} GFLOP/s",
            report.preset,
            report.layers.len(),
            n,
            report.threads,
            report.sgemm_peak_gflops
        );
        for (name, p) in std::iter::once(("fused", &report.fused))
            .chain(report.unfused.as_ref().map(|u| ("unfused", u)))
        {
            println!(
                "{name:>8}: forward {:.3} s ({:.1} GFLOP/s), normals {:.3} s ({:.1}), backward {:.3} s ({:.1}); normals + backward {:.1} GFLOP/s = {:.0}% of peak; S-only query {:.3} s ({:.1} GFLOP/s)",
                p.forward_s,
                p.forward_gflops,
                p.normals_s,
                p.normals_gflops,
                p.backward_s,
                p.backward_gflops,
                p.step_gflops,
                100.0 * p.step_gflops / report.sgemm_peak_gflops,
                p.query_s,
                p.query_gflops
            );
        }
    }
    Ok(())
}
