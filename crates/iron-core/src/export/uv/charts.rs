//! Chart growing: triangles are grouped into charts by region growing across manifold edges
//! within a normal cone around the seed triangle's normal, largest seeds first. A chart whose
//! projection folds over itself, or that projects more than 1% of its area over 15° beyond the
//! cone, is grown again within its own triangles with a narrower cone (down to 4°); a chart
//! with a large hole (Euler characteristic ≤ 0 and a second boundary loop at least a quarter
//! as long as the longest) is split in two across its longer side, each half grown again.

use super::projection::{Chart, Scratch, project_chart};
use crate::geometry::TriMesh;
use glam::{DVec2, DVec3};
use std::collections::VecDeque;

/// The charts of a mesh, projected.
pub(super) struct Charts {
    /// For every triangle, its chart.
    pub(super) chart_of: Vec<u32>,
    /// For every chart, its triangles (indices into the mesh).
    pub(super) triangles: Vec<Vec<u32>>,
    /// For every chart, its projection ([`project_chart`]).
    pub(super) projected: Vec<Chart>,
}

/// Per-triangle geometry of the mesh being charted.
struct Faces {
    /// Face normals scaled by twice the triangle area.
    scaled: Vec<DVec3>,
    /// Unit face normals (zero for a triangle without area).
    normals: Vec<DVec3>,
    areas: Vec<f64>,
    mean_area: f64,
}

impl Faces {
    fn new(mesh: &TriMesh) -> Self {
        let nt = mesh.num_triangles();
        let scaled: Vec<DVec3> = (0..nt).map(|t| mesh.scaled_face_normal(t)).collect();
        let normals: Vec<DVec3> = scaled.iter().map(|n| n.normalize_or_zero()).collect();
        let areas: Vec<f64> = scaled.iter().map(|n| 0.5 * n.length()).collect();
        let mean_area = areas.iter().sum::<f64>() / nt as f64;
        Self {
            scaled,
            normals,
            areas,
            mean_area,
        }
    }

    /// Whether triangle `t` is too small to have a reliable normal (it joins any chart next to
    /// it and constrains no projection).
    fn degenerate(&self, t: usize) -> bool {
        self.areas[t] <= 1e-12 * self.mean_area || self.normals[t] == DVec3::ZERO
    }
}

/// Triangle adjacency across manifold edges (edges used by exactly two triangles); `u32::MAX`
/// where there is no such neighbour.
fn adjacency(mesh: &TriMesh) -> Vec<[u32; 3]> {
    let mut half: Vec<(u64, u32, u8)> = Vec::with_capacity(mesh.triangles.len() * 3);
    for (t, tri) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            if a != b {
                let key = ((a.min(b) as u64) << 32) | a.max(b) as u64;
                half.push((key, t as u32, k as u8));
            }
        }
    }
    half.sort_unstable();
    let mut adj = vec![[u32::MAX; 3]; mesh.triangles.len()];
    let mut i = 0;
    while i < half.len() {
        let mut j = i;
        while j < half.len() && half[j].0 == half[i].0 {
            j += 1;
        }
        if j - i == 2 {
            let (a, b) = (half[i], half[i + 1]);
            adj[a.1 as usize][a.2 as usize] = b.1;
            adj[b.1 as usize][b.2 as usize] = a.1;
        }
        i = j;
    }
    adj
}

/// The state of chart growing over the whole mesh.
struct Grower<'a> {
    mesh: &'a TriMesh,
    faces: Faces,
    adj: Vec<[u32; 3]>,
    /// Which work item a triangle belongs to (the `token` of its last one).
    region: Vec<u32>,
    /// Whether a triangle went into a chart of its current work item.
    grown: Vec<bool>,
    token: u32,
    queue: VecDeque<u32>,
    scratch: Scratch,
}

impl<'a> Grower<'a> {
    fn new(mesh: &'a TriMesh) -> Self {
        let nt = mesh.num_triangles();
        Self {
            mesh,
            faces: Faces::new(mesh),
            adj: adjacency(mesh),
            region: vec![0u32; nt],
            grown: vec![false; nt],
            token: 0,
            queue: VecDeque::new(),
            scratch: Scratch::new(mesh.num_vertices()),
        }
    }

    /// Starts a work item: `tris` become the region that the next charts grow in.
    fn begin_region(&mut self, tris: &[u32]) {
        self.token += 1;
        for &t in tris {
            self.region[t as usize] = self.token;
            self.grown[t as usize] = false;
        }
    }

    /// Grows a chart from `seed` breadth-first across manifold edges, within the current
    /// region, over triangles not grown yet whose normal is within the cone `cos_max` of the
    /// seed's (degenerate triangles always join; a degenerate seed stays alone).
    fn grow(&mut self, seed: u32, cos_max: f64) -> Vec<u32> {
        let faces = &self.faces;
        let axis = if faces.degenerate(seed as usize) {
            DVec3::ZERO
        } else {
            faces.normals[seed as usize]
        };
        let mut chart = vec![seed];
        self.grown[seed as usize] = true;
        self.queue.clear();
        self.queue.push_back(seed);
        while let Some(t) = self.queue.pop_front() {
            for &nb in &self.adj[t as usize] {
                if nb == u32::MAX
                    || self.region[nb as usize] != self.token
                    || self.grown[nb as usize]
                {
                    continue;
                }
                let ok = axis != DVec3::ZERO
                    && (faces.degenerate(nb as usize)
                        || faces.normals[nb as usize].dot(axis) >= cos_max);
                if ok {
                    self.grown[nb as usize] = true;
                    chart.push(nb);
                    self.queue.push_back(nb);
                }
            }
        }
        chart
    }

    /// [`project_chart`] of `chart`.
    fn project(&mut self, chart: &[u32]) -> Chart {
        let faces = &self.faces;
        let degenerate = |t: usize| faces.degenerate(t);
        project_chart(
            self.mesh,
            chart,
            &faces.scaled,
            &faces.normals,
            &degenerate,
            &mut self.scratch,
        )
    }

    /// Whether more than 1% of the chart's area faces away from its projection axis by more
    /// than `cos_bound`. A chart seeded on a bevel between two faces may take in both faces
    /// (each within the cone of the seed) and project one of them nearly edge-on.
    fn overstretched(&self, chart: &[u32], projected: &Chart, cos_bound: f64) -> bool {
        let faces = &self.faces;
        let over: f64 = chart
            .iter()
            .filter(|&&t| {
                !faces.degenerate(t as usize)
                    && faces.normals[t as usize].dot(projected.axis) < cos_bound
            })
            .map(|&t| faces.areas[t as usize])
            .sum();
        over > 0.01 * chart.iter().map(|&t| faces.areas[t as usize]).sum::<f64>()
    }

    /// Whether a chart grown with the cone half-angle `angle` (degrees) is to be grown again,
    /// within its own triangles, with a narrower cone: it projects too much of its area with
    /// a large stretch ([`Self::overstretched`]) or folds over itself ([`chart_folds`]).
    fn needs_narrower_cone(
        &self,
        chart: &[u32],
        projected: &Chart,
        angle: f64,
        cos_bound: f64,
    ) -> bool {
        angle > 4.0
            && chart.len() > 1
            && (self.overstretched(chart, projected, cos_bound)
                || chart_folds(self.mesh, chart, projected, &self.scratch))
    }

    /// Whether a chart is to be split for a large hole: a flat face of a frame around its
    /// window wastes the hole in the packing, while each half, grown again, nests. (Small
    /// holes, a triangle or two left to another chart, cost nothing.)
    fn has_hole_to_split(&self, chart: &[u32]) -> bool {
        chart.len() >= 8
            && euler_characteristic(self.mesh, chart) <= 0
            && has_large_hole(self.mesh, chart)
    }

    /// Splits a chart in two halves of equal triangle counts across the longer side of its
    /// projection, by triangle centroid (ties by index). Needs `scratch.local` from the
    /// projection of this chart.
    fn split_across_longer_side(&self, chart: Vec<u32>, projected: &Chart) -> [Vec<u32>; 2] {
        let axis = usize::from(projected.size.x < projected.size.y);
        let centroid = |t: u32| -> f64 {
            self.mesh.triangles[t as usize]
                .iter()
                .map(|&v| projected.coords[self.scratch.local[v as usize] as usize][axis])
                .sum::<f64>()
        };
        let mut sorted = chart;
        sorted.sort_by(|&a, &b| centroid(a).total_cmp(&centroid(b)).then(a.cmp(&b)));
        let second = sorted.split_off(sorted.len() / 2);
        [sorted, second]
    }
}

/// Grows the charts of `mesh` with a normal cone of half-angle `max_angle_deg` and projects
/// them (see the module docs). Work items (a set of triangles and a cone) are taken last in,
/// first out, starting from the whole mesh; a work item's seeds are its triangles, largest
/// first.
pub(super) fn grow_charts(mesh: &TriMesh, max_angle_deg: f64) -> Charts {
    let nt = mesh.num_triangles();
    let mut grower = Grower::new(mesh);
    let mut out = Charts {
        chart_of: vec![u32::MAX; nt],
        triangles: Vec::new(),
        projected: Vec::new(),
    };
    let cos_bound = (max_angle_deg + 15.0).min(89.0).to_radians().cos();
    let mut work: Vec<(Vec<u32>, f64)> = vec![((0..nt as u32).collect(), max_angle_deg)];
    while let Some((tris, angle)) = work.pop() {
        grower.begin_region(&tris);
        let cos_max = angle.to_radians().cos();
        let mut seeds = tris;
        let areas = &grower.faces.areas;
        seeds.sort_by(|&a, &b| areas[b as usize].total_cmp(&areas[a as usize]));
        for &seed in &seeds {
            if grower.grown[seed as usize] {
                continue;
            }
            let chart = grower.grow(seed, cos_max);
            let projected = grower.project(&chart);
            if grower.needs_narrower_cone(&chart, &projected, angle, cos_bound) {
                work.push((chart, angle * 0.6));
                continue;
            }
            if grower.has_hole_to_split(&chart) {
                let [first, second] = grower.split_across_longer_side(chart, &projected);
                work.push((first, angle));
                work.push((second, angle));
                continue;
            }
            let id = out.triangles.len() as u32;
            for &t in &chart {
                out.chart_of[t as usize] = id;
            }
            out.triangles.push(chart);
            out.projected.push(projected);
        }
    }
    out
}

/// Whether the boundary of a set of triangles has, besides its longest loop, a loop at least
/// a quarter as long (3D edge lengths): a hole worth splitting the chart for.
fn has_large_hole(mesh: &TriMesh, tris: &[u32]) -> bool {
    // Boundary half-edges: directed edges whose twin is not in the set.
    let mut directed: Vec<(u32, u32)> = tris
        .iter()
        .flat_map(|&t| {
            let tri = mesh.triangles[t as usize];
            (0..3).map(move |k| (tri[k], tri[(k + 1) % 3]))
        })
        .collect();
    directed.sort_unstable();
    let has = |e: (u32, u32)| directed.binary_search(&e).is_ok();
    let mut boundary: Vec<(u32, u32)> = directed
        .iter()
        .copied()
        .filter(|&(a, b)| !has((b, a)))
        .collect();
    boundary.sort_unstable();
    boundary.dedup();
    let mut used = vec![false; boundary.len()];
    let mut loops: Vec<f64> = Vec::new();
    for start in 0..boundary.len() {
        if used[start] {
            continue;
        }
        let mut length = 0.0;
        let mut i = start;
        loop {
            used[i] = true;
            let (a, b) = boundary[i];
            length += (mesh.positions[b as usize] - mesh.positions[a as usize]).length();
            // The next unused boundary edge leaving b (any, at a non-manifold vertex).
            let from = boundary.partition_point(|&(x, _)| x < b);
            match (from..boundary.len())
                .take_while(|&j| boundary[j].0 == b)
                .find(|&j| !used[j])
            {
                Some(j) => i = j,
                None => break,
            }
        }
        loops.push(length);
    }
    loops.sort_by(|a, b| b.total_cmp(a));
    loops.len() >= 2 && loops[1] >= 0.25 * loops[0]
}

/// V − E + F of a set of triangles (1 for a disk, 0 for a disk with one hole).
fn euler_characteristic(mesh: &TriMesh, tris: &[u32]) -> i64 {
    let mut vertices: Vec<u32> = Vec::with_capacity(tris.len() * 3);
    let mut edges: Vec<u64> = Vec::with_capacity(tris.len() * 3);
    for &t in tris {
        let tri = mesh.triangles[t as usize];
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            vertices.push(a);
            edges.push(((a.min(b) as u64) << 32) | a.max(b) as u64);
        }
    }
    vertices.sort_unstable();
    vertices.dedup();
    edges.sort_unstable();
    edges.dedup();
    vertices.len() as i64 - edges.len() as i64 + tris.len() as i64
}

/// Whether two 2D triangles (counter-clockwise) have intersecting interiors: no separating
/// axis among their edge normals, with a relative tolerance so that triangles sharing an edge
/// or a vertex do not count.
fn triangles_overlap(a: &[DVec2; 3], b: &[DVec2; 3]) -> bool {
    let scale = (a[1] - a[0])
        .length()
        .max((b[1] - b[0]).length())
        .max(1e-300);
    let eps = 1e-9 * scale * scale;
    for (t, other) in [(a, b), (b, a)] {
        for k in 0..3 {
            let (p, q) = (t[k], t[(k + 1) % 3]);
            let e = q - p;
            // Every vertex of `other` on the outer side (or on the edge line): separated.
            if other.iter().all(|&r| e.perp_dot(r - p) <= eps) {
                return false;
            }
        }
    }
    true
}

/// Whether a projected chart overlaps itself: triangles are bucketed in a uniform grid and
/// pairs in a bucket are tested with [`triangles_overlap`]. Needs `scratch.local` from
/// [`project_chart`] of this chart.
fn chart_folds(mesh: &TriMesh, tris: &[u32], chart: &Chart, scratch: &Scratch) -> bool {
    let corners: Vec<[DVec2; 3]> = tris
        .iter()
        .map(|&t| {
            mesh.triangles[t as usize].map(|v| chart.coords[scratch.local[v as usize] as usize])
        })
        .collect();
    let cells = (tris.len() as f64).sqrt().ceil().max(1.0) as usize;
    let cell = DVec2::new(
        chart.size.x.max(1e-300) / cells as f64,
        chart.size.y.max(1e-300) / cells as f64,
    );
    let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); cells * cells];
    let clampi = |x: f64| (x.max(0.0) as usize).min(cells - 1);
    for (i, c) in corners.iter().enumerate() {
        let lo = c[0].min(c[1]).min(c[2]);
        let hi = c[0].max(c[1]).max(c[2]);
        for y in clampi(lo.y / cell.y)..=clampi(hi.y / cell.y) {
            for x in clampi(lo.x / cell.x)..=clampi(hi.x / cell.x) {
                buckets[y * cells + x].push(i as u32);
            }
        }
    }
    for b in &buckets {
        for (k, &i) in b.iter().enumerate() {
            for &j in &b[k + 1..] {
                let (ci, cj) = (&corners[i as usize], &corners[j as usize]);
                let area = |c: &[DVec2; 3]| (c[1] - c[0]).perp_dot(c[2] - c[0]);
                if area(ci) <= 0.0 || area(cj) <= 0.0 {
                    continue; // degenerate triangles cover nothing
                }
                if triangles_overlap(ci, cj) {
                    return true;
                }
            }
        }
    }
    false
}
