//! BVH queries against brute force, and the Chamfer metric.

use iron_core::DVec3;
use iron_core::camera::Ray;
use iron_core::geometry::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn random_point(rng: &mut Pcg64, r: f64) -> DVec3 {
    DVec3::new(
        rng.random_range(-r..r),
        rng.random_range(-r..r),
        rng.random_range(-r..r),
    )
}

/// A soup of random triangles, including a few degenerate ones (collinear, coincident corners).
fn random_soup(rng: &mut Pcg64, n: usize) -> TriMesh {
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for t in 0..n {
        let c = random_point(rng, 1.0);
        let a = c + random_point(rng, 0.2);
        let mut b = c + random_point(rng, 0.2);
        let mut d = c + random_point(rng, 0.2);
        if t % 17 == 0 {
            d = a + (b - a) * 0.3; // collinear
        }
        if t % 23 == 0 {
            b = a; // two coincident corners
        }
        if t % 41 == 0 {
            b = a;
            d = a; // a point
        }
        let base = positions.len() as u32;
        positions.extend([a, b, d]);
        triangles.push([base, base + 1, base + 2]);
    }
    TriMesh::new(positions, triangles)
}

#[test]
fn ray_casts_match_brute_force() {
    let mut rng = Pcg64::seed_from_u64(1);
    for (mesh, rays) in [
        (random_soup(&mut rng, 300), 2000),
        (icosphere(0.8, 3), 1000),
    ] {
        let bvh = MeshBvh::new(&mesh).unwrap();
        let mut hits = 0;
        for _ in 0..rays {
            let origin = random_point(&mut rng, 1.5);
            let dir = (random_point(&mut rng, 1.0) - origin * 0.5).normalize();
            let ray = Ray { origin, dir };
            let t_min = rng.random_range(-0.5..0.5);
            let t_max = if rng.random_bool(0.5) {
                f64::INFINITY
            } else {
                rng.random_range(0.0..3.0)
            };
            let fast = bvh.intersect(&ray, t_min, t_max);
            let slow = bvh.intersect_brute_force(&ray, t_min, t_max);
            match (fast, slow) {
                (None, None) => {}
                (Some(f), Some(s)) => {
                    hits += 1;
                    assert_eq!(f.t, s.t);
                    let [a, b, c] = bvh.triangle(f.triangle);
                    let p = a * f.barycentric[0] + b * f.barycentric[1] + c * f.barycentric[2];
                    assert!(p.distance(ray.at(f.t)) < 1e-9);
                    assert!((f.barycentric.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                    assert!(f.t >= t_min && f.t < t_max);
                    assert!((f.geometric_normal.length() - 1.0).abs() < 1e-12);
                }
                other => panic!("bvh and brute force disagree: {other:?}"),
            }
            let shadow = bvh.occluded(&ray, t_max);
            let expect = bvh
                .intersect_brute_force(&ray, f64::MIN_POSITIVE, t_max)
                .is_some();
            assert_eq!(shadow, expect);
        }
        assert!(hits > rays / 10, "too few hits to be a test: {hits}");
    }
}

#[test]
fn rays_hit_both_faces_and_report_the_stored_normal() {
    let tri = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::Y], vec![[0, 1, 2]]);
    let bvh = MeshBvh::new(&tri).unwrap();
    let down = Ray {
        origin: DVec3::new(0.2, 0.2, 1.0),
        dir: -DVec3::Z,
    };
    let up = Ray {
        origin: DVec3::new(0.2, 0.2, -1.0),
        dir: DVec3::Z,
    };
    for ray in [down, up] {
        let h = bvh.intersect(&ray, 0.0, f64::INFINITY).expect("hit");
        assert!((h.t - 1.0).abs() < 1e-15);
        assert_eq!(h.geometric_normal, DVec3::Z);
        let b = h.barycentric;
        assert!(
            (b[0] - 0.6).abs() < 1e-12 && (b[1] - 0.2).abs() < 1e-12 && (b[2] - 0.2).abs() < 1e-12
        );
    }
    assert!(
        bvh.intersect(&down, 0.0, 1.0).is_none(),
        "t_max is exclusive"
    );
    assert!(bvh.intersect(&down, 1.5, 9.0).is_none());
    assert!(bvh.occluded(&down, 2.0) && !bvh.occluded(&down, 0.5));
    // A ray along a shared edge of a closed mesh hits (watertight test).
    let sphere = icosphere(1.0, 1);
    let sb = MeshBvh::new(&sphere).unwrap();
    for v in &sphere.positions {
        let ray = Ray {
            origin: *v * 3.0,
            dir: -v.normalize(),
        };
        assert!(
            sb.intersect(&ray, 0.0, f64::INFINITY).is_some(),
            "ray through a vertex missed"
        );
    }
}

#[test]
fn closest_points_match_brute_force_and_are_exact() {
    let mut rng = Pcg64::seed_from_u64(2);
    let mesh = random_soup(&mut rng, 300);
    let bvh = MeshBvh::new(&mesh).unwrap();
    for _ in 0..2000 {
        let p = random_point(&mut rng, 1.6);
        let fast = bvh.closest_point(p);
        let slow = bvh.closest_point_brute_force(p);
        assert_eq!(fast.distance, slow.distance);
        assert!((fast.point.distance(p) - fast.distance).abs() < 1e-15);
    }
    // The point-triangle distance against parry's independent projection, on proper triangles.
    use parry3d_f64::query::PointQuery;
    for _ in 0..5000 {
        let [a, b, c] = [0; 3].map(|_| random_point(&mut rng, 1.0));
        let p = random_point(&mut rng, 2.0);
        let q = closest_point_on_triangle(p, [a, b, c]);
        let r = parry3d_f64::shape::Triangle::new(a, b, c)
            .project_local_point(p, true)
            .point;
        assert!((q.distance(p) - r.distance(p)).abs() < 1e-12, "{q} vs {r}");
    }
    // Degenerate triangles: distance to the segment / point.
    let q = closest_point_on_triangle(
        DVec3::new(0.5, 1.0, 0.0),
        [DVec3::ZERO, DVec3::X, DVec3::X * 0.5],
    );
    assert!((q - DVec3::new(0.5, 0.0, 0.0)).length() < 1e-15);
    let q = closest_point_on_triangle(DVec3::ONE, [DVec3::X; 3]);
    assert_eq!(q, DVec3::X);
}

#[test]
fn bvh_rejects_bad_meshes_and_is_send_sync() {
    fn is_send_sync<T: Send + Sync>() {}
    is_send_sync::<MeshBvh>();
    let err = MeshBvh::new(&TriMesh::default()).unwrap_err();
    assert!(format!("{err:#}").contains("no triangles"));
    let bad = TriMesh::new(vec![DVec3::ZERO], vec![[0, 1, 2]]);
    assert!(format!("{:#}", MeshBvh::new(&bad).unwrap_err()).contains("vertex 1"));
    let nan = TriMesh::new(vec![DVec3::ZERO, DVec3::X, DVec3::NAN], vec![[0, 1, 2]]);
    assert!(MeshBvh::new(&nan).is_err());
}

#[test]
fn icosphere_chamfer_matches_the_radius_gap() {
    for sub in [4, 5] {
        let a = icosphere(0.9, sub);
        let b = icosphere(0.95, sub);
        assert!(a.is_watertight() && a.signed_volume() > 0.0);
        assert_eq!(a.num_vertices(), 10 * 4usize.pow(sub) + 2);
        let r = chamfer_l1(&a, &b).unwrap();
        println!("icosphere r=0.9 vs 0.95, {sub} subdivisions: {r:?}");
        assert!((r.chamfer_l1 - 0.05).abs() <= 1e-3, "{r:?}");
        assert!((r.chamfer_l1 - 0.5 * (r.a_to_b_mean + r.b_to_a_mean)).abs() < 1e-15);
        assert!(r.a_to_b_max >= r.a_to_b_mean - 1e-12 && r.b_to_a_max >= r.b_to_a_mean - 1e-12);
        let json = serde_json::to_value(r).unwrap();
        assert!(
            json["chamfer_l1"].is_f64()
                && json["a_to_b_mean"].is_f64()
                && json["b_to_a_mean"].is_f64()
        );
    }
    let a = icosphere(0.9, 4);
    let same = chamfer_l1(&a, &a).unwrap();
    assert_eq!(same.chamfer_l1, 0.0);
    assert!(chamfer_l1(&a, &TriMesh::default()).is_err());
}
