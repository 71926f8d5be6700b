//! An indexed triangle mesh with optional per-vertex attributes, and the small utilities the rest
//! of the code needs on it: validation, face normals and areas, area-weighted vertex normals,
//! bounding box, signed volume, edge topology (watertightness) and sub-meshes.

use crate::brdf::Material;
use anyhow::{Result, bail};
use glam::{DVec2, DVec3};

/// Indexed triangle mesh in world units. Triangles are counter-clockwise seen from outside
/// (their right-hand normal points out of the object).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<DVec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Optional per-vertex unit normals (pointing out).
    pub normals: Option<Vec<DVec3>>,
    /// Optional per-vertex texture coordinates (u right, v up, OBJ convention).
    pub uvs: Option<Vec<DVec2>>,
    /// Optional per-vertex materials.
    pub materials: Option<Vec<Material>>,
}

/// How the undirected edges of a mesh are used by its triangles (see [`TriMesh::edge_topology`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EdgeTopology {
    /// Number of distinct undirected edges.
    pub edges: usize,
    /// Edges used by exactly one triangle (holes, open borders).
    pub boundary: usize,
    /// Edges used by three or more triangles.
    pub non_manifold: usize,
    /// Edges used by exactly two triangles that traverse it in the same direction (the two
    /// triangles disagree on orientation).
    pub inconsistent: usize,
    /// Triangles with a repeated vertex index (they contribute no proper edges).
    pub collapsed_triangles: usize,
}

impl EdgeTopology {
    /// Closed, edge-manifold and consistently oriented: every undirected edge is used by exactly
    /// two triangles, once in each direction, and no triangle repeats a vertex index.
    pub fn is_watertight(&self) -> bool {
        self.edges > 0
            && self.boundary == 0
            && self.non_manifold == 0
            && self.inconsistent == 0
            && self.collapsed_triangles == 0
    }
}

impl TriMesh {
    /// A mesh without attributes.
    pub fn new(positions: Vec<DVec3>, triangles: Vec<[u32; 3]>) -> Self {
        Self {
            positions,
            triangles,
            ..Default::default()
        }
    }

    /// Number of vertices (including unused ones).
    pub fn num_vertices(&self) -> usize {
        self.positions.len()
    }

    /// Number of triangles.
    pub fn num_triangles(&self) -> usize {
        self.triangles.len()
    }

    /// Checks the invariants other code relies on: indices in range, attribute arrays as long
    /// as `positions`, finite positions. Returns a message naming the first offending item.
    pub fn validate(&self) -> Result<()> {
        let n = self.positions.len();
        if let Some(i) = self.positions.iter().position(|p| !p.is_finite()) {
            bail!(
                "vertex {i} has a non-finite position {:?}",
                self.positions[i]
            );
        }
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&v) = tri.iter().find(|&&v| v as usize >= n) {
                bail!("triangle {t} refers to vertex {v}, but the mesh has {n} vertices");
            }
        }
        let check = |name: &str, len: Option<usize>| -> Result<()> {
            match len {
                Some(l) if l != n => bail!("{name} has {l} entries for {n} vertices"),
                _ => Ok(()),
            }
        };
        check("normals", self.normals.as_ref().map(Vec::len))?;
        check("uvs", self.uvs.as_ref().map(Vec::len))?;
        check("materials", self.materials.as_ref().map(Vec::len))?;
        Ok(())
    }

    /// The three corner positions of triangle `t`. Panics if `t` or its indices are out of
    /// range (see [`TriMesh::validate`]).
    #[inline]
    pub fn triangle_positions(&self, t: usize) -> [DVec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.positions[a as usize],
            self.positions[b as usize],
            self.positions[c as usize],
        ]
    }

    /// `(b - a) × (c - a)` of triangle `t`: its right-hand normal scaled by twice its area.
    #[inline]
    pub fn scaled_face_normal(&self, t: usize) -> DVec3 {
        let [a, b, c] = self.triangle_positions(t);
        (b - a).cross(c - a)
    }

    /// Unit right-hand normal of triangle `t` (outward for a correctly oriented mesh); zero for a
    /// degenerate (zero-area) triangle.
    pub fn face_normal(&self, t: usize) -> DVec3 {
        self.scaled_face_normal(t).normalize_or_zero()
    }

    /// [`TriMesh::face_normal`] of every triangle.
    pub fn face_normals(&self) -> Vec<DVec3> {
        (0..self.triangles.len())
            .map(|t| self.face_normal(t))
            .collect()
    }

    /// Area of every triangle (square world units).
    pub fn face_areas(&self) -> Vec<f64> {
        (0..self.triangles.len())
            .map(|t| 0.5 * self.scaled_face_normal(t).length())
            .collect()
    }

    /// Total surface area (square world units).
    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| 0.5 * self.scaled_face_normal(t).length())
            .sum()
    }

    /// Area-weighted vertex normals: the normalized sum of the scaled face normals of the
    /// triangles around each vertex, so zero-area triangles contribute nothing. A vertex whose
    /// sum vanishes (unused, or only touched by degenerate triangles) gets `+z`, so every
    /// returned normal has unit length.
    pub fn vertex_normals(&self) -> Vec<DVec3> {
        let mut acc = vec![DVec3::ZERO; self.positions.len()];
        for t in 0..self.triangles.len() {
            let n = self.scaled_face_normal(t);
            for &v in &self.triangles[t] {
                acc[v as usize] += n;
            }
        }
        acc.into_iter()
            .map(|n| n.try_normalize().unwrap_or(DVec3::Z))
            .collect()
    }

    /// Sets `normals` to [`TriMesh::vertex_normals`].
    pub fn compute_vertex_normals(&mut self) {
        self.normals = Some(self.vertex_normals());
    }

    /// Axis-aligned bounding box `(min, max)` of all vertices, `None` for a mesh without any.
    pub fn bounding_box(&self) -> Option<(DVec3, DVec3)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), &p| (lo.min(p), hi.max(p))),
        )
    }

    /// Signed enclosed volume by the divergence theorem, Σ a·(b×c)/6 (cubic world units).
    /// Positive for a closed mesh oriented outward, negative if inside out; meaningless for an
    /// open mesh. Computed relative to the bounding-box centre to limit cancellation.
    pub fn signed_volume(&self) -> f64 {
        let Some((lo, hi)) = self.bounding_box() else {
            return 0.0;
        };
        let o = 0.5 * (lo + hi);
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.triangle_positions(t);
                (a - o).dot((b - o).cross(c - o))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Counts how the undirected edges are used by the triangles (see [`EdgeTopology`]).
    /// Indices must be in range.
    pub fn edge_topology(&self) -> EdgeTopology {
        // Each directed half-edge as (min, max, forward?) sorted so equal edges are adjacent.
        let mut half: Vec<(u64, bool)> = Vec::with_capacity(self.triangles.len() * 3);
        let mut topo = EdgeTopology::default();
        for tri in &self.triangles {
            if tri[0] == tri[1] || tri[1] == tri[2] || tri[0] == tri[2] {
                topo.collapsed_triangles += 1;
                continue;
            }
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let key = ((a.min(b) as u64) << 32) | a.max(b) as u64;
                half.push((key, a < b));
            }
        }
        half.sort_unstable();
        let mut i = 0;
        while i < half.len() {
            let mut j = i;
            while j < half.len() && half[j].0 == half[i].0 {
                j += 1;
            }
            topo.edges += 1;
            match j - i {
                1 => topo.boundary += 1,
                2 => {
                    if half[i].1 == half[i + 1].1 {
                        topo.inconsistent += 1;
                    }
                }
                _ => topo.non_manifold += 1,
            }
            i = j;
        }
        topo
    }

    /// Closed, edge-manifold and consistently oriented (see [`EdgeTopology::is_watertight`]).
    /// Coincident but distinct vertices are *not* merged: this is a property of the indices.
    pub fn is_watertight(&self) -> bool {
        self.edge_topology().is_watertight()
    }

    /// Euler characteristic V − E + F over the vertices used by triangles (2 for a sphere, 0 for
    /// a torus, 2 − 2g for a closed orientable surface of genus g, summed over components).
    pub fn euler_characteristic(&self) -> i64 {
        let mut used = vec![false; self.positions.len()];
        for tri in &self.triangles {
            for &v in tri {
                if let Some(u) = used.get_mut(v as usize) {
                    *u = true;
                }
            }
        }
        let v = used.iter().filter(|&&u| u).count() as i64;
        let e = self.edge_topology().edges as i64;
        v - e + self.triangles.len() as i64
    }

    /// The mesh made of the triangles `t` with `keep[t]`, without the vertices no kept triangle
    /// uses; attributes follow their vertices, relative order is preserved.
    pub fn select_triangles(&self, keep: &[bool]) -> Self {
        let triangles = self
            .triangles
            .iter()
            .zip(keep)
            .filter(|(_, k)| **k)
            .map(|(t, _)| *t)
            .collect();
        Self {
            triangles,
            ..self.clone()
        }
        .without_unused_vertices()
    }

    /// Drops the vertices that no triangle uses, renumbering the rest in their original order
    /// and keeping their attributes. Indices must be in range; an attribute array whose length
    /// differs from `positions` is dropped.
    pub fn without_unused_vertices(mut self) -> Self {
        let n = self.positions.len();
        let mut remap = vec![u32::MAX; n];
        for tri in &self.triangles {
            for &v in tri {
                remap[v as usize] = 0;
            }
        }
        let mut next = 0u32;
        let mut kept = Vec::new();
        for (old, r) in remap.iter_mut().enumerate() {
            if *r == 0 {
                *r = next;
                next += 1;
                kept.push(old);
            }
        }
        for tri in &mut self.triangles {
            for v in tri.iter_mut() {
                *v = remap[*v as usize];
            }
        }
        fn pick<T: Copy>(v: &[T], kept: &[usize]) -> Vec<T> {
            kept.iter().map(|&i| v[i]).collect()
        }
        Self {
            positions: pick(&self.positions, &kept),
            triangles: self.triangles,
            normals: self
                .normals
                .as_deref()
                .filter(|a| a.len() == n)
                .map(|a| pick(a, &kept)),
            uvs: self
                .uvs
                .as_deref()
                .filter(|a| a.len() == n)
                .map(|a| pick(a, &kept)),
            materials: self
                .materials
                .as_deref()
                .filter(|a| a.len() == n)
                .map(|a| pick(a, &kept)),
        }
    }
}
