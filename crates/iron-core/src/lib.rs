//! Everything of IRON that needs no neural network: cameras and rays, IRON datasets, images,
//! the Mitsuba 0.6 rough-plastic BRDF with its transmittance tables, geometry (meshes, marching
//! cubes, BVH queries, Chamfer), metrics, the CPU reference renderer and the synthetic scenes.
//!
//! Conventions used throughout: world units are the normalized scene (object inside the unit
//! sphere), cameras follow OpenCV (x right, y down, z forward), pixel (i, j) has its centre at
//! (i + 0.5, j + 0.5), and images in memory are **linear** radiance unless a name says otherwise.

pub mod brdf;
pub mod camera;
pub mod dataset;
pub mod export;
pub mod geometry;
pub mod image;
pub mod limits;
pub mod metrics;
pub mod paths;
pub mod render;
pub mod rng;
pub mod samples;
pub mod synth;

pub use glam::{DMat3, DMat4, DVec2, DVec3};

/// Helpers for the test suites of this workspace.
#[doc(hidden)]
pub mod testing {
    use std::path::PathBuf;

    /// The folder of the crate under test: the one `cargo test` names at run time
    /// (`CARGO_MANIFEST_DIR` in the environment), else the one this crate was compiled in, so
    /// that a test binary reused from a build cache filled by another checkout still finds this
    /// checkout's files.
    pub fn crate_dir() -> PathBuf {
        std::env::var_os("CARGO_MANIFEST_DIR")
            .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
    }

    /// The repository's `reference/` folder (Mitsuba conformance data and its provenance, see
    /// its README), found from the crate folder: every crate sits at `crates/<name>/`.
    /// Panics with a clear message when it is missing: conformance tests never skip silently.
    pub fn reference_dir() -> PathBuf {
        let dir = crate_dir().join("../../reference");
        assert!(
            dir.join("README.md").is_file(),
            "reference data not found at {} (the repository's reference/ folder; is the checkout \
             complete?)",
            dir.display()
        );
        dir
    }
}
