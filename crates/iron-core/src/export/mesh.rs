//! The export mesh: marching cubes of a signed distance field on a grid aligned with the
//! object's principal axes, evaluated slab by slab so that memory stays bounded.
//!
//! Steps ([`extract_mesh`]):
//! 1. A coarse pass: the field on an axis-aligned grid of `coarse_resolution³` samples over
//!    `bounds`, marching cubes, largest component. Its triangles give the principal axes (PCA of
//!    the area-weighted triangle centroids) and the oriented extent of the object.
//! 2. The fine grid: isotropic spacing, `samples_shortest` samples along the shortest oriented
//!    extent, the other axes proportional, over the oriented box padded by
//!    `padding_coarse_cells` coarse cells (the coarse surface can be off by up to about one
//!    coarse cell, and the boundary samples must be outside so the surface closes).
//! 3. The fine field is evaluated one z-slab of `slab_layers` cube layers at a time (the grid's
//!    z is the longest axis, so a slab is as small as possible); each slab is triangulated by
//!    [`marching_cubes`] in grid index coordinates, and the vertices on the plane shared by two
//!    slabs are welded (they are computed from the same two samples with exact integer
//!    coordinates, so they agree bit for bit). Only one slab of `f64` values is held at a time.
//! 4. Positions are mapped to world units, the largest component is kept and area-weighted
//!    vertex normals are computed.
//!
//! Samples whose value is exactly 0 (or closer to 0 than `1e-7` grid cells) are nudged off the
//! level so that no crossing sits exactly on a grid sample: this keeps every triangle
//! non-degenerate at the welded slab planes and the mesh watertight.

use crate::geometry::{Grid, TriMesh, largest_component, marching_cubes};
use anyhow::{Context, Result, bail, ensure};
use glam::{DMat3, DVec3};
use rayon::prelude::*;
use std::collections::HashMap;

/// A signed distance field evaluated on a batch of world points (negative inside, world units).
/// It must return exactly one value per point, or an error (a network that failed): the first
/// error stops the extraction and reaches the caller. The neural SDF is wrapped this way; the
/// batch size is [`ExtractOptions::chunk_points`] at most.
pub type SdfBatch<'a> = &'a (dyn Fn(&[DVec3]) -> Result<Vec<f64>> + Sync);

/// Options of [`extract_mesh`].
#[derive(Clone, Debug, PartialEq)]
pub struct ExtractOptions {
    /// Samples along the shortest principal extent of the object (IRON: 512).
    pub samples_shortest: usize,
    /// Axis-aligned box `(min, max)` searched by the coarse pass, world units (the normalized
    /// scene: the object is inside the unit sphere).
    pub bounds: (DVec3, DVec3),
    /// Samples per axis of the coarse pass over `bounds`.
    pub coarse_resolution: usize,
    /// Padding of the oriented box on each side, in coarse cells.
    pub padding_coarse_cells: f64,
    /// Cube layers per z-slab of the fine grid (memory: about `8 · nx · ny · (slab_layers + 1)`
    /// bytes of field values at a time).
    pub slab_layers: usize,
    /// Most points per call of the field.
    pub chunk_points: usize,
    /// Narrow band, in coarse-cell diagonals: a fine sample whose trilinearly interpolated
    /// coarse value is farther than this from 0 takes that value instead of a field query (its
    /// sign is certain for a field with |∇S| ≈ 1, so no triangle is lost; only cells that cross
    /// the surface need exact values). `None` queries every fine sample.
    pub band_coarse_diagonals: Option<f64>,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        Self {
            samples_shortest: 512,
            bounds: (DVec3::splat(-1.0), DVec3::splat(1.0)),
            coarse_resolution: 160,
            padding_coarse_cells: 1.5,
            slab_layers: 32,
            chunk_points: 1 << 14,
            band_coarse_diagonals: Some(1.5),
        }
    }
}

/// The oriented fine grid: sample `(i, j, k)` sits at
/// `center + axes · (origin + spacing · (i, j, k))` in world units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientedGrid {
    /// Centroid of the coarse surface (world units).
    pub center: DVec3,
    /// Columns: the grid's x (shortest extent), y and z (longest extent) axes in world
    /// coordinates; orthonormal and right-handed.
    pub axes: DMat3,
    /// Local coordinates of sample (0, 0, 0) relative to `center`, along `axes`.
    pub origin: DVec3,
    /// Isotropic spacing, world units.
    pub spacing: f64,
    /// Samples along x, y, z.
    pub dims: [usize; 3],
}

impl OrientedGrid {
    /// World position of a (fractional) grid index.
    pub fn world(&self, index: DVec3) -> DVec3 {
        self.center + self.axes * (self.origin + index * self.spacing)
    }
}

/// What [`extract_mesh`] produced.
#[derive(Clone, Debug)]
pub struct ExtractedMesh {
    /// The largest component, world units, with area-weighted vertex normals.
    pub mesh: TriMesh,
    /// The fine grid it was extracted from.
    pub grid: OrientedGrid,
    /// Connected components before keeping the largest.
    pub components: usize,
    /// Whether the kept mesh is closed and consistently oriented
    /// ([`TriMesh::is_watertight`]).
    pub watertight: bool,
    /// Number of samples of the fine grid's boundary that were inside (then the surface is open
    /// there; increase the padding).
    pub boundary_inside_samples: usize,
}

/// Evaluates `sdf` on `points` in parallel chunks, checking the returned lengths; the first
/// error of the field stops the loop and is returned.
pub(crate) fn eval_sdf(sdf: SdfBatch<'_>, points: &[DVec3], chunk: usize) -> Result<Vec<f64>> {
    let chunk = chunk.max(1);
    let parts: Vec<Vec<f64>> = points
        .par_chunks(chunk)
        .map(sdf)
        .collect::<Result<_>>()
        .context("evaluating the SDF for the mesh")?;
    let mut out = Vec::with_capacity(points.len());
    for (part, pts) in parts.into_iter().zip(points.chunks(chunk)) {
        ensure!(
            part.len() == pts.len(),
            "the SDF returned {} values for {} points",
            part.len(),
            pts.len()
        );
        out.extend(part);
    }
    Ok(out)
}

/// Trilinear interpolation of `grid` at world point `p`, clamped to the grid's box.
fn trilinear(grid: &Grid, p: DVec3) -> f64 {
    let t = (p - grid.origin) / grid.spacing;
    let mut idx = [0usize; 3];
    let mut frac = [0.0f64; 3];
    for a in 0..3 {
        let max = (grid.dims[a] - 2) as f64;
        let f = t[a].clamp(0.0, max + 1.0);
        let i = f.floor().min(max);
        idx[a] = i as usize;
        frac[a] = f - i;
    }
    let mut v = 0.0;
    for c in 0..8 {
        let (di, dj, dk) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
        let w = [di, dj, dk]
            .iter()
            .zip(frac)
            .map(|(&d, f)| if d == 1 { f } else { 1.0 - f })
            .product::<f64>();
        v += w * grid.value(idx[0] + di, idx[1] + dj, idx[2] + dk);
    }
    v
}

/// Symmetric 3×3 eigen-decomposition by cyclic Jacobi rotations: `(eigenvalues, eigenvectors as
/// columns)`.
fn symmetric_eigen(m: DMat3) -> (DVec3, DMat3) {
    let mut a = m.to_cols_array_2d(); // a[col][row]; symmetric, so also [row][col]
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..50 {
        let off = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
        if off < 1e-30 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A' = Jᵀ A J with J the rotation in the (p, q) plane.
            for k in 0..3 {
                let (akp, akq) = (a[k][p], a[k][q]);
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let (apk, aqk) = (a[p][k], a[q][k]);
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in &mut v {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let vals = DVec3::new(a[0][0], a[1][1], a[2][2]);
    // v[row][col]: eigenvector `col` is the column.
    let vecs = DMat3::from_cols(
        DVec3::new(v[0][0], v[1][0], v[2][0]),
        DVec3::new(v[0][1], v[1][1], v[2][1]),
        DVec3::new(v[0][2], v[1][2], v[2][2]),
    );
    (vals, vecs)
}

/// The principal axes of a surface mesh: area-weighted centroid and an orthonormal
/// right-handed frame (columns) of the covariance's eigenvectors, unordered.
pub fn principal_axes(mesh: &TriMesh) -> Result<(DVec3, DMat3)> {
    let areas = mesh.face_areas();
    let total: f64 = areas.iter().sum();
    ensure!(total > 0.0, "the surface has no area");
    let centroids: Vec<DVec3> = (0..mesh.num_triangles())
        .map(|t| {
            let [a, b, c] = mesh.triangle_positions(t);
            (a + b + c) / 3.0
        })
        .collect();
    let mean = centroids
        .iter()
        .zip(&areas)
        .fold(DVec3::ZERO, |s, (c, a)| s + *c * *a)
        / total;
    let mut cov = DMat3::ZERO;
    for (c, a) in centroids.iter().zip(&areas) {
        let d = *c - mean;
        cov += DMat3::from_cols(d * d.x, d * d.y, d * d.z) * *a;
    }
    let (_, vecs) = symmetric_eigen(cov / total);
    let x = vecs.x_axis.normalize();
    let y = (vecs.y_axis - x * x.dot(vecs.y_axis)).normalize();
    Ok((mean, DMat3::from_cols(x, y, x.cross(y))))
}

/// Extracts the export mesh of `sdf` (see the module docs). Fails when the coarse pass finds no
/// surface, when the surface touches `bounds`, when the field returns wrong batch sizes, or
/// with the field's own first error.
pub fn extract_mesh(sdf: SdfBatch<'_>, options: &ExtractOptions) -> Result<ExtractedMesh> {
    ensure!(
        options.samples_shortest >= 4,
        "samples_shortest must be at least 4"
    );
    ensure!(
        options.coarse_resolution >= 8,
        "coarse_resolution must be at least 8"
    );
    let (lo, hi) = options.bounds;
    ensure!(
        (hi - lo).min_element() > 0.0,
        "empty search bounds {lo:?}..{hi:?}"
    );

    // 1. Coarse pass.
    let n = options.coarse_resolution;
    let cell = (hi - lo) / (n as f64 - 1.0);
    let mut pts = Vec::with_capacity(n * n * n);
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                pts.push(lo + cell * DVec3::new(i as f64, j as f64, k as f64));
            }
        }
    }
    let values = eval_sdf(sdf, &pts, options.chunk_points).context("coarse pass")?;
    drop(pts);
    let coarse = Grid::new(lo, cell, [n; 3], values)?;
    let touches = (0..n).any(|a| {
        (0..n).any(|b| {
            [
                coarse.value(0, a, b),
                coarse.value(n - 1, a, b),
                coarse.value(a, 0, b),
                coarse.value(a, n - 1, b),
                coarse.value(a, b, 0),
                coarse.value(a, b, n - 1),
            ]
            .iter()
            .any(|v| *v < 0.0)
        })
    });
    if touches {
        bail!(
            "the surface reaches the search bounds {lo:?}..{hi:?} (the object must lie inside them)"
        );
    }
    let coarse_mesh = largest_component(&marching_cubes(&coarse, 0.0));
    if coarse_mesh.num_triangles() == 0 {
        bail!(
            "the SDF has no zero level set inside {lo:?}..{hi:?} at {n}³ samples (empty or \
             everywhere-inside field)"
        );
    }

    // 2. Oriented box from the principal axes, axes ordered by extent (x shortest).
    let (center, frame) = principal_axes(&coarse_mesh)?;
    let extent = |axis: DVec3| {
        coarse_mesh
            .positions
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                let t = (*p - center).dot(axis);
                (a.min(t), b.max(t))
            })
    };
    let mut cols: Vec<(DVec3, (f64, f64))> = [frame.x_axis, frame.y_axis, frame.z_axis]
        .into_iter()
        .map(|a| (a, extent(a)))
        .collect();
    cols.sort_by(|a, b| (a.1.1 - a.1.0).total_cmp(&(b.1.1 - b.1.0)));
    let x = cols[0].0;
    let y = cols[1].0;
    let z = x.cross(y);
    let range_z = extent(z); // z may have flipped sign to keep the frame right-handed
    let ranges = [cols[0].1, cols[1].1, range_z];
    let pad = options.padding_coarse_cells * cell.max_element();
    let short = ranges[0].1 - ranges[0].0 + 2.0 * pad;
    let spacing = short / (options.samples_shortest as f64 - 1.0);
    let mut dims = [0usize; 3];
    let mut origin = DVec3::ZERO;
    for a in 0..3 {
        let len = ranges[a].1 - ranges[a].0 + 2.0 * pad;
        dims[a] = if a == 0 {
            options.samples_shortest
        } else {
            (len / spacing).ceil() as usize + 1
        };
        let mid = 0.5 * (ranges[a].0 + ranges[a].1);
        origin[a] = mid - 0.5 * spacing * (dims[a] as f64 - 1.0);
    }
    let grid = OrientedGrid {
        center,
        axes: DMat3::from_cols(x, y, z),
        origin,
        spacing,
        dims,
    };
    drop(coarse_mesh);

    // 3. Slabs.
    let [nx, ny, nz] = dims;
    let layer_len = nx * ny;
    let nudge = 1e-7 * spacing;
    let band = options
        .band_coarse_diagonals
        .map_or(f64::INFINITY, |b| b * cell.length());
    let eval_layer = |k: usize| -> Result<Vec<f64>> {
        let pts: Vec<DVec3> = (0..layer_len)
            .map(|idx| grid.world(DVec3::new((idx % nx) as f64, (idx / nx) as f64, k as f64)))
            .collect();
        let guess: Vec<f64> = pts.iter().map(|p| trilinear(&coarse, *p)).collect();
        let near: Vec<usize> = (0..pts.len()).filter(|&i| guess[i].abs() <= band).collect();
        let near_pts: Vec<DVec3> = near.iter().map(|&i| pts[i]).collect();
        let exact = eval_sdf(sdf, &near_pts, options.chunk_points)
            .with_context(|| format!("fine grid, layer {k}"))?;
        let mut v = guess;
        for (&i, e) in near.iter().zip(exact) {
            v[i] = e;
        }
        for x in &mut v {
            if x.is_nan() {
                bail!("the SDF returned NaN at layer {k}");
            }
            if x.abs() < nudge {
                *x = if *x < 0.0 { -nudge } else { nudge };
            }
        }
        Ok(v)
    };
    let mut boundary_inside = 0usize;
    let count_boundary = |v: &[f64], k: usize| -> usize {
        if k == 0 || k == nz - 1 {
            return v.iter().filter(|x| **x < 0.0).count();
        }
        let mut c = 0;
        for j in 0..ny {
            for i in 0..nx {
                if (i == 0 || j == 0 || i == nx - 1 || j == ny - 1) && v[i + nx * j] < 0.0 {
                    c += 1;
                }
            }
        }
        c
    };
    let mut positions: Vec<DVec3> = Vec::new();
    let mut triangles: Vec<[u32; 3]> = Vec::new();
    let mut shared: HashMap<(u64, u64), u32> = HashMap::new();
    let step = options.slab_layers.max(1);
    let mut last_layer: Option<Vec<f64>> = None;
    let mut k0 = 0usize;
    while k0 + 1 < nz {
        let k1 = (k0 + step).min(nz - 1);
        let mut values = Vec::with_capacity(layer_len * (k1 - k0 + 1));
        if let Some(l) = last_layer.take() {
            values.extend(l);
        } else {
            let l = eval_layer(k0)?;
            boundary_inside += count_boundary(&l, k0);
            values.extend(l);
        }
        for k in k0 + 1..=k1 {
            let l = eval_layer(k)?;
            boundary_inside += count_boundary(&l, k);
            values.extend(l);
        }
        last_layer = Some(values[layer_len * (k1 - k0)..].to_vec());
        let slab = Grid::new(
            DVec3::new(0.0, 0.0, k0 as f64),
            DVec3::ONE,
            [nx, ny, k1 - k0 + 1],
            values,
        )?;
        let part = marching_cubes(&slab, 0.0);
        drop(slab);
        let (bottom, top) = (k0 as f64, k1 as f64);
        let mut next_shared = HashMap::new();
        let mut remap = Vec::with_capacity(part.positions.len());
        for p in &part.positions {
            let key = (p.x.to_bits(), p.y.to_bits());
            let id = if p.z == bottom {
                if let Some(&id) = shared.get(&key) {
                    id
                } else {
                    positions.push(*p);
                    (positions.len() - 1) as u32
                }
            } else {
                positions.push(*p);
                (positions.len() - 1) as u32
            };
            if p.z == top {
                next_shared.insert(key, id);
            }
            remap.push(id);
        }
        triangles.extend(part.triangles.iter().map(|t| t.map(|v| remap[v as usize])));
        shared = next_shared;
        k0 = k1;
    }
    drop(shared);
    for p in &mut positions {
        *p = grid.world(*p);
    }
    let full = TriMesh::new(positions, triangles);
    let (_, components) = crate::geometry::triangle_components(&full);
    let mut mesh = largest_component(&full);
    drop(full);
    if mesh.num_triangles() == 0 {
        bail!("the fine grid found no surface (the coarse pass did)");
    }
    mesh.compute_vertex_normals();
    let watertight = mesh.is_watertight();
    Ok(ExtractedMesh {
        mesh,
        grid,
        components,
        watertight,
        boundary_inside_samples: boundary_inside,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_diagonalizes() {
        let a = DMat3::from_cols(
            DVec3::new(4.0, 1.0, 0.5),
            DVec3::new(1.0, 3.0, 0.2),
            DVec3::new(0.5, 0.2, 1.0),
        );
        let (vals, vecs) = symmetric_eigen(a);
        for c in 0..3 {
            let v = vecs.col(c);
            assert!((a * v - v * vals[c]).length() < 1e-10);
        }
    }
}
