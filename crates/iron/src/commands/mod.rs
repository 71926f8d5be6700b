//! One module per subcommand: its clap arguments and its `run`.

pub mod bench;
pub mod bench_unwrap;
pub mod chamfer;
pub mod check;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod progress;
pub mod render;
pub mod report;
pub mod synth;
pub mod train;
pub mod visualize;
#[cfg(feature = "xatlas-compare")]
pub mod xatlas_ffi;
