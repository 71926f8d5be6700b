//! Renderers: the NeuS volume renderer of stage 1 (METHOD.md §3).

pub mod neus;

pub use neus::{NeusConfig, NeusFields, NeusOutput, NeusRenderer, RaySamples, transmittance};
