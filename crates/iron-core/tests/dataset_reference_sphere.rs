//! Conformance of the dataset loader, the cameras and the PNG decoding with the Mitsuba 3
//! reference sphere (`reference/mitsuba3_sphere`, see its README): a sphere of radius
//! 0.9 at the origin, masks = pixel-centre rays that hit it, PNG = encode_u8(EXR).

use iron_core::DVec3;
use iron_core::camera::{Camera, Ray};
use iron_core::dataset::{IronDataset, View};
use iron_core::image::{ChannelMode, Image, encode_u8, read_exr};

const RADIUS: f64 = 0.9;

fn load() -> IronDataset {
    IronDataset::load(iron_core::testing::reference_dir().join("mitsuba3_sphere")).unwrap()
}

fn all_views(ds: &IronDataset) -> Vec<(&'static str, &View)> {
    let mut v: Vec<(&'static str, &View)> = ds.train.views.iter().map(|v| ("train", v)).collect();
    v.extend(ds.test.as_ref().unwrap().views.iter().map(|v| ("test", v)));
    v
}

/// Distance from the origin to the ray's half-line (the sphere at the origin is hit iff < r).
fn ray_origin_distance(r: &Ray) -> f64 {
    let t = (-r.origin.dot(r.dir)).max(0.0);
    r.at(t).length()
}

fn in_mask(m: &Image, x: i64, y: i64) -> bool {
    x >= 0
        && y >= 0
        && (x as usize) < m.width
        && (y as usize) < m.height
        && m.get(x as usize, y as usize, 0) > 0.5
}

/// Pixel (x, y) or one of its 8 neighbours is in the mask.
fn near_mask(m: &Image, x: i64, y: i64) -> bool {
    (-1..=1).any(|dy| (-1..=1).any(|dx| in_mask(m, x + dx, y + dy)))
}

/// The vertices and triangles of `gt_mesh.obj` (an icosphere of radius 0.9).
fn load_mesh() -> (Vec<DVec3>, Vec<[usize; 3]>) {
    let path = iron_core::testing::reference_dir().join("mitsuba3_sphere/gt_mesh.obj");
    let (models, _) = tobj::load_obj(&path, &tobj::LoadOptions::default()).unwrap();
    let mesh = &models[0].mesh;
    let verts = mesh
        .positions
        .chunks_exact(3)
        .map(|p| DVec3::new(p[0], p[1], p[2]))
        .collect();
    let faces = mesh
        .indices
        .chunks_exact(3)
        .map(|f| [f[0] as usize, f[1] as usize, f[2] as usize])
        .collect();
    (verts, faces)
}

/// Radius of the largest ball at the origin inside the (convex) mesh: the smallest distance of
/// a face plane to the origin.
fn inscribed_radius(verts: &[DVec3], faces: &[[usize; 3]]) -> f64 {
    faces
        .iter()
        .map(|f| {
            let (a, b, c) = (verts[f[0]], verts[f[1]], verts[f[2]]);
            (b - a).cross(c - a).normalize().dot(a).abs()
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn loads_without_errors_or_warnings() {
    let ds = load();
    assert!(ds.warnings.is_empty(), "{:?}", ds.warnings);
    assert_eq!(ds.light, Some(20.0));
    assert_eq!(ds.train.len(), 16);
    assert_eq!(ds.test.as_ref().unwrap().len(), 4);
    let names: Vec<&str> = ds.train.views.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(&names[..3], ["0.png", "1.png", "2.png"]);
    assert_eq!(names[15], "15.png");
    for (_, v) in all_views(&ds) {
        assert_eq!((v.camera.width, v.camera.height), (128, 128));
        assert_eq!(
            (v.image.width, v.image.height, v.image.channels),
            (128, 128, 3)
        );
        let m = v.mask.as_ref().expect("every reference view has a mask");
        assert!(m.data.iter().all(|&x| x == 0.0 || x == 1.0), "binary mask");
        // Distance 3, 40 degree horizontal field of view.
        assert!((v.camera.center().length() - 3.0).abs() < 1e-9);
        let fx = 64.0 / (20f64.to_radians()).tan();
        assert!((v.camera.k.x_axis.x - fx).abs() < 1e-9);
    }
}

#[test]
fn pixel_centre_rays_and_projection_are_mutually_consistent() {
    let ds = load();
    let mut worst = 0.0f64;
    for (_, v) in all_views(&ds) {
        let c = &v.camera;
        for j in 0..c.height {
            for i in 0..c.width {
                let r = c.pixel_ray(i, j);
                assert!((r.dir.length() - 1.0).abs() < 1e-12);
                assert_eq!(r.origin, c.center());
                for t in [0.5, 3.0] {
                    let (q, z) = c.project(r.at(t)).unwrap();
                    worst = worst
                        .max((q.x - (i as f64 + 0.5)).abs())
                        .max((q.y - (j as f64 + 0.5)).abs());
                    // Camera-space depth is t times the cosine to the optical axis.
                    assert!((z - t * r.dir.dot(c.forward())).abs() < 1e-12);
                }
            }
        }
        // The cameras look at the sphere: the principal point's ray passes through the origin.
        let centre = c.ray(c.k.z_axis.x, c.k.z_axis.y);
        assert!(ray_origin_distance(&centre) < 1e-9);
    }
    assert!(worst < 1e-9, "reprojection error {worst} px");
}

#[test]
fn mask_pixels_are_the_pixel_centre_hits_of_the_sphere_up_to_a_1px_rim_band() {
    let ds = load();
    let (verts, faces) = load_mesh();
    let r_in = inscribed_radius(&verts, &faces);
    assert!(r_in < RADIUS && r_in > RADIUS * (1.0 - 5e-4), "{r_in}");
    let (mut mask_px, mut band_hits, mut min_band_dist) = (0usize, 0usize, f64::INFINITY);
    for (split, v) in all_views(&ds) {
        let m = v.mask.as_ref().unwrap();
        for j in 0..128u32 {
            for i in 0..128u32 {
                let d = ray_origin_distance(&v.camera.pixel_ray(i, j));
                if m.get(i as usize, j as usize, 0) > 0.5 {
                    mask_px += 1;
                    assert!(
                        d < RADIUS,
                        "{split}/{}: mask pixel ({i}, {j}) misses (distance {d})",
                        v.name
                    );
                } else if d < RADIUS {
                    // Outside the mask but hitting the analytic sphere: only on the rim, where the
                    // icosphere lies slightly inside the sphere.
                    band_hits += 1;
                    min_band_dist = min_band_dist.min(d);
                    assert!(
                        near_mask(m, i as i64, j as i64),
                        "{split}/{}: pixel ({i}, {j}) hits the sphere (distance {d}) far from the mask",
                        v.name
                    );
                }
            }
        }
    }
    eprintln!(
        "mask pixels {mask_px}, non-mask pixel hits in the 1-px band {band_hits}, smallest \
         distance among them {min_band_dist:.6} (mesh inscribed radius {r_in:.6})"
    );
    assert!(mask_px > 20 * 5000, "the sphere covers ~40% of each view");
    // Rays closer to the origin than the mesh's inscribed ball hit the mesh, so a pixel outside
    // the mask can only graze the sphere between the icosphere and the sphere.
    assert!(
        min_band_dist >= r_in,
        "{min_band_dist} < inscribed radius {r_in}"
    );
}

#[test]
fn projected_gt_mesh_vertices_land_in_the_masks() {
    let ds = load();
    let path = iron_core::testing::reference_dir().join("mitsuba3_sphere/gt_mesh.obj");
    let (models, _) = tobj::load_obj(&path, &tobj::LoadOptions::default()).unwrap();
    let pos = &models[0].mesh.positions;
    let verts: Vec<DVec3> = pos
        .chunks_exact(3)
        .map(|p| DVec3::new(p[0], p[1], p[2]))
        .collect();
    assert_eq!(verts.len(), 10242);
    for v in &verts {
        assert!(
            (v.length() - RADIUS).abs() < 1e-6,
            "icosphere vertices lie on the sphere"
        );
    }
    let (mut interior_total, mut rim_outside) = (0usize, 0usize);
    for (split, view) in all_views(&ds) {
        let cam: &Camera = &view.camera;
        let m = view.mask.as_ref().unwrap();
        let c = cam.center();
        let fx = cam.k.x_axis.x.min(cam.k.y_axis.y);
        // Angular radius of the sphere's silhouette as seen from the camera.
        let silhouette = (RADIUS / c.length()).asin();
        let mut interior = 0usize;
        for v in &verts {
            let (q, _) = cam
                .project(*v)
                .expect("the whole sphere is in front of every camera");
            let (x, y) = (q.x.floor() as i64, q.y.floor() as i64);
            // Every vertex (front or back) projects into the sphere's disk: a mask pixel or,
            // on the rim, a neighbour of one.
            assert!(
                near_mask(m, x, y),
                "{split}/{}: vertex {v} lands at {q} far from the mask",
                view.name
            );
            if !in_mask(m, x, y) {
                rim_outside += 1;
            }
            // Facing the camera and at least 1 px (in angle, 1/fx) inside the silhouette: the
            // centre of the pixel it lands in is within 0.71 px, so its ray hits the sphere.
            let facing = v.dot(c - *v) > 0.0;
            let angle = (*v - c).angle_between(-c);
            if facing && angle < silhouette - 1.0 / fx {
                interior += 1;
                assert!(
                    in_mask(m, x, y),
                    "{split}/{}: interior vertex {v} at {q} outside the mask",
                    view.name
                );
            }
        }
        // A cap of (1 - 0.3) / 2 = 35% of the vertices (~3580) faces a camera at distance 3;
        // the 1-px margin removes a rim band, wide on the sphere as it is foreshortened.
        assert!(
            interior > 2500,
            "{split}/{}: only {interior} interior vertices",
            view.name
        );
        interior_total += interior;
    }
    eprintln!(
        "interior camera-facing vertices in mask pixels: {interior_total} over 20 views; \
         vertex projections on the rim just outside the mask: {rim_outside}"
    );
}

#[test]
fn png_is_the_reference_encoding_of_the_linear_exr() {
    let ds = load();
    let root = iron_core::testing::reference_dir().join("mitsuba3_sphere");
    let (mut exact, mut total, mut worst) = (0usize, 0usize, 0i32);
    for (split, v) in all_views(&ds) {
        let exr = read_exr(
            root.join(split)
                .join("image_linear")
                .join(format!("{}.exr", v.stem())),
            ChannelMode::Rgb,
        )
        .unwrap();
        assert_eq!((exr.width, exr.height, exr.channels), (128, 128, 3));
        assert!(exr.first_non_finite().is_none());
        // Decoding the 8-bit PNG and re-encoding gives back the stored codes, so comparing codes
        // compares the file with encode_u8(EXR).
        let raw = image::open(root.join(split).join("image").join(&v.name))
            .unwrap()
            .to_rgb8()
            .into_raw();
        for ((png, lin), code) in v.image.data.iter().zip(&exr.data).zip(&raw) {
            assert_eq!(encode_u8(*png), *code);
            let d = (encode_u8(*lin) as i32 - *code as i32).abs();
            worst = worst.max(d);
            exact += (d == 0) as usize;
            total += 1;
        }
    }
    eprintln!(
        "PNG == encode_u8(EXR) for {exact} of {total} values; worst difference {worst} code(s)"
    );
    assert!(worst <= 1, "PNG and EXR differ by {worst}/255");
    assert!(exact as f64 > 0.99 * total as f64, "{exact} / {total}");
}
