//! Camera import: COLMAP (text and binary), IDR/NeuS npz, NeRF transforms.json, and `check`.
//!
//! The synthetic rig's cameras (normalized frame, object = the blob scene's GT mesh) are moved
//! into a "source" frame by a similarity `x_src = s Q x + T`, written in each format, imported,
//! and compared with the originals after composing the similarity with the importer's
//! normalization: `x_imported = k (x_src - c) = (k s) Q x + k (T - c)`.

use std::path::Path;

use glam::{DMat3, DQuat, DVec3};
use iron_core::camera::Camera;
use iron_core::dataset::check::{Visibility, check_dataset, draw_frusta};
use iron_core::dataset::colmap::{
    CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, write_binary_model,
    write_text_model,
};
use iron_core::dataset::import::{ImportOptions, SourceScene, SphereChoice, write_import};
use iron_core::dataset::normalize::{NormalizationFile, Sphere, SphereOptions};
use iron_core::dataset::{View, WriteOptions, idr, nerf, npy, read_cam_dict, write_split};
use iron_core::image::Image;
use iron_core::synth::{CameraRig, Layout, scene_mesh, scenes::Blob};
use rand::{Rng, SeedableRng};

struct Similarity {
    s: f64,
    q: DMat3,
    t: DVec3,
}

impl Similarity {
    fn apply(&self, p: DVec3) -> DVec3 {
        self.q * p * self.s + self.t
    }
    /// A camera of the normalized frame expressed in the source frame (camera space scaled by s).
    fn camera(&self, c: &Camera) -> Camera {
        let r = c.rotation * self.q.transpose();
        Camera {
            rotation: r,
            translation: c.translation * self.s - r * self.t,
            ..c.clone()
        }
    }
}

fn similarity() -> Similarity {
    Similarity {
        s: 3.7,
        q: DMat3::from_quat(DQuat::from_axis_angle(
            DVec3::new(0.3, -0.8, 0.5).normalize(),
            2.1,
        )),
        t: DVec3::new(12.0, -4.5, 30.25),
    }
}

fn rig_cameras() -> Vec<Camera> {
    CameraRig {
        layout: Layout::Sphere,
        distance: 2.5,
        fov_x_deg: 40.0,
        width: 64,
        height: 48,
    }
    .cameras(14, 0.0)
}

/// Points on the GT surface (area-uniform) plus 5% outliers, in the normalized frame.
fn sample_points(n: usize) -> (Vec<DVec3>, Vec<DVec3>) {
    let mesh = scene_mesh(&Blob).unwrap();
    let areas = mesh.face_areas();
    let total: f64 = areas.iter().sum();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let mut pts = Vec::new();
    while pts.len() < n {
        let t = rng.random_range(0..mesh.num_triangles());
        if rng.random::<f64>() * areas.iter().copied().fold(0.0, f64::max) > areas[t] {
            continue;
        }
        let [a, b, c] = mesh.triangle_positions(t);
        let (mut u, mut v) = (rng.random::<f64>(), rng.random::<f64>());
        if u + v > 1.0 {
            (u, v) = (1.0 - u, 1.0 - v);
        }
        pts.push(a + (b - a) * u + (c - a) * v);
    }
    assert!(total > 0.0);
    let outliers = (0..n / 19)
        .map(|_| {
            let d = DVec3::new(
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
                rng.random::<f64>() - 0.5,
            )
            .normalize();
            d * rng.random_range(1.5..40.0)
        })
        .collect();
    (pts, outliers)
}

fn write_photos(dir: &Path, names: &[String], w: u32, h: u32) {
    std::fs::create_dir_all(dir).unwrap();
    for n in names {
        let p = dir.join(n);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        image::RgbImage::from_pixel(w, h, image::Rgb([120, 100, 90]))
            .save(&p)
            .unwrap();
    }
}

/// A COLMAP model of the rig in the source frame (PINHOLE for even, SIMPLE_PINHOLE-like shared
/// camera otherwise), with the sampled points.
fn colmap_model(sim: &Similarity) -> (ColmapModel, Vec<String>) {
    let cams = rig_cameras();
    let mut m = ColmapModel::default();
    let k = cams[0].k;
    m.cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 64,
            height: 48,
            params: vec![k.x_axis.x, k.y_axis.y, k.z_axis.x, k.z_axis.y],
        },
    );
    m.cameras.insert(
        2,
        ColmapCamera {
            id: 2,
            model: CameraModel::SimplePinhole,
            width: 64,
            height: 48,
            params: vec![k.x_axis.x, k.z_axis.x, k.z_axis.y],
        },
    );
    let mut names = Vec::new();
    for (i, c) in cams.iter().enumerate() {
        let sc = sim.camera(c);
        let name = format!("sub/img_{i:03}.jpg");
        names.push(name.clone());
        m.images.push(ColmapImage {
            id: 100 + i as u32,
            qvec: ColmapImage::qvec_from_rotation(sc.rotation),
            tvec: sc.translation.to_array(),
            camera_id: 1 + (i % 2) as u32,
            name,
            points2d: vec![(10.5, 20.25, 3), (1.0, 2.0, -1)],
        });
    }
    let (pts, outl) = sample_points(1900);
    for (i, p) in pts.iter().chain(outl.iter()).enumerate() {
        m.points.push(ColmapPoint {
            id: i as u64 + 1,
            xyz: sim.apply(*p),
            rgb: [1, 2, 3],
            error: 0.7,
            track: vec![(100, 0), (101, 1), (102, 2)],
        });
    }
    (m, names)
}

fn options(out: &Path, sphere: SphereChoice) -> ImportOptions {
    ImportOptions {
        out: out.to_path_buf(),
        masks: None,
        test_every: 5,
        max_size: None,
        sphere,
        force: false,
        inputs: Vec::new(),
    }
}

/// Imported cameras by source index (names `..._NNN.png` / `NNN.png`).
fn imported(out: &Path) -> Vec<(usize, Camera)> {
    let mut v = Vec::new();
    for s in ["train", "test"] {
        if let Ok(c) = read_cam_dict(out.join(s).join("cam_dict_norm.json")) {
            for (k, cam) in c {
                let digits: String = k
                    .trim_end_matches(".png")
                    .chars()
                    .rev()
                    .take_while(|c| c.is_ascii_digit())
                    .collect::<Vec<_>>()
                    .into_iter()
                    .rev()
                    .collect();
                v.push((digits.parse().unwrap(), cam));
            }
        }
    }
    v.sort_by_key(|x| x.0);
    v
}

fn rot_err_deg(a: DMat3, b: DMat3) -> f64 {
    // ‖A − B‖_F = 2√2 sin(θ/2) for rotations θ apart (no acos precision floor near 0).
    let f = (a - b)
        .to_cols_array()
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt();
    (2.0 * (f / (2.0 * 2f64.sqrt())).min(1.0).asin()).to_degrees()
}

/// Compares imported cameras with the rig's, through the similarity and normalization.json;
/// returns (max rotation error in degrees, max relative centre error).
fn compare(out: &Path, sim: &Similarity) -> (f64, f64) {
    let norm = NormalizationFile::read(out.join("normalization.json"))
        .unwrap()
        .normalization();
    let cams = rig_cameras();
    let got = imported(out);
    assert_eq!(got.len(), cams.len());
    let (mut re, mut ce) = (0.0f64, 0.0f64);
    for (i, c) in got {
        let orig = &cams[i];
        let exp_center = norm.apply(sim.apply(orig.center()));
        let exp_rot = orig.rotation * sim.q.transpose();
        re = re.max(rot_err_deg(c.rotation, exp_rot));
        ce = ce.max((c.center() - exp_center).length() / exp_center.length());
        assert!(
            (c.k - orig.k)
                .to_cols_array()
                .iter()
                .all(|v| v.abs() < 1e-9)
        );
        assert!(c.center().length() > 1.0);
    }
    // The object (GT mesh) is inside the unit sphere.
    let mesh = scene_mesh(&Blob).unwrap();
    let far = mesh
        .positions
        .iter()
        .map(|p| norm.apply(sim.apply(*p)).length())
        .fold(0.0, f64::max);
    assert!(far < 1.0, "GT mesh reaches {far}");
    assert!(far > 0.5, "sphere far too loose: {far}");
    (re, ce)
}

fn auto() -> SphereChoice {
    SphereChoice::Auto(SphereOptions::default())
}

fn colmap_round_trip(binary: bool) {
    let tmp = tempfile::tempdir().unwrap();
    let sim = similarity();
    let (model, names) = colmap_model(&sim);
    let sparse = tmp.path().join("sparse/0");
    if binary {
        write_binary_model(&sparse, &model).unwrap();
    } else {
        write_text_model(&sparse, &model).unwrap();
    }
    let (back, fmt) = iron_core::dataset::colmap::read_model(&sparse).unwrap();
    assert_eq!(back, model, "{fmt:?} model round trip");
    write_photos(&tmp.path().join("images"), &names, 64, 48);
    let scene =
        iron_core::dataset::colmap::source_scene(&sparse, &tmp.path().join("images")).unwrap();
    let out = tmp.path().join("data");
    let rep = write_import(&scene, &options(&out, auto())).unwrap();
    assert_eq!((rep.train, rep.test), (12, 2));
    let (re, ce) = compare(&out, &sim);
    eprintln!(
        "colmap {}: rotation error {re:.3e} deg, relative centre error {ce:.3e}",
        if binary { "binary" } else { "text" }
    );
    assert!(re <= 0.01 && ce <= 1e-4, "{re} {ce}");
    // The imported dataset loads and the photo survived (gamma 2.2 round trip of 120).
    let ds = iron_core::dataset::IronDataset::load(&out).unwrap();
    assert!(ds.warnings.is_empty(), "{:?}", ds.warnings);
    let px = ds.train.views[0].image.pixel(3, 3)[0];
    assert!((px - (120.0f32 / 255.0).powf(2.2)).abs() < 0.01);
    assert!(ds.train.views[0].name.starts_with("sub_img_"));
}

#[test]
fn colmap_text_import_recovers_cameras_up_to_the_similarity() {
    colmap_round_trip(false);
}

#[test]
fn colmap_binary_import_recovers_cameras_up_to_the_similarity() {
    colmap_round_trip(true);
}

#[test]
fn max_size_scales_k_so_that_projections_match() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = similarity();
    let (model, names) = colmap_model(&sim);
    let sparse = tmp.path().join("sparse");
    write_text_model(&sparse, &model).unwrap();
    write_photos(&tmp.path().join("images"), &names, 64, 48);
    let scene =
        iron_core::dataset::colmap::source_scene(&sparse, &tmp.path().join("images")).unwrap();
    let out = tmp.path().join("data");
    let mut o = options(
        &out,
        SphereChoice::Given(Sphere {
            center: sim.t,
            radius: sim.s,
        }),
    );
    o.max_size = Some(40);
    o.test_every = 0;
    write_import(&scene, &o).unwrap();
    let cams = rig_cameras();
    for (i, c) in imported(&out) {
        assert_eq!((c.width, c.height), (40, 30));
        // The given sphere is the image of the unit sphere: normalized = Q x.
        for p in [DVec3::ZERO, DVec3::new(0.3, -0.2, 0.1)] {
            let (a, _) = cams[i].project(p).unwrap();
            let (b, _) = c.project(sim.q * p).unwrap();
            assert!((b - a * (40.0 / 64.0)).length() < 1e-9, "{a:?} {b:?}");
        }
    }
    let img = iron_core::image::read_png(
        out.join("train/image/sub_img_000.png"),
        iron_core::image::ChannelMode::Rgb,
    )
    .unwrap();
    assert_eq!(img.size(), (40, 30));
}

#[test]
fn distorted_models_are_undistorted_or_rejected_with_advice() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = similarity();
    let (mut model, names) = colmap_model(&sim);
    let k = rig_cameras()[0].k;
    model.cameras.insert(
        2,
        ColmapCamera {
            id: 2,
            model: CameraModel::SimpleRadial,
            width: 64,
            height: 48,
            params: vec![k.x_axis.x, k.z_axis.x, k.z_axis.y, -0.05],
        },
    );
    let sparse = tmp.path().join("sparse");
    write_text_model(&sparse, &model).unwrap();
    write_photos(&tmp.path().join("images"), &names, 64, 48);
    let scene =
        iron_core::dataset::colmap::source_scene(&sparse, &tmp.path().join("images")).unwrap();
    let rep = write_import(&scene, &options(&tmp.path().join("data"), auto())).unwrap();
    assert!(
        rep.notes
            .iter()
            .any(|n| n.contains("7 view(s) undistorted")),
        "{:?}",
        rep.notes
    );
    model.cameras.insert(
        2,
        ColmapCamera {
            id: 2,
            model: CameraModel::ThinPrismFisheye,
            width: 64,
            height: 48,
            params: vec![50.0; 12],
        },
    );
    write_text_model(&sparse, &model).unwrap();
    let e =
        iron_core::dataset::colmap::source_scene(&sparse, &tmp.path().join("images")).unwrap_err();
    assert!(format!("{e:#}").contains("image_undistorter"), "{e:#}");
}

#[test]
fn malformed_colmap_files_name_the_file_and_line_or_offset() {
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = colmap_model(&similarity());
    let d = tmp.path().join("t");
    write_text_model(&d, &model).unwrap();
    let err = |d: &Path| {
        format!(
            "{:#}",
            iron_core::dataset::colmap::read_model(d).unwrap_err()
        )
    };
    let cams = std::fs::read_to_string(d.join("cameras.txt")).unwrap();
    std::fs::write(
        d.join("cameras.txt"),
        cams.replace(" PINHOLE 64 48 ", " PINHOLE 64 48 1.0 "),
    )
    .unwrap();
    let e = err(&d);
    assert!(
        e.contains("cameras.txt:3:") && e.contains("5 parameters, expected 4"),
        "{e}"
    );
    std::fs::write(d.join("cameras.txt"), cams.replace("PINHOLE", "PINHOLLE")).unwrap();
    assert!(
        err(&d).contains("cameras.txt:3: unknown camera model `PINHOLLE`"),
        "{}",
        err(&d)
    );
    std::fs::write(d.join("cameras.txt"), &cams).unwrap();
    let ims = std::fs::read_to_string(d.join("images.txt")).unwrap();
    let mut lines: Vec<String> = ims.lines().map(String::from).collect();
    lines[6] = lines[6].replacen(' ', " x", 2);
    std::fs::write(d.join("images.txt"), lines.join("\n")).unwrap();
    let e = err(&d);
    assert!(e.contains("images.txt:7:"), "{e}");
    std::fs::write(d.join("images.txt"), &ims).unwrap();
    let pts = std::fs::read_to_string(d.join("points3D.txt")).unwrap();
    std::fs::write(
        d.join("points3D.txt"),
        pts.replacen(" 100 0 101 1", " 100 0 101", 1),
    )
    .unwrap();
    let e = err(&d);
    assert!(e.contains("points3D.txt:3:") && e.contains("track"), "{e}");

    let b = tmp.path().join("b");
    write_binary_model(&b, &model).unwrap();
    let bytes = std::fs::read(b.join("images.bin")).unwrap();
    std::fs::write(b.join("images.bin"), &bytes[..bytes.len() - 10]).unwrap();
    let e = err(&b);
    assert!(
        e.contains("images.bin") && e.contains("byte offset") && e.contains("image record"),
        "{e}"
    );
    let mut cb = std::fs::read(b.join("cameras.bin")).unwrap();
    cb[12] = 42; // model id of the first camera
    std::fs::write(b.join("images.bin"), &bytes).unwrap();
    std::fs::write(b.join("cameras.bin"), &cb).unwrap();
    let e = err(&b);
    assert!(
        e.contains("cameras.bin: byte offset 12, camera record 0: unknown camera model id 42"),
        "{e}"
    );
    let e = format!(
        "{:#}",
        iron_core::dataset::colmap::read_model(tmp.path()).unwrap_err()
    );
    assert!(e.contains("not a COLMAP sparse model"), "{e}");
}

#[test]
fn nerf_transforms_convert_opengl_to_opencv() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = similarity();
    let cams = rig_cameras();
    let fx = cams[0].k.x_axis.x;
    let frames: Vec<serde_json::Value> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let m = nerf::opencv_camera_to_opengl_c2w(&sim.camera(c))
                .transpose()
                .to_cols_array_2d();
            let mut f =
                serde_json::json!({"file_path": format!("./train/r_{i}"), "transform_matrix": m});
            if i % 3 == 0 {
                f["fl_x"] = serde_json::json!(fx); // per-frame intrinsics override the shared angle
            }
            f
        })
        .collect();
    let angle = 2.0 * (32.0 / fx).atan();
    let j = serde_json::json!({"camera_angle_x": angle, "frames": frames});
    std::fs::write(
        tmp.path().join("transforms.json"),
        serde_json::to_string(&j).unwrap(),
    )
    .unwrap();
    let names: Vec<String> = (0..cams.len())
        .map(|i| format!("train/r_{i}.png"))
        .collect();
    write_photos(tmp.path(), &names, 64, 48);
    let scene = nerf::source_scene(tmp.path(), None).unwrap();
    // An OpenGL camera looks along -z: the imported OpenCV camera must look at the object.
    for (v, c) in scene.views.iter().zip(&cams) {
        let exp = sim.camera(c);
        assert!(rot_err_deg(v.camera.rotation, exp.rotation) < 1e-9);
        assert!((v.camera.translation - exp.translation).length() < 1e-9);
        assert!(
            (v.camera.k - c.k)
                .to_cols_array()
                .iter()
                .all(|x| x.abs() < 1e-9)
        );
        assert!(v.camera.depth(sim.t) > 0.0);
    }
    let out = tmp.path().join("data");
    write_import(
        &scene,
        &options(
            &out,
            SphereChoice::Given(Sphere {
                center: sim.t,
                radius: sim.s * 0.9,
            }),
        ),
    )
    .unwrap();
    let (re, ce) = compare(&out, &sim);
    eprintln!("nerf: rotation error {re:.3e} deg, relative centre error {ce:.3e}");
    assert!(re < 1e-6 && ce < 1e-9);
    // Without points or a given sphere: the cameras' look-at point becomes the centre.
    let out2 = tmp.path().join("data2");
    let rep = write_import(&scene, &options(&out2, auto())).unwrap();
    assert!(
        (rep.normalization.center - sim.t).length() < 1e-6 * sim.s,
        "{:?}",
        rep.normalization
    );
}

#[test]
fn idr_cameras_sphere_npz_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = similarity();
    let cams = rig_cameras();
    let mats: Vec<(String, npy::NpyArray)> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| {
            // IDR stores P scaled arbitrarily: use a negative factor for some.
            let mut m = idr::world_mat(&sim.camera(c));
            let f = if i % 2 == 0 { 1.0 } else { -0.01 };
            m.iter_mut()
                .take(3)
                .for_each(|r| r.iter_mut().for_each(|v| *v *= f));
            (format!("world_mat_{i}"), idr::mat_array(&m))
        })
        .collect();
    let r = sim.s * 1.05;
    let scale = idr::mat_array(&[
        [r, 0.0, 0.0, sim.t.x],
        [0.0, r, 0.0, sim.t.y],
        [0.0, 0.0, r, sim.t.z],
        [0.0, 0.0, 0.0, 1.0],
    ]);
    let mut all: Vec<(&str, &npy::NpyArray)> = mats.iter().map(|(k, a)| (k.as_str(), a)).collect();
    all.push(("scale_mat_0", &scale));
    npy::write_npz(tmp.path().join("cameras_sphere.npz"), all).unwrap();
    let names: Vec<String> = (0..cams.len()).map(|i| format!("{i:03}.png")).collect();
    write_photos(&tmp.path().join("image"), &names, 64, 48);
    let scene: SourceScene = idr::source_scene(tmp.path(), None).unwrap();
    assert_eq!(
        scene.format_sphere,
        Some(Sphere {
            center: sim.t,
            radius: r
        })
    );
    let out = tmp.path().join("data");
    write_import(&scene, &options(&out, auto())).unwrap();
    let (re, ce) = compare(&out, &sim);
    eprintln!("idr: rotation error {re:.3e} deg, relative centre error {ce:.3e}");
    assert!(re < 1e-6 && ce < 1e-9, "{re} {ce}");
}

fn grey_views(cams: &[Camera]) -> Vec<View> {
    cams.iter()
        .enumerate()
        .map(|(i, c)| View {
            name: format!("{i}.png"),
            camera: c.clone(),
            image: Image::filled(64, 48, &[0.2, 0.2, 0.2]),
            mask: None,
        })
        .collect()
}

#[test]
fn check_passes_a_good_dataset_and_fails_a_broken_one() {
    let tmp = tempfile::tempdir().unwrap();
    let cams = rig_cameras();
    let good = tmp.path().join("good");
    write_split(
        good.join("train"),
        &grey_views(&cams),
        &WriteOptions::default(),
    )
    .unwrap();
    let rep = check_dataset(&good).unwrap();
    assert!(rep.ok(), "{:?}", rep.errors);
    assert_eq!(rep.views.len(), 14);
    // The rig's vertical field of view does not hold the whole unit sphere (only the object).
    assert!(
        rep.views
            .iter()
            .all(|v| v.visibility != Visibility::None && v.coverage > 0.1)
    );
    assert!(
        rep.warnings.iter().all(|w| !w.contains("brightness")),
        "{:?}",
        rep.warnings
    );
    draw_frusta(&rep, tmp.path().join("f.png")).unwrap();
    assert_eq!(
        image::image_dimensions(tmp.path().join("f.png")).unwrap(),
        (960, 480)
    );

    let mut broken = cams;
    broken[3] = Camera::look_at(
        DVec3::new(0.0, 0.0, 0.5),
        DVec3::new(0.0, 0.0, 3.0),
        DVec3::Y,
        40.0,
        64,
        48,
    );
    broken[5] = Camera::look_at(
        DVec3::new(0.0, 0.0, 3.0),
        DVec3::new(0.0, 0.0, 6.0),
        DVec3::Y,
        40.0,
        64,
        48,
    );
    let mut views = grey_views(&broken);
    views[7].image = Image::filled(64, 48, &[0.9, 0.9, 0.9]);
    let bad = tmp.path().join("bad");
    write_split(bad.join("train"), &views, &WriteOptions::default()).unwrap();
    let rep = check_dataset(&bad).unwrap();
    assert!(!rep.ok());
    assert!(
        rep.errors
            .iter()
            .any(|e| e.starts_with("train/3.png") && e.contains("inside the unit sphere")),
        "{:?}",
        rep.errors
    );
    assert!(
        rep.errors
            .iter()
            .any(|e| e.starts_with("train/5.png") && e.contains("does not see")),
        "{:?}",
        rep.errors
    );
    assert!(
        rep.warnings
            .iter()
            .any(|w| w.contains("brightness") && w.contains("train/7.png")),
        "{:?}",
        rep.warnings
    );
}
