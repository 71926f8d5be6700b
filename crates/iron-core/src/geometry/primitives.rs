//! Analytic meshes for tests, references and synthetic scenes.

use super::TriMesh;
use glam::DVec3;
use std::collections::HashMap;

/// The most subdivisions [`icosphere`] performs (10 gives 10 485 762 vertices).
pub const MAX_ICOSPHERE_SUBDIVISIONS: u32 = 10;

/// A geodesic sphere of `radius` centred at the origin: the regular icosahedron with each
/// triangle split into four `subdivisions` times, every vertex projected onto the sphere.
/// `10 · 4ⁿ + 2` vertices and `20 · 4ⁿ` triangles, counter-clockwise seen from outside, with
/// exact outward unit normals. Watertight. `subdivisions` is clamped to
/// [`MAX_ICOSPHERE_SUBDIVISIONS`].
pub fn icosphere(radius: f64, subdivisions: u32) -> TriMesh {
    let phi = (1.0 + 5f64.sqrt()) / 2.0;
    // The 12 vertices (0, ±1, ±φ) and their cyclic permutations; edges have length 2, and the
    // 20 faces are the triples of mutually adjacent vertices, oriented outward.
    let mut corners = Vec::with_capacity(12);
    for s1 in [-1.0, 1.0] {
        for s2 in [-1.0, 1.0] {
            corners.push(DVec3::new(0.0, s1, s2 * phi));
            corners.push(DVec3::new(s1, s2 * phi, 0.0));
            corners.push(DVec3::new(s2 * phi, 0.0, s1));
        }
    }
    let adjacent = |i: usize, j: usize| (corners[i].distance(corners[j]) - 2.0).abs() < 1e-9;
    let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(20);
    for i in 0..12 {
        for j in i + 1..12 {
            for k in j + 1..12 {
                if adjacent(i, j) && adjacent(j, k) && adjacent(i, k) {
                    let (a, b, c) = (corners[i], corners[j], corners[k]);
                    let outward = (b - a).cross(c - a).dot(a + b + c) > 0.0;
                    let (i, j, k) = (i as u32, j as u32, k as u32);
                    triangles.push(if outward { [i, j, k] } else { [i, k, j] });
                }
            }
        }
    }
    let mut dirs: Vec<DVec3> = corners.iter().map(|c| c.normalize()).collect();
    for _ in 0..subdivisions.min(MAX_ICOSPHERE_SUBDIVISIONS) {
        let mut midpoint: HashMap<(u32, u32), u32> =
            HashMap::with_capacity(triangles.len() * 3 / 2);
        let mut mid = |a: u32, b: u32, dirs: &mut Vec<DVec3>| -> u32 {
            *midpoint.entry((a.min(b), a.max(b))).or_insert_with(|| {
                dirs.push((dirs[a as usize] + dirs[b as usize]).normalize());
                dirs.len() as u32 - 1
            })
        };
        let mut next = Vec::with_capacity(triangles.len() * 4);
        for &[a, b, c] in &triangles {
            let ab = mid(a, b, &mut dirs);
            let bc = mid(b, c, &mut dirs);
            let ca = mid(c, a, &mut dirs);
            next.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    let positions = dirs.iter().map(|&d| d * radius).collect();
    TriMesh {
        positions,
        triangles,
        normals: Some(dirs),
        ..Default::default()
    }
}
