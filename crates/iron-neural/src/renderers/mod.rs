//! Renderers: the NeuS volume renderer of stage 1 (docs/method.md §3), and stage 2's renderer
//! ([`patch`], §4) with its ray–surface intersection ([`surface`]) and edge-aware sampling
//! ([`edges`]).

pub mod edges;
pub mod neus;
pub mod patch;
pub mod surface;

pub use edges::{EdgeConfig, EdgePixel, EdgePoint, EdgeSamples, PixelWindow, sample_edges};
pub use neus::{
    NeusConfig, NeusFields, NeusOutput, NeusRenderer, RaySamples, ShadedSamples, transmittance,
};
pub use patch::{PatchOptions, PatchRender, SurfaceShader, SurfaceShading, render_patch};
pub use surface::{
    HitKind, IntersectConfig, SphereField, SurfaceHits, differentiable_surface_points, intersect,
};
