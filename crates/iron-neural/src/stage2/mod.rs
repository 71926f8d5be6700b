//! Stage 2 of IRON (docs/method.md §4): edge-aware physically based surface rendering of the SDF
//! with spatially varying materials and a learned collocated light, trained on random patches.
//!
//! - [`config`]: [`Stage2Config`], every knob, with the embedded `paper` and `cpu` presets;
//! - [`model`]: [`Stage2Model`], the SDF and diffuse albedo (initialized from stage 1), the
//!   specular-albedo and roughness heads and the light, with collocated shading;
//! - [`trainer`]: [`Stage2Trainer`], the loop (deterministic for a seed, resumable bit for bit),
//!   validation grids, whole-view rendering ([`render_view`]) and mesh extraction.
//!
//! Run folder: `RUN/stage2/config.toml` (the resolved stage-2 config; the SDF and diffuse
//! shapes are stage 1's, in `RUN/config.toml`), stage-2 lines of `RUN/metrics.jsonl`
//! (`"stage": 2`), `RUN/stage2/ckpt_<iter>.safetensors` (weights, Adam state, sampler state),
//! `RUN/stage2/val/<iter>_grid.png`, `RUN/stage2/mesh.ply`, copied to `RUN/mesh.ply`.

pub mod config;
pub mod model;
pub mod trainer;

pub use config::{LightConfig, Stage2Config, Stage2OutputConfig, Stage2TrainConfig};
pub use model::{Stage2Model, SurfaceShading};
pub use trainer::{
    LoadedRun, RenderLight, RunMode, Silent2, Stage2Observer, Stage2Outcome, Stage2Render,
    Stage2StepStats, Stage2Trainer, finished_stage1, load_run, prepare_stage2, render_view,
    stage_dir,
};
