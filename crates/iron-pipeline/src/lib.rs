//! The steps of iron's pipeline as library calls, between the method (`iron-neural`, which
//! trains) and the `iron` command (which parses arguments, draws progress bars and prints):
//!
//! - [`synth`]: a synthetic flash-photo dataset with ground truth ([`synth::synthesize`]);
//! - [`render`]: what a render shows ([`render::Source`]: a trained run or an exported asset)
//!   and rendering a camera file ([`render::render_cameras`]);
//! - [`compare`]: the metrics of a render against a dataset split's ground truth;
//! - [`eval`]: a run's held-out split against the ground truth ([`eval::evaluate`]);
//! - [`export`]: a trained run to an ASSET folder ([`export::export_run`]);
//! - [`report`]: the self-contained HTML page of a run ([`report::write_report`]);
//! - [`demo`]: synth → train → export → eval → report on a built-in scene
//!   ([`demo::run_demo`]);
//! - [`visualize`] (display images of AOVs), [`progress`] (how long calls report progress and
//!   status lines) and [`memory`] (peak resident memory).
//!
//! Nothing here prints: long loops report through a [`progress::Progress`], and every call
//! returns what the command prints.

pub mod calibration;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod export;
pub mod memory;
pub mod progress;
pub mod render;
pub mod report;
pub mod synth;
pub mod visualize;

pub use progress::{Progress, Quiet};
