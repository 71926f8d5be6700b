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

fn main() {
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
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
