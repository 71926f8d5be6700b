//! Figures of an atlas computed from a mesh with UVs alone, the same for iron's atlas and for
//! any other unwrapper's (`iron bench unwrap`): packing efficiency, charts found from shared
//! vertices, stretch, flips and the gap in texels between charts.

use super::UnwrapStats;
use crate::geometry::TriMesh;
use glam::DVec2;

/// Packing efficiency, stretch and flips of a mesh with UVs, for a nominal density of
/// `uv_per_unit` (UV units per world unit).
pub fn atlas_stats(mesh: &TriMesh, uv_per_unit: f64, charts: usize) -> UnwrapStats {
    let Some(uvs) = &mesh.uvs else {
        return UnwrapStats::default();
    };
    let (mut l2_acc, mut area_acc, mut worst) = (0.0, 0.0, 1.0f64);
    let mut flipped = 0;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = tri.map(|v| uvs[v as usize] / uv_per_unit);
        let a2 = 0.5 * (b - a).perp_dot(c - a);
        let [q1, q2, q3] = mesh.triangle_positions(t);
        let a3 = 0.5 * (q2 - q1).cross(q3 - q1).length();
        if a3 <= 0.0 {
            continue;
        }
        if a2 <= 0.0 {
            flipped += 1;
            continue;
        }
        // Sander et al.'s 2D→3D Jacobian columns.
        let ss = (q1 * (b.y - c.y) + q2 * (c.y - a.y) + q3 * (a.y - b.y)) / (2.0 * a2);
        let st = (q1 * (c.x - b.x) + q2 * (a.x - c.x) + q3 * (b.x - a.x)) / (2.0 * a2);
        let (p, q, r) = (ss.dot(ss), ss.dot(st), st.dot(st));
        let root = ((p - r).powi(2) + 4.0 * q * q).sqrt();
        let big = (0.5 * (p + r + root)).sqrt();
        worst = worst.max(big);
        l2_acc += a3 * 0.5 * (p + r);
        area_acc += a3;
    }
    UnwrapStats {
        charts,
        packing_efficiency: packing_efficiency(mesh),
        texels_per_unit: 0.0,
        stretch_l2: (l2_acc / area_acc.max(1e-300)).sqrt(),
        stretch_max: worst,
        flipped,
    }
}

/// Packing efficiency of a mesh with UVs: Σ |UV triangle area| over the unit square, i.e. the
/// fraction of [0, 1]² covered by charts when charts do not overlap (0 without UVs). The one
/// definition used for iron's atlas ([`UnwrapStats::packing_efficiency`]) and for any other
/// unwrapper it is compared with (`iron bench unwrap`). Absolute areas, so a chart that another
/// unwrapper mirrored counts like any other.
pub fn packing_efficiency(mesh: &TriMesh) -> f64 {
    let Some(uvs) = &mesh.uvs else {
        return 0.0;
    };
    mesh.triangles
        .iter()
        .map(|tri| {
            let [a, b, c] = tri.map(|v| uvs[v as usize]);
            0.5 * (b - a).perp_dot(c - a).abs()
        })
        .sum()
}

/// Charts of a mesh with UVs, found from the UVs alone: the connected components of triangles
/// that share a vertex (unwrappers split vertices along chart seams, so two charts share
/// none). Returns the number of charts and the chart of every triangle.
pub fn uv_charts(mesh: &TriMesh) -> (usize, Vec<u32>) {
    let n = mesh.num_vertices();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn find(parent: &mut [u32], mut v: u32) -> u32 {
        while parent[v as usize] != v {
            parent[v as usize] = parent[parent[v as usize] as usize];
            v = parent[v as usize];
        }
        v
    }
    for tri in &mesh.triangles {
        let r0 = find(&mut parent, tri[0]);
        for &v in &tri[1..] {
            let r = find(&mut parent, v);
            if r != r0 {
                let (lo, hi) = (r.min(r0), r.max(r0));
                parent[hi as usize] = lo;
            }
        }
    }
    let mut label = vec![u32::MAX; n];
    let mut count = 0u32;
    let chart_of = mesh
        .triangles
        .iter()
        .map(|tri| {
            let r = find(&mut parent, tri[0]) as usize;
            if label[r] == u32::MAX {
                label[r] = count;
                count += 1;
            }
            label[r]
        })
        .collect();
    (count as usize, chart_of)
}

/// Figures of an atlas computed from a mesh with UVs alone, so that two unwrappers can be
/// compared with the same definitions (`iron bench unwrap`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AtlasMetrics {
    /// Charts ([`uv_charts`]).
    pub charts: usize,
    /// [`packing_efficiency`].
    pub packing_efficiency: f64,
    /// Texel-area stretch of a triangle: its share of the UV area over its share of the 3D
    /// area (1 where texel density is the mesh's mean), taken as max(s, 1/s) so that shrinking
    /// and growing count alike; the largest over triangles with a positive 3D area (infinite
    /// if one has no UV area).
    pub area_stretch_max: f64,
    /// 3D-area-weighted mean of the same max(s, 1/s) (1 for uniform density).
    pub area_stretch_mean: f64,
    /// Sander's L2 stretch, normalized by the mesh's mean density (1 for an isometry up to
    /// scale; ≥ 1).
    pub stretch_l2: f64,
    /// Largest 2D→3D singular value of any triangle at the mean density.
    pub stretch_max: f64,
    /// Triangles whose orientation in UV differs from the majority of their chart (a fold or
    /// a flip; a mirrored chart counts as none), or whose UV area is zero while their 3D area
    /// is positive.
    pub flipped: usize,
    /// Smallest distance in texels between texels covered by different charts, minus one
    /// (the number of empty texels between them), checked up to a radius; `None` if no two
    /// charts come that close. See [`min_chart_gap_texels`].
    pub min_gap_texels: Option<usize>,
}

/// [`AtlasMetrics`] of `mesh`; the gap is measured on a `texture_size`² grid up to
/// `gap_radius` texels (0 skips it).
pub fn atlas_metrics(mesh: &TriMesh, texture_size: usize, gap_radius: usize) -> AtlasMetrics {
    let Some(uvs) = &mesh.uvs else {
        return AtlasMetrics::default();
    };
    let (charts, chart_of) = uv_charts(mesh);
    let nt = mesh.num_triangles();
    let mut a2s = vec![0.0; nt];
    let mut a3s = vec![0.0; nt];
    let mut orient = vec![0i64; charts];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = tri.map(|v| uvs[v as usize]);
        a2s[t] = 0.5 * (b - a).perp_dot(c - a);
        a3s[t] = 0.5 * mesh.scaled_face_normal(t).length();
        if a3s[t] > 0.0 {
            orient[chart_of[t] as usize] += if a2s[t] > 0.0 { 1 } else { -1 };
        }
    }
    let total2: f64 = a2s.iter().map(|a| a.abs()).sum();
    let total3: f64 = a3s.iter().sum();
    let density = (total2 / total3.max(1e-300)).sqrt(); // UV units per world unit
    let mut m = AtlasMetrics {
        charts,
        packing_efficiency: packing_efficiency(mesh),
        stretch_max: 1.0,
        area_stretch_max: 1.0,
        ..Default::default()
    };
    let (mut l2_acc, mut mean_acc, mut area_acc) = (0.0, 0.0, 0.0);
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let a3 = a3s[t];
        if a3 <= 0.0 {
            continue;
        }
        let sign = if orient[chart_of[t] as usize] >= 0 {
            1.0
        } else {
            -1.0
        };
        let a2 = a2s[t] * sign;
        area_acc += a3;
        if a2 <= 0.0 {
            m.flipped += 1;
            m.area_stretch_max = f64::INFINITY;
            continue;
        }
        let s = (a2 / total2) / (a3 / total3);
        let d = s.max(1.0 / s);
        m.area_stretch_max = m.area_stretch_max.max(d);
        mean_acc += a3 * d;
        // Sander et al.'s 2D→3D Jacobian, with UVs in world units at the mean density.
        let [a, b, c] = tri.map(|v| uvs[v as usize] / density);
        let a2w = a2 / (density * density) * sign;
        let [q1, q2, q3] = mesh.triangle_positions(t);
        let ss = (q1 * (b.y - c.y) + q2 * (c.y - a.y) + q3 * (a.y - b.y)) / (2.0 * a2w);
        let st = (q1 * (c.x - b.x) + q2 * (a.x - c.x) + q3 * (b.x - a.x)) / (2.0 * a2w);
        let (p, q, r) = (ss.dot(ss), ss.dot(st), st.dot(st));
        let root = ((p - r).powi(2) + 4.0 * q * q).sqrt();
        m.stretch_max = m.stretch_max.max((0.5 * (p + r + root)).sqrt());
        l2_acc += a3 * 0.5 * (p + r);
    }
    m.area_stretch_mean = mean_acc / area_acc.max(1e-300);
    m.stretch_l2 = (l2_acc / area_acc.max(1e-300)).sqrt();
    if gap_radius > 0 {
        m.min_gap_texels = min_chart_gap_texels(mesh, &chart_of, texture_size, gap_radius);
    }
    m
}

/// Rasterizes every triangle conservatively (every texel whose interior meets the triangle's) into
/// a `size`² grid labelled by chart, and returns the smallest number of empty texels between
/// texels of two different charts along a row, a column or a diagonal — the gutter the atlas
/// actually has — looking up to `radius` texels away; `None` if no two charts are that close.
/// Texels claimed by two charts (overlapping charts) give `Some(0)`.
pub fn min_chart_gap_texels(
    mesh: &TriMesh,
    chart_of: &[u32],
    size: usize,
    radius: usize,
) -> Option<usize> {
    let uvs = mesh.uvs.as_ref()?;
    const EMPTY: u32 = u32::MAX;
    let mut label = vec![EMPTY; size * size];
    let mut overlap = false;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let p = tri.map(|v| uvs[v as usize] * size as f64);
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
        if area == 0.0 {
            continue;
        }
        let sign = area.signum();
        let first = |l: f64| (l.floor().max(0.0) as usize).min(size - 1);
        let last =
            |l: f64, h: f64| ((h.ceil() - 1.0).max(l.floor()).max(0.0) as usize).min(size - 1);
        let eps = 1e-9 * area.abs().sqrt();
        for y in first(lo.y)..=last(lo.y, hi.y) {
            for x in first(lo.x)..=last(lo.x, hi.x) {
                // The open texel square (x, x+1)×(y, y+1) meets the triangle's interior unless
                // an edge line separates them (the bounding box gives the other axes).
                let touches = (0..3).all(|k| {
                    let (a, b) = (p[k], p[(k + 1) % 3]);
                    let e = b - a;
                    let corners = [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)];
                    corners.iter().any(|&(cx, cy)| {
                        let q = DVec2::new(x as f64 + cx, y as f64 + cy);
                        sign * e.perp_dot(q - a) > eps
                    })
                });
                if !touches {
                    continue;
                }
                let l = &mut label[y * size + x];
                if *l == EMPTY {
                    *l = chart_of[t];
                } else if *l != chart_of[t] {
                    overlap = true;
                }
            }
        }
    }
    if overlap {
        return Some(0);
    }
    let mut best: Option<usize> = None;
    let dirs: [(isize, isize); 4] = [(1, 0), (0, 1), (1, 1), (1, -1)];
    for y in 0..size {
        for x in 0..size {
            let l = label[y * size + x];
            if l == EMPTY {
                continue;
            }
            for &(dx, dy) in &dirs {
                // Walk from a texel of a chart across empty texels to the next covered one.
                let nx = x as isize + dx;
                let ny = y as isize + dy;
                if nx < 0 || ny < 0 || nx >= size as isize || ny >= size as isize {
                    continue;
                }
                let next = label[ny as usize * size + nx as usize];
                if next != EMPTY {
                    if next != l {
                        best = Some(0); // two charts touch
                    }
                    continue;
                }
                for k in 2..=radius + 1 {
                    let (qx, qy) = (x as isize + dx * k as isize, y as isize + dy * k as isize);
                    if qx < 0 || qy < 0 || qx >= size as isize || qy >= size as isize {
                        break;
                    }
                    let m = label[qy as usize * size + qx as usize];
                    if m == EMPTY {
                        continue;
                    }
                    if m != l {
                        best = Some(best.map_or(k - 1, |b| b.min(k - 1)));
                    }
                    break;
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// A square chart (two triangles) and a mirrored triangle chart, 3D positions = 2 × UV.
    fn two_chart_atlas() -> TriMesh {
        let uv = [
            (0.1, 0.1),
            (0.3, 0.1),
            (0.3, 0.3),
            (0.1, 0.3),
            (0.5, 0.5),
            (0.5, 0.9),
            (0.7, 0.5),
        ];
        TriMesh {
            positions: uv
                .iter()
                .map(|&(x, y)| DVec3::new(2.0 * x, 2.0 * y, 0.0))
                .collect(),
            triangles: vec![[0, 1, 2], [0, 2, 3], [4, 5, 6]],
            normals: None,
            uvs: Some(uv.iter().map(|&(x, y)| DVec2::new(x, y)).collect()),
            materials: None,
        }
    }

    #[test]
    fn packing_efficiency_and_metrics_of_a_hand_computed_atlas() {
        let mesh = two_chart_atlas();
        // 0.2 × 0.2 square + ½ · 0.2 · 0.4 triangle (clockwise in UV: counted by its area).
        assert!((packing_efficiency(&mesh) - 0.08).abs() < 1e-12);
        let (charts, chart_of) = uv_charts(&mesh);
        assert_eq!((charts, chart_of), (2, vec![0, 0, 1]));
        let m = atlas_metrics(&mesh, 10, 8);
        assert_eq!(m.charts, 2);
        assert!((m.packing_efficiency - 0.08).abs() < 1e-12);
        assert_eq!(m.flipped, 0, "a mirrored chart is not a flip");
        for v in [
            m.area_stretch_max,
            m.area_stretch_mean,
            m.stretch_l2,
            m.stretch_max,
        ] {
            assert!((v - 1.0).abs() < 1e-9, "{m:?}");
        }
        // On a 10² grid the square covers texels 1..=2, the triangle starts at texel (5, 5):
        // texels (3, 3) and (4, 4) lie between them on the diagonal.
        assert_eq!(m.min_gap_texels, Some(2));
        let (_, chart_of) = uv_charts(&mesh);
        assert_eq!(min_chart_gap_texels(&mesh, &chart_of, 10, 1), None);
        // Halving the triangle's UV area doubles the square's share: area stretch 4/3 and 2/3.
        let mut skew = mesh.clone();
        skew.uvs.as_mut().unwrap()[5] = DVec2::new(0.5, 0.7);
        let m = atlas_metrics(&skew, 10, 0);
        assert!((m.packing_efficiency - 0.06).abs() < 1e-12);
        assert!((m.area_stretch_max - 1.5).abs() < 1e-9, "{m:?}");
        // A triangle folded against its chart is a flip.
        let mut fold = mesh;
        fold.uvs.as_mut().unwrap()[3] = DVec2::new(0.35, 0.0);
        assert_eq!(atlas_metrics(&fold, 10, 0).flipped, 1);
    }
}
