//! `iron synth` end to end on tiny configurations (`iron demo`: cli_demo.rs).

use iron_core::dataset::{IronDataset, Split, read_cam_dict};
use iron_core::geometry::{chamfer_l1, icosphere, read_mesh};
use iron_core::image::{ChannelMode, read_exr};
use std::path::Path;

mod common;
use common::{iron, ok};

fn synth_sphere(dir: &Path) {
    let d = dir.to_str().unwrap();
    ok(&iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        d,
        "--train-views",
        "4",
        "--test-views",
        "2",
        "--width",
        "32",
    ]));
}

#[test]
fn synth_writes_a_valid_dataset_with_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("sphere");
    synth_sphere(&d);
    let ds = IronDataset::load(&d).unwrap();
    assert!(ds.warnings.is_empty(), "{:?}", ds.warnings);
    assert_eq!(
        (ds.train.len(), ds.test.as_ref().unwrap().len(), ds.light),
        (4, 2, Some(20.0))
    );
    let view = &ds.test.as_ref().unwrap().views[0];
    assert_eq!((view.camera.width, view.camera.height), (32, 32));
    // Ground-truth mesh: watertight, with materials, and the sphere of radius 0.6.
    let gt = read_mesh(&d.join("gt_mesh.ply")).unwrap();
    assert!(gt.is_watertight());
    assert_eq!(gt.materials.as_ref().unwrap()[0].diffuse, [0.5, 0.3, 0.2]);
    let c = chamfer_l1(&gt, &icosphere(0.6, 6)).unwrap();
    assert!(c.chamfer_l1 < 2e-3, "{c:?}");
    // AOVs of the test views: the albedo map equals the constant material inside the mask.
    let albedo = read_exr(
        d.join("test/aov/0_diffuse_albedo.exr"),
        ChannelMode::AsStored,
    )
    .unwrap();
    let mask = view.mask.as_ref().unwrap();
    for (p, m) in albedo.data.chunks(3).zip(&mask.data) {
        if *m > 0.5 {
            assert!((p[0] - 0.5).abs() < 1e-6 && (p[2] - 0.2).abs() < 1e-6);
        } else {
            assert_eq!(p, [0.0; 3]);
        }
    }
    for aov in [
        "depth",
        "normal",
        "specular_albedo",
        "roughness",
        "diffuse",
        "specular",
        "mask",
    ] {
        assert!(
            d.join(format!("test/aov/1_{aov}.exr")).is_file(),
            "missing {aov}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("gt_materials.json")).unwrap())
            .unwrap();
    assert_eq!(json["light_intensity"], 20.0);
    // Refuses to overwrite without --force.
    let again = iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        d.to_str().unwrap(),
        "--width",
        "16",
    ]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));

    // --cameras renders exactly those cameras.
    let out = tmp.path().join("rerender");
    ok(&iron(&[
        "synth",
        "--mesh",
        d.join("gt_mesh.ply").to_str().unwrap(),
        "--cameras",
        d.join("test").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    let (split, warnings) = Split::load(&out).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    let original = read_cam_dict(d.join("test/cam_dict_norm.json")).unwrap();
    assert_eq!(
        split
            .views
            .iter()
            .map(|v| (v.name.clone(), v.camera.clone()))
            .collect::<Vec<_>>(),
        original
    );
    // Same mesh, same materials (per-vertex from the PLY), same cameras: the same images up
    // to the interpolation of the marching-cubes mesh.
    let test = ds.test.unwrap();
    for (a, b) in split.views.iter().zip(&test.views) {
        let db = iron_core::metrics::psnr(&a.image, &b.image, None).unwrap();
        assert!(db > 40.0, "{}: {db} dB", a.name);
    }
}

#[test]
fn synth_renders_a_user_mesh_with_vertex_colours_and_rejects_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    // An octahedron with uchar vertex colours (gamma-encoded): all red.
    let ply = tmp.path().join("octa.ply");
    let verts = [
        "0.5 0 0", "-0.5 0 0", "0 0.5 0", "0 -0.5 0", "0 0 0.5", "0 0 -0.5",
    ];
    let faces = [
        "0 2 4", "2 1 4", "1 3 4", "3 0 4", "2 0 5", "1 2 5", "3 1 5", "0 3 5",
    ];
    let mut text = "ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 8\nproperty list uchar int vertex_indices\nend_header\n".to_owned();
    for v in verts {
        text += &format!("{v} 255 0 0\n");
    }
    for f in faces {
        text += &format!("3 {f}\n");
    }
    std::fs::write(&ply, text).unwrap();
    let out = tmp.path().join("octa");
    ok(&iron(&[
        "synth",
        "--mesh",
        ply.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--train-views",
        "2",
        "--test-views",
        "1",
        "--width",
        "24",
        "--roughness",
        "0.2",
    ]));
    let albedo = read_exr(
        out.join("test/aov/0_diffuse_albedo.exr"),
        ChannelMode::AsStored,
    )
    .unwrap();
    let rough = read_exr(out.join("test/aov/0_roughness.exr"), ChannelMode::AsStored).unwrap();
    let hit = rough
        .data
        .iter()
        .position(|&r| r > 0.0)
        .expect("the mesh is visible");
    assert!((rough.data[hit] - 0.2).abs() < 1e-6);
    assert_eq!(&albedo.data[3 * hit..3 * hit + 3], &[1.0, 0.0, 0.0]);

    let bad = iron(&[
        "synth",
        "--scene",
        "teapot",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(msg.contains("teapot") && msg.contains("blob"), "{msg}");
    let bad = iron(&[
        "synth",
        "--scene",
        "sphere",
        "--fov",
        "200",
        "--out",
        tmp.path().join("y").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--fov"));
    let bad = iron(&[
        "synth",
        "--mesh",
        tmp.path().join("missing.obj").to_str().unwrap(),
        "--out",
        tmp.path().join("z").to_str().unwrap(),
    ]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("missing.obj"));
}

/// The arguments of `iron synth` for a tiny sphere dataset in `out`: `train` training views
/// and one test view of 32 pixels, without supersampling.
fn tiny_sphere_synth(out: &Path, train: usize) -> Vec<String> {
    let train = train.to_string();
    [
        "synth",
        "--scene",
        "sphere",
        "--out",
        out.to_str().unwrap(),
        "--train-views",
        &train,
        "--test-views",
        "1",
        "--width",
        "32",
        "--supersample",
        "1",
    ]
    .map(String::from)
    .to_vec()
}

/// A capture with every simulated effect: JPEG training photos that load, cameras written with
/// the asked pose error and the true ones beside them, exposures recorded, test photos clean.
#[test]
fn synth_simulates_a_real_capture() {
    let tmp = tempfile::tempdir().unwrap();
    let (ideal, real) = (tmp.path().join("ideal"), tmp.path().join("real"));
    let args = |out: &Path| tiny_sphere_synth(out, 6);
    let run = |v: Vec<String>| ok(&iron(&v.iter().map(String::as_str).collect::<Vec<_>>()));
    run(args(&ideal));
    let mut with = args(&real);
    with.extend(
        [
            "--light-offset",
            "0.04,-0.05,0",
            "--flash-cone",
            "40",
            "--ambient",
            "0.03",
            "--exposure-jitter",
            "0.2",
            "--noise",
            "0.005",
            "--jpeg",
            "90",
            "--pose-noise",
            "0.15,0.003",
            "--seed",
            "3",
        ]
        .map(String::from),
    );
    run(with);
    let (a, b) = (
        IronDataset::load(&ideal).unwrap(),
        IronDataset::load(&real).unwrap(),
    );
    assert!(real.join("train/image/0.jpg").is_file() && real.join("test/image/0.png").is_file());
    // Written cameras: off by the pose error; the true ones are the ideal capture's.
    let truth = read_cam_dict(real.join("train/cam_dict_true.json")).unwrap();
    for (k, v) in b.train.views.iter().enumerate() {
        assert_eq!(truth[k].1, a.train.views[k].camera);
        let deg = iron_core::synth::capture::rotation_error_deg(&v.camera, &truth[k].1);
        let shift = (v.camera.center() - truth[k].1.center()).length();
        assert!(
            deg < 1.0 && shift < 0.02 && (deg > 0.0 || shift > 0.0),
            "{deg} {shift}"
        );
    }
    // Exposures recorded per view; the photos differ from the ideal ones (light, gain, noise).
    let text = std::fs::read_to_string(real.join("train/capture_truth.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let gains = json["exposure_gain"].as_object().unwrap();
    assert_eq!(gains.len(), 6);
    assert!(
        gains
            .values()
            .all(|g| (0.4..2.5).contains(&g.as_f64().unwrap()))
    );
    assert_ne!(a.train.views[0].image, b.train.views[0].image);
    // The test split has the same cameras, the offset flash, no sensor effects.
    let (ta, tb) = (
        &a.test.as_ref().unwrap().views[0],
        &b.test.as_ref().unwrap().views[0],
    );
    assert_eq!(ta.camera, tb.camera);
    assert!(!real.join("test/cam_dict_true.json").exists());
    // `iron check`'s brightness is the object's, not the noise's (the noisy black background
    // stays below the floor of what counts as lit), and neither background looks lit.
    let (ca, cb) = (
        iron_core::dataset::check::check_dataset(&ideal).unwrap(),
        iron_core::dataset::check::check_dataset(&real).unwrap(),
    );
    for (va, vb) in ca
        .views
        .iter()
        .zip(&cb.views)
        .filter(|(v, _)| v.split == "train")
    {
        let gain = gains[&va.name].as_f64().unwrap();
        let ratio = vb.median.unwrap() / va.median.unwrap() / gain;
        assert!((0.8..1.25).contains(&ratio), "{}: {ratio}", va.name);
    }
    for w in ca.warnings.iter().chain(&cb.warnings) {
        assert!(!w.contains("background"), "{w}");
    }
    // The sensor noise is found and warned about; the ideal photos' 8-bit steps are not.
    let limit = iron_core::dataset::check::NOISE_WARNING;
    let (na, nb) = (ca.noise.unwrap(), cb.noise.unwrap());
    assert!(na < 0.5 * limit && nb > limit, "{na} {nb}");
    assert!(cb.warnings.iter().any(|w| w.contains("photos are noisy")));
    assert!(!ca.warnings.iter().any(|w| w.contains("noisy")));
    // The ideal capture records no capture settings.
    let gt = std::fs::read_to_string(ideal.join("gt_materials.json")).unwrap();
    assert!(!gt.contains("\"capture\"") && !ideal.join("train/capture_truth.json").exists());
    // Effects beyond their bounds are refused, naming the flag.
    let mut bad = args(&tmp.path().join("bad"));
    bad.extend(["--jpeg", "0"].map(String::from));
    let o = iron(&bad.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--jpeg"));
}

/// `--noflash` writes every view twice, flash on and off; loading subtracts the second from
/// the first, which takes the room's light away again: the photos of a dim room become those
/// of a dark one, up to the 8-bit coding. A split missing one no-flash photo is refused.
#[test]
fn synth_noflash_photos_subtract_the_room() {
    let tmp = tempfile::tempdir().unwrap();
    let (dark, room) = (tmp.path().join("dark"), tmp.path().join("room"));
    let args = |out: &Path, extra: &[&str]| {
        let mut v = tiny_sphere_synth(out, 3);
        v.extend(extra.iter().map(|s| s.to_string()));
        ok(&iron(&v.iter().map(String::as_str).collect::<Vec<_>>()));
    };
    args(&dark, &[]);
    args(&room, &["--ambient", "0.1", "--noflash"]);
    for split in ["train", "test"] {
        assert!(room.join(split).join("image_noflash/0.png").is_file());
    }
    let (a, b) = (
        IronDataset::load(&dark).unwrap(),
        IronDataset::load(&room).unwrap(),
    );
    let mean_abs = |x: &iron_core::image::Image, y: &iron_core::image::Image| {
        x.data
            .iter()
            .zip(&y.data)
            .map(|(p, q)| f64::from((p - q).abs()))
            .sum::<f64>()
            / x.data.len() as f64
    };
    let scanned = iron_core::dataset::scan_split(&room.join("train")).unwrap();
    assert!(scanned.has_noflash());
    let (raw, _) = iron_core::dataset::validate::load_split_files(
        scanned.with_noflash(iron_core::dataset::NoFlash::Ignore),
    )
    .unwrap();
    for (k, (va, vb)) in a.train.views.iter().zip(&b.train.views).enumerate() {
        let (subtracted, ignored) = (
            mean_abs(&va.image, &vb.image),
            mean_abs(&va.image, &raw.views[k].image),
        );
        assert!(
            subtracted < 1e-3 && ignored > 10.0 * subtracted,
            "view {k}: {subtracted} subtracted, {ignored} as photographed"
        );
    }
    let (ta, tb) = (
        &a.test.as_ref().unwrap().views[0],
        &b.test.as_ref().unwrap().views[0],
    );
    assert!(mean_abs(&ta.image, &tb.image) < 1e-3);
    // `iron check` reports the room's share of the light on the object: the no-flash photo's
    // luminance over the photo's, summed over the unit sphere's footprint.
    let lum = |i: &iron_core::image::Image, x: usize, y: usize| {
        let p = i.pixel(x, y);
        0.2126 * f64::from(p[0]) + 0.7152 * f64::from(p[1]) + 0.0722 * f64::from(p[2])
    };
    let report = iron_core::dataset::check::check_dataset(&room).unwrap();
    for (k, view) in b.train.views.iter().enumerate() {
        let fp = iron_core::dataset::validate::sphere_footprint(&view.camera);
        let (taken, flash) = fp.pixels.iter().fold((0.0, 0.0), |(t, f), &(x, y)| {
            (
                t + lum(&raw.views[k].image, x, y),
                f + lum(&view.image, x, y),
            )
        });
        let expected = (taken - flash) / taken;
        let found = report
            .views
            .iter()
            .find(|v| v.split == "train" && v.name == view.name);
        let share = found.and_then(|v| v.ambient_share).unwrap();
        assert!(
            expected > 0.01 && (share - expected).abs() < 1e-6,
            "view {k}: share {share}, expected {expected}"
        );
    }
    let dark_report = iron_core::dataset::check::check_dataset(&dark).unwrap();
    assert!(dark_report.views.iter().all(|v| v.ambient_share.is_none()));
    // Every view needs its no-flash photo; stray ones are refused too.
    let noflash = room.join("train/image_noflash");
    std::fs::rename(noflash.join("1.png"), tmp.path().join("1.png")).unwrap();
    let e = format!("{:#}", IronDataset::load(&room).unwrap_err());
    assert!(
        e.contains("no no-flash photo") && e.contains("\"1.png\""),
        "{e}"
    );
    std::fs::rename(tmp.path().join("1.png"), noflash.join("1.png")).unwrap();
    std::fs::copy(noflash.join("1.png"), noflash.join("7.png")).unwrap();
    let e = format!("{:#}", IronDataset::load(&room).unwrap_err());
    assert!(e.contains("without a camera") && e.contains("7.png"), "{e}");
}
