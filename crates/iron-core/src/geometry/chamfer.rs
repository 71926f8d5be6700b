//! Chamfer L1 distance between two meshes, IRON's protocol.

use super::TriMesh;
use super::bvh::{MeshBvh, bvh_for};
use anyhow::{Result, bail};
use rayon::prelude::*;

/// Result of [`chamfer_l1`]; distances in world (normalized scene) units.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChamferReport {
    /// ½ (`a_to_b_mean` + `b_to_a_mean`).
    pub chamfer_l1: f64,
    /// Mean distance from the vertices of A to the surface of B.
    pub a_to_b_mean: f64,
    /// Mean distance from the vertices of B to the surface of A.
    pub b_to_a_mean: f64,
    /// Largest distance from a vertex of A to the surface of B.
    pub a_to_b_max: f64,
    /// Largest distance from a vertex of B to the surface of A.
    pub b_to_a_max: f64,
    /// Number of vertices of A (all of them, used by a triangle or not).
    pub a_vertices: usize,
    /// Number of vertices of B.
    pub b_vertices: usize,
}

/// Chamfer L1 as IRON evaluates it: every vertex of `a` to the closest point of the *surface*
/// of `b` (exact point-triangle distance, not vertex-to-vertex), every vertex of `b` to the
/// surface of `a`, and `chamfer_l1 = ½ (mean_a + mean_b)`. All vertices count, so a mesh with
/// unused vertices should be cleaned first ([`TriMesh::without_unused_vertices`]). Both meshes
/// need triangles. Runs in parallel (rayon).
pub fn chamfer_l1(a: &TriMesh, b: &TriMesh) -> Result<ChamferReport> {
    let bvh_a = bvh_for(a, "mesh A")?;
    let bvh_b = bvh_for(b, "mesh B")?;
    chamfer_l1_with(a, &bvh_a, b, &bvh_b)
}

/// [`chamfer_l1`] reusing BVHs already built on `a` and `b` (e.g. a reference mesh evaluated
/// against many outputs).
pub fn chamfer_l1_with(
    a: &TriMesh,
    bvh_a: &MeshBvh,
    b: &TriMesh,
    bvh_b: &MeshBvh,
) -> Result<ChamferReport> {
    if a.positions.is_empty() || b.positions.is_empty() {
        bail!(
            "Chamfer distance needs vertices on both meshes ({} and {})",
            a.positions.len(),
            b.positions.len()
        );
    }
    let (a_to_b_mean, a_to_b_max) = one_way(a, bvh_b);
    let (b_to_a_mean, b_to_a_max) = one_way(b, bvh_a);
    Ok(ChamferReport {
        chamfer_l1: 0.5 * (a_to_b_mean + b_to_a_mean),
        a_to_b_mean,
        b_to_a_mean,
        a_to_b_max,
        b_to_a_max,
        a_vertices: a.positions.len(),
        b_vertices: b.positions.len(),
    })
}

/// (mean, max) distance of the vertices of `from` to the surface in `to`.
fn one_way(from: &TriMesh, to: &MeshBvh) -> (f64, f64) {
    let (sum, max) = from
        .positions
        .par_iter()
        .map(|&p| {
            let d = to.closest_point(p).distance;
            (d, d)
        })
        .reduce(|| (0.0, 0.0), |x, y| (x.0 + y.0, x.1.max(y.1)));
    (sum / from.positions.len() as f64, max)
}
