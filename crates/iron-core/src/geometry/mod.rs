//! Triangle meshes and what IRON does with them: marching cubes on a sampled field, the
//! largest-connected-component filter, OBJ/PLY input and output, BVH queries (ray casts and
//! closest points) and the Chamfer L1 metric of IRON's protocol.

pub mod mesh;

pub use mesh::TriMesh;
