//! An indexed triangle mesh with optional per-vertex attributes.

use crate::brdf::Material;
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
