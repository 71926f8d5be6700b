//! What a careless or hostile user must not be able to do with iron's commands: lose files iron
//! did not make, make iron read outside the folders it was given, hang it or make it abort on a
//! size, or get `iron check` and `iron train` to disagree. Each test is one case of the probe
//! that found them; every refusal is exit 1 with a message naming the option or file, and the
//! files involved are compared byte for byte before and after.
//!
//! `IRON_PROBE_BIN=/path/to/iron cargo test --test cli_hardening` runs the same cases against
//! another build (the before/after table of the hardening work).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use iron_core::camera::Camera;
use iron_core::dataset::colmap::{
    CameraModel, ColmapCamera, ColmapImage, ColmapModel, write_text_model,
};
use iron_core::dataset::read_cam_dict;

mod common;
use common::{TINY_STAGE1, iron, ok, synth_sphere};

/// A tiny dataset (8 + 1 views of the sphere at 32 px) in `dir`.
fn synth(dir: &Path) {
    synth_sphere(dir, 8, 32);
}

/// Every file under `dir` with its bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// Asserts that `out` was refused cleanly: exit status 1, no panic, and a message holding every
/// one of `parts`.
fn refused(out: &Output, parts: &[&str]) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(1), "expected exit 1: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for p in parts {
        assert!(err.contains(p), "message lacks {p:?}: {err}");
    }
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A NeRF `transforms.json` in `dir` for the training cameras of `data`, with `file_path`s
/// from `name` (the camera's index → the name written).
fn write_transforms(data: &Path, dir: &Path, name: impl Fn(usize) -> String) {
    let cams = read_cam_dict(data.join("train/cam_dict_norm.json")).unwrap();
    let fx = cams[0].1.k.x_axis.x;
    let frames: Vec<serde_json::Value> = cams
        .iter()
        .enumerate()
        .map(|(i, (_, c))| {
            let m = iron_core::dataset::nerf::opencv_camera_to_opengl_c2w(c);
            let rows: Vec<Vec<f64>> = (0..4).map(|r| m.row(r).to_array().to_vec()).collect();
            serde_json::json!({ "file_path": name(i), "transform_matrix": rows })
        })
        .collect();
    let w = f64::from(cams[0].1.width);
    let json = serde_json::json!({
        "camera_angle_x": 2.0 * (0.5 * w / fx).atan(),
        "frames": frames,
    });
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("transforms.json"), json.to_string()).unwrap();
}

#[test]
fn import_never_deletes_its_own_input() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let src = tmp.path().join("nerf");
    std::fs::create_dir_all(src.join("mask")).unwrap();
    for (i, (k, _)) in read_cam_dict(data.join("train/cam_dict_norm.json"))
        .unwrap()
        .iter()
        .enumerate()
    {
        std::fs::copy(
            data.join("train/image").join(k),
            src.join(format!("{i}.png")),
        )
        .unwrap();
        std::fs::copy(
            data.join("train/mask").join(k),
            src.join("mask").join(format!("{i}.png")),
        )
        .unwrap();
    }
    write_transforms(&data, &src, |i| format!("{i}.png"));
    let before = snapshot(&src);
    for out in [src.clone(), src.join("mask"), tmp.path().to_path_buf()] {
        let o = iron(&[
            "import",
            "nerf",
            s(&src),
            "--out",
            s(&out),
            "--masks",
            s(&src.join("mask")),
            "--force",
        ]);
        refused(&o, &["--out"]);
        assert_eq!(snapshot(&src), before, "the import touched its input");
    }
    // The same import into a new folder works.
    ok(&iron(&[
        "import",
        "nerf",
        s(&src),
        "--out",
        s(&tmp.path().join("imported")),
        "--masks",
        s(&src.join("mask")),
    ]));
}

#[test]
fn importers_never_read_outside_their_folders() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let secret = tmp.path().join("secret.png");
    std::fs::copy(data.join("train/image/0.png"), &secret).unwrap();
    let images = tmp.path().join("photos");
    std::fs::create_dir_all(&images).unwrap();
    let outside = ["../secret.png", secret.to_str().unwrap()];

    // NeRF: file_path with `..` or an absolute path.
    for bad in outside {
        write_transforms(&data, &images, |_| bad.to_owned());
        let o = iron(&[
            "import",
            "nerf",
            s(&images),
            "--out",
            s(&tmp.path().join("out")),
        ]);
        refused(&o, &["transforms.json", "frame 0"]);
        assert!(!tmp.path().join("out").exists());
    }
    // NeRF: a symbolic link inside the folder that points out of it.
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(&secret, images.join("link.png")).unwrap();
        write_transforms(&data, &images, |_| "link.png".to_owned());
        let o = iron(&[
            "import",
            "nerf",
            s(&images),
            "--out",
            s(&tmp.path().join("out")),
        ]);
        refused(&o, &["link.png", "symbolic link"]);
    }

    // COLMAP: image names with `..` or an absolute path.
    for bad in outside {
        let mut m = ColmapModel::default();
        m.cameras.insert(
            1,
            ColmapCamera {
                id: 1,
                model: CameraModel::Pinhole,
                width: 32,
                height: 32,
                params: vec![40.0, 40.0, 16.0, 16.0],
            },
        );
        let c = Camera::look_at(
            iron_core::DVec3::new(0.0, 0.0, 3.0),
            iron_core::DVec3::ZERO,
            iron_core::DVec3::Y,
            40.0,
            32,
            32,
        );
        m.images.push(ColmapImage {
            id: 1,
            qvec: ColmapImage::qvec_from_rotation(c.rotation),
            tvec: c.translation.to_array(),
            camera_id: 1,
            name: bad.to_owned(),
            points2d: vec![],
        });
        let sparse = tmp.path().join("sparse");
        write_text_model(&sparse, &m).unwrap();
        let o = iron(&[
            "import",
            "colmap",
            s(&sparse),
            "--images",
            s(&images),
            "--out",
            s(&tmp.path().join("out")),
        ]);
        refused(&o, &["sparse", "names must"]);
        assert!(!tmp.path().join("out").exists());
    }
}

#[test]
fn render_never_writes_into_its_cameras_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let before = snapshot(&data);
    for out in [data.join("test"), data.clone(), data.join("test/new")] {
        let o = iron(&[
            "render",
            s(&run),
            "--cameras",
            s(&data.join("test")),
            "--out",
            s(&out),
        ]);
        refused(&o, &["--out", "--cameras"]);
        assert_eq!(snapshot(&data), before);
    }
}

#[test]
fn renders_of_distinct_cameras_never_share_a_file() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let cams = read_cam_dict(data.join("train/cam_dict_norm.json")).unwrap();
    let file = tmp.path().join("cams.json");
    iron_core::dataset::write_cam_dict(&file, [("x/0.png", &cams[0].1), ("y/0.png", &cams[1].1)])
        .unwrap();
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let o = iron(&[
        "render",
        s(&run),
        "--cameras",
        s(&file),
        "--out",
        s(&tmp.path().join("renders")),
    ]);
    refused(&o, &["cams.json", "x/0.png", "plain file name"]);
    assert!(!tmp.path().join("renders").exists());
}

#[test]
fn report_and_check_never_overwrite_files_iron_did_not_write() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let before = snapshot(&data);
    let dict = data.join("train/cam_dict_norm.json");
    let o = iron(&["report", s(&run), "--out", s(&dict)]);
    refused(&o, &["--out", "cam_dict_norm.json", "not a report page"]);
    let photo = data.join("train/image/0.png");
    let o = iron(&["check", s(&data), "--picture", s(&photo)]);
    refused(&o, &["--picture", "0.png", "not a camera picture"]);
    assert_eq!(snapshot(&data), before);

    // Their own earlier outputs are replaced.
    let pic = tmp.path().join("cams.png");
    ok(&iron(&["check", s(&data), "--picture", s(&pic)]));
    ok(&iron(&["check", s(&data), "--picture", s(&pic)]));
}

#[test]
fn synth_force_replaces_only_a_dataset_iron_made() {
    let tmp = tempfile::tempdir().unwrap();
    let user = tmp.path().join("photos");
    std::fs::create_dir_all(user.join("train")).unwrap();
    std::fs::write(user.join("train/IMG_0001.jpg"), b"a photo").unwrap();
    std::fs::write(user.join("notes.txt"), b"mine").unwrap();
    let before = snapshot(&user);
    let o = iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        s(&user),
        "--train-views",
        "2",
        "--width",
        "16",
        "--force",
    ]);
    refused(&o, &["photos", "not made by iron"]);
    assert_eq!(snapshot(&user), before);

    // A dataset synth made is replaced with --force (and refused without).
    let data = tmp.path().join("data");
    synth(&data);
    let again = [
        "synth",
        "--scene",
        "sphere",
        "--out",
        s(&data),
        "--train-views",
        "3",
        "--width",
        "16",
    ];
    refused(&iron(&again), &["--force"]);
    let mut forced = again.to_vec();
    forced.push("--force");
    ok(&iron(&forced));
    assert_eq!(
        read_cam_dict(data.join("train/cam_dict_norm.json"))
            .unwrap()
            .len(),
        3
    );
}

#[test]
fn demo_never_writes_into_a_folder_it_did_not_make() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("mine");
    std::fs::create_dir_all(dir.join("data/image")).unwrap();
    std::fs::create_dir_all(dir.join("data/train")).unwrap();
    std::fs::write(dir.join("data/image/a.png"), b"x").unwrap();
    std::fs::write(dir.join("data/train/b.png"), b"y").unwrap();
    std::fs::write(dir.join("thesis.tex"), b"z").unwrap();
    let before = snapshot(&dir);
    let o = iron(&["demo", "--out", s(&dir), "--quick"]);
    refused(&o, &["not a demo folder", "thesis.tex"]);
    assert_eq!(snapshot(&dir), before);
}

/// A dataset whose training split has one broken view, made by `breaker` from a good one.
fn broken_dataset(tmp: &Path, name: &str, breaker: impl Fn(&Path)) -> PathBuf {
    let data = tmp.join(name);
    synth(&data);
    // A case named `test-…` breaks the test split, the others the training split.
    let split = if name.starts_with("test-") {
        "test"
    } else {
        "train"
    };
    breaker(&data.join(split));
    data
}

/// Both `iron check` and `iron train` refuse `data` (exit 1), naming `part`.
fn check_and_train_refuse(data: &Path, run: &Path, part: &str) {
    let o = iron(&["check", s(data)]);
    assert_eq!(o.status.code(), Some(1), "check passed a broken dataset");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(text.contains(part), "check does not name {part:?}: {text}");
    let mut args = vec![
        "train",
        s(data),
        "--out",
        s(run),
        "--stage",
        "1",
        "--iters",
        "1",
    ];
    for t in TINY_STAGE1 {
        args.extend(["--set", t]);
    }
    let o = iron(&args);
    refused(&o, &[part]);
}

/// A broken-dataset case: its folder name, how it breaks a split, what the refusals name.
type Breakage<'a> = (&'a str, &'a dyn Fn(&Path), &'a str);

#[test]
fn check_and_train_agree_on_broken_datasets() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let rename_key = |split: &Path| {
        let p = split.join("cam_dict_norm.json");
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(&p, text.replacen("\"4.png\"", "\"sub/4.png\"", 1)).unwrap();
    };
    let small_mask = |split: &Path| {
        image::GrayImage::new(8, 8)
            .save(split.join("mask/3.png"))
            .unwrap();
    };
    let truncated_mask = |split: &Path| {
        let p = split.join("mask/2.png");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    };
    let photo_without_camera = |split: &Path| {
        std::fs::copy(split.join("image/0.png"), split.join("image/99.png")).unwrap();
    };
    let camera_inside = |split: &Path| {
        let p = split.join("cam_dict_norm.json");
        let mut cams = read_cam_dict(&p).unwrap();
        let c = &cams[1].1;
        cams[1].1 = Camera::look_at(
            iron_core::DVec3::new(0.0, 0.0, 0.5),
            iron_core::DVec3::new(0.0, 0.0, -3.0),
            iron_core::DVec3::Y,
            40.0,
            c.width,
            c.height,
        );
        iron_core::dataset::write_cam_dict(&p, cams.iter().map(|(k, c)| (k.as_str(), c))).unwrap();
    };
    let small_photo = |split: &Path| {
        image::RgbImage::new(8, 8)
            .save(split.join("image/0.png"))
            .unwrap();
    };
    let truncated_test_mask = |split: &Path| {
        let p = split.join("mask/0.png");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    };
    let cases: [Breakage<'_>; 7] = [
        ("key", &rename_key, "sub/4.png"),
        ("mask", &small_mask, "3.png"),
        ("test-mask", &truncated_test_mask, "mask/0.png"),
        ("test-photo", &small_photo, "img_size"),
        ("trunc", &truncated_mask, "2.png"),
        ("extra", &photo_without_camera, "99.png"),
        ("inside", &camera_inside, "inside the unit sphere"),
    ];
    for (name, breaker, part) in cases {
        let data = broken_dataset(tmp.path(), name, breaker);
        check_and_train_refuse(&data, &run, part);
        assert!(!run.exists(), "train wrote a run for a dataset it refuses");
    }
}

#[test]
fn degenerate_cameras_fail_fast_in_check_and_train() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let edits: [(&str, &str); 4] = [
        ("fx", "degenerate focal length fx"),
        ("cx", "principal point cx"),
        ("size", "exceeds iron's bound"),
        ("wide", "exceeds iron's bound"),
    ];
    for (name, part) in edits {
        let data = broken_dataset(tmp.path(), name, |split| {
            let p = split.join("cam_dict_norm.json");
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            let e = &mut v["0.png"];
            match name {
                "fx" => e["K"][0] = serde_json::json!(1e-12),
                "cx" => e["K"][2] = serde_json::json!(1e308),
                "size" => e["img_size"] = serde_json::json!([4e9, 4e9]),
                _ => e["img_size"] = serde_json::json!([2_000_000, 32]),
            }
            std::fs::write(&p, v.to_string()).unwrap();
        });
        check_and_train_refuse(&data, &run, part);
    }
}

#[test]
fn user_sizes_are_bounded_before_allocating() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let asset = tmp.path().join("asset");
    let o = iron(&[
        "export",
        s(&run),
        "--out",
        s(&asset),
        "--resolution",
        "100000",
    ]);
    refused(&o, &["--resolution 100000", "between 16 and 2048"]);
    let o = iron(&[
        "export",
        s(&run),
        "--out",
        s(&asset),
        "--texture-size",
        "100000",
    ]);
    refused(&o, &["--texture-size 100000", "between 64 and 16384"]);
    let o = iron(&["report", s(&run), "--frame-size", "100000"]);
    refused(&o, &["--frame-size 100000", "between 16 and 4096"]);
    let o = iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        s(&tmp.path().join("big")),
        "--width",
        "100000",
    ]);
    refused(&o, &["--width", "exceeds iron's bound"]);
    assert!(!asset.exists() && !tmp.path().join("big").exists());
    // Within every bound, but far more memory than a machine has (about 800 GB).
    let big_run = tmp.path().join("big_run");
    let o = iron(&[
        "train",
        s(&tmp.path().join("data")),
        "--out",
        s(&big_run),
        "--set",
        "stage1.train.rays_per_batch=16384",
        "--set",
        "stage1.sdf.width=4096",
    ]);
    refused(
        &o,
        &["stage-1 training iteration needs about", "rays_per_batch"],
    );
    assert!(!big_run.exists());
}
