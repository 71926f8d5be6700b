//! A pure-Rust UV unwrapper: charts by region growing within a normal cone (a chart whose
//! projection folds, or that projects more than 1% of its area over 15° beyond the cone, is
//! grown again with a narrower cone; a chart with a large hole is split in two), orthographic
//! projection of each chart onto the plane perpendicular to its mean normal, rotation to the
//! minimum-area bounding rectangle, and bottom-left fill of the charts' texel footprints into an
//! occupancy bitmap of [0, 1]² with a gutter ([`Packer::Raster`]: small charts go into the
//! windows of a frame's faces, which a skyline closes over; the earlier packers, column
//! profiles against a skyline and bounding rectangles, are [`Packer::Profiles`] and
//! [`Packer::Rectangles`]).
//!
//! Why not xatlas: the only Rust binding on crates.io (`xatlas-rs` 0.1.3) vendors a 2019
//! xatlas, builds it with `cc`, has seen no release since and does not link on Linux as
//! published. `iron bench unwrap` (built with `--features xatlas-compare`) compares the two on
//! the same meshes with the same metrics ([`atlas_metrics`]); that 2019 xatlas handles
//! marching-cubes meshes of the built-in scenes up to about 15k vertices (its charting time
//! grows about quadratically, it crashed on blob at 48 samples, and it leaves some triangles
//! unmapped, flipped or collapsed). Packing (Σ UV area) at 2048², iron with a 6-texel gutter,
//! xatlas with `padding` 3 (gap 3 to 7 texels, the `gap` column of the bench) unless noted:
//!
//! | mesh | iron | iron, gutter 3 | xatlas (gap) | iron / xatlas L2 stretch |
//! |---|---|---|---|---|
//! | sphere@48 | 0.583 | | 0.553 (7) | 1.021 / 1.018 |
//! | blob@32 | 0.623 | | 0.519 (7) | 1.017 / 1.018 |
//! | blob@40 | 0.598 | | 0.595 (6) | 1.018 / 1.452 |
//! | frame@32 | 0.564 | 0.593 | 0.422 (3); 0.408 (7, padding 6) | 1.010 / 1.219 |
//! | frame@48 | 0.544 | 0.544 | 0.500 (3) | 1.005 / 1.012 |
//!
//! (Before the raster packer and the stretch check, iron packed the frame to 0.37 and kept a
//! chart of L2 stretch 4 on frame@48: the slab's bottom seeded on its bevel with the slab's
//! sides projected edge-on.) This unwrapper has no C++ and its guarantees are easy to state and
//! test:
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

use crate::geometry::TriMesh;
use anyhow::{Result, ensure};
use glam::{DVec2, DVec3};
use std::collections::VecDeque;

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
    /// How charts are packed.
    pub packer: Packer,
}

/// Chart packers of [`unwrap`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Packer {
    /// Each chart's minimum-area bounding rectangle, skyline-packed (the first packer).
    Rectangles,
    /// Each chart's column profile (the rows its triangles touch in every texel column),
    /// packed against a skyline of the tops of the charts below in four rotations, so that
    /// ragged charts nest into each other (see `profile_pack`).
    Profiles,
    /// Each chart's texel footprint (the texels its triangles may touch, row by row), placed
    /// bottom-left first against an occupancy bitmap of the charts placed so far in four
    /// rotations, so that small charts also fill the holes that the skyline of
    /// [`Packer::Profiles`] closes over (the windows of a frame's faces; see `raster_pack`).
    #[default]
    Raster,
}

impl Default for UnwrapOptions {
    fn default() -> Self {
        Self {
            texture_size: 2048,
            gutter_texels: 6,
            max_chart_angle_deg: 50.0,
            packer: Packer::default(),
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

/// A chart's rectangle in texels and where the packer put it.
#[derive(Clone, Copy, Debug)]
struct Placement {
    x: usize,
    y: usize,
    rotated: bool,
}

/// Bottom-left skyline packing of `rects` (width, height in texels, gutter included) into a
/// `bin`×`bin` square, largest first, trying both orientations. `None` if they do not fit.
fn skyline_pack(rects: &[(usize, usize)], bin: usize) -> Option<Vec<Placement>> {
    let mut order: Vec<usize> = (0..rects.len()).collect();
    order
        .sort_by_key(|&i| std::cmp::Reverse((rects[i].0.max(rects[i].1), rects[i].0 * rects[i].1)));
    // Skyline segments (x, y, width), left to right, covering [0, bin).
    let mut sky: Vec<(usize, usize, usize)> = vec![(0, 0, bin)];
    let mut out = vec![
        Placement {
            x: 0,
            y: 0,
            rotated: false
        };
        rects.len()
    ];
    for &r in &order {
        let mut best: Option<(usize, usize, usize, usize, bool, usize)> = None; // (top, x, y, seg, rot, w)
        for rot in [false, true] {
            let (w, h) = if rot {
                (rects[r].1, rects[r].0)
            } else {
                rects[r]
            };
            if w > bin || h > bin {
                continue;
            }
            for s in 0..sky.len() {
                let x = sky[s].0;
                if x + w > bin {
                    break;
                }
                let mut y = 0;
                let mut covered = 0;
                let mut k = s;
                while covered < w {
                    y = y.max(sky[k].1);
                    covered = sky[k].0 + sky[k].2 - x;
                    k += 1;
                }
                if y + h > bin {
                    continue;
                }
                let cand = (y + h, x, y, s, rot, w);
                if best.is_none_or(|b| (cand.0, cand.1) < (b.0, b.1)) {
                    best = Some(cand);
                }
            }
        }
        let (top, x, y, _, rot, w) = best?;
        out[r] = Placement { x, y, rotated: rot };
        // Insert the new segment [x, x + w) at height `top`, cutting the ones below it.
        let mut next = Vec::with_capacity(sky.len() + 2);
        let end = x + w;
        let mut inserted = false;
        for &(sx, sy, sw) in &sky {
            let se = sx + sw;
            if se <= x || sx >= end {
                if sx >= end && !inserted {
                    next.push((x, top, w));
                    inserted = true;
                }
                next.push((sx, sy, sw));
                continue;
            }
            if sx < x {
                next.push((sx, sy, x - sx));
            }
            if !inserted {
                next.push((x, top, w));
                inserted = true;
            }
            if se > end {
                next.push((end, sy, se - end));
            }
        }
        if !inserted {
            next.push((x, top, w));
        }
        // Merge neighbours of equal height.
        sky.clear();
        for seg in next {
            match sky.last_mut() {
                Some(last) if last.1 == seg.1 && last.0 + last.2 == seg.0 => last.2 += seg.2,
                _ => sky.push(seg),
            }
        }
    }
    Some(out)
}

/// Per-chart data before packing: its triangles, vertices and 2D coordinates (world units,
/// rotated so the bounding rectangle is minimal, starting at (0, 0)).
struct Chart {
    /// The direction the chart is projected along.
    axis: DVec3,
    vertices: Vec<u32>,
    coords: Vec<DVec2>,
    size: DVec2,
    /// The chart's triangles in indices into `vertices`.
    local_tris: Vec<[u32; 3]>,
}

/// Σ of a chart's 2D triangle areas (world units²).
fn chart_area(chart: &Chart) -> f64 {
    chart
        .local_tris
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|v| chart.coords[v as usize]);
            0.5 * (b - a).perp_dot(c - a).abs()
        })
        .sum()
}

/// Per-vertex scratch arrays shared by the chart projections.
struct Scratch {
    stamp: Vec<u32>,
    local: Vec<u32>,
    generation: u32,
}

/// Projects one chart orthographically (see the module docs) and rotates it to its
/// minimum-area bounding rectangle. Leaves `scratch.local[v]` = the chart-local index of `v`.
fn project_chart(
    mesh: &TriMesh,
    tris: &[u32],
    scaled: &[DVec3],
    normals: &[DVec3],
    degenerate: &dyn Fn(usize) -> bool,
    scratch: &mut Scratch,
) -> Chart {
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
    let d = if valid(mean) {
        mean
    } else {
        let s = normals[tris[0] as usize];
        if s == DVec3::ZERO { DVec3::Z } else { s }
    };
    let (bu, bv) = plane_basis(d);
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

/// UV-unwraps `mesh` (see the module docs). The mesh must be valid; triangles are kept in
/// order. Fails on an empty mesh.
pub fn unwrap(mesh: &TriMesh, options: &UnwrapOptions) -> Result<UvMesh> {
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
    let nt = mesh.num_triangles();
    let scaled: Vec<DVec3> = (0..nt).map(|t| mesh.scaled_face_normal(t)).collect();
    let normals: Vec<DVec3> = scaled.iter().map(|n| n.normalize_or_zero()).collect();
    let areas: Vec<f64> = scaled.iter().map(|n| 0.5 * n.length()).collect();
    let mean_area = areas.iter().sum::<f64>() / nt as f64;
    let degenerate = |t: usize| areas[t] <= 1e-12 * mean_area || normals[t] == DVec3::ZERO;
    let adj = adjacency(mesh);

    // 1. Region growing, then 2. projection; a chart whose projection folds over itself is
    // grown again, within its own triangles, with a narrower cone.
    let mut chart_of = vec![u32::MAX; nt];
    let mut charts_tris: Vec<Vec<u32>> = Vec::new();
    let mut charts: Vec<Chart> = Vec::new();
    let mut region = vec![0u32; nt]; // which work item a triangle belongs to
    let mut scratch = Scratch {
        stamp: vec![u32::MAX; mesh.num_vertices()],
        local: vec![0u32; mesh.num_vertices()],
        generation: 0,
    };
    let mut work: Vec<(Vec<u32>, f64)> =
        vec![((0..nt as u32).collect(), options.max_chart_angle_deg)];
    let mut token = 0u32;
    let mut grown = vec![false; nt];
    while let Some((tris, angle)) = work.pop() {
        token += 1;
        for &t in &tris {
            region[t as usize] = token;
            grown[t as usize] = false;
        }
        let cos_max = angle.to_radians().cos();
        let cos_bound = (options.max_chart_angle_deg + 15.0)
            .min(89.0)
            .to_radians()
            .cos();
        let mut seeds = tris.clone();
        seeds.sort_by(|&a, &b| areas[b as usize].total_cmp(&areas[a as usize]));
        let mut queue = VecDeque::new();
        for &seed in &seeds {
            if grown[seed as usize] {
                continue;
            }
            let axis = if degenerate(seed as usize) {
                DVec3::ZERO
            } else {
                normals[seed as usize]
            };
            let mut chart = vec![seed];
            grown[seed as usize] = true;
            queue.clear();
            queue.push_back(seed);
            while let Some(t) = queue.pop_front() {
                for &nb in &adj[t as usize] {
                    if nb == u32::MAX || region[nb as usize] != token || grown[nb as usize] {
                        continue;
                    }
                    let ok = axis != DVec3::ZERO
                        && (degenerate(nb as usize) || normals[nb as usize].dot(axis) >= cos_max);
                    if ok {
                        grown[nb as usize] = true;
                        chart.push(nb);
                        queue.push_back(nb);
                    }
                }
            }
            let projected =
                project_chart(mesh, &chart, &scaled, &normals, &degenerate, &mut scratch);
            // A chart seeded on a bevel between two faces may take in both faces (each within
            // the cone of the seed) and project one of them nearly edge-on: regrown too when
            // more than 1% of its area lies over 15° outside the cone around its axis.
            let overstretched = || {
                let over: f64 = chart
                    .iter()
                    .filter(|&&t| {
                        !degenerate(t as usize)
                            && normals[t as usize].dot(projected.axis) < cos_bound
                    })
                    .map(|&t| areas[t as usize])
                    .sum();
                over > 0.01 * chart.iter().map(|&t| areas[t as usize]).sum::<f64>()
            };
            if angle > 4.0
                && chart.len() > 1
                && (overstretched() || chart_folds(mesh, &chart, &projected, &scratch))
            {
                work.push((chart, angle * 0.6));
                continue;
            }
            // A chart with a large hole (a flat face of a frame around its window) wastes the
            // hole in the packing: split it across its longer side; each half, grown again,
            // nests. (Small holes, a triangle or two left to another chart, cost nothing.)
            if chart.len() >= 8
                && euler_characteristic(mesh, &chart) <= 0
                && has_large_hole(mesh, &chart)
            {
                let axis = if projected.size.x >= projected.size.y {
                    0
                } else {
                    1
                };
                let centroid = |t: u32| -> f64 {
                    mesh.triangles[t as usize]
                        .iter()
                        .map(|&v| projected.coords[scratch.local[v as usize] as usize][axis])
                        .sum::<f64>()
                };
                let mut sorted = chart;
                sorted.sort_by(|&a, &b| centroid(a).total_cmp(&centroid(b)).then(a.cmp(&b)));
                let second = sorted.split_off(sorted.len() / 2);
                work.push((sorted, angle));
                work.push((second, angle));
                continue;
            }
            let id = charts_tris.len() as u32;
            for &t in &chart {
                chart_of[t as usize] = id;
            }
            charts_tris.push(chart);
            charts.push(projected);
        }
    }

    // 3. Packing: the largest texel density for which every chart (plus gutter) fits, found by
    // halving until one packing succeeds, then bisection.
    let g = options.gutter_texels;
    let size = options.texture_size;
    // The search starts where the charts' bounding rectangles (for the rectangle packer) or
    // the charts themselves would cover the whole texture: no packing succeeds above.
    let total_area: f64 = match options.packer {
        Packer::Rectangles => charts.iter().map(|c| c.size.x * c.size.y).sum(),
        Packer::Profiles | Packer::Raster => charts.iter().map(chart_area).sum(),
    };
    let start = size as f64 / total_area.sqrt().max(1e-300);
    let placement = match options.packer {
        Packer::Rectangles => {
            let bin = size - g;
            let rects_at = |scale: f64| -> Vec<(usize, usize)> {
                charts
                    .iter()
                    .map(|c| {
                        (
                            (c.size.x * scale).ceil() as usize + 1 + g,
                            (c.size.y * scale).ceil() as usize + 1 + g,
                        )
                    })
                    .collect()
            };
            let (scale, placed) = search_scale(start, 24, |s| skyline_pack(&rects_at(s), bin))
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "{} charts do not fit a {size}² texture with a gutter of {g} texels",
                        charts.len()
                    )
                })?;
            let placed = placed
                .iter()
                .map(|pl| ProfilePlacement {
                    x: pl.x + g,
                    y: pl.y + g,
                    rot: if pl.rotated { 1 } else { 0 },
                })
                .collect();
            (scale, placed)
        }
        Packer::Raster => search_scale(start, 10, |s| raster_pack(&charts, s, size, g))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "{} charts do not fit a {size}² texture with a gutter of {g} texels",
                    charts.len()
                )
            })?,
        // 10 bisections: the scale within 0.1% of the largest that packs.
        Packer::Profiles => search_scale(start, 10, |s| profile_pack(&charts, s, size, g))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "{} charts do not fit a {size}² texture with a gutter of {g} texels",
                    charts.len()
                )
            })?,
    };
    let (scale, placed) = placement;

    // 4. Split vertices and write UVs.
    let mut positions = Vec::new();
    let mut uvs = Vec::new();
    let mut original_vertex = Vec::new();
    let mut new_index = vec![0u32; mesh.num_vertices()];
    let mut new_tris = vec![[0u32; 3]; nt];
    for (c, chart) in charts.iter().enumerate() {
        let pl = placed[c];
        let base = positions.len() as u32;
        let (q, _, _) = chart_texels(chart, scale, pl.rot);
        for (i, (&v, t)) in chart.vertices.iter().zip(&q).enumerate() {
            let texel = DVec2::new(pl.x as f64, pl.y as f64) + *t;
            uvs.push(texel / size as f64);
            positions.push(mesh.positions[v as usize]);
            original_vertex.push(v);
            new_index[v as usize] = base + i as u32;
        }
        for &t in &charts_tris[c] {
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
    let mut stats = atlas_stats(&out, scale / size as f64, charts.len());
    stats.texels_per_unit = scale;
    Ok(UvMesh {
        mesh: out,
        original_vertex,
        chart_of_triangle: chart_of,
        stats,
    })
}

/// A chart's footprint in texels at one scale and rotation: for each of its texel columns, the
/// rows `[bottom, top)` its triangles may touch (conservatively: their bounding boxes);
/// `bottom > top` for a column nothing touches.
#[derive(Debug)]
struct Profile {
    bottom: Vec<i32>,
    top: Vec<i32>,
    max_top: i32,
}

/// Texel coordinates of a chart's vertices at `scale`, in the rotation `rot` (quarter turns
/// counter-clockwise) of its `w`×`h` texel box, and that box's size in the rotation.
fn chart_texels(chart: &Chart, scale: f64, rot: u8) -> (Vec<DVec2>, usize, usize) {
    let w = (chart.size.x * scale).ceil() + 1.0;
    let h = (chart.size.y * scale).ceil() + 1.0;
    let q: Vec<DVec2> = chart
        .coords
        .iter()
        .map(|p| {
            let t = *p * scale + DVec2::splat(0.5);
            match rot {
                0 => t,
                1 => DVec2::new(h - t.y, t.x),
                2 => DVec2::new(w - t.x, h - t.y),
                _ => DVec2::new(t.y, w - t.x),
            }
        })
        .collect();
    let (w, h) = (w as usize, h as usize);
    if rot.is_multiple_of(2) {
        (q, w, h)
    } else {
        (q, h, w)
    }
}

/// [`Profile`] of a chart from its texel coordinates (see [`chart_texels`]).
fn chart_profile(chart: &Chart, q: &[DVec2], w: usize, h: usize) -> Profile {
    let mut bottom = vec![i32::MAX; w];
    let mut top = vec![i32::MIN; w];
    for tri in &chart.local_tris {
        let [a, b, c] = tri.map(|v| q[v as usize]);
        let lo = a.min(b).min(c);
        let hi = a.max(b).max(c);
        let x0 = (lo.x.floor().max(0.0) as usize).min(w - 1);
        let x1 = ((hi.x.ceil() - 1.0).max(lo.x.floor()).max(0.0) as usize).min(w - 1);
        let y0 = (lo.y.floor().max(0.0) as i32).min(h as i32 - 1);
        let y1 = (hi.y.ceil() as i32).clamp(y0 + 1, h as i32);
        for x in x0..=x1 {
            bottom[x] = bottom[x].min(y0);
            top[x] = top[x].max(y1);
        }
    }
    let max_top = top.iter().copied().max().unwrap_or(0).max(0);
    Profile {
        bottom,
        top,
        max_top,
    }
}

/// A column of the dilated profile that constrains nothing: far below any skyline value once
/// subtracted (skyline values are below 2²⁰ texels), without overflow.
const NO_CONSTRAINT: i32 = 1 << 28;

/// Where [`profile_pack`] put a chart: its box's bottom-left texel and its rotation.
#[derive(Clone, Copy, Debug)]
struct ProfilePlacement {
    x: usize,
    y: usize,
    rot: u8,
}

/// The order the footprint packers place charts in: longest side first, then largest
/// rectangle, then index (deterministic).
fn packing_order(charts: &[Chart], scale: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..charts.len()).collect();
    let key = |c: &Chart| {
        let (w, h) = (c.size.x * scale, c.size.y * scale);
        (w.max(h), w * h)
    };
    order.sort_by(|&a, &b| {
        let (ka, kb) = (key(&charts[a]), key(&charts[b]));
        kb.0.total_cmp(&ka.0)
            .then(kb.1.total_cmp(&ka.1))
            .then(a.cmp(&b))
    });
    order
}

/// Packs chart footprints into a `size`² texture, largest first, each at the position and
/// quarter-turn rotation where its top ends lowest (then leftmost), against a skyline of the
/// tops of the charts placed so far: a chart's ragged bottom nests into the ragged tops below
/// it, which rectangles cannot do. At least `gutter` empty texels separate two footprints
/// (along rows, columns and diagonals) and a footprint from the border. `None` if they do not
/// all fit. Deterministic.
fn profile_pack(
    charts: &[Chart],
    scale: f64,
    size: usize,
    gutter: usize,
) -> Option<Vec<ProfilePlacement>> {
    let g = gutter as i32;
    let order = packing_order(charts, scale);
    let mut sky = vec![0i32; size]; // top of the footprints placed in each column
    let mut out = vec![ProfilePlacement { x: 0, y: 0, rot: 0 }; charts.len()];
    let mut dil: Vec<i32> = Vec::new();
    for &ci in &order {
        let chart = &charts[ci];
        let mut best: Option<(i32, i32, usize, u8)> = None; // (top, y, x, rot)
        for rot in 0..4u8 {
            let (q, w, h) = chart_texels(chart, scale, rot);
            if w + 2 * gutter > size || h + 2 * gutter > size {
                continue;
            }
            let p = chart_profile(chart, &q, w, h);
            // Dilated bottom over columns -g..w+g of the box: the lowest row a texel of the
            // skyline may reach in that column, relative to the box's bottom.
            let dw = w + 2 * gutter;
            dil.clear();
            dil.resize(dw, NO_CONSTRAINT);
            for c in 0..w {
                if p.bottom[c] <= p.top[c] {
                    let v = p.bottom[c] - g;
                    for d in &mut dil[c..=c + 2 * gutter] {
                        *d = (*d).min(v);
                    }
                }
            }
            let limit = size as i32 - g; // tops must stay at or below this row
            for x in gutter..=size - gutter - w {
                // Lowest y such that y + dil[k] >= sky[x - g + k] for every column k, in
                // chunks (that the compiler vectorizes) with a check against the best so far.
                let window = &sky[x - gutter..x - gutter + dw];
                let bound = best.map_or(i32::MAX, |b| b.0) - p.max_top; // prune: y must stay below
                let mut y = 0i32;
                for (sk, dk) in window.chunks(32).zip(dil.chunks(32)) {
                    y = sk.iter().zip(dk).fold(y, |m, (&a, &d)| m.max(a - d));
                    if y > bound {
                        break;
                    }
                }
                if y > bound {
                    continue;
                }
                let top = y + p.max_top;
                if top > limit {
                    continue;
                }
                let cand = (top, y, x, rot);
                if best.is_none_or(|b| (cand.0, cand.1, cand.2) < (b.0, b.1, b.2)) {
                    best = Some(cand);
                }
            }
        }
        let (_, y, x, rot) = best?;
        let (q, w, h) = chart_texels(chart, scale, rot);
        let p = chart_profile(chart, &q, w, h);
        for (c, (&b, &t)) in p.bottom.iter().zip(&p.top).enumerate() {
            if b <= t {
                sky[x + c] = sky[x + c].max(y + t);
            }
        }
        out[ci] = ProfilePlacement {
            x,
            y: y as usize,
            rot,
        };
    }
    Some(out)
}

/// The texels a chart's triangles may touch at one scale in its four rotations (see
/// [`chart_texels`]), row by row: for each texel row of the rotated box, sorted disjoint column
/// intervals `[a, b)`. A texel is in when the triangle meets the closed texel row and its
/// column lies within the triangle's extent across that row (a superset of the texels whose
/// interior meets it). The chart is rasterized once, unrotated, into a bitmap; the quarter
/// turns map texel cells onto texel cells, so the other rotations are read off the bitmap.
fn chart_rows(chart: &Chart, scale: f64) -> [Footprint; 4] {
    let (q, w, h) = chart_texels(chart, scale, 0);
    let words = w.div_ceil(64);
    let mut bits = vec![0u64; words * h];
    for tri in &chart.local_tris {
        let p = tri.map(|v| q[v as usize]);
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        let y0 = (lo.y.floor().max(0.0) as usize).min(h - 1);
        let y1 = ((hi.y.ceil() - 1.0).max(lo.y.floor()).max(0.0) as usize).min(h - 1);
        for y in y0..=y1 {
            let (s0, s1) = (y as f64, y as f64 + 1.0);
            let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..3 {
                let (a, b) = (p[k], p[(k + 1) % 3]);
                if a.y >= s0 && a.y <= s1 {
                    x0 = x0.min(a.x);
                    x1 = x1.max(a.x);
                }
                for s in [s0, s1] {
                    if (a.y - s) * (b.y - s) < 0.0 {
                        let x = a.x + (s - a.y) / (b.y - a.y) * (b.x - a.x);
                        x0 = x0.min(x);
                        x1 = x1.max(x);
                    }
                }
            }
            if x0 > x1 {
                // Rounding left the row without a point: take the triangle's extent.
                (x0, x1) = (lo.x, hi.x);
            }
            let c0 = (x0.floor().max(0.0) as usize).min(w - 1);
            let c1 = (x1.ceil() as usize).clamp(c0 + 1, w);
            let row = &mut bits[y * words..(y + 1) * words];
            for c in c0..c1 {
                row[c / 64] |= 1 << (c % 64);
            }
        }
    }
    let bit = |c: usize, r: usize| bits[r * words + c / 64] >> (c % 64) & 1 == 1;
    // Runs of set bits along a line of `n` cells.
    let runs = |n: usize, get: &dyn Fn(usize) -> bool| -> Vec<(i32, i32)> {
        let mut out = Vec::new();
        let mut k = 0;
        while k < n {
            if get(k) {
                let start = k;
                while k < n && get(k) {
                    k += 1;
                }
                out.push((start as i32, k as i32));
            } else {
                k += 1;
            }
        }
        out
    };
    let rot0: Footprint = (0..h).map(|r| runs(w, &|c| bit(c, r))).collect();
    // Half turn: cell (c, r) → (w − 1 − c, h − 1 − r).
    let rot2 = (0..h)
        .map(|r| {
            rot0[h - 1 - r]
                .iter()
                .rev()
                .map(|&(a, b)| (w as i32 - b, w as i32 - a))
                .collect()
        })
        .collect();
    // Quarter turn: cell (c, r) → (h − 1 − r, c): row c of the turned box is column c,
    // reversed.
    let rot1 = (0..w).map(|c| runs(h, &|k| bit(c, h - 1 - k))).collect();
    // Three quarters: cell (c, r) → (r, w − 1 − c).
    let rot3 = (0..w).map(|k| runs(h, &|r| bit(w - 1 - k, r))).collect();
    [rot0, rot1, rot2, rot3]
}

/// A chart's footprint: per texel row of its box, sorted disjoint column intervals `[a, b)`.
type Footprint = Vec<Vec<(i32, i32)>>;

/// Sorts intervals `[a, b)` and merges those that overlap or touch.
fn merge_intervals(row: &mut Vec<(i32, i32)>) {
    row.sort_unstable();
    let mut out: Vec<(i32, i32)> = Vec::with_capacity(row.len());
    for &(a, b) in row.iter() {
        match out.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    *row = out;
}

/// An occupancy bitmap of `size`² texels, one bit per texel, rows of `words` 64-bit words.
struct Occupancy {
    bits: Vec<u64>,
    words: usize,
    size: usize,
    /// The longest run of free texels in each row.
    max_run: Vec<i32>,
}

impl Occupancy {
    fn new(size: usize) -> Self {
        let words = size.div_ceil(64);
        Self {
            bits: vec![0; words * size],
            words,
            size,
            max_run: vec![size as i32; size],
        }
    }

    /// Recomputes `max_run[y]`.
    fn update_run(&mut self, y: usize) {
        let (mut x, mut best) = (0, 0);
        while x < self.size {
            let f = self.first_clear(y, x);
            if f >= self.size {
                break;
            }
            let e = self.first_set(y, f, self.size).unwrap_or(self.size);
            best = best.max(e - f);
            x = e;
        }
        self.max_run[y] = best as i32;
    }

    /// The first occupied texel of row `y` in columns `[from, to)`.
    fn first_set(&self, y: usize, from: usize, to: usize) -> Option<usize> {
        let row = &self.bits[y * self.words..(y + 1) * self.words];
        let mut i = from;
        while i < to {
            let word = row[i / 64] >> (i % 64);
            if word != 0 {
                let p = i + word.trailing_zeros() as usize;
                return (p < to).then_some(p);
            }
            i = (i / 64 + 1) * 64;
        }
        None
    }

    /// The first free texel of row `y` at or after column `from` (`size` if none).
    fn first_clear(&self, y: usize, from: usize) -> usize {
        let row = &self.bits[y * self.words..(y + 1) * self.words];
        let mut i = from;
        while i < self.size {
            let word = !row[i / 64] >> (i % 64);
            if word != 0 {
                return (i + word.trailing_zeros() as usize).min(self.size);
            }
            i = (i / 64 + 1) * 64;
        }
        self.size
    }

    /// Marks columns `[from, to)` of row `y` occupied.
    fn set(&mut self, y: usize, from: usize, to: usize) {
        let row = &mut self.bits[y * self.words..(y + 1) * self.words];
        for i in from..to {
            row[i / 64] |= 1 << (i % 64);
        }
    }
}

/// Packs chart footprints ([`chart_rows`]) into a `size`² texture, largest first, each at the
/// position and quarter-turn rotation where its top ends lowest (then lowest, then leftmost)
/// among all positions where its footprint dilated by `gutter` texels (along rows, columns and
/// diagonals) meets no texel of a chart placed before and stays inside the texture: bottom-left
/// fill against an occupancy bitmap, so a chart may go into a hole enclosed by others. Every
/// row of positions is scanned left to right, jumping past each occupied run that blocks a
/// footprint row. `None` if the charts do not all fit. Deterministic.
fn raster_pack(
    charts: &[Chart],
    scale: f64,
    size: usize,
    gutter: usize,
) -> Option<Vec<ProfilePlacement>> {
    let g = gutter as i32;
    let order = packing_order(charts, scale);
    let mut occ = Occupancy::new(size);
    let mut out = vec![ProfilePlacement { x: 0, y: 0, rot: 0 }; charts.len()];
    let n = size as i32;
    for &ci in &order {
        let chart = &charts[ci];
        // (top, y, x, rot, core rows) of the best position so far.
        let mut best: Option<(i32, i32, i32, u8, Footprint)> = None;
        let footprints = chart_rows(chart, scale);
        // The unrotated box is footprints[1].len() columns by footprints[0].len() rows.
        let (w0, h0) = (footprints[1].len(), footprints[0].len());
        for (rot, rows) in (0..4u8).zip(footprints) {
            let (w, h) = if rot % 2 == 0 { (w0, h0) } else { (h0, w0) };
            if w + 2 * gutter > size || h + 2 * gutter > size {
                continue;
            }
            let Some(r_lo) = rows.iter().position(|r| !r.is_empty()) else {
                continue;
            };
            let r_hi = rows.iter().rposition(|r| !r.is_empty()).unwrap_or(r_lo) as i32;
            // Dilated intervals (atlas row offset from the box's bottom, a, b), widest first.
            let mut dil: Vec<Vec<(i32, i32)>> = vec![Vec::new(); h + 2 * gutter];
            for (r, row) in rows.iter().enumerate() {
                for &(a, b) in row {
                    for d in &mut dil[r..=r + 2 * gutter] {
                        d.push((a - g, b + g));
                    }
                }
            }
            let mut tests: Vec<(i32, i32, i32)> = Vec::new();
            for (j, d) in dil.iter_mut().enumerate() {
                merge_intervals(d);
                tests.extend(d.iter().map(|&(a, b)| (j as i32 - g, a, b)));
            }
            tests.sort_by_key(|&(r, a, b)| (std::cmp::Reverse(b - a), r, a));
            // Quick rejection of a row of positions: some footprint rows of the widest
            // intervals, each against the longest free run of its atlas row.
            let quick: Vec<(i32, i32)> =
                tests.iter().take(4).map(|&(r, a, b)| (r, b - a)).collect();
            let a_min = tests.iter().map(|t| t.1).min()?;
            let b_max = tests.iter().map(|t| t.2).max()?;
            let (x_lo, x_hi) = ((-a_min).max(0), n - b_max);
            let (y_lo, y_hi) = ((g - r_lo as i32).max(0), n - 1 - g - r_hi);
            let top_off = r_hi + 1;
            let mut y = y_lo;
            'rows: while y <= y_hi {
                let top = y + top_off;
                if best.as_ref().is_some_and(|b| (top, y) >= (b.0, b.1)) {
                    break;
                }
                if quick
                    .iter()
                    .any(|&(r, w)| occ.max_run[(y + r) as usize] < w)
                {
                    y += 1;
                    continue;
                }
                let mut x = x_lo;
                'cols: while x <= x_hi {
                    for i in 0..tests.len() {
                        let (r, a, b) = tests[i];
                        let row = (y + r) as usize;
                        if let Some(o) = occ.first_set(row, (x + a) as usize, (x + b) as usize) {
                            // Every position until this interval starts past the run is blocked.
                            x = occ.first_clear(row, o) as i32 - a;
                            // The interval that failed is tested first at the next positions.
                            tests[..=i].rotate_right(1);
                            continue 'cols;
                        }
                    }
                    best = Some((top, y, x, rot, rows));
                    break 'rows;
                }
                y += 1;
            }
        }
        let (_, y, x, rot, rows) = best?;
        for (r, row) in rows.iter().enumerate() {
            let ay = (y + r as i32) as usize;
            for &(a, b) in row {
                occ.set(ay, (x + a) as usize, (x + b) as usize);
            }
            occ.update_run(ay);
        }
        out[ci] = ProfilePlacement {
            x: x as usize,
            y: y as usize,
            rot,
        };
    }
    Some(out)
}

/// A large scale (texels per world unit) at which `pack` succeeds, and its result: from
/// `start`, halved until a packing succeeds (at most 60 times), then `steps` bisections between
/// that scale and the last one that failed, then probes 1% to 5% above the result (packing is
/// not monotonic in the scale), keeping the largest that succeeds.
fn search_scale<P>(
    start: f64,
    steps: usize,
    mut pack: impl FnMut(f64) -> Option<P>,
) -> Option<(f64, P)> {
    let mut hi = start;
    let mut probe = start;
    let mut found = None;
    for _ in 0..60 {
        if let Some(p) = pack(probe) {
            found = Some((probe, p));
            break;
        }
        hi = probe;
        probe *= 0.5;
    }
    let (mut lo, mut placed) = found?;
    for _ in 0..steps {
        let mid = 0.5 * (lo + hi);
        match pack(mid) {
            Some(p) => {
                lo = mid;
                placed = p;
            }
            None => hi = mid,
        }
    }
    // Packings are not monotonic in the scale (a chart that grows a little may nest better):
    // a few probes above the bisection's result.
    let base = lo;
    for k in 1..=5 {
        let s = base * (1.0 + 0.01 * k as f64);
        if let Some(p) = pack(s) {
            lo = s;
            placed = p;
        }
    }
    Some((lo, placed))
}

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
        let mut fold = mesh.clone();
        fold.uvs.as_mut().unwrap()[3] = DVec2::new(0.35, 0.0);
        assert_eq!(atlas_metrics(&fold, 10, 0).flipped, 1);
    }

    /// Unwraps `mesh` for a `size`² texture with `gutter` and `packer`, and checks what every
    /// atlas must have: no flipped triangle and at least the gutter between charts.
    fn unwrap_checked(
        mesh: &TriMesh,
        size: usize,
        gutter: usize,
        packer: Packer,
    ) -> (UvMesh, AtlasMetrics) {
        let options = UnwrapOptions {
            texture_size: size,
            gutter_texels: gutter,
            packer,
            ..Default::default()
        };
        let uv = unwrap(mesh, &options).unwrap();
        let m = atlas_metrics(&uv.mesh, size, 8);
        assert_eq!(m.flipped, 0, "{packer:?}");
        assert!(
            m.min_gap_texels.is_some_and(|g| g >= gutter),
            "{packer:?}: {m:?}"
        );
        (uv, m)
    }

    #[test]
    fn all_packers_keep_the_gutter_and_raster_packs_densest() {
        let mesh = crate::geometry::primitives::icosphere(1.0, 4);
        let mut eff = Vec::new();
        for packer in [Packer::Rectangles, Packer::Profiles, Packer::Raster] {
            let (uv, m) = unwrap_checked(&mesh, 256, 3, packer);
            let uvs = uv.mesh.uvs.as_ref().unwrap();
            let border = 3.0 / 256.0;
            assert!(
                uvs.iter()
                    .all(|p| p.min_element() >= border && p.max_element() <= 1.0 - border),
                "{packer:?}: a chart in the border gutter"
            );
            assert_eq!(
                unwrap_checked(&mesh, 256, 3, packer).0.mesh.uvs,
                uv.mesh.uvs
            );
            eff.push(m.packing_efficiency);
        }
        assert!(eff[1] > eff[0] && eff[2] > eff[1], "{eff:?}");
    }

    #[test]
    fn footprints_of_the_four_rotations_are_the_rotated_rasters() {
        // An L-shaped chart of three unit squares (six triangles), at 3.3 texels per unit.
        let coords: Vec<DVec2> = [(0., 0.), (1., 0.), (2., 0.), (0., 1.), (1., 1.), (2., 1.)]
            .iter()
            .chain(&[(0., 2.), (1., 2.)])
            .map(|&(x, y)| DVec2::new(x, y))
            .collect();
        let chart = Chart {
            axis: DVec3::Z,
            vertices: (0..8).collect(),
            coords,
            size: DVec2::new(2.0, 2.0),
            local_tris: vec![
                [0, 1, 4],
                [0, 4, 3],
                [1, 2, 5],
                [1, 5, 4],
                [3, 4, 7],
                [3, 7, 6],
            ],
        };
        let rows = chart_rows(&chart, 3.3);
        for (rot, rows) in rows.iter().enumerate() {
            // Every texel whose centre lies in a triangle of the turned chart is in its
            // footprint, and the footprint has at most a texel's border more.
            let (q, w, h) = chart_texels(&chart, 3.3, rot as u8);
            assert_eq!(rows.len(), h, "rotation {rot}");
            let has = |c: i32, r: usize| rows[r].iter().any(|&(a, b)| a <= c && c < b);
            let mut centres = 0;
            for r in 0..h {
                for c in 0..w {
                    let p = DVec2::new(c as f64 + 0.5, r as f64 + 0.5);
                    let inside = chart.local_tris.iter().any(|t| {
                        let [a, b, d] = t.map(|v| q[v as usize]);
                        [(a, b), (b, d), (d, a)]
                            .iter()
                            .all(|&(u, v)| (v - u).perp_dot(p - u) >= 0.0)
                    });
                    if inside {
                        centres += 1;
                        assert!(has(c as i32, r), "rotation {rot}: texel ({c}, {r}) missing");
                    }
                }
            }
            let filled: usize = rows.iter().flatten().map(|&(a, b)| (b - a) as usize).sum();
            assert!(
                centres >= 30 && filled <= centres + 2 * (w + h),
                "rotation {rot}"
            );
            assert!(filled < w * h, "rotation {rot}: the empty quarter is empty");
        }
        // The empty quarter is at the top right unrotated, top left after a quarter turn.
        let top = |r: &Vec<Vec<(i32, i32)>>| r.last().unwrap().clone();
        assert!(top(&rows[0])[0].0 == 0 && top(&rows[0])[0].1 < 7);
        assert!(top(&rows[1])[0].0 > 0 && top(&rows[1])[0].1 == 8);
    }

    /// The frame scene at a low resolution: thin bars, sharp edges, windows.
    fn small_frame() -> TriMesh {
        use crate::synth::scenes::{Frame, SyntheticScene};
        let sdf = |p: &[DVec3]| p.iter().map(|&q| Frame.sdf(q)).collect::<Vec<f64>>();
        let options = crate::export::ExtractOptions {
            samples_shortest: 32,
            ..Default::default()
        };
        crate::export::extract_mesh(&sdf, &options).unwrap().mesh
    }

    #[test]
    fn the_frame_packs_densely_without_flips_overlaps_or_stretched_charts() {
        let mesh = small_frame();
        let mut eff = Vec::new();
        for packer in [Packer::Profiles, Packer::Raster] {
            let (_, m) = unwrap_checked(&mesh, 1024, 3, packer);
            assert!(m.stretch_l2 < 1.02, "{packer:?}: {m:?}");
            eff.push(m.packing_efficiency);
        }
        // xatlas-rs 0.1.3 packs this mesh to 0.42 at 2048² with a 3-texel gap.
        assert!(eff[1] > 0.45 && eff[1] > 1.2 * eff[0], "{eff:?}");
    }

    #[test]
    fn skyline_packs_squares_without_overlap() {
        let rects: Vec<(usize, usize)> = (1..40).map(|i| (3 + i % 7, 2 + (i * 5) % 9)).collect();
        let p = skyline_pack(&rects, 64).expect("fits");
        let mut occ = vec![0u8; 64 * 64];
        for (r, pl) in rects.iter().zip(&p) {
            let (w, h) = if pl.rotated { (r.1, r.0) } else { *r };
            for y in pl.y..pl.y + h {
                for x in pl.x..pl.x + w {
                    occ[y * 64 + x] += 1;
                }
            }
        }
        assert!(occ.iter().all(|&o| o <= 1));
        assert!(skyline_pack(&[(65, 1)], 64).is_none());
    }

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
