//! Neural fields, volume and surface renderers and the two IRON training stages (candle).
//!
//! Empty until the stage-1 issue: the foundation (`iron-core`) comes first, and `iron-core`
//! never depends on this crate or on candle.

pub mod checkpoint;
pub mod config;
pub mod logging;
pub mod optim;
pub mod pixel_sampler;
pub mod schedule;
