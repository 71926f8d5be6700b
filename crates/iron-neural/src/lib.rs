//! The neural method of IRON (CVPR 2022) on candle, by role:
//!
//! - networks: [`encodings`] (γ_L), [`mlp`] (weight-normalized MLPs with the reverse sweep for
//!   ∇ₓS, on the [`fused`] CPU kernels or candle's ops), [`params`] (named, seeded parameters);
//! - [`fields`]: the SDF with its exact, differentiable ∇ₓS, the radiance / diffuse-albedo
//!   network, the specular-albedo and roughness heads, the NeRF++ background, the NeuS variance
//!   and the light (docs/method.md §2), each a [`fields::Field`] whose parameter values for a
//!   step are built once and passed explicitly;
//! - [`samplers`] and [`pixel_sampler`]: samples along rays, pixels and patches of images;
//! - [`renderers`]: the NeuS volume renderer of stage 1 (§3) and the stage-2 renderer with its
//!   intersection and edge-aware sampling (§4); [`brdf`]: the differentiable rough plastic;
//! - [`losses`], [`optim`], [`schedule`], [`rng`]: what a step minimizes and how;
//! - [`stage1`], [`stage2`]: the two stages, each a model, a config and an
//!   [`engine::Stage`];
//! - [`engine`]: the one training loop of both stages, the run folder, `iron train` as a
//!   library call; [`config`]: the run's one config and its presets; [`checkpoint`],
//!   [`logging`], [`meshing`]: what a run writes.
//!
//! Conventions used throughout the crate:
//! - Batches are rows: points are `[N, 3]` tensors, every per-point output is `[N, C]`.
//! - Networks are dtype-generic: they are built in the [`candle_core::DType`] asked for (`F32`
//!   for training, `F64` for the gradient tests) and expect inputs of that dtype.
//! - Every trainable tensor is a [`candle_core::Var`] with a stable dotted name such as
//!   `sdf.lin3.v` (see [`params`]), so optimizers and safetensors checkpoints can address it.
//! - Initial values are drawn on the host from a seeded PCG stream per parameter name (never from
//!   candle's global RNG), so a seed fixes every network bit for bit, independently of the order
//!   in which networks are built.
//! - `iron-core` never depends on this crate: geometry, IO and the reference renderer stay free
//!   of candle.

pub mod brdf;
pub mod calibration;
pub mod checkpoint;
pub mod config;
pub mod encodings;
pub mod engine;
pub mod fields;
pub mod fused;
mod host;
pub mod logging;
pub mod losses;
pub mod meshing;
pub mod mlp;
pub mod occupancy;
pub mod optim;
pub mod params;
pub mod pixel_sampler;
pub mod renderers;
pub mod rng;
pub mod samplers;
pub mod schedule;
pub mod stage1;
pub mod stage2;

pub use encodings::PositionalEncoding;
pub use fields::background::{
    BackgroundConfig, BackgroundNetwork, BackgroundOutput, BackgroundParams,
};
pub use fields::light::PointLight;
pub use fields::materials::{
    MaterialHeadConfig, RoughnessNetwork, SpecularAlbedoConfig, SpecularAlbedoNetwork,
};
pub use fields::radiance::{RadianceConfig, RadianceNetwork, SdfShading};
pub use fields::sdf::{SdfConfig, SdfNetwork};
pub use fields::variance::{VarianceConfig, VarianceNetwork};
pub use fields::{BoundSdf, Field, Sdf, SdfField, SdfOutput, SdfRequest};
pub use mlp::{
    Activation, Linear, Mlp, MlpBackend, MlpConfig, MlpInit, MlpOutput, MlpParams, MlpRequest,
    MlpTape, NnConfig, OutputCotangent, SkipStyle,
};
pub use params::{NamedVar, ParamCount, ParamKind, Parameters};
