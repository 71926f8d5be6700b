//! The `iron` command line.

mod commands;

use clap::{Parser, Subcommand};

// Keeps freed memory for reuse instead of returning pages to the kernel: per-op allocations of
// the neural code otherwise spend a large share of their time in page faults.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "iron",
    version,
    about = "IRON inverse rendering: flash photos to a relightable, textured 3D asset"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the main job on the built-in demo scene.
    Demo(commands::demo::DemoArgs),
    /// Render a synthetic flash-photo dataset with ground truth.
    Synth(commands::synth::SynthArgs),
    /// Compute the Chamfer L1 distance between two meshes (IRON's protocol).
    Chamfer(commands::chamfer::ChamferArgs),
    /// Import cameras from COLMAP, NeuS/IDR or NeRF into an IRON dataset.
    Import(commands::import::ImportArgs),
    /// Report on a dataset before training; fails when it cannot work.
    Check(commands::check::CheckArgs),
    /// Train on a dataset into a run folder: stage 1 (NeuS volume rendering of the SDF), then
    /// stage 2 (edge-aware physically based rendering: materials, light, refined surface).
    Train(commands::train::TrainArgs),
    /// Render cameras with a trained model (images and AOVs), under the flash or a point light.
    Render(commands::render::RenderArgs),
    /// Evaluate a trained run on a dataset's test split: image, geometry and material metrics
    /// against the ground truth (`RUN/eval/metrics.json`, per-view images).
    Eval(commands::eval::EvalArgs),
    /// Export a trained run as a textured asset: OBJ+MTL, GLB, Mitsuba 3 XML, PLY and maps.
    Export(commands::export::ExportArgs),
    /// Build a self-contained HTML report of a run: metrics, test views next to the truth,
    /// material maps, training curves, a relit turntable and the config.
    Report(commands::report::ReportArgs),
    /// Time the training loops (seconds per iteration, peak memory) and the UV unwrapper.
    Bench(commands::bench::BenchArgs),
}

/// Sets flush-to-zero and denormals-are-zero for this thread's SSE unit: the SDF network's
/// softplus with beta = 100 produces subnormals that make matrix kernels several times slower.
/// Threads spawned later (rayon) inherit nothing, so thread pools set it again (see `ftz`).
fn set_flush_to_zero() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: reading and writing MXCSR only changes how this thread rounds subnormal floats.
    unsafe {
        let mut csr: u32 = 0;
        std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack));
        csr |= (1 << 15) | (1 << 6); // FTZ | DAZ
        std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack));
    }
}

// mimalloc's `mi_option_set` (linked through the `mimalloc` crate; declared here because the
// crate exposes it only with a feature that needs another dependency).
unsafe extern "C" {
    fn mi_option_set(option: i32, value: std::ffi::c_long);
}
/// `mi_option_purge_delay` in mimalloc.h (v2 and v3): -1 never returns freed pages to the OS.
const MI_OPTION_PURGE_DELAY: i32 = 15;

/// Runtime settings measured to matter on small shared CPUs (docs/architecture.md, issue 3):
/// - mimalloc keeps freed memory (by default it purges after 10 ms, and the per-op tensors of a
///   training step then cost a third of the time in page faults: `clear_page_erms`);
/// - candle's element-wise ops run on the calling thread unless `CANDLE_NUM_THREADS` says
///   otherwise: its spinning barrier pool cost 10-15% of a stage-1 step waiting for workers on
///   2 busy cores, while matrix products keep both cores through rayon.
fn tune_runtime() {
    // SAFETY: called first thing in `main`, before any other thread exists; mi_option_set only
    // stores an integer option.
    unsafe {
        mi_option_set(MI_OPTION_PURGE_DELAY, -1);
        if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
            std::env::set_var("CANDLE_NUM_THREADS", "1");
        }
    }
}

fn main() {
    tune_runtime();
    set_flush_to_zero();
    let _ = rayon::ThreadPoolBuilder::new()
        .start_handler(|_| set_flush_to_zero())
        .build_global();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Demo(a) => commands::demo::run(a),
        Command::Synth(a) => commands::synth::run(a).map(|_| ()),
        Command::Chamfer(a) => commands::chamfer::run(a),
        Command::Import(a) => commands::import::run(a),
        Command::Check(a) => commands::check::run(a),
        Command::Train(a) => commands::train::run(a),
        Command::Render(a) => commands::render::run(a),
        Command::Eval(a) => commands::eval::run(a),
        Command::Export(a) => commands::export::run(a),
        Command::Report(a) => commands::report::run(a),
        Command::Bench(a) => commands::bench::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
