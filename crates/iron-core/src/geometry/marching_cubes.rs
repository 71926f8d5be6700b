//! Marching cubes on a sampled scalar field, with a triangulation table generated at first use
//! (no copied lookup table) that is watertight by construction.
//!
//! # Conventions
//! - A grid sample is **inside** when `value < level` and **outside** otherwise (so a sample
//!   exactly at the level, or NaN, counts as outside). Our SDFs are negative inside.
//! - Triangles are counter-clockwise seen from the outside: their right-hand normal points
//!   towards **increasing** field values, i.e. out of the object for an SDF. A closed surface
//!   extracted from an SDF therefore has a positive [`TriMesh::signed_volume`].
//! - The surface is closed if no boundary sample of the grid is inside; otherwise it is open
//!   where it meets the grid boundary (pad the field with outside values to close it).
//!
//! # Why the result is watertight
//! Vertices are welded: there is exactly one vertex per grid edge whose end samples are on
//! different sides, shared by the (up to four) cubes around that edge. Within a cube, the table
//! is built per cube *face*: on a face, the crossings are joined by segments that cut off the
//! inside corners, and on an ambiguous face (inside corners on one diagonal) each inside corner
//! is cut off separately. This rule depends only on the four signs of that face, so the two cubes
//! sharing the face produce the same segments, traversed in opposite directions. Every crossing
//! is the start of one segment and the end of another (its two faces traverse its edge in
//! opposite directions), so the segments chain into closed loops, which are triangulated without
//! adding any edge on a cube face: the triangle edges lying on a face are exactly that face's
//! segments, shared with the neighbour, and every other edge is interior to one cube and used by
//! two of its triangles. A loop is fan-triangulated from a pivot whose diagonals do not lie on a
//! cube face; when no such pivot exists (loops through ambiguous faces), an extra vertex at the
//! loop's centroid is added and the loop is triangulated as a fan around it (a safety net: with
//! the face rule above, every loop of the generated table has such a pivot; a unit test checks).
//!
//! # Degenerate triangles
//! When a sample equals the level exactly, the crossings on its edges sit on the sample itself,
//! so several (distinct, welded-per-edge) vertices can coincide and some triangles have zero area.
//! They are kept: removing them would open holes in the index-level topology. They are harmless
//! downstream: area-weighted normals ignore them, the BVH and point-triangle queries handle
//! degenerate triangles, and the mesh stays watertight as a set of indices.

use super::TriMesh;
use anyhow::{Result, bail};
use glam::DVec3;
use rayon::prelude::*;
use std::sync::OnceLock;

/// Scalar samples on a regular axis-aligned grid ("scalar field").
///
/// Sample `(i, j, k)` sits at `origin + spacing * (i, j, k)` and is stored at
/// `values[i + dims[0] * (j + dims[1] * k)]` (x fastest). Units: world units for `origin` and
/// `spacing`; values in whatever unit the field has (world units for an SDF).
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub origin: DVec3,
    pub spacing: DVec3,
    /// Number of samples along x, y and z.
    pub dims: [usize; 3],
    pub values: Vec<f64>,
}

impl Grid {
    /// A grid from its parts; fails if `values` does not hold `dims[0] * dims[1] * dims[2]`
    /// samples.
    pub fn new(origin: DVec3, spacing: DVec3, dims: [usize; 3], values: Vec<f64>) -> Result<Self> {
        let n = dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        if n != Some(values.len()) {
            bail!(
                "grid of {dims:?} samples needs {n:?} values, got {}",
                values.len()
            );
        }
        Ok(Self {
            origin,
            spacing,
            dims,
            values,
        })
    }

    /// Linear index of sample `(i, j, k)`.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// Value of sample `(i, j, k)`.
    #[inline]
    pub fn value(&self, i: usize, j: usize, k: usize) -> f64 {
        self.values[self.index(i, j, k)]
    }

    /// World position of sample `(i, j, k)`.
    #[inline]
    pub fn point(&self, i: usize, j: usize, k: usize) -> DVec3 {
        self.origin + self.spacing * DVec3::new(i as f64, j as f64, k as f64)
    }
}

/// Samples `f` on `resolution` points along every axis of the box `[min, max]` (both ends
/// included, so the spacing is `(max - min) / (resolution - 1)` per axis), in parallel.
/// `resolution` below 2 is raised to 2.
pub fn sample_grid(
    f: impl Fn(DVec3) -> f64 + Sync,
    min: DVec3,
    max: DVec3,
    resolution: usize,
) -> Grid {
    sample_grid_dims(f, min, max, [resolution; 3])
}

/// [`sample_grid`] with a number of samples per axis (for boxes that are not cubes); each entry
/// below 2 is raised to 2.
pub fn sample_grid_dims(
    f: impl Fn(DVec3) -> f64 + Sync,
    min: DVec3,
    max: DVec3,
    dims: [usize; 3],
) -> Grid {
    let dims = dims.map(|d| d.max(2));
    let spacing = (max - min)
        / DVec3::new(
            dims[0] as f64 - 1.0,
            dims[1] as f64 - 1.0,
            dims[2] as f64 - 1.0,
        );
    let mut values = vec![0.0; dims[0] * dims[1] * dims[2]];
    values
        .par_chunks_mut(dims[0])
        .enumerate()
        .for_each(|(row, out)| {
            let (j, k) = (row % dims[1], row / dims[1]);
            for (i, v) in out.iter_mut().enumerate() {
                *v = f(min + spacing * DVec3::new(i as f64, j as f64, k as f64));
            }
        });
    Grid {
        origin: min,
        spacing,
        dims,
        values,
    }
}

// ----- The generated case table -----------------------------------------------------------------

/// Cube corner `c` has offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`.
const fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// Cube edge `e = 4 * axis + m` joins corner `low(e)` (bit `axis` clear) and `low(e) | 1 << axis`.
fn edge_low_corner(e: usize) -> usize {
    let (axis, m) = (e / 4, e % 4);
    // Spread the two bits of m over the two axes other than `axis`.
    let others = [(axis + 1) % 3, (axis + 2) % 3];
    let (u, v) = (others[0].min(others[1]), others[0].max(others[1]));
    ((m & 1) << u) | (((m >> 1) & 1) << v)
}

fn edge_of(c0: usize, c1: usize) -> usize {
    let (lo, hi) = (c0.min(c1), c0.max(c1));
    let axis = (hi ^ lo).trailing_zeros() as usize;
    (0..4)
        .map(|m| 4 * axis + m)
        .find(|&e| edge_low_corner(e) == lo)
        .expect("cube edge")
}

/// The faces (axis, side) an edge lies on.
fn edge_faces(e: usize) -> [(usize, usize); 2] {
    let (axis, lo) = (e / 4, edge_low_corner(e));
    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
    [(u, (lo >> u) & 1), (v, (lo >> v) & 1)]
}

/// How one loop of crossings becomes triangles.
#[derive(Clone, Debug)]
enum LoopTriangulation {
    /// Fan around the loop's `pivot`-th entry.
    Fan { pivot: usize },
    /// Fan around an extra vertex at the centroid of the loop.
    Centroid,
}

#[derive(Clone, Debug)]
struct CubeLoop {
    /// Cube edges, in order around the loop (counter-clockwise seen from outside).
    edges: Vec<u8>,
    triangulation: LoopTriangulation,
}

/// `table[mask]`: the loops for the cube whose inside corners are the set bits of `mask`.
fn case_table() -> &'static [Vec<CubeLoop>; 256] {
    static TABLE: OnceLock<[Vec<CubeLoop>; 256]> = OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(build_case))
}

fn build_case(mask: usize) -> Vec<CubeLoop> {
    let inside = |c: usize| (mask >> c) & 1 == 1;
    // next[e] = the edge where the segment starting at crossing e ends.
    let mut next = [usize::MAX; 12];
    for axis in 0..3 {
        for side in 0..2 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = side << axis;
            // Counter-clockwise about +axis: (0,0) (1,0) (1,1) (0,1) in (u, v).
            let mut face = [base, base | 1 << u, base | 1 << u | 1 << v, base | 1 << v];
            if side == 0 {
                face.reverse(); // the outward normal is -axis
            }
            // Cut off each inside corner: from the crossing where the walk enters the inside to
            // the one where it leaves. An inside run of two corners gives one segment.
            for k in 0..4 {
                let (prev, cur) = (face[(k + 3) % 4], face[k]);
                if inside(cur) && !inside(prev) {
                    let enter = edge_of(prev, cur);
                    let mut m = k;
                    while inside(face[(m + 1) % 4]) {
                        m += 1;
                    }
                    let leave = edge_of(face[m % 4], face[(m + 1) % 4]);
                    next[enter] = leave;
                }
            }
        }
    }
    let mut loops = Vec::new();
    let mut seen = [false; 12];
    for start in 0..12 {
        if next[start] == usize::MAX || seen[start] {
            continue;
        }
        let mut edges = Vec::new();
        let mut e = start;
        while !seen[e] {
            seen[e] = true;
            edges.push(e as u8);
            e = next[e];
        }
        debug_assert_eq!(e, start, "segments must chain into closed loops");
        let triangulation = choose_triangulation(&edges);
        loops.push(CubeLoop {
            edges,
            triangulation,
        });
    }
    loops
}

fn choose_triangulation(edges: &[u8]) -> LoopTriangulation {
    let n = edges.len();
    let share_face = |a: u8, b: u8| {
        let fb = edge_faces(b as usize);
        edge_faces(a as usize).iter().any(|f| fb.contains(f))
    };
    (0..n)
        .find(|&p| (2..n - 1).all(|d| !share_face(edges[p], edges[(p + d) % n])))
        .map_or(LoopTriangulation::Centroid, |pivot| {
            LoopTriangulation::Fan { pivot }
        })
}

// ----- Extraction --------------------------------------------------------------------------------

/// Key of a welded vertex: `3 * (linear index of the edge's lower sample) + axis` for a crossing,
/// or `CENTROID_BIT | (4 * linear cube index + loop)` for a loop centroid.
const CENTROID_BIT: u64 = 1 << 63;

/// What one z-slab of cubes produces: `(vertex key, position)` for every vertex it references
/// (with repeats), and its triangles as vertex keys.
type SlabOutput = (Vec<(u64, DVec3)>, Vec<[u64; 3]>);

/// Extracts the isosurface `value == level` of `grid` (see the module docs for orientation,
/// watertightness and degenerate triangles). Vertices are welded, one per crossed grid edge
/// (plus one per loop that needs a centroid), and numbered deterministically. Runs in parallel
/// over z-slabs. A grid with fewer than 2 samples along an axis gives an empty mesh.
pub fn marching_cubes(grid: &Grid, level: f64) -> TriMesh {
    let [nx, ny, nz] = grid.dims;
    if nx < 2 || ny < 2 || nz < 2 || grid.values.len() != nx * ny * nz {
        return TriMesh::default();
    }
    let table = case_table();
    let crossing = |i: usize, j: usize, k: usize, axis: usize| -> DVec3 {
        let mut hi = [i, j, k];
        hi[axis] += 1;
        let v0 = grid.value(i, j, k);
        let v1 = grid.value(hi[0], hi[1], hi[2]);
        let t = (level - v0) / (v1 - v0);
        let t = if t.is_finite() {
            t.clamp(0.0, 1.0)
        } else {
            0.5
        };
        let mut p = grid.point(i, j, k);
        p[axis] = grid.origin[axis] + grid.spacing[axis] * ([i, j, k][axis] as f64 + t);
        p
    };
    let slabs: Vec<SlabOutput> = (0..nz - 1)
        .into_par_iter()
        .map(|k| {
            let mut verts = Vec::new();
            let mut tris = Vec::new();
            let mut loop_keys = Vec::with_capacity(12);
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let mut mask = 0usize;
                    for c in 0..8 {
                        let [dx, dy, dz] = corner_offset(c);
                        if grid.value(i + dx, j + dy, k + dz) < level {
                            mask |= 1 << c;
                        }
                    }
                    if mask == 0 || mask == 255 {
                        continue;
                    }
                    let cube = (i + (nx - 1) * (j + (ny - 1) * k)) as u64;
                    for (l, cube_loop) in table[mask].iter().enumerate() {
                        loop_keys.clear();
                        let mut centroid = DVec3::ZERO;
                        for &e in &cube_loop.edges {
                            let axis = e as usize / 4;
                            let [dx, dy, dz] = corner_offset(edge_low_corner(e as usize));
                            let (a, b, c) = (i + dx, j + dy, k + dz);
                            let key = 3 * grid.index(a, b, c) as u64 + axis as u64;
                            let p = crossing(a, b, c, axis);
                            centroid += p;
                            verts.push((key, p));
                            loop_keys.push(key);
                        }
                        let n = loop_keys.len();
                        match cube_loop.triangulation {
                            LoopTriangulation::Fan { pivot } => {
                                for d in 1..n - 1 {
                                    tris.push([
                                        loop_keys[pivot],
                                        loop_keys[(pivot + d) % n],
                                        loop_keys[(pivot + d + 1) % n],
                                    ]);
                                }
                            }
                            LoopTriangulation::Centroid => {
                                let key = CENTROID_BIT | (4 * cube + l as u64);
                                verts.push((key, centroid / n as f64));
                                for d in 0..n {
                                    tris.push([key, loop_keys[d], loop_keys[(d + 1) % n]]);
                                }
                            }
                        }
                    }
                }
            }
            (verts, tris)
        })
        .collect();

    let mut verts: Vec<(u64, DVec3)> = slabs.iter().flat_map(|s| s.0.iter().copied()).collect();
    verts.par_sort_unstable_by_key(|v| v.0);
    verts.dedup_by_key(|v| v.0);
    let index_of = |key: u64| {
        verts
            .binary_search_by_key(&key, |v| v.0)
            .expect("welded vertex") as u32
    };
    let triangles: Vec<[u32; 3]> = slabs
        .par_iter()
        .flat_map_iter(|s| s.1.iter().map(|t| t.map(index_of)))
        .collect();
    TriMesh::new(verts.into_iter().map(|v| v.1).collect(), triangles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_chains_into_loops_with_each_crossing_once() {
        for mask in 0..256usize {
            let inside = |c: usize| (mask >> c) & 1 == 1;
            let mut crossed: Vec<usize> = (0..12)
                .filter(|&e| {
                    inside(edge_low_corner(e)) != inside(edge_low_corner(e) | 1 << (e / 4))
                })
                .collect();
            let mut in_loops: Vec<usize> = build_case(mask)
                .iter()
                .flat_map(|l| l.edges.iter().map(|&e| e as usize))
                .collect();
            crossed.sort();
            in_loops.sort();
            assert_eq!(crossed, in_loops, "mask {mask:#010b}");
        }
    }

    #[test]
    fn table_shape() {
        let loops: Vec<CubeLoop> = (0..256).flat_map(build_case).collect();
        let centroid = loops
            .iter()
            .filter(|l| matches!(l.triangulation, LoopTriangulation::Centroid))
            .count();
        let longest = loops.iter().map(|l| l.edges.len()).max().unwrap();
        // Loops have 3 to 12 crossings. With the cut-off-inside-corners rule every loop has a fan
        // pivot whose diagonals avoid the cube faces, so the centroid fallback is never needed.
        assert!(
            loops
                .iter()
                .all(|l| l.edges.len() >= 3 && l.edges.len() <= 12)
        );
        assert_eq!(centroid, 0);
        println!(
            "{} loops, {centroid} with a centroid vertex, longest {longest}",
            loops.len()
        );
    }

    #[test]
    fn edges_are_distinct_and_well_formed() {
        let mut seen = std::collections::HashSet::new();
        for e in 0..12 {
            let lo = edge_low_corner(e);
            assert_eq!(lo >> (e / 4) & 1, 0);
            assert!(seen.insert((lo, e / 4)));
            assert_eq!(edge_of(lo, lo | 1 << (e / 4)), e);
        }
    }
}
