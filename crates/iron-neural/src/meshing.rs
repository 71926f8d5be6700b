//! The SDF on a grid and its mesh: marching cubes at level 0 over [-1, 1]³, largest connected
//! component (docs/method.md §5), for the validation and final meshes of both stages.

use anyhow::{Result, ensure};
use iron_core::DVec3;
use iron_core::geometry::{Grid, TriMesh, largest_component, marching_cubes};

use crate::fields::SdfField;

/// The SDF sampled on `resolution` points per axis over [-1, 1]³, without gradient (one detached
/// snapshot of the parameters, forward passes in chunks of `chunk` points).
pub fn sdf_grid<S: SdfField>(sdf: &S, resolution: usize, chunk: usize) -> Result<Grid> {
    let n = resolution.max(2);
    let spacing = 2.0 / (n - 1) as f64;
    let total = n * n * n;
    let chunk = chunk.max(1);
    let frozen = sdf.params_detached()?;
    let mut values = Vec::with_capacity(total);
    let mut pts = Vec::with_capacity(chunk.min(total));
    let mut start = 0;
    while start < total {
        let end = (start + chunk).min(total);
        pts.clear();
        for idx in start..end {
            let (i, j, k) = (idx % n, (idx / n) % n, idx / (n * n));
            pts.push([
                (-1.0 + spacing * i as f64) as f32,
                (-1.0 + spacing * j as f64) as f32,
                (-1.0 + spacing * k as f64) as f32,
            ]);
        }
        values.extend(
            sdf.sdf_values(&frozen, &pts, chunk)?
                .into_iter()
                .map(f64::from),
        );
        start = end;
    }
    Grid::new(DVec3::splat(-1.0), DVec3::splat(spacing), [n; 3], values)
}

/// Marching cubes of the SDF at level 0 on a `resolution`³ grid over [-1, 1]³, largest
/// connected component. Fails, naming `when` (e.g. "stage-2 iteration 300"), when the SDF has
/// no zero crossing there.
pub fn extract_mesh<S: SdfField>(
    sdf: &S,
    resolution: usize,
    chunk: usize,
    when: &str,
) -> Result<TriMesh> {
    let mesh = largest_component(&marching_cubes(&sdf_grid(sdf, resolution, chunk)?, 0.0));
    ensure!(
        mesh.num_triangles() > 0,
        "the SDF has no zero crossing in [-1, 1]³ at {when} (resolution {resolution}): no \
         surface to extract"
    );
    Ok(mesh)
}
