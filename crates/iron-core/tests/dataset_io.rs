//! Dataset writer/loader round trips and every validation error and warning, on small
//! fixtures built in temporary folders.

use std::fs;
use std::path::Path;

use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_core::dataset::{
    CAM_DICT, ImageFileFormat, IronDataset, Split, View, WriteOptions, read_light, write_light,
    write_split,
};
use iron_core::image::{
    self, ChannelMode, ExrPrecision, Image, PngDepth, encode_u8, encode_u16, write_exr, write_png,
};

const W: usize = 16;
const H: usize = 12;

fn cam_at(eye: DVec3, target: DVec3) -> Camera {
    Camera::look_at(eye, target, DVec3::Z, 40.0, W as u32, H as u32)
}

/// A view with a smooth colour ramp, a disk mask, camera at distance 3 looking at the origin.
fn view(name: &str, k: usize) -> View {
    let a = k as f64 * 0.7;
    let camera = cam_at(DVec3::new(3.0 * a.cos(), 3.0 * a.sin(), 0.5), DVec3::ZERO);
    let image = Image::from_fn(W, H, 3, |x, y, c| {
        ((x as f32 + 0.3 * y as f32 + 2.0 * c as f32 + k as f32) / 30.0).powf(1.7)
    });
    let mask = Image::from_fn(W, H, 1, |x, y, _| {
        let (dx, dy) = (x as f32 - 8.0, y as f32 - 6.0);
        if dx * dx + dy * dy < 16.0 { 1.0 } else { 0.0 }
    });
    View {
        name: name.to_owned(),
        camera,
        image,
        mask: Some(mask),
    }
}

fn views() -> Vec<View> {
    vec![view("10.png", 0), view("2.png", 1), view("1.png", 2)]
}

/// A valid scene root with train (3 views, masks), test (1 view, no masks) and light.txt.
fn scene(root: &Path) {
    write_split(root.join("train"), &views(), &WriteOptions::default()).unwrap();
    let mut t = view("0.png", 5);
    t.mask = None;
    write_split(root.join("test"), &[t], &WriteOptions::default()).unwrap();
    write_light(root, 20.0).unwrap();
}

fn load_err(root: &Path) -> String {
    let msg = format!(
        "{:#}",
        IronDataset::load(root).expect_err("loading should fail")
    );
    eprintln!("{msg}");
    msg
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "message lacks {p:?}: {msg}");
    }
}

fn max_cam_diff(a: &Camera, b: &Camera) -> f64 {
    let d = |x: [f64; 16], y: [f64; 16]| {
        x.iter()
            .zip(y)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max)
    };
    assert_eq!((a.width, a.height), (b.width, b.height));
    d(a.k_row_major(), b.k_row_major()).max(d(a.w2c_row_major(), b.w2c_row_major()))
}

#[test]
fn round_trip_png8_natural_order_masks_light() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let ds = IronDataset::load(dir.path()).unwrap();
    assert!(ds.warnings.is_empty(), "{:?}", ds.warnings);
    assert_eq!(ds.light, Some(20.0));
    let names: Vec<&str> = ds.train.views.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(names, ["1.png", "2.png", "10.png"]);
    assert_eq!(ds.test.as_ref().unwrap().len(), 1);
    assert!(ds.test.as_ref().unwrap().views[0].mask.is_none());
    for orig in views() {
        let v = ds.train.get(&orig.name).unwrap();
        assert_eq!(v.stem(), orig.name.trim_end_matches(".png"));
        assert_eq!(
            max_cam_diff(&v.camera, &orig.camera),
            0.0,
            "JSON round trip is exact"
        );
        assert_eq!(v.image.channels, 3);
        // The file holds encode_u8(linear); decoding gives back the same code.
        for (p, q) in v.image.data.iter().zip(&orig.image.data) {
            assert_eq!(encode_u8(*p), encode_u8(*q));
        }
        assert_eq!(v.mask.as_ref().unwrap(), orig.mask.as_ref().unwrap());
    }
}

#[test]
fn round_trip_png16_exr_and_linear_copies() {
    let dir = tempfile::tempdir().unwrap();
    let opts16 = WriteOptions {
        image: ImageFileFormat::Png(PngDepth::Sixteen),
        linear_copy: Some(ExrPrecision::F32),
        noflash: false,
    };
    write_split(dir.path().join("a"), &views(), &opts16).unwrap();
    let (split, warnings) = Split::load(dir.path().join("a")).unwrap();
    assert!(warnings.is_empty());
    for v in &split.views {
        let orig = views().into_iter().find(|o| o.name == v.name).unwrap();
        for (p, q) in v.image.data.iter().zip(&orig.image.data) {
            assert_eq!(encode_u16(*p), encode_u16(*q));
        }
        let copy = image::read_exr(
            dir.path()
                .join("a/image_linear")
                .join(format!("{}.exr", v.stem())),
            ChannelMode::Rgb,
        )
        .unwrap();
        assert_eq!(copy, orig.image, "f32 EXR copy is exact");
    }
    // EXR as the training input (half floats): relative error of f16 is below 2^-11.
    let exr = WriteOptions {
        image: ImageFileFormat::Exr(ExrPrecision::F16),
        linear_copy: None,
        noflash: false,
    };
    write_split(dir.path().join("b"), &views(), &exr).unwrap();
    assert!(dir.path().join("b/image/10.exr").is_file());
    let ds = IronDataset::load(dir.path().join("b")).unwrap();
    assert!(ds.test.is_none() && ds.light.is_none());
    for v in &ds.train.views {
        let orig = views().into_iter().find(|o| o.name == v.name).unwrap();
        for (p, q) in v.image.data.iter().zip(&orig.image.data) {
            assert!((p - q).abs() <= q.abs() * 4.9e-4 + 1e-7, "{p} vs {q}");
        }
    }
}

#[test]
fn single_split_folder_finds_light_in_parent_and_grey_images_are_replicated() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let ds = IronDataset::load(dir.path().join("train")).unwrap();
    assert_eq!(ds.train.len(), 3);
    assert_eq!(ds.light, Some(20.0));
    // A grey 8-bit PNG is read as RGB (replicated), its values gamma-decoded.
    let grey = Image::from_fn(W, H, 1, |x, _, _| x as f32 / 15.0);
    write_png(dir.path().join("train/image/2.png"), &grey, PngDepth::Eight).unwrap();
    let ds = IronDataset::load(dir.path()).unwrap();
    let v = ds.train.get("2.png").unwrap();
    let px = v.image.pixel(15, 3);
    assert_eq!(px, &[1.0, 1.0, 1.0]);
    let expect = (encode_u8(7.0 / 15.0) as f32 / 255.0).powf(2.2);
    assert!((v.image.get(7, 0, 1) - expect).abs() < 1e-6);
    // AsStored keeps one channel.
    let g = image::read_png(dir.path().join("train/image/2.png"), ChannelMode::AsStored).unwrap();
    assert_eq!(g.channels, 1);
}

#[test]
fn light_file_rules() {
    let dir = tempfile::tempdir().unwrap();
    write_light(dir.path(), 12.5).unwrap();
    assert_eq!(read_light(dir.path().join("light.txt")).unwrap(), 12.5);
    for bad in ["", "abc", "1 2", "-3", "nan"] {
        fs::write(dir.path().join("light.txt"), bad).unwrap();
        let e = format!(
            "{:#}",
            read_light(dir.path().join("light.txt")).unwrap_err()
        );
        assert_has(&e, &["light.txt"]);
    }
    assert!(write_light(dir.path(), f64::INFINITY).is_err());
}

#[test]
fn error_missing_image() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    fs::remove_file(dir.path().join("train/image/2.png")).unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/cam_dict_norm.json", "without an image", "\"2.png\""],
    );
}

#[test]
fn error_extra_image() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    fs::copy(
        dir.path().join("train/image/2.png"),
        dir.path().join("train/image/7.png"),
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/image", "without a camera", "\"7.png\""],
    );
}

#[test]
fn error_png_and_exr_for_one_key() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    write_exr(
        dir.path().join("train/image/2.exr"),
        &view("2.png", 1).image,
        ExrPrecision::F16,
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &[
            "train/image",
            "more than one image (.png, .jpg, .exr)",
            "\"2.png\"",
        ],
    );
}

#[test]
fn error_image_size_differs_from_img_size() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    write_png(
        dir.path().join("train/image/10.png"),
        &Image::new(W + 1, H, 3),
        PngDepth::Eight,
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/image/10.png", "17x12", "\"10.png\"", "16x12"],
    );
}

#[test]
fn error_mask_size() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    image::write_mask(
        dir.path().join("train/mask/1.png"),
        &Image::new(W, H - 2, 1),
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/mask/1.png", "mask is 16x10", "\"1.png\""],
    );
}

/// Replaces the W2C of key `key` in the train cam_dict by `w2c`.
fn set_w2c(root: &Path, key: &str, w2c: [f64; 16]) {
    let path = root.join("train").join(CAM_DICT);
    let mut v: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
    v[key]["W2C"] = serde_json::json!(w2c.to_vec());
    fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn error_non_rigid_and_singular_w2c_name_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let mut w = view("2.png", 1).camera.w2c_row_major();
    w[0] *= 1.5;
    set_w2c(dir.path(), "2.png", w);
    assert_has(
        &load_err(dir.path()),
        &["train/cam_dict_norm.json", "camera \"2.png\"", "not rigid"],
    );
    let mut z = [0.0; 16];
    z[15] = 1.0;
    set_w2c(dir.path(), "2.png", z);
    assert_has(
        &load_err(dir.path()),
        &[
            "train/cam_dict_norm.json",
            "camera \"2.png\"",
            "not invertible",
        ],
    );
}

#[test]
fn error_nan_and_infinity_in_json() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let path = dir.path().join("train").join(CAM_DICT);
    let text = fs::read_to_string(&path).unwrap();
    // Python's json.dump writes NaN / Infinity tokens for non-finite floats.
    let first_number = text.find("\"K\": [").unwrap() + 6;
    let end = first_number + text[first_number..].find(',').unwrap();
    for tok in ["NaN", "Infinity", "-Infinity"] {
        let bad = format!("{}{}{}", &text[..first_number], tok, &text[end..]);
        fs::write(&path, bad).unwrap();
        assert_has(
            &load_err(dir.path()),
            &["train/cam_dict_norm.json", "non-finite", tok, "line 3"],
        );
    }
    // A number overflowing f64 is rejected by serde (with its position).
    let bad = format!("{}1e999{}", &text[..first_number], &text[end..]);
    fs::write(&path, bad).unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/cam_dict_norm.json", "line 3"],
    );
}

#[test]
fn error_malformed_json_reports_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let path = dir.path().join("train").join(CAM_DICT);
    let text = fs::read_to_string(&path).unwrap();
    fs::write(&path, text.replacen("\"W2C\"", "\"W2C\" [", 1)).unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/cam_dict_norm.json", "malformed", "line 4 column"],
    );
    // Wrong structure: a matrix with 15 values.
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["1.png"]["K"].as_array_mut().unwrap().pop();
    fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/cam_dict_norm.json", "\"1.png\"", "K has 15 values"],
    );
    // A missing field.
    v["1.png"].as_object_mut().unwrap().remove("img_size");
    fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    assert_has(
        &load_err(dir.path()),
        &[
            "train/cam_dict_norm.json",
            "missing field `img_size`",
            "line 1 column",
        ],
    );
}

#[test]
fn error_corrupt_image() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    let p = dir.path().join("train/image/1.png");
    let bytes = fs::read(&p).unwrap();
    fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/image/1.png", "cannot decode PNG"],
    );
    fs::write(&p, b"not an image at all").unwrap();
    assert_has(&load_err(dir.path()), &["train/image/1.png"]);
}

#[test]
fn error_non_finite_exr() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    fs::remove_file(dir.path().join("train/image/2.png")).unwrap();
    let mut img = view("2.png", 1).image;
    img.pixel_mut(3, 4)[1] = f32::NAN;
    write_exr(
        dir.path().join("train/image/2.exr"),
        &img,
        ExrPrecision::F32,
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &[
            "train/image/2.exr",
            "non-finite value NaN at pixel (3, 4) channel 1",
        ],
    );
    img.pixel_mut(3, 4)[1] = f32::INFINITY;
    write_exr(
        dir.path().join("train/image/2.exr"),
        &img,
        ExrPrecision::F16,
    )
    .unwrap();
    assert_has(
        &load_err(dir.path()),
        &["train/image/2.exr", "non-finite value inf"],
    );
}

#[test]
fn error_not_a_dataset() {
    let dir = tempfile::tempdir().unwrap();
    assert_has(
        &load_err(dir.path()),
        &["not an IRON dataset", "train/cam_dict_norm.json"],
    );
}

/// A training split with these cameras (each with a valid image and mask) in a new folder.
fn dataset_with(cams: &[(usize, Camera)]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let vs: Vec<View> = cams
        .iter()
        .map(|(k, c)| View {
            camera: c.clone(),
            ..view(&format!("{k}.png"), *k)
        })
        .collect();
    write_split(dir.path().join("train"), &vs, &WriteOptions::default()).unwrap();
    dir
}

fn load_warnings(cams: &[(usize, Camera)]) -> Vec<String> {
    IronDataset::load(dataset_with(cams).path())
        .unwrap()
        .warnings
}

/// Loading (what `iron train` does) fails with `parts`, and `iron check` reports the same
/// problem (the last of `parts`) for the view `key`.
fn assert_refused_by_train_and_check(cams: &[(usize, Camera)], key: &str, parts: &[&str]) {
    let dir = dataset_with(cams);
    assert_has(&load_err(dir.path()), parts);
    let rep = iron_core::dataset::check::check_dataset(dir.path()).unwrap();
    assert!(!rep.ok(), "check passed what train refuses");
    let problem = parts[parts.len() - 1];
    assert!(
        rep.errors
            .iter()
            .any(|e| e.contains(&format!("train/{key}")) && e.contains(problem)),
        "{:?}",
        rep.errors
    );
}

#[test]
fn error_camera_inside_unit_sphere_in_train_and_check() {
    assert_refused_by_train_and_check(
        &[
            (0, view("0.png", 0).camera),
            (1, cam_at(DVec3::new(0.0, 0.0, 0.5), DVec3::ZERO)),
        ],
        "1.png",
        &[
            "train/cam_dict_norm.json",
            "camera \"1.png\"",
            "distance 0.500",
            "inside the unit sphere",
        ],
    );
}

#[test]
fn error_camera_that_does_not_see_the_sphere_in_train_and_check() {
    assert_refused_by_train_and_check(
        &[(
            3,
            cam_at(DVec3::new(0.0, 0.0, 3.0), DVec3::new(0.0, 0.0, 6.0)),
        )],
        "3.png",
        &["train/cam_dict_norm.json", "does not see the unit sphere"],
    );
}

#[test]
fn warning_origin_outside_image() {
    // 25 degrees off axis with a 40 x 30 degree field of view: the sphere (19.5 degrees across
    // from distance 3) is partly in view, its centre is not.
    let dir = DVec3::new(25f64.to_radians().sin(), 0.0, -25f64.to_radians().cos());
    let eye = DVec3::new(0.0, 0.0, 3.0);
    let w = load_warnings(&[(4, cam_at(eye, eye + 3.0 * dir))]);
    assert_eq!(w.len(), 1, "{w:?}");
    assert_has(
        &w[0],
        &[
            "camera \"4.png\"",
            "does not see the origin",
            "outside the 16x12 image",
        ],
    );
}

#[test]
fn warnings_for_masks_and_stray_files() {
    let dir = tempfile::tempdir().unwrap();
    scene(dir.path());
    fs::remove_file(dir.path().join("train/mask/2.png")).unwrap();
    fs::copy(
        dir.path().join("train/mask/1.png"),
        dir.path().join("train/mask/99.png"),
    )
    .unwrap();
    fs::write(dir.path().join("train/image/notes.txt"), "x").unwrap();
    let ds = IronDataset::load(dir.path()).unwrap();
    assert!(ds.train.get("2.png").unwrap().mask.is_none());
    assert_eq!(ds.warnings.len(), 3, "{:?}", ds.warnings);
    let all = ds.warnings.join("\n");
    assert_has(
        &all,
        &[
            "no mask for 1 of 3 views: \"2.png\"",
            "\"99.png\"",
            "ignored file \"notes.txt\"",
        ],
    );
}

#[test]
fn writer_refuses_inconsistent_input_and_stray_files() {
    let dir = tempfile::tempdir().unwrap();
    let mut vs = views();
    vs[1].image = Image::new(W, H + 1, 3);
    let e = format!(
        "{:#}",
        write_split(dir.path(), &vs, &WriteOptions::default()).unwrap_err()
    );
    assert_has(&e, &["\"2.png\"", "16x13 image for a 16x12 camera"]);
    let mut vs = views();
    vs[2].name = "2".into(); // becomes "2.png": a duplicate
    assert!(write_split(dir.path(), &vs, &WriteOptions::default()).is_err());
    let mut vs = views();
    vs[0].name = "../x.png".into();
    assert!(write_split(dir.path(), &vs, &WriteOptions::default()).is_err());
    assert!(
        !dir.path().join(CAM_DICT).exists(),
        "nothing written on error"
    );
    // Rewriting the same split is fine; writing fewer views over it would leave strays.
    write_split(dir.path(), &views(), &WriteOptions::default()).unwrap();
    write_split(dir.path(), &views(), &WriteOptions::default()).unwrap();
    let e = format!(
        "{:#}",
        write_split(dir.path(), &views()[..2], &WriteOptions::default()).unwrap_err()
    );
    assert_has(&e, &["would not overwrite", "\"1.png\""]);
}
