//! Marching cubes, mesh utilities and the largest-component filter on analytic fields.

use iron_core::DVec3;
use iron_core::geometry::*;
use rand::{Rng, SeedableRng};

fn sphere_sdf(r: f64) -> impl Fn(DVec3) -> f64 + Sync {
    move |p: DVec3| p.length() - r
}

/// Torus around z with major radius `big` and minor radius `small`.
fn torus_sdf(big: f64, small: f64) -> impl Fn(DVec3) -> f64 + Sync {
    move |p: DVec3| DVec3::new(p.truncate().length() - big, p.z, 0.0).length() - small
}

fn assert_watertight(mesh: &TriMesh, what: &str) {
    mesh.validate().unwrap();
    let topo = mesh.edge_topology();
    assert!(topo.is_watertight(), "{what}: {topo:?}");
}

#[test]
fn sphere_is_watertight_outward_genus_zero_and_close_to_the_sphere() {
    let r = 0.6;
    let grid = sample_grid(sphere_sdf(r), DVec3::splat(-1.0), DVec3::splat(1.0), 128);
    let mesh = marching_cubes(&grid, 0.0);
    assert_watertight(&mesh, "sphere");
    assert_eq!(mesh.euler_characteristic(), 2);
    // Outward orientation: positive volume close to 4/3 π r³ and normals pointing away.
    let v = mesh.signed_volume();
    let exact = 4.0 / 3.0 * std::f64::consts::PI * r * r * r;
    assert!((v - exact).abs() < 2e-3 * exact, "volume {v} vs {exact}");
    let normals = mesh.face_normals();
    let outward = (0..mesh.num_triangles())
        .filter(|&t| {
            let c = mesh.triangle_positions(t).iter().sum::<DVec3>() / 3.0;
            normals[t].dot(c) > 0.0
        })
        .count();
    assert!(outward as f64 > 0.999 * mesh.num_triangles() as f64);
    for n in mesh.vertex_normals() {
        assert!((n.length() - 1.0).abs() < 1e-9);
    }

    // Chamfer to the true sphere: mesh vertices to the sphere analytically, and dense points of
    // the sphere (an icosphere's vertices lie exactly on it) to the mesh surface.
    let to_sphere = mesh
        .positions
        .iter()
        .map(|p| (p.length() - r).abs())
        .sum::<f64>()
        / mesh.num_vertices() as f64;
    let bvh = MeshBvh::new(&mesh).unwrap();
    let samples = icosphere(r, 6);
    let to_mesh = samples
        .positions
        .iter()
        .map(|&p| bvh.closest_point(p).distance)
        .sum::<f64>()
        / samples.num_vertices() as f64;
    let chamfer = 0.5 * (to_sphere + to_mesh);
    println!(
        "marching cubes sphere r={r} at 128^3: Chamfer L1 {chamfer:.3e} ({to_sphere:.3e}, {to_mesh:.3e})"
    );
    assert!(chamfer <= 1e-3, "{chamfer}");
}

#[test]
fn torus_has_euler_characteristic_zero() {
    let grid = sample_grid(
        torus_sdf(0.55, 0.2),
        DVec3::splat(-1.0),
        DVec3::splat(1.0),
        64,
    );
    let mesh = marching_cubes(&grid, 0.0);
    assert_watertight(&mesh, "torus");
    assert_eq!(mesh.euler_characteristic(), 0);
    assert!(mesh.signed_volume() > 0.0);
}

#[test]
fn level_and_orientation_follow_increasing_values() {
    // Level 0.25 of the sphere SDF is the sphere of radius 0.75; the negated field flips the
    // triangles (normals towards increasing values, i.e. inwards).
    let grid = sample_grid(sphere_sdf(0.5), DVec3::splat(-1.0), DVec3::splat(1.0), 48);
    let mesh = marching_cubes(&grid, 0.25);
    let mean_r =
        mesh.positions.iter().map(|p| p.length()).sum::<f64>() / mesh.num_vertices() as f64;
    assert!((mean_r - 0.75).abs() < 1e-3, "{mean_r}");
    let neg = Grid {
        values: grid.values.iter().map(|v| -v).collect(),
        ..grid.clone()
    };
    let inv = marching_cubes(&neg, -0.25);
    assert_watertight(&inv, "negated");
    assert!(inv.signed_volume() < 0.0);
}

/// A smooth random field: a sum of random Gaussian bumps of both signs with a positive offset,
/// forced positive on the grid boundary so all surfaces are closed.
fn noise_grid(seed: u64, n: usize, quantize: Option<f64>) -> Grid {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let bumps: Vec<(DVec3, f64, f64)> = (0..40)
        .map(|_| {
            let c = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            (c, rng.random_range(0.08..0.3), rng.random_range(-1.0..1.0))
        })
        .collect();
    let f = move |p: DVec3| {
        0.1 + bumps
            .iter()
            .map(|(c, s, a)| a * (-(p - *c).length_squared() / (s * s)).exp())
            .sum::<f64>()
    };
    let mut grid = sample_grid(f, DVec3::splat(-1.0), DVec3::splat(1.0), n);
    let [nx, ny, nz] = grid.dims;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let idx = grid.index(i, j, k);
                if let Some(q) = quantize {
                    grid.values[idx] = (grid.values[idx] / q).round() * q;
                }
                if i == 0 || j == 0 || k == 0 || i == nx - 1 || j == ny - 1 || k == nz - 1 {
                    grid.values[idx] = 1.0;
                }
            }
        }
    }
    grid
}

/// Number of cube faces with inside corners on one diagonal only (the ambiguous case).
fn ambiguous_faces(grid: &Grid, level: f64) -> usize {
    let [nx, ny, nz] = grid.dims;
    let inside = |i, j, k| grid.value(i, j, k) < level;
    let mut count = 0;
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx {
                // faces normal to x at sample plane i
                let (a, b, c, d) = (
                    inside(i, j, k),
                    inside(i, j + 1, k),
                    inside(i, j + 1, k + 1),
                    inside(i, j, k + 1),
                );
                if a == c && b == d && a != b {
                    count += 1;
                }
            }
        }
    }
    count
}

#[test]
fn random_smooth_fields_are_watertight_including_ambiguous_cases() {
    let mut total_ambiguous = 0;
    for seed in 0..6 {
        let grid = noise_grid(seed, 40, None);
        total_ambiguous += ambiguous_faces(&grid, 0.0);
        let mesh = marching_cubes(&grid, 0.0);
        assert!(
            mesh.num_triangles() > 100,
            "seed {seed}: {} triangles",
            mesh.num_triangles()
        );
        assert_watertight(&mesh, &format!("noise seed {seed}"));
        assert_eq!(
            mesh.euler_characteristic() % 2,
            0,
            "closed orientable surfaces have even χ"
        );
    }
    assert!(
        total_ambiguous > 0,
        "the fields should exercise ambiguous faces"
    );
}

#[test]
fn samples_exactly_at_the_level_keep_the_mesh_watertight() {
    // Quantized values make many samples equal to the level: crossings land on samples and some
    // triangles have zero area. The index topology must stay closed.
    for seed in 10..14 {
        let grid = noise_grid(seed, 32, Some(0.05));
        let at_level = grid.values.iter().filter(|&&v| v == 0.0).count();
        assert!(at_level > 0);
        let mesh = marching_cubes(&grid, 0.0);
        assert_watertight(&mesh, &format!("quantized seed {seed}"));
        let degenerate = mesh.face_areas().iter().filter(|&&a| a == 0.0).count();
        // Normals stay finite and unit even with zero-area triangles.
        assert!(
            mesh.vertex_normals()
                .iter()
                .all(|n| (n.length() - 1.0).abs() < 1e-9)
        );
        if seed == 10 {
            println!(
                "quantized field: {} triangles, {degenerate} of zero area",
                mesh.num_triangles()
            );
        }
    }
}

#[test]
fn tiny_and_empty_grids() {
    let g = Grid::new(DVec3::ZERO, DVec3::ONE, [1, 5, 5], vec![0.0; 25]).unwrap();
    assert_eq!(marching_cubes(&g, 0.0).num_triangles(), 0);
    assert!(Grid::new(DVec3::ZERO, DVec3::ONE, [2, 2, 2], vec![0.0; 7]).is_err());
    // A single cube with one inside corner: one triangle, oriented away from the corner.
    let mut values = vec![1.0; 8];
    values[0] = -1.0;
    let g = Grid::new(DVec3::ZERO, DVec3::ONE, [2, 2, 2], values).unwrap();
    let m = marching_cubes(&g, 0.0);
    assert_eq!(m.num_triangles(), 1);
    assert!(m.face_normal(0).dot(DVec3::ONE) > 0.0);
    // Every case of a single cube: the surface of a cube padded by outside samples is closed.
    for mask in 0..256u32 {
        let mut values = vec![1.0; 64];
        for c in 0..8 {
            if mask >> c & 1 == 1 {
                let (i, j, k) = (
                    1 + (c & 1) as usize,
                    1 + (c >> 1 & 1) as usize,
                    1 + (c >> 2 & 1) as usize,
                );
                values[i + 4 * (j + 4 * k)] = -1.0;
            }
        }
        let g = Grid::new(DVec3::ZERO, DVec3::ONE, [4, 4, 4], values).unwrap();
        let m = marching_cubes(&g, 0.0);
        if mask != 0 {
            assert_watertight(&m, &format!("padded cube {mask:#010b}"));
            assert!(m.signed_volume() > 0.0);
        }
    }
}

#[test]
fn largest_component_keeps_the_big_sphere_and_its_attributes() {
    let f = |p: DVec3| (p.length() - 0.5).min((p - DVec3::new(0.8, 0.8, 0.8)).length() - 0.1);
    let grid = sample_grid(f, DVec3::splat(-1.0), DVec3::splat(1.0), 48);
    let mut mesh = marching_cubes(&grid, 0.0);
    mesh.compute_vertex_normals();
    let (_, count) = triangle_components(&mesh);
    assert_eq!(count, 2);
    let big = largest_component(&mesh);
    assert_watertight(&big, "largest component");
    assert_eq!(big.euler_characteristic(), 2);
    assert!(big.positions.iter().all(|p| p.length() < 0.6));
    let normals = big.normals.as_ref().expect("normals kept");
    assert_eq!(normals.len(), big.num_vertices());
    // Attributes followed their vertices.
    for (p, n) in big.positions.iter().zip(normals) {
        assert!(n.dot(p.normalize()) > 0.9);
    }
    assert!(big.num_triangles() < mesh.num_triangles());
    assert_eq!(largest_component(&TriMesh::default()), TriMesh::default());
}

#[test]
fn mesh_utilities_on_a_unit_cube() {
    // Unit cube as 12 outward triangles.
    let p: Vec<DVec3> = (0..8)
        .map(|c| DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64))
        .collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let tris = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    let cube = TriMesh::new(p, tris);
    assert!(cube.is_watertight());
    assert!((cube.signed_volume() - 1.0).abs() < 1e-12);
    assert!((cube.surface_area() - 6.0).abs() < 1e-12);
    assert_eq!(cube.euler_characteristic(), 2);
    assert_eq!(cube.bounding_box(), Some((DVec3::ZERO, DVec3::ONE)));
    for (v, n) in cube.positions.iter().zip(cube.vertex_normals()) {
        assert!(n.dot(*v - DVec3::splat(0.5)) > 0.0);
    }
    // Open it: boundary edges; flip a triangle: inconsistent edges.
    let mut open = cube.clone();
    open.triangles.pop();
    assert_eq!(open.edge_topology().boundary, 3);
    let mut flipped = cube.clone();
    flipped.triangles[0].swap(1, 2);
    assert!(flipped.edge_topology().inconsistent > 0);
    assert!(!flipped.is_watertight());
    let mut bad = cube;
    bad.triangles[0][0] = 99;
    assert!(bad.validate().is_err());
}
