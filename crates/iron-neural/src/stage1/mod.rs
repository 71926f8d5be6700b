//! Stage 1 of IRON (docs/method.md §3): NeuS volume rendering of the SDF, radiance and background
//! fields, trained on random pixels with an L1 colour loss and the eikonal term.
//!
//! - [`config`]: [`Stage1Config`], every knob, with the embedded `paper` and `cpu` presets;
//! - [`model`]: [`Stage1Model`], the four networks, implementing the renderer's
//!   [`crate::renderers::neus::NeusFields`];
//! - [`trainer`]: [`Stage1Trainer`], the loop (deterministic for a seed, resumable bit for bit
//!   from its checkpoints), validation renders and mesh extraction, and [`prepare_run`] for the
//!   run folder.
//!
//! Run folder (docs/architecture.md): `RUN/config.toml` (the resolved config), `RUN/metrics.jsonl`,
//! `RUN/stage1/ckpt_<iter>.safetensors` (weights, Adam state, sampler state),
//! `RUN/stage1/val/<iter>_{color,normal,depth}.png` and `<iter>_mesh.ply`,
//! `RUN/stage1/mesh.ply`, copied to `RUN/mesh.ply`.

pub mod config;
pub mod model;
pub mod trainer;

pub use config::{OutputConfig, Stage1Config, TrainConfig};
pub use model::Stage1Model;
pub use trainer::{
    RunMode, Silent, Stage1Observer, Stage1Outcome, Stage1Trainer, StepStats, ViewRender,
    prepare_run,
};
