//! A pure-Rust UV unwrapper: charts by region growing within a normal cone, orthographic
//! projection of each chart onto the plane perpendicular to its mean normal, minimum-area
//! bounding rectangles, and skyline packing into [0, 1]² with a gutter.
//!
//! Why not xatlas: the only Rust binding on crates.io (`xatlas-rs` 0.1.3) vendors a 2019
//! xatlas, builds it with `cc` and has seen no release since; this unwrapper has no C++ and
//! its guarantees are easy to state and test:
//! - **No flips**: every triangle of a chart has a normal within `max_chart_angle_deg` (< 90°)
//!   of the chart's seed normal, and the chart is projected along a direction `d` such that
//!   every non-degenerate triangle has `n · d > 0` (its mean normal, or the seed normal if the
//!   mean fails that test), so projected triangles keep their counter-clockwise orientation.
//! - **Bounded stretch**: an orthographic projection shrinks a triangle by `n · d` across one
//!   direction and not at all along the other, so the 2D→3D singular values are 1 and
//!   `1 / (n · d)` (at most `1 / cos(2 · max_chart_angle_deg)` in the worst case, in practice
//!   much less), and texel density is uniform across charts.
//! - **No overlaps between charts**: charts occupy disjoint texel rectangles separated by at
//!   least `gutter_texels`. Overlaps *within* a chart are possible in principle (a chart that
//!   folds over itself in projection); the tests rasterize the atlas and count them.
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
    vertices: Vec<u32>,
    coords: Vec<DVec2>,
    size: DVec2,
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
    Chart {
        vertices,
        coords,
        size: hi - lo,
    }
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
            if angle > 4.0 && chart.len() > 1 && chart_folds(mesh, &chart, &projected, &scratch) {
                work.push((chart, angle * 0.6));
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

    // 3. Packing: the largest texel density for which every chart rectangle (plus gutter) fits.
    let g = options.gutter_texels;
    let size = options.texture_size;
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
    let total_area: f64 = charts.iter().map(|c| c.size.x * c.size.y).sum();
    let mut hi_s = size as f64 / total_area.sqrt().max(1e-300);
    let mut lo_s = 0.0;
    let mut placed = None;
    // The lower end must pack: shrink until it does (tiny charts still need their gutter).
    let mut probe = hi_s;
    for _ in 0..60 {
        if let Some(p) = skyline_pack(&rects_at(probe), bin) {
            lo_s = probe;
            placed = Some(p);
            break;
        }
        hi_s = probe;
        probe *= 0.5;
    }
    let mut placed = placed.ok_or_else(|| {
        anyhow::anyhow!(
            "{} charts do not fit a {size}² texture with a gutter of {g} texels",
            charts.len()
        )
    })?;
    for _ in 0..24 {
        let mid = 0.5 * (lo_s + hi_s);
        match skyline_pack(&rects_at(mid), bin) {
            Some(p) => {
                lo_s = mid;
                placed = p;
            }
            None => hi_s = mid,
        }
    }
    let scale = lo_s;

    // 4. Split vertices and write UVs.
    let mut positions = Vec::new();
    let mut uvs = Vec::new();
    let mut original_vertex = Vec::new();
    let mut new_index = vec![0u32; mesh.num_vertices()];
    let mut new_tris = vec![[0u32; 3]; nt];
    for (c, chart) in charts.iter().enumerate() {
        let pl = placed[c];
        let base = positions.len() as u32;
        let h_tex = (chart.size.y * scale).ceil() + 1.0;
        for (i, (&v, p)) in chart.vertices.iter().zip(&chart.coords).enumerate() {
            let t = *p * scale + DVec2::splat(0.5);
            let t = if pl.rotated {
                DVec2::new(h_tex - t.y, t.x)
            } else {
                t
            };
            let texel = DVec2::new((pl.x + g) as f64, (pl.y + g) as f64) + t;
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

/// Packing efficiency, stretch and flips of a mesh with UVs, for a nominal density of
/// `uv_per_unit` (UV units per world unit).
pub fn atlas_stats(mesh: &TriMesh, uv_per_unit: f64, charts: usize) -> UnwrapStats {
    let Some(uvs) = &mesh.uvs else {
        return UnwrapStats::default();
    };
    let mut covered = 0.0;
    let (mut l2_acc, mut area_acc, mut worst) = (0.0, 0.0, 1.0f64);
    let mut flipped = 0;
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = tri.map(|v| uvs[v as usize] / uv_per_unit);
        let a2 = 0.5 * (b - a).perp_dot(c - a);
        let [q1, q2, q3] = mesh.triangle_positions(t);
        let a3 = 0.5 * (q2 - q1).cross(q3 - q1).length();
        covered += a2 * uv_per_unit * uv_per_unit;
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
        packing_efficiency: covered,
        texels_per_unit: 0.0,
        stretch_l2: (l2_acc / area_acc.max(1e-300)).sqrt(),
        stretch_max: worst,
        flipped,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
