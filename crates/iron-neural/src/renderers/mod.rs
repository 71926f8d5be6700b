//! Renderers: the NeuS volume renderer of stage 1 (docs/method.md §3), and stage 2's
//! ray–surface intersection and edge-aware sampling (§4).

pub mod edges;
pub mod neus;
pub mod surface;

pub use edges::{EdgeConfig, EdgePixel, EdgePoint, EdgeSamples, PixelWindow, sample_edges};
pub use neus::{
    NeusConfig, NeusFields, NeusOutput, NeusRenderer, RaySamples, ShadedSamples, transmittance,
};
pub use surface::{
    HitKind, IntersectConfig, SphereField, SurfaceHits, differentiable_surface_points, intersect,
};
