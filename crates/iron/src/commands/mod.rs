//! One module per subcommand: its clap arguments, one call of `iron_pipeline` (or
//! `iron_neural`, `iron_core`) and what it prints.

pub mod bench;
pub mod bench_encoding;
pub mod bench_unwrap;
pub mod chamfer;
pub mod check;
pub mod demo;
pub mod eval;
pub mod export;
pub mod import;
pub mod progress;
pub mod render;
pub mod report;
pub mod synth;
pub mod train;
#[cfg(feature = "xatlas-compare")]
pub mod xatlas_ffi;
