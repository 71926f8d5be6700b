//! Triangle meshes and what IRON does with them: marching cubes on a sampled field, the
//! largest-connected-component filter, OBJ/PLY input and output, BVH queries (ray casts and
//! closest points) and the Chamfer L1 metric of IRON's protocol.
//!
//! Orientation convention everywhere: triangles are counter-clockwise seen from outside, so the
//! right-hand normal `(b - a) × (c - a)` points out of the object and a closed mesh has a positive
//! signed volume. Marching cubes produces this orientation for fields that are negative inside.

pub mod bvh;
pub mod chamfer;
pub mod components;
pub mod marching_cubes;
pub mod mesh;
pub mod obj;
pub mod ply;
pub mod primitives;

pub use bvh::{Closest, Hit, MeshBvh, closest_point_on_triangle, intersect_triangle};
pub use chamfer::{ChamferReport, chamfer_l1, chamfer_l1_with};
pub use components::{largest_component, triangle_components};
pub use marching_cubes::{Grid, marching_cubes, sample_grid, sample_grid_dims};
pub use mesh::{EdgeTopology, TriMesh};
pub use obj::{ObjVertices, ObjWriteOptions, obj_from_bytes, read_obj, read_obj_with, write_obj};
pub use ply::{ply_from_bytes, read_ply, write_ply};
pub use primitives::icosphere;

use anyhow::{Result, bail};
use std::path::Path;

/// Mesh file formats iron reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    Obj,
    Ply,
}

impl MeshFormat {
    /// The format named by a path's extension (`.obj` or `.ply`, any case).
    pub fn from_path(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("obj") => Ok(Self::Obj),
            Some("ply") => Ok(Self::Ply),
            _ => bail!(
                "{}: unknown mesh format (expected a .obj or .ply file)",
                path.display()
            ),
        }
    }
}

/// Reads an OBJ ([`read_obj`]: positions welded) or PLY ([`read_ply`]) file, by extension.
pub fn read_mesh(path: &Path) -> Result<TriMesh> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Obj => read_obj(path),
        MeshFormat::Ply => read_ply(path),
    }
}

/// Writes an OBJ ([`write_obj`], no material library) or binary PLY ([`write_ply`]) file, by
/// extension. Only PLY keeps per-vertex materials.
pub fn write_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Obj => write_obj(path, mesh, &ObjWriteOptions::default()),
        MeshFormat::Ply => write_ply(path, mesh),
    }
}
