//! `iron import colmap` on a COLMAP text model and `iron check` on good and broken datasets.

use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_core::dataset::colmap::{
    CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, write_text_model,
};
use iron_core::dataset::{View, WriteOptions, write_split};
use iron_core::image::Image;
use iron_core::synth::{CameraRig, Layout};

mod common;
use common::iron;

fn rig() -> Vec<Camera> {
    CameraRig {
        layout: Layout::Sphere,
        distance: 2.5,
        fov_x_deg: 40.0,
        width: 64,
        height: 48,
    }
    .cameras(12, 0.0)
}

#[test]
fn import_colmap_then_check_passes() {
    let tmp = tempfile::tempdir().unwrap();
    let cams = rig();
    let k = cams[0].k;
    let mut m = ColmapModel::default();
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
    let imgs = tmp.path().join("images");
    std::fs::create_dir_all(&imgs).unwrap();
    for (i, c) in cams.iter().enumerate() {
        let name = format!("{i}.png");
        image::RgbImage::from_pixel(64, 48, image::Rgb([90, 90, 90]))
            .save(imgs.join(&name))
            .unwrap();
        m.images.push(ColmapImage {
            id: i as u32 + 1,
            qvec: ColmapImage::qvec_from_rotation(c.rotation),
            tvec: (c.translation * 2.0).to_array(),
            camera_id: 1,
            name,
            points2d: vec![],
        });
    }
    // Points on a sphere of radius 0.6 (times the model's scale 2) around the origin.
    for i in 0..400 {
        let d = DVec3::new(
            (i as f64 * 0.7).sin(),
            (i as f64 * 1.3).cos(),
            (i as f64 * 0.37).sin(),
        )
        .normalize();
        m.points.push(ColmapPoint {
            id: i + 1,
            xyz: d * 1.2,
            rgb: [0; 3],
            error: 0.5,
            track: vec![(1, 0), (2, 0), (3, 0)],
        });
    }
    write_text_model(tmp.path().join("sparse"), &m).unwrap();
    let out = tmp.path().join("data");
    let o = iron(&[
        "import",
        "colmap",
        tmp.path().join("sparse").to_str().unwrap(),
        "--images",
        imgs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--test-every",
        "4",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.join("normalization.json").is_file() && out.join("test/cam_dict_norm.json").is_file()
    );
    let o = iron(&["check", out.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        text.contains("9 train, 3 test views") && text.contains("ok:"),
        "{text}"
    );
    assert!(out.join("check_cameras.png").is_file());
    assert!(
        text.contains("9 of 9 (") && text.contains("image store time per iteration"),
        "{text}"
    );
    // The training cost with every photo in the spill file.
    let o = iron(&["check", out.to_str().unwrap(), "--image-memory", "0"]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && text.contains("0 of 9 (0 MiB)"),
        "{text}"
    );

    // The imported dataset trains: a few stage-1 iterations with a coarse final mesh, every
    // photo read from the spill file in the run folder (which leaves no file behind).
    let run = tmp.path().join("run");
    let o = iron(&[
        "train",
        out.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--preset",
        "cpu",
        "--stage",
        "1",
        "--iters",
        "3",
        "--set",
        "stage1.output.mesh_resolution=24",
        "--image-memory",
        "0",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(run.join("stage1/mesh.ply").is_file() && run.join("metrics.jsonl").is_file());
    let mut top: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    top.sort();
    assert_eq!(
        top,
        [
            ".iron-made",
            "config.toml",
            "mesh.ply",
            "metrics.jsonl",
            "stage1"
        ]
    );
}

#[test]
fn check_fails_on_a_camera_inside_the_sphere() {
    let tmp = tempfile::tempdir().unwrap();
    let mut cams = rig();
    cams[2] = Camera::look_at(
        DVec3::new(0.2, 0.0, 0.0),
        DVec3::new(3.0, 0.0, 0.0),
        DVec3::Y,
        40.0,
        64,
        48,
    );
    let views: Vec<View> = cams
        .iter()
        .enumerate()
        .map(|(i, c)| View {
            name: format!("{i}.png"),
            camera: c.clone(),
            image: Image::filled(64, 48, &[0.2; 3]),
            mask: None,
        })
        .collect();
    write_split(tmp.path().join("train"), &views, &WriteOptions::default()).unwrap();
    let o = iron(&["check", tmp.path().to_str().unwrap()]);
    assert!(!o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("ERROR: train/2.png: the camera is inside the unit sphere"),
        "{text}"
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("unusable"));
}
