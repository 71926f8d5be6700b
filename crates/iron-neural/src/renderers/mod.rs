//! Renderers: the NeuS volume renderer of stage 1 (docs/method.md §3).

pub mod edges;
pub mod neus;
pub mod surface;

pub use edges::{EdgeConfig, EdgePixel, EdgePoint, EdgeSamples, PixelWindow, sample_edges};
pub use neus::{
    NeusConfig, NeusFields, NeusOutput, NeusRenderer, RaySamples, ShadedSamples, transmittance,
};
pub use surface::{
    HitKind, IntersectConfig, SphereField, SurfaceField, SurfaceHits,
    differentiable_surface_points, intersect,
};
