//! Stage 2 of IRON (docs/method.md §4): edge-aware physically based surface rendering of the SDF
//! with spatially varying materials and a learned collocated light, trained on random patches.
//!
//! - [`config`]: [`Stage2Config`], every knob (the `stage2` table of the run's config);
//! - [`model`]: [`Stage2Model`], the SDF and diffuse albedo (initialized from stage 1), the
//!   specular-albedo and roughness heads and the light, with collocated shading;
//! - [`trainer`]: [`Stage2Trainer`], the stage as the engine drives it ([`crate::engine::Stage`]:
//!   deterministic for a seed, resumable bit for bit), validation grids and mesh extraction;
//! - [`render`]: whole-view rendering under the flash or a point light ([`render_view`]) and
//!   loading a trained run ([`load_run`]).
//!
//! Its files in the run folder ([`crate::engine::run_folder`]): stage-2 lines of
//! `RUN/metrics.jsonl` (`"stage": 2`), `RUN/stage2/ckpt_<iter>.safetensors` (weights, Adam
//! state, sampler state), `RUN/stage2/val/<iter>_grid.png`, `RUN/stage2/mesh.ply`, copied to
//! `RUN/mesh.ply`.

pub mod config;
pub mod model;
pub mod render;
pub mod trainer;

pub use config::{LightConfig, Stage2Config, Stage2OutputConfig, Stage2TrainConfig};
pub use model::{FlashShader, ShadedRays, Stage2Model, Stage2Params, SurfaceMaterials, ViewLight};
pub use render::{LoadedRun, RenderLight, Stage2Render, load_run, render_view};
pub use trainer::{Stage2StepStats, Stage2Trainer};
