//! A pure-Rust UV unwrapper: charts by region growing within a normal cone (a chart whose
//! projection folds, or that projects more than 1% of its area over 15° beyond the cone, is
//! grown again with a narrower cone; a chart with a large hole is split in two; `charts`),
//! orthographic projection of each chart onto the plane perpendicular to its mean normal and
//! rotation to the minimum-area bounding rectangle (`projection`), and bottom-left fill of
//! the charts' texel footprints into an occupancy bitmap of [0, 1]² with a gutter, so that
//! small charts also go into holes that other charts enclose, such as the windows of a frame's
//! faces (`packing`). `metrics` measures any atlas, iron's or another unwrapper's, with the
//! same definitions.
//!
//! Why not xatlas: the only Rust binding on crates.io (`xatlas-rs` 0.1.3) vendors a 2019
//! xatlas, builds it with `cc`, has had no release since and does not link on Linux as
//! published; that xatlas's charting time grows about quadratically with the mesh, which
//! limits it to small marching-cubes meshes, and it leaves some triangles unmapped, flipped or
//! collapsed. `iron bench unwrap` (built with `--features xatlas-compare`) compares the two on
//! the same meshes with the same metrics ([`atlas_metrics`]). This unwrapper has no C++ and its
//! guarantees are easy to state and test:
//! - **No flips**: every triangle of a chart has a normal within `max_chart_angle_deg` (< 90°)
//!   of the chart's seed normal, and the chart is projected along a direction `d` such that
//!   every non-degenerate triangle has `n · d > 0` (its mean normal, or the seed normal if the
//!   mean fails that test), so projected triangles keep their counter-clockwise orientation.
//! - **Bounded stretch**: an orthographic projection shrinks a triangle by `n · d` across one
//!   direction and not at all along the other, so the 2D→3D singular values are 1 and
//!   `1 / (n · d)`; at least 99% of every chart's area has `n · d ≥ cos(max_chart_angle_deg +
//!   15°)` (singular value ≤ 2.37 at the default 50°), and texel density is uniform across
//!   charts.
//! - **No overlaps between charts**: each chart's footprint (a superset of the texels its
//!   triangles touch), dilated by `gutter_texels` along rows, columns and diagonals, meets no
//!   texel of another chart's footprint nor the border. Overlaps *within* a chart are
//!   possible in principle (a chart that folds over itself in projection is grown again, down
//!   to a 4° cone); the tests rasterize the atlas and count them.
//!
//! UV convention: OBJ (u right, v up, origin at the bottom-left of the image), like
//! [`crate::render::MaterialTextures`].

mod charts;
mod metrics;
mod packing;
mod projection;

pub use metrics::{
    AtlasMetrics, atlas_metrics, atlas_stats, min_chart_gap_texels, packing_efficiency, uv_charts,
};

use crate::geometry::TriMesh;
use anyhow::{Result, ensure};
use charts::Charts;
use glam::DVec2;
use packing::Placement;

/// Options of [`unwrap`].
#[derive(Clone, Debug, PartialEq)]
pub struct UnwrapOptions {
    /// Texture width and height in texels the atlas is packed for (the gutter is in texels).
    pub texture_size: usize,
    /// Empty texels kept between charts and between charts and the border.
    pub gutter_texels: usize,
    /// Half-angle of the normal cone of a chart around its seed triangle's normal, degrees
    /// (below 90).
    pub max_chart_angle_deg: f64,
}

impl Default for UnwrapOptions {
    fn default() -> Self {
        Self {
            texture_size: 2048,
            gutter_texels: 6,
            max_chart_angle_deg: 50.0,
        }
    }
}

/// Quality figures of an atlas.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UnwrapStats {
    /// Number of charts.
    pub charts: usize,
    /// Σ UV triangle areas: the fraction of [0, 1]² covered by charts ("packing efficiency",
    /// used texel area over total).
    pub packing_efficiency: f64,
    /// Texels per world unit along the texture axes (uniform across charts).
    pub texels_per_unit: f64,
    /// Sander's L2 stretch over the mesh (1 for an isometry, relative to `texels_per_unit`).
    pub stretch_l2: f64,
    /// Largest 2D→3D singular value of any triangle, relative to `texels_per_unit` (≥ 1).
    pub stretch_max: f64,
    /// Triangles with a non-positive UV area while their 3D area is positive (0 when correct).
    pub flipped: usize,
}

/// A UV-unwrapped mesh.
#[derive(Clone, Debug)]
pub struct UvMesh {
    /// The mesh with vertices split along chart seams: per-vertex `uvs` (OBJ convention), and
    /// the normals and materials of the input copied to the split vertices.
    pub mesh: TriMesh,
    /// For every vertex of `mesh`, the input vertex it comes from.
    pub original_vertex: Vec<u32>,
    /// For every triangle, its chart.
    pub chart_of_triangle: Vec<u32>,
    /// Quality figures.
    pub stats: UnwrapStats,
}

/// UV-unwraps `mesh` (see the module docs). The mesh must be valid; triangles are kept in
/// order. Fails on an empty mesh.
pub fn unwrap(mesh: &TriMesh, options: &UnwrapOptions) -> Result<UvMesh> {
    check_inputs(mesh, options)?;
    let charts = charts::grow_charts(mesh, options.max_chart_angle_deg);
    let size = options.texture_size;
    let (scale, placed) = packing::pack(&charts.projected, size, options.gutter_texels)?;
    Ok(uv_mesh(mesh, charts, scale, &placed, size))
}

/// Fails on an invalid or empty mesh, a cone outside (0°, 90°) or a texture too small for the
/// gutter.
fn check_inputs(mesh: &TriMesh, options: &UnwrapOptions) -> Result<()> {
    mesh.validate()?;
    ensure!(mesh.num_triangles() > 0, "cannot unwrap an empty mesh");
    ensure!(
        options.max_chart_angle_deg > 0.0 && options.max_chart_angle_deg < 90.0,
        "max_chart_angle_deg must be in (0, 90)"
    );
    ensure!(
        options.texture_size > 4 * options.gutter_texels + 4,
        "texture of {} texels too small for a gutter of {}",
        options.texture_size,
        options.gutter_texels
    );
    Ok(())
}

/// The unwrapped mesh: `mesh`'s vertices split along the seams of `charts`, chart by chart,
/// with the UVs of the charts placed at `placed` at `scale` texels per world unit in a `size`²
/// texture, normals and materials copied, and the atlas's [`UnwrapStats`].
fn uv_mesh(
    mesh: &TriMesh,
    charts: Charts,
    scale: f64,
    placed: &[Placement],
    size: usize,
) -> UvMesh {
    let mut positions = Vec::new();
    let mut uvs = Vec::new();
    let mut original_vertex = Vec::new();
    let mut new_index = vec![0u32; mesh.num_vertices()];
    let mut new_tris = vec![[0u32; 3]; mesh.num_triangles()];
    for (c, chart) in charts.projected.iter().enumerate() {
        let pl = placed[c];
        let base = positions.len() as u32;
        let (q, _, _) = packing::chart_texels(chart, scale, pl.rot);
        for (i, (&v, t)) in chart.vertices.iter().zip(&q).enumerate() {
            let texel = DVec2::new(pl.x as f64, pl.y as f64) + *t;
            uvs.push(texel / size as f64);
            positions.push(mesh.positions[v as usize]);
            original_vertex.push(v);
            new_index[v as usize] = base + i as u32;
        }
        for &t in &charts.triangles[c] {
            new_tris[t as usize] = mesh.triangles[t as usize].map(|v| new_index[v as usize]);
        }
    }
    let pick = |a: &Option<Vec<_>>| {
        a.as_ref()
            .map(|a: &Vec<_>| original_vertex.iter().map(|&v| a[v as usize]).collect())
    };
    let out = TriMesh {
        positions,
        triangles: new_tris,
        normals: pick(&mesh.normals),
        uvs: Some(uvs),
        materials: mesh
            .materials
            .as_ref()
            .map(|a| original_vertex.iter().map(|&v| a[v as usize]).collect()),
    };
    let mut stats = atlas_stats(&out, scale / size as f64, charts.projected.len());
    stats.texels_per_unit = scale;
    UvMesh {
        mesh: out,
        original_vertex,
        chart_of_triangle: charts.chart_of,
        stats,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// Unwraps `mesh` for a `size`² texture with `gutter`, and checks what every atlas must
    /// have: no flipped triangle and at least the gutter between charts.
    fn unwrap_checked(mesh: &TriMesh, size: usize, gutter: usize) -> (UvMesh, AtlasMetrics) {
        let options = UnwrapOptions {
            texture_size: size,
            gutter_texels: gutter,
            ..Default::default()
        };
        let uv = unwrap(mesh, &options).unwrap();
        let m = atlas_metrics(&uv.mesh, size, 8);
        assert_eq!(m.flipped, 0);
        assert!(m.min_gap_texels.is_some_and(|g| g >= gutter), "{m:?}");
        (uv, m)
    }

    #[test]
    fn the_atlas_keeps_the_gutter_and_the_border_and_is_deterministic() {
        let mesh = crate::geometry::primitives::icosphere(1.0, 4);
        let (uv, _) = unwrap_checked(&mesh, 256, 3);
        let uvs = uv.mesh.uvs.as_ref().unwrap();
        let border = 3.0 / 256.0;
        assert!(
            uvs.iter()
                .all(|p| p.min_element() >= border && p.max_element() <= 1.0 - border),
            "a chart in the border gutter"
        );
        assert_eq!(unwrap_checked(&mesh, 256, 3).0.mesh.uvs, uv.mesh.uvs);
    }

    /// The frame scene at a low resolution: thin bars, sharp edges, windows.
    fn small_frame() -> TriMesh {
        use crate::synth::scenes::{Frame, SyntheticScene};
        let sdf = |p: &[DVec3]| anyhow::Ok(p.iter().map(|&q| Frame.sdf(q)).collect::<Vec<f64>>());
        let options = crate::export::ExtractOptions {
            samples_shortest: 32,
            ..Default::default()
        };
        crate::export::extract_mesh(&sdf, &options).unwrap().mesh
    }

    #[test]
    fn the_frame_packs_densely_without_flips_overlaps_or_stretched_charts() {
        let mesh = small_frame();
        let (_, m) = unwrap_checked(&mesh, 1024, 3);
        assert!(m.stretch_l2 < 1.02, "{m:?}");
        // xatlas-rs 0.1.3 packs this mesh to 0.42 at 2048² with a 3-texel gap.
        assert!(m.packing_efficiency > 0.45, "{m:?}");
    }
}
