//! Asset export on the synthetic scenes (their analytic SDF and procedural materials stand in for
//! the trained networks): principal-axis marching cubes, UV atlas quality, baking accuracy,
//! writers, and an end-to-end render comparison against the ground truth.

use iron_core::brdf::Material;
use iron_core::camera::Camera;
use iron_core::export::bake::rasterize_triangle_ids;
use iron_core::export::{
    self, BakeOptions, ExportOptions, ExtractOptions, UnwrapOptions, bake_textures, extract_mesh,
    unwrap,
};
use iron_core::geometry::TriMesh;
use iron_core::metrics::psnr;
use iron_core::render::{Light, MaterialSource, RenderSettings, Scene};
use iron_core::synth::generate::GroundTruth;
use iron_core::synth::scenes::{Blob, Frame, Sphere, SyntheticScene};
use iron_core::{DVec2, DVec3};
use rand::{Rng, SeedableRng};

fn sdf_of(scene: &dyn SyntheticScene) -> impl Fn(&[DVec3]) -> anyhow::Result<Vec<f64>> + Sync + '_ {
    move |p: &[DVec3]| Ok(p.iter().map(|&q| scene.sdf(q)).collect())
}

fn materials_of(
    scene: &dyn SyntheticScene,
) -> impl Fn(&[DVec3], &[DVec3]) -> anyhow::Result<Vec<Material>> + Sync + '_ {
    move |p: &[DVec3], _n: &[DVec3]| Ok(p.iter().map(|&q| scene.material(q)).collect())
}

fn small_extract(samples: usize) -> ExtractOptions {
    ExtractOptions {
        samples_shortest: samples,
        coarse_resolution: 48,
        ..Default::default()
    }
}

#[test]
fn export_mesh_is_watertight_on_the_surface_and_principal_axis_aligned() {
    let scene = Blob;
    let sdf = sdf_of(&scene);
    let ex = extract_mesh(&sdf, &small_extract(64)).unwrap();
    assert!(ex.watertight, "{:?}", ex.mesh.edge_topology());
    assert_eq!(ex.boundary_inside_samples, 0);
    assert!(ex.mesh.signed_volume() > 0.0);
    assert_eq!(ex.grid.dims[0], 64);
    assert!(ex.grid.dims[0] <= ex.grid.dims[1] && ex.grid.dims[1] <= ex.grid.dims[2]);
    let axes = ex.grid.axes;
    assert!((axes.determinant() - 1.0).abs() < 1e-9);
    // Every vertex lies on the analytic surface within a fraction of a cell.
    let worst = ex
        .mesh
        .positions
        .iter()
        .map(|&p| scene.sdf(p).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 0.25 * ex.grid.spacing,
        "{worst} vs spacing {}",
        ex.grid.spacing
    );

    // Slab size does not change the result (stitching is exact).
    let one_slab = extract_mesh(
        &sdf,
        &ExtractOptions {
            slab_layers: 10_000,
            ..small_extract(64)
        },
    )
    .unwrap();
    assert_eq!(one_slab.mesh.num_triangles(), ex.mesh.num_triangles());
    assert_eq!(one_slab.mesh.num_vertices(), ex.mesh.num_vertices());
}

#[test]
fn narrow_band_extraction_equals_querying_every_sample() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    for scene in [&Blob as &dyn SyntheticScene, &Frame] {
        let queries = AtomicUsize::new(0);
        let counted = |p: &[DVec3]| {
            queries.fetch_add(p.len(), Ordering::Relaxed);
            anyhow::Ok(p.iter().map(|&q| scene.sdf(q)).collect::<Vec<f64>>())
        };
        let banded = extract_mesh(&counted, &small_extract(96)).unwrap();
        let banded_queries = queries.swap(0, Ordering::Relaxed);
        let full = extract_mesh(
            &counted,
            &ExtractOptions {
                band_coarse_diagonals: None,
                ..small_extract(96)
            },
        )
        .unwrap();
        let full_queries = queries.load(Ordering::Relaxed);
        println!(
            "{}: {} of {} field queries with the narrow band",
            scene.name(),
            banded_queries,
            full_queries
        );
        // Same triangles at the same places: far samples only ever decide signs.
        assert_eq!(
            banded.mesh.triangles,
            full.mesh.triangles,
            "{}",
            scene.name()
        );
        assert_eq!(
            banded.mesh.positions,
            full.mesh.positions,
            "{}",
            scene.name()
        );
        assert!(
            (banded_queries as f64) < 0.6 * full_queries as f64,
            "{}: {banded_queries} vs {full_queries}",
            scene.name()
        );
    }
}

#[test]
fn extraction_errors_are_clear() {
    let empty = |p: &[DVec3]| anyhow::Ok(vec![1.0; p.len()]);
    let e = extract_mesh(&empty, &small_extract(32))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no zero level set"), "{e}");
    let big = |p: &[DVec3]| anyhow::Ok(p.iter().map(|q| q.length() - 5.0).collect::<Vec<_>>());
    let e = extract_mesh(&big, &small_extract(32))
        .unwrap_err()
        .to_string();
    assert!(e.contains("search bounds"), "{e}");
    let short = |p: &[DVec3]| anyhow::Ok(vec![0.0; p.len() / 2]);
    let e = format!(
        "{:#}",
        extract_mesh(&short, &small_extract(32)).unwrap_err()
    );
    assert!(e.contains("values for"), "{e}");
}

/// Rasterizes the atlas at `res`² and counts texel centres strictly inside two triangles.
fn uv_overlaps(mesh: &TriMesh, res: usize) -> usize {
    let uvs = mesh.uvs.as_ref().unwrap();
    let mut count = vec![0u8; res * res];
    for tri in &mesh.triangles {
        let [a, b, c] = tri.map(|v| uvs[v as usize] * res as f64);
        let d = (b - a).perp_dot(c - a);
        if d <= 0.0 {
            continue;
        }
        let lo = a.min(b).min(c);
        let hi = a.max(b).max(c);
        for y in (lo.y - 0.5).ceil().max(0.0) as usize
            ..=((hi.y - 0.5).floor().max(0.0) as usize).min(res - 1)
        {
            for x in (lo.x - 0.5).ceil().max(0.0) as usize
                ..=((hi.x - 0.5).floor().max(0.0) as usize).min(res - 1)
            {
                let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                let w1 = (p - a).perp_dot(c - a) / d;
                let w2 = (b - a).perp_dot(p - a) / d;
                let w0 = 1.0 - w1 - w2;
                if w0 > 1e-9 && w1 > 1e-9 && w2 > 1e-9 {
                    count[y * res + x] = count[y * res + x].saturating_add(1);
                }
            }
        }
    }
    count.iter().filter(|&&c| c > 1).count()
}

#[test]
fn atlas_is_in_the_unit_square_without_flips_or_overlaps() {
    for scene in [&Blob as &dyn SyntheticScene, &Frame] {
        let sdf = sdf_of(scene);
        let samples = if scene.name() == "frame" { 160 } else { 96 };
        let ex = extract_mesh(&sdf, &small_extract(samples)).unwrap();
        let uv = unwrap(
            &ex.mesh,
            &UnwrapOptions {
                texture_size: 1024,
                gutter_texels: 4,
                ..Default::default()
            },
        )
        .unwrap();
        let m = &uv.mesh;
        let uvs = m.uvs.as_ref().unwrap();
        assert!(
            uvs.iter()
                .all(|t| (0.0..=1.0).contains(&t.x) && (0.0..=1.0).contains(&t.y))
        );
        assert_eq!(m.num_triangles(), ex.mesh.num_triangles());
        assert_eq!(uv.original_vertex.len(), m.num_vertices());
        for (v, &o) in uv.original_vertex.iter().enumerate() {
            assert_eq!(m.positions[v], ex.mesh.positions[o as usize]);
        }
        // Same triangles, renumbered through the map.
        for (t, tri) in m.triangles.iter().enumerate() {
            assert_eq!(
                tri.map(|v| uv.original_vertex[v as usize]),
                ex.mesh.triangles[t]
            );
        }
        let s = &uv.stats;
        assert_eq!(s.flipped, 0);
        let areas = ex.mesh.face_areas();
        let mean = areas.iter().sum::<f64>() / areas.len() as f64;
        for (t, tri) in m.triangles.iter().enumerate() {
            if areas[t] > 1e-6 * mean {
                let [a, b, c] = tri.map(|v| uvs[v as usize]);
                assert!(
                    (b - a).perp_dot(c - a) > 0.0,
                    "triangle {t} has no positive UV area"
                );
            }
        }
        let overlaps = uv_overlaps(m, 2048);
        println!(
            "{}: {} triangles, {} charts, packing efficiency {:.3}, L2 stretch {:.3}, max stretch {:.2}, {} overlapping texels at 2048²",
            scene.name(),
            m.num_triangles(),
            s.charts,
            s.packing_efficiency,
            s.stretch_l2,
            s.stretch_max,
            overlaps
        );
        assert_eq!(overlaps, 0);
        assert!(s.packing_efficiency > 0.3, "{}", s.packing_efficiency);
        // Area-weighted stretch; the max includes near-degenerate slivers of marching cubes.
        assert!(s.stretch_l2 < 1.15, "{}", s.stretch_l2);
    }
}

#[test]
fn baked_textures_match_the_field_at_random_surface_points() {
    let scene = Blob;
    let sdf = sdf_of(&scene);
    let mats = materials_of(&scene);
    let size = 256;
    let ex = extract_mesh(&sdf, &small_extract(96)).unwrap();
    let uv = unwrap(
        &ex.mesh,
        &UnwrapOptions {
            texture_size: size,
            gutter_texels: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let baked = bake_textures(
        &uv.mesh,
        &mats,
        &BakeOptions {
            size,
            dilation_texels: 4,
            chunk_points: 1000,
        },
    )
    .unwrap();
    // Coverage: every texel is filled; texels next to a chart were dilated.
    assert!(baked.coverage.iter().all(|&c| c != 0));
    let ids = rasterize_triangle_ids(&uv.mesh, size).unwrap();
    let mut next_to_chart = 0;
    for y in 1..size - 1 {
        for x in 1..size - 1 {
            let i = y * size + x;
            if ids[i] == u32::MAX && (ids[i - 1] != u32::MAX || ids[i + 1] != u32::MAX) {
                assert_eq!(
                    baked.coverage[i], 2,
                    "texel ({x}, {y}) next to a chart was not dilated"
                );
                next_to_chart += 1;
            }
        }
    }
    assert!(next_to_chart > 0);

    let texel_world = 1.0 / uv.stats.texels_per_unit;
    // Lipschitz bound of the diffuse albedo, by finite differences at random points.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let areas = uv.mesh.face_areas();
    let total: f64 = areas.iter().sum();
    let mut lip: f64 = 0.0;
    let mut errs = Vec::new();
    let uvs = uv.mesh.uvs.as_ref().unwrap();
    while errs.len() < 3000 {
        let t = rng.random_range(0..uv.mesh.num_triangles());
        if rng.random::<f64>() * total / areas.len() as f64 > areas[t] * 2.0 {
            continue; // crude area weighting
        }
        let (mut b1, mut b2) = (rng.random::<f64>(), rng.random::<f64>());
        if b1 + b2 > 1.0 {
            (b1, b2) = (1.0 - b1, 1.0 - b2);
        }
        let w = [1.0 - b1 - b2, b1, b2];
        let tri = uv.mesh.triangles[t];
        let [pa, pb, pc] = uv.mesh.triangle_positions(t);
        let p = pa * w[0] + pb * w[1] + pc * w[2];
        let tuv =
            uvs[tri[0] as usize] * w[0] + uvs[tri[1] as usize] * w[1] + uvs[tri[2] as usize] * w[2];
        let truth = scene.material(p);
        let got = baked.textures.sample(tuv);
        // Every map: diffuse RGB, grey specular albedo, roughness.
        let channels = |m: &iron_core::brdf::Material| {
            [
                m.diffuse[0],
                m.diffuse[1],
                m.diffuse[2],
                m.specular[0],
                m.roughness,
            ]
        };
        let (tc, gc) = (channels(&truth), channels(&got));
        let e = (0..5).map(|c| (tc[c] - gc[c]).abs()).fold(0.0, f64::max);
        errs.push(e);
        let h = 1e-4;
        for axis in [DVec3::X, DVec3::Y, DVec3::Z] {
            let d = channels(&scene.material(p + axis * h));
            for c in 0..5 {
                lip = lip.max(((d[c] - tc[c]) / h).abs() * 3f64.sqrt());
            }
        }
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let max = errs.iter().copied().fold(0.0, f64::max);
    println!(
        "bake {size}²: texel {texel_world:.4} world units, field Lipschitz ~{lip:.2}, material error mean {mean:.4} max {max:.4} (bound 2·L·texel = {:.4})",
        2.0 * lip * texel_world
    );
    assert!(max <= 2.0 * lip * texel_world, "max error {max}");
    assert!(mean <= 0.25 * lip * texel_world, "mean error {mean}");
}

#[test]
fn constant_material_bakes_exactly() {
    let scene = Sphere;
    let sdf = sdf_of(&scene);
    let mats = materials_of(&scene);
    let ex = extract_mesh(&sdf, &small_extract(40)).unwrap();
    let uv = unwrap(
        &ex.mesh,
        &UnwrapOptions {
            texture_size: 128,
            gutter_texels: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let baked = bake_textures(
        &uv.mesh,
        &mats,
        &BakeOptions {
            size: 128,
            ..Default::default()
        },
    )
    .unwrap();
    for (i, v) in baked.textures.diffuse.data.iter().enumerate() {
        assert!((*v as f64 - Sphere::MATERIAL.diffuse[i % 3]).abs() < 1e-6);
    }
    let bad = |p: &[DVec3], _: &[DVec3]| anyhow::Ok(vec![Material::default(); p.len() + 1]);
    let e = format!(
        "{:#}",
        bake_textures(
            &uv.mesh,
            &bad,
            &BakeOptions {
                size: 64,
                ..Default::default()
            }
        )
        .unwrap_err()
    );
    assert!(e.contains("materials for"), "{e}");
}

fn small_export_options(samples: usize, size: usize) -> ExportOptions {
    ExportOptions {
        extract: small_extract(samples),
        bake: BakeOptions {
            size,
            dilation_texels: 4,
            chunk_points: 4096,
        },
        unwrap: UnwrapOptions {
            gutter_texels: 2,
            ..Default::default()
        },
        force: false,
    }
}

fn test_camera(width: u32) -> Camera {
    Camera::look_at(
        DVec3::new(1.2, 0.9, 2.6),
        DVec3::ZERO,
        DVec3::Y,
        40.0,
        width,
        width,
    )
}

#[test]
fn end_to_end_asset_renders_like_the_ground_truth() {
    let scene = Blob;
    let sdf = sdf_of(&scene);
    let mats = materials_of(&scene);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("asset");
    let light = Light::flash(20.0);
    let camera = test_camera(128);
    let report = export::export_asset(
        &sdf,
        &mats,
        &light,
        Some(&camera),
        &out,
        &small_export_options(96, 256),
    )
    .unwrap();
    println!("export report: {}", serde_json::to_string(&report).unwrap());
    for f in [
        "asset.json",
        "mesh.obj",
        "mesh.mtl",
        "mesh.ply",
        "model.glb",
        "scene.xml",
        "diffuse_albedo.png",
        "specular_albedo.png",
        "roughness.png",
        "diffuse_albedo.exr",
        "specular_albedo.exr",
        "roughness_alpha.exr",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let obj = std::fs::read_to_string(out.join("mesh.obj")).unwrap();
    assert!(obj.lines().any(|l| l == "mtllib mesh.mtl"));
    let mtl = std::fs::read_to_string(out.join("mesh.mtl")).unwrap();
    for key in [
        "map_Kd diffuse_albedo.png",
        "map_Ks specular_albedo.png",
        "map_Pr roughness.png",
    ] {
        assert!(mtl.contains(key), "{key}");
    }
    let xml = std::fs::read_to_string(out.join("scene.xml")).unwrap();
    assert!(xml.contains(r#"<bsdf type="roughplastic""#) && xml.contains(r#"value="1.49""#));
    let ply = iron_core::geometry::read_ply(&out.join("mesh.ply")).unwrap();
    assert!(ply.materials.is_some() && ply.is_watertight());

    let asset = export::read_asset(&out).unwrap();
    assert!(asset.manifest.watertight);
    let rendered = Scene::new(
        asset.mesh.clone(),
        MaterialSource::Textured(asset.textures.clone()),
    )
    .unwrap();
    let gt = GroundTruth::builtin(&scene).unwrap();
    let settings = RenderSettings::default();
    let flash = asset.flash().unwrap();
    let mut worst = f64::INFINITY;
    for cam in [
        camera,
        Camera::look_at(
            DVec3::new(-2.0, -0.8, -1.8),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            128,
            128,
        ),
    ] {
        let a = rendered.render(&cam, &flash, &settings).color.to_gamma();
        let b = gt.scene.render(&cam, &flash, &settings).color.to_gamma();
        let p = psnr(&a, &b, None).unwrap();
        println!("asset vs ground truth: PSNR {p:.2} dB");
        worst = worst.min(p);
    }
    assert!(worst >= 30.0, "PSNR {worst}");

    // Never overwrite without force; force replaces our own asset only.
    let opts = small_export_options(24, 64);
    let e = export::export_asset(&sdf, &mats, &light, None, &out, &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--force"), "{e}");
    let forced = ExportOptions {
        force: true,
        ..opts
    };
    export::export_asset(&sdf, &mats, &light, None, &out, &forced).unwrap();
    assert!(!out.join("scene.xml").exists());
    let foreign = dir.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let e = format!(
        "{:#}",
        export::export_asset(&sdf, &mats, &light, None, &foreign, &forced).unwrap_err()
    );
    assert!(e.contains("not an iron asset"), "{e}");
    assert!(foreign.join("notes.txt").is_file());
    let e = export::read_asset(&foreign).unwrap_err().to_string();
    assert!(e.contains("not an iron asset"), "{e}");
    std::fs::write(
        foreign.join("asset.json"),
        r#"{"format": "something-else"}"#,
    )
    .unwrap();
    let e = export::read_asset(&foreign).unwrap_err().to_string();
    assert!(e.contains("not an iron asset manifest"), "{e}");
}

#[test]
fn a_field_error_reaches_the_caller_and_leaves_no_asset_folder() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let scene = Sphere;
    let mats = materials_of(&scene);
    let dir = tempfile::tempdir().unwrap();
    let light = Light::flash(20.0);
    let opts = small_export_options(24, 64);

    // The SDF fails: nothing is written and the error names the phase.
    let out = dir.path().join("no_sdf");
    let broken = |_: &[DVec3]| -> anyhow::Result<Vec<f64>> { anyhow::bail!("SDF network broke") };
    let e = format!(
        "{:#}",
        export::export_asset(&broken, &mats, &light, None, &out, &opts).unwrap_err()
    );
    assert!(
        e.contains("SDF network broke") && e.contains("evaluating the SDF for the mesh"),
        "{e}"
    );
    assert!(!out.exists(), "{} left behind", out.display());

    // The materials fail at their last call (the PLY's vertex materials), after the maps, the
    // OBJ and the GLB were written: the folder is removed again.
    let sdf = sdf_of(&scene);
    let calls = AtomicUsize::new(0);
    let counted = |p: &[DVec3], n: &[DVec3]| {
        calls.fetch_add(1, Ordering::Relaxed);
        mats(p, n)
    };
    let good = dir.path().join("good");
    export::export_asset(&sdf, &counted, &light, None, &good, &opts).unwrap();
    let total = calls.load(Ordering::Relaxed);
    let call = AtomicUsize::new(0);
    let late = |p: &[DVec3], n: &[DVec3]| {
        if call.fetch_add(1, Ordering::Relaxed) + 1 >= total {
            anyhow::bail!("material network broke");
        }
        mats(p, n)
    };
    let out = dir.path().join("no_materials");
    let e = format!(
        "{:#}",
        export::export_asset(&sdf, &late, &light, None, &out, &opts).unwrap_err()
    );
    assert!(
        e.contains("material network broke") && e.contains("materials at the mesh vertices"),
        "{e}"
    );
    assert!(!out.exists(), "{} left behind", out.display());

    // A failed forced export over an asset removes it, so the next --force can write there.
    let forced = ExportOptions {
        force: true,
        ..opts
    };
    let e = format!(
        "{:#}",
        export::export_asset(&broken, &mats, &light, None, &good, &forced).unwrap_err()
    );
    assert!(e.contains("SDF network broke"), "{e}");
    assert!(!good.exists());
    export::export_asset(&sdf, &mats, &light, None, &good, &forced).unwrap();
    assert!(good.join("asset.json").is_file());
}
