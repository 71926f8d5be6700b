//! Stage 1 of IRON (docs/method.md §3): NeuS volume rendering of the SDF, radiance and background
//! fields, trained on random pixels with an L1 colour loss and the eikonal term.
//!
//! - [`config`]: [`Stage1Config`], every knob (the `stage1` table of the run's config);
//! - [`model`]: [`Stage1Model`], the four networks, and the fields the renderer shades with
//!   ([`crate::renderers::neus::NeusFields`]);
//! - [`trainer`]: [`Stage1Trainer`], the stage as the engine drives it ([`crate::engine::Stage`]:
//!   deterministic for a seed, resumable bit for bit from its checkpoints), validation renders
//!   and mesh extraction.
//!
//! Its files in the run folder ([`crate::engine::run_folder`]): `RUN/stage1/ckpt_<iter>.safetensors`
//! (weights, Adam state, sampler state), `RUN/stage1/val/<iter>_{color,normal,depth}.png` and
//! `<iter>_mesh.ply`, `RUN/stage1/mesh.ply`, copied to `RUN/mesh.ply`.

pub mod config;
pub mod model;
pub mod trainer;

pub use config::{OutputConfig, Stage1Config, TrainConfig};
pub use model::{Stage1Fields, Stage1Model, Stage1Params};
pub use trainer::{Stage1Trainer, StepStats, ViewRender};
