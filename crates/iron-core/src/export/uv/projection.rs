//! Orthographic projection of a chart onto the plane perpendicular to its projection direction
//! (see the module docs of [`super`] for why that keeps triangles unflipped and stretch
//! bounded), and its rotation to the minimum-area bounding rectangle: plane basis, convex hull
//! and the rotation search over hull edge directions.

use crate::geometry::TriMesh;
use glam::{DVec2, DVec3};

/// Per-chart data before packing: its triangles, vertices and 2D coordinates (world units,
/// rotated so the bounding rectangle is minimal, starting at (0, 0)).
pub(super) struct Chart {
    /// The direction the chart is projected along.
    pub(super) axis: DVec3,
    pub(super) vertices: Vec<u32>,
    pub(super) coords: Vec<DVec2>,
    pub(super) size: DVec2,
    /// The chart's triangles in indices into `vertices`.
    pub(super) local_tris: Vec<[u32; 3]>,
}

impl Chart {
    /// Σ of the chart's 2D triangle areas (world units²).
    pub(super) fn area(&self) -> f64 {
        self.local_tris
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|v| self.coords[v as usize]);
                0.5 * (b - a).perp_dot(c - a).abs()
            })
            .sum()
    }
}

/// Per-vertex scratch arrays shared by the chart projections.
pub(super) struct Scratch {
    stamp: Vec<u32>,
    /// After [`project_chart`]: the chart-local index of every vertex of that chart.
    pub(super) local: Vec<u32>,
    generation: u32,
}

impl Scratch {
    /// Scratch arrays for a mesh of `vertices` vertices.
    pub(super) fn new(vertices: usize) -> Self {
        Self {
            stamp: vec![u32::MAX; vertices],
            local: vec![0u32; vertices],
            generation: 0,
        }
    }
}

/// An orthonormal basis `(u, v)` of the plane perpendicular to unit `d` with `u × v = d`.
fn plane_basis(d: DVec3) -> (DVec3, DVec3) {
    let helper = if d.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let u = helper.cross(d).normalize();
    (u, d.cross(u))
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, without repeated end point.
fn convex_hull(mut pts: Vec<DVec2>) -> Vec<DVec2> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let mut hull: Vec<DVec2> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &DVec2>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// The rotation angle (radians) that minimizes the bounding-rectangle area of `hull`, trying
/// every hull edge direction (the optimum is aligned with one of them).
fn best_rotation(hull: &[DVec2]) -> f64 {
    if hull.len() < 3 {
        return 0.0;
    }
    // Candidate angles: hull edge directions, deduplicated to at most 256 by quantization.
    let mut angles: Vec<f64> = (0..hull.len())
        .map(|i| {
            let e = hull[(i + 1) % hull.len()] - hull[i];
            e.y.atan2(e.x).rem_euclid(std::f64::consts::FRAC_PI_2)
        })
        .collect();
    if angles.len() > 256 {
        let q = std::f64::consts::FRAC_PI_2 / 256.0;
        angles = (0..256).map(|i| i as f64 * q).collect();
    }
    let mut best = (f64::INFINITY, 0.0);
    for a in angles {
        let (s, c) = (-a).sin_cos();
        let (mut lo, mut hi) = (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY));
        for p in hull {
            let r = DVec2::new(c * p.x - s * p.y, s * p.x + c * p.y);
            lo = lo.min(r);
            hi = hi.max(r);
        }
        let area = (hi - lo).x * (hi - lo).y;
        if area < best.0 {
            best = (area, a);
        }
    }
    best.1
}

/// The direction chart `tris` is projected along: the mean of the triangles' scaled normals if
/// every non-degenerate triangle faces it (`n · d > 0`), else the first triangle's (seed)
/// normal, else +z.
fn projection_axis(
    tris: &[u32],
    scaled: &[DVec3],
    normals: &[DVec3],
    degenerate: &dyn Fn(usize) -> bool,
) -> DVec3 {
    let mean = tris
        .iter()
        .fold(DVec3::ZERO, |s, &t| s + scaled[t as usize])
        .normalize_or_zero();
    let valid = |d: DVec3| {
        d != DVec3::ZERO
            && tris
                .iter()
                .all(|&t| degenerate(t as usize) || normals[t as usize].dot(d) > 1e-6)
    };
    if valid(mean) {
        mean
    } else {
        let s = normals[tris[0] as usize];
        if s == DVec3::ZERO { DVec3::Z } else { s }
    }
}

/// The vertices of `tris` in order of first use; sets `scratch.local[v]` to the index of `v`
/// among them.
fn chart_vertices(mesh: &TriMesh, tris: &[u32], scratch: &mut Scratch) -> Vec<u32> {
    scratch.generation = scratch.generation.wrapping_add(1);
    if scratch.generation == u32::MAX {
        scratch.stamp.fill(u32::MAX);
        scratch.generation = 0;
    }
    let g = scratch.generation;
    let mut vertices = Vec::new();
    for &t in tris {
        for &v in &mesh.triangles[t as usize] {
            if scratch.stamp[v as usize] != g {
                scratch.stamp[v as usize] = g;
                scratch.local[v as usize] = vertices.len() as u32;
                vertices.push(v);
            }
        }
    }
    vertices
}

/// Projects one chart orthographically (see the module docs of [`super`]) and rotates it to its
/// minimum-area bounding rectangle. Leaves `scratch.local[v]` = the chart-local index of `v`.
pub(super) fn project_chart(
    mesh: &TriMesh,
    tris: &[u32],
    scaled: &[DVec3],
    normals: &[DVec3],
    degenerate: &dyn Fn(usize) -> bool,
    scratch: &mut Scratch,
) -> Chart {
    let d = projection_axis(tris, scaled, normals, degenerate);
    let (bu, bv) = plane_basis(d);
    let vertices = chart_vertices(mesh, tris, scratch);
    let mut coords: Vec<DVec2> = vertices
        .iter()
        .map(|&v| {
            let p = mesh.positions[v as usize];
            DVec2::new(p.dot(bu), p.dot(bv))
        })
        .collect();
    let angle = best_rotation(&convex_hull(coords.clone()));
    let (s, co) = (-angle).sin_cos();
    let mut lo = DVec2::splat(f64::INFINITY);
    let mut hi = DVec2::splat(f64::NEG_INFINITY);
    for p in &mut coords {
        *p = DVec2::new(co * p.x - s * p.y, s * p.x + co * p.y);
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    for p in &mut coords {
        *p -= lo;
    }
    let local_tris = tris
        .iter()
        .map(|&t| mesh.triangles[t as usize].map(|v| scratch.local[v as usize]))
        .collect();
    Chart {
        axis: d,
        vertices,
        coords,
        size: hi - lo,
        local_tris,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_and_rotation_of_a_tilted_rectangle() {
        let (s, c) = 0.3f64.sin_cos();
        let pts: Vec<DVec2> = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0), (1.0, 0.5)]
            .iter()
            .map(|&(x, y)| DVec2::new(c * x - s * y, s * x + c * y))
            .collect();
        let hull = convex_hull(pts);
        assert_eq!(hull.len(), 4);
        let a = best_rotation(&hull);
        assert!((a - 0.3).abs() < 1e-9 || (a - 0.3 - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
