//! Fuzzing of every file parser of iron-core (issue 22, item 6): COLMAP text and binary models,
//! `.npy`, `cameras_sphere.npz` (through the IDR importer that reads it), `cam_dict_norm.json`,
//! `transforms.json`, PLY and OBJ. Each test starts from valid files written here and mutates them
//! (see `fuzz_common`); the parser must return `Ok` or an error naming the file, without a panic,
//! an allocation sized by an unchecked count, or a hang.
//!
//! CI runs a short, deterministic pass; `IRON_FUZZ_SECONDS=600 cargo test --release --test
//! fuzz_parsers -- --test-threads 1 --nocapture` runs each for ten minutes (see `fuzz_common`).
//! The regression tests at the end hold the minimized inputs of the bugs fuzzing found.

mod fuzz_common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fuzz_common::{Seed, Target, fuzz};
use iron_core::camera::Camera;
use iron_core::dataset::colmap::{
    CameraModel, ColmapCamera, ColmapImage, ColmapModel, ColmapPoint, parse_cameras_bin,
    parse_cameras_txt, parse_images_bin, parse_images_txt, parse_points_bin, parse_points_txt,
    write_binary_model, write_text_model,
};
use iron_core::dataset::npy::{NpyArray, format_npy, parse_npy, write_npz};
use iron_core::dataset::{format_cam_dict, idr, nerf, parse_cam_dict};
use iron_core::geometry::{
    ObjVertices, ObjWriteOptions, icosphere, obj_from_bytes, ply_from_bytes, write_obj, write_ply,
};
use iron_core::{DVec2, DVec3};

/// Random cases per target in CI (all targets together take a few seconds in release).
const CI_CASES: u32 = 2000;

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn cameras() -> Vec<Camera> {
    (0..3)
        .map(|i| {
            let a = f64::from(i) * 2.1;
            Camera::look_at(
                DVec3::new(3.0 * a.cos(), 0.5 + f64::from(i), 3.0 * a.sin()),
                DVec3::ZERO,
                DVec3::Y,
                40.0 + f64::from(i),
                32 + i,
                24,
            )
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// COLMAP

const COLMAP_TOKENS: &[&str] = &[
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "OPENCV_FISHEYE",
    "FULL_OPENCV",
    "FOV",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "image.jpg",
    "1e-300",
];

fn colmap_model() -> ColmapModel {
    let mut colmap_cameras = BTreeMap::new();
    colmap_cameras.insert(
        1,
        ColmapCamera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 32,
            height: 24,
            params: vec![30.0, 31.0, 16.0, 12.0],
        },
    );
    colmap_cameras.insert(
        2,
        ColmapCamera {
            id: 2,
            model: CameraModel::OpenCv,
            width: 40,
            height: 30,
            params: vec![35.0, 35.5, 20.0, 15.0, 0.01, -0.002, 0.0001, 0.0002],
        },
    );
    colmap_cameras.insert(
        3,
        ColmapCamera {
            id: 3,
            model: CameraModel::SimpleRadial,
            width: 20,
            height: 20,
            params: vec![25.0, 10.0, 10.0, 0.05],
        },
    );
    let images = cameras()
        .iter()
        .enumerate()
        .zip(1u32..)
        .map(|((i, c), id)| ColmapImage {
            id,
            qvec: ColmapImage::qvec_from_rotation(c.rotation),
            tvec: c.translation.to_array(),
            camera_id: (id - 1) % 3 + 1,
            name: format!("sub/img_{i}.jpg"),
            points2d: (0..i)
                .map(|k| (k as f64 + 0.5, 2.0 * k as f64, k as i64 - 1))
                .collect(),
        })
        .collect();
    let points = (0..4)
        .map(|i| ColmapPoint {
            id: i + 1,
            xyz: DVec3::new(i as f64 * 0.1, -0.2, 0.3),
            rgb: [10, 20, i as u8],
            error: 0.5,
            track: (0..i as u32).map(|k| (k + 1, k)).collect(),
        })
        .collect();
    ColmapModel {
        cameras: colmap_cameras,
        images,
        points,
    }
}

/// Parses one COLMAP file, then turns the model it belongs to into cameras, as the importer
/// does (the other two files come from the valid model).
fn colmap_parse(seed: &Seed, bytes: &[u8], binary: bool) -> anyhow::Result<()> {
    let file = PathBuf::from("sparse/0").join(&seed.label);
    let text = || std::str::from_utf8(bytes).ok();
    let mut model = colmap_model();
    match (seed.label.split('.').next(), binary) {
        (Some("cameras"), true) => model.cameras = parse_cameras_bin(bytes, &file)?,
        (Some("images"), true) => model.images = parse_images_bin(bytes, &file)?,
        (Some("points3D"), true) => model.points = parse_points_bin(bytes, &file)?,
        // Invalid UTF-8 is refused before parsing (read_text_model).
        (_, false) if text().is_none() => return Ok(()),
        (Some("cameras"), false) => model.cameras = parse_cameras_txt(text().unwrap(), &file)?,
        (Some("images"), false) => model.images = parse_images_txt(text().unwrap(), &file)?,
        (Some("points3D"), false) => model.points = parse_points_txt(text().unwrap(), &file)?,
        _ => unreachable!("unknown seed {}", seed.label),
    }
    model
        .cameras_of_images()
        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
    Ok(())
}

fn colmap_seeds(binary: bool) -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let m = colmap_model();
    let ext = if binary {
        write_binary_model(dir.path(), &m).unwrap();
        "bin"
    } else {
        write_text_model(dir.path(), &m).unwrap();
        "txt"
    };
    ["cameras", "images", "points3D"]
        .iter()
        .map(|n| {
            let label = format!("{n}.{ext}");
            Seed::new(&label, read(&dir.path().join(&label)))
        })
        .collect()
}

#[test]
fn colmap_text_never_panics_or_overallocates() {
    let target = Target {
        name: "colmap_text",
        seeds: colmap_seeds(false),
        tokens: COLMAP_TOKENS,
        default_cases: CI_CASES,
        // Tokens (16 bytes per 2-byte token, doubled by Vec growth) and 2D points.
        alloc_per_byte: 32,
        alloc_slack: 1 << 16,
    };
    fuzz(&target, |seed, bytes| colmap_parse(seed, bytes, false));
}

#[test]
fn colmap_binary_never_panics_or_overallocates() {
    let target = Target {
        name: "colmap_binary",
        seeds: colmap_seeds(true),
        tokens: COLMAP_TOKENS,
        default_cases: CI_CASES,
        // Records are allocated for counts checked against the bytes left: a decoded record is
        // at most a few times its encoded size.
        alloc_per_byte: 16,
        alloc_slack: 1 << 16,
    };
    fuzz(&target, |seed, bytes| colmap_parse(seed, bytes, true));
}

// ---------------------------------------------------------------------------------------------
// .npy and cameras_sphere.npz

const NPY_TOKENS: &[&str] = &[
    "<f8",
    "<f4",
    "<i8",
    "<i4",
    ">f8",
    "<f2",
    "|u1",
    "|b1",
    "<c16",
    "<U8",
    "|O",
    "descr",
    "fortran_order",
    "shape",
    "NUMPY",
    "3037000500",
    "1099511627776",
    "world_mat_0",
    "scale_mat_0",
    "world_mat_9",
    "npy",
];

fn npy_with(descr: &str, fortran: bool, shape: &str, data: &[u8], version: u8) -> Vec<u8> {
    let order = if fortran { "True" } else { "False" };
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}");
    h.push('\n');
    let mut out = b"\x93NUMPY".to_vec();
    out.extend([version, 0]);
    if version == 1 {
        out.extend((h.len() as u16).to_le_bytes());
    } else {
        out.extend((h.len() as u32).to_le_bytes());
    }
    out.extend(h.as_bytes());
    out.extend(data);
    out
}

fn npy_seeds() -> Vec<Seed> {
    let m = idr::world_mat(&cameras()[0]);
    let f4: Vec<u8> = (0..6)
        .flat_map(|i| (i as f32 * 1.5).to_le_bytes())
        .collect();
    let i8s: Vec<u8> = (0..4i64).flat_map(|i| (i - 2).to_le_bytes()).collect();
    let i4s: Vec<u8> = (0..3i32).flat_map(|i| (i * 7).to_le_bytes()).collect();
    vec![
        Seed::new("world_mat_0.npy", format_npy(&idr::mat_array(&m))),
        Seed::new(
            "vector.npy",
            format_npy(&NpyArray {
                shape: vec![5],
                data: vec![1.0, -2.0, 3.5, 1e-9, 7.0],
            }),
        ),
        Seed::new("fortran.npy", npy_with("<f4", true, "(2, 3)", &f4, 1)),
        Seed::new("int64.npy", npy_with("<i8", false, "(2, 2)", &i8s, 2)),
        Seed::new("int32.npy", npy_with("<i4", false, "(3,)", &i4s, 3)),
        Seed::new(
            "scalar.npy",
            npy_with("<f8", false, "()", &2.5f64.to_le_bytes(), 1),
        ),
    ]
}

#[test]
fn npy_never_panics_or_overallocates() {
    let target = Target {
        name: "npy",
        seeds: npy_seeds(),
        tokens: NPY_TOKENS,
        default_cases: CI_CASES,
        // float32/int32 data becomes f64 (2x), a Fortran-order matrix is copied once more.
        alloc_per_byte: 8,
        alloc_slack: 1 << 16,
    };
    fuzz(&target, |seed, bytes| {
        parse_npy(bytes, &seed.label).map(drop)
    });
}

/// A folder with `image/000.png`, `image/001.png`, `image/002.png` for the IDR importer.
fn idr_folder() -> tempfile::TempDir {
    let dir = fuzz_common::scratch_dir();
    std::fs::create_dir(dir.path().join("image")).unwrap();
    for (i, c) in cameras().iter().enumerate() {
        image::RgbImage::new(c.width, c.height)
            .save(dir.path().join(format!("image/{i:03}.png")))
            .unwrap();
    }
    dir
}

fn npz_seeds(dir: &Path) -> Vec<Seed> {
    let cams = cameras();
    let scale = NpyArray {
        shape: vec![4, 4],
        data: vec![
            2.0, 0.0, 0.0, 0.1, 0.0, 2.0, 0.0, -0.2, 0.0, 0.0, 2.0, 0.3, 0.0, 0.0, 0.0, 1.0,
        ],
    };
    let mut arrays: Vec<(String, NpyArray)> = Vec::new();
    for (i, c) in cams.iter().enumerate() {
        let mut w = idr::mat_array(&idr::world_mat(c));
        if i == 1 {
            // A 3x4 projection, as some exports write.
            w.shape = vec![3, 4];
            w.data.truncate(12);
        }
        arrays.push((format!("world_mat_{i}"), w));
        arrays.push((format!("scale_mat_{i}"), scale.clone()));
    }
    let stored = dir.join("stored.npz");
    write_npz(&stored, arrays.iter().map(|(k, a)| (k.as_str(), a))).unwrap();
    // np.savez_compressed deflates.
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    for (k, a) in &arrays {
        z.start_file(format!("{k}.npy"), opts).unwrap();
        std::io::Write::write_all(&mut z, &format_npy(a)).unwrap();
    }
    let deflated = z.finish().unwrap().into_inner();
    vec![
        Seed::new("cameras_sphere.npz", read(&stored)),
        Seed::new("cameras_sphere.npz", deflated),
    ]
}

#[test]
fn cameras_sphere_npz_never_panics_or_overallocates() {
    let dir = idr_folder();
    let target = Target {
        name: "cameras_sphere_npz",
        seeds: npz_seeds(dir.path()),
        tokens: NPY_TOKENS,
        default_cases: CI_CASES,
        // The zip reader's buffers are in the slack; members inflate to at most their size.
        alloc_per_byte: 16,
        alloc_slack: 1 << 20,
    };
    let npz = dir.path().join("cameras_sphere.npz");
    fuzz(&target, |_, bytes| {
        std::fs::write(&npz, bytes).unwrap();
        idr::source_scene(&npz, None).map(drop)
    });
}

// ---------------------------------------------------------------------------------------------
// cam_dict_norm.json and transforms.json

const JSON_TOKENS: &[&str] = &[
    "K",
    "W2C",
    "img_size",
    "frames",
    "file_path",
    "transform_matrix",
    "camera_angle_x",
    "camera_angle_y",
    "fl_x",
    "fl_y",
    "cx",
    "cy",
    "w",
    "h",
    "k1",
    "k2",
    "p1",
    "p2",
    "1.5707963267948966",
    "3.141592653589793",
    "6.283185307179586",
    "1e-300",
];

#[test]
fn cam_dict_never_panics_or_overallocates() {
    let cams = cameras();
    let keys = ["000.png", "001.png", "010.png"];
    let text = format_cam_dict(keys.iter().copied().zip(&cams)).unwrap();
    // Extra fields are ignored; keys come back in natural order.
    let extra = text.replacen("\"K\"", "\"note\": [1, {\"a\": null}], \"K\"", 1);
    let target = Target {
        name: "cam_dict",
        seeds: vec![
            Seed::new("cam_dict_norm.json", text),
            Seed::new("cam_dict_norm.json", extra),
        ],
        tokens: JSON_TOKENS,
        default_cases: CI_CASES,
        // serde's vectors of f64 (8 bytes for a 2-byte `1,`, doubled by Vec growth).
        alloc_per_byte: 32,
        alloc_slack: 1 << 16,
    };
    let file = Path::new("scan/cam_dict_norm.json");
    fuzz(&target, |_, bytes| match std::str::from_utf8(bytes) {
        Ok(text) => parse_cam_dict(text, file).map(drop),
        // read_cam_dict refuses invalid UTF-8 before parsing.
        Err(_) => Ok(()),
    });
}

fn transforms_seeds(dir: &Path) -> Vec<Seed> {
    let cams = cameras();
    std::fs::create_dir_all(dir.join("train")).unwrap();
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let rows = |c: &Camera| {
        let m = nerf::opencv_camera_to_opengl_c2w(c)
            .transpose()
            .to_cols_array_2d();
        serde_json::to_string(&m).unwrap()
    };
    let mut blender =
        String::from("{\n  \"camera_angle_x\": 0.6911112070083618,\n  \"frames\": [\n");
    let mut ngp = String::from(
        "{\"fl_x\": 30.5, \"fl_y\": 31.0, \"cx\": 16.0, \"cy\": 12.5, \"w\": 32, \"h\": 24,\n \
         \"k1\": 0.01, \"k2\": -0.001, \"p1\": 0.0001, \"p2\": 0.0, \"aabb_scale\": 4,\n \"frames\": [\n",
    );
    for (i, c) in cams.iter().enumerate() {
        image::RgbImage::new(c.width, c.height)
            .save(dir.join(format!("train/r_{i}.png")))
            .unwrap();
        image::RgbImage::new(32, 24)
            .save(dir.join(format!("images/{i:04}.jpg")))
            .unwrap();
        let sep = if i + 1 < cams.len() { "," } else { "" };
        blender.push_str(&format!(
            "    {{\"file_path\": \"./train/r_{i}\", \"rotation\": 0.012, \"transform_matrix\": {}}}{sep}\n",
            rows(c)
        ));
        let per_frame = if i == 1 { "\"fl_x\": 29.0, " } else { "" };
        ngp.push_str(&format!(
            "  {{{per_frame}\"file_path\": \"images/{i:04}.jpg\", \"transform_matrix\": {}}}{sep}\n",
            rows(c)
        ));
    }
    blender.push_str("  ]\n}\n");
    ngp.push_str("]}\n");
    vec![
        Seed::new("transforms.json", blender),
        Seed::new("transforms.json", ngp),
    ]
}

#[test]
fn transforms_json_never_panics_or_overallocates() {
    let dir = fuzz_common::scratch_dir();
    let target = Target {
        name: "transforms_json",
        seeds: transforms_seeds(dir.path()),
        tokens: JSON_TOKENS,
        default_cases: CI_CASES,
        // serde_json::Value trees: 32 bytes per value of at least 2 bytes, doubled by growth.
        alloc_per_byte: 64,
        alloc_slack: 1 << 16,
    };
    let json = dir.path().join("transforms.json");
    fuzz(&target, |_, bytes| {
        std::fs::write(&json, bytes).unwrap();
        nerf::source_scene(&json, None).map(drop)
    });
}

// ---------------------------------------------------------------------------------------------
// PLY and OBJ

const PLY_TOKENS: &[&str] = &[
    "ply",
    "format",
    "ascii",
    "binary_little_endian",
    "binary_big_endian",
    "1.0",
    "element",
    "property",
    "list",
    "vertex",
    "face",
    "edge",
    "vertex_indices",
    "vertex_index",
    "end_header",
    "comment",
    "obj_info",
    "char",
    "uchar",
    "short",
    "ushort",
    "int",
    "uint",
    "float",
    "double",
    "int8",
    "uint8",
    "int32",
    "uint32",
    "float32",
    "float64",
    "x",
    "y",
    "z",
    "nx",
    "red",
    "s",
    "t",
    "roughness",
    "diffuse_r",
];

fn ply_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let mut mesh = icosphere(1.0, 0);
    let n = mesh.positions.len();
    mesh.uvs = Some(
        (0..n)
            .map(|i| DVec2::new(i as f64 / n as f64, 0.5))
            .collect(),
    );
    mesh.materials = Some(vec![iron_core::brdf::Material::default(); n]);
    let path = dir.path().join("mesh.ply");
    write_ply(&path, &mesh).unwrap();
    let binary = read(&path);
    let ascii = "ply\nformat ascii 1.0\ncomment by hand\nelement vertex 4\nproperty float x\n\
                 property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
                 property uchar blue\nproperty float nx\nproperty float ny\nproperty float nz\n\
                 element face 2\nproperty list uchar int vertex_indices\nproperty uchar flags\n\
                 element edge 1\nproperty int vertex1\nproperty list uint8 float32 w\nend_header\n\
                 0 0 0 255 0 128 0 0 1\n1 0 0 0 10 0 0 0 1\n1 1 0 0 0 0 0 0 2\n0 1 0 9 9 9 0 0 1\n\
                 4 0 1 2 3 7\n3 0 2 1 0\n\n0 2 0.5 1.5\n";
    let mut be =
        b"ply\r\nformat binary_big_endian 1.0\r\nelement vertex 3\r\nproperty double x\r\n\
                   property double y\r\nproperty double z\r\nproperty ushort red\r\n\
                   element face 1\r\nproperty list uchar uint vertex_index\r\nend_header\r\n"
            .to_vec();
    for (i, p) in [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]
        .iter()
        .enumerate()
    {
        for v in p {
            be.extend(f64::to_be_bytes(*v));
        }
        be.extend((i as u16 * 30000).to_be_bytes());
    }
    be.push(3);
    for v in [0u32, 1, 2] {
        be.extend(v.to_be_bytes());
    }
    vec![
        Seed::new("mesh.ply", binary),
        Seed::new("mesh.ply", ascii),
        Seed::new("mesh.ply", be),
    ]
}

#[test]
fn ply_never_panics_or_overallocates() {
    let target = Target {
        name: "ply",
        seeds: ply_seeds(),
        tokens: PLY_TOKENS,
        default_cases: CI_CASES,
        // Reservations are bounded by what the body can hold: up to 56 bytes of material or 24
        // of position for an element of a few 1-byte values, doubled by growth.
        alloc_per_byte: 64,
        alloc_slack: 1 << 16,
    };
    let file = Path::new("scan/mesh.ply");
    fuzz(&target, |_, bytes| ply_from_bytes(bytes, file).map(drop));
}

const OBJ_TOKENS: &[&str] = &[
    "v",
    "vt",
    "vn",
    "vp",
    "f",
    "l",
    "p",
    "o",
    "g",
    "s",
    "off",
    "usemtl",
    "mtllib",
    "1/1/1",
    "1//1",
    "-1/-1/-1",
    "2/",
    "-4",
    "-2147483648",
    "0/0/0",
];

fn obj_seeds() -> Vec<Seed> {
    let dir = tempfile::tempdir().unwrap();
    let mut mesh = icosphere(1.0, 0);
    let n = mesh.positions.len();
    mesh.uvs = Some(
        (0..n)
            .map(|i| DVec2::new(i as f64 / n as f64, 0.25))
            .collect(),
    );
    let path = dir.path().join("mesh.obj");
    let options = ObjWriteOptions {
        mtllib: Some("mesh.mtl".into()),
        usemtl: Some("skin".into()),
    };
    write_obj(&path, &mesh, &options).unwrap();
    let written = read(&path);
    let hand = "# by hand\nmtllib none.mtl\no quad\nv 0 0 0\nv 1 0 0\nv 1 1 0 1.0\nv 0 1 0\n\
                vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\ng top\nusemtl a\ns 1\n\
                f 1/1/1 2/2/1 3/3/1 4/4/1\no tri\nv 0 0 1\nf -1 -4 -3\nf 5//1 1//1 2//1\n\
                l 1 2\np 3\nf 2/2 3/3 5/1\n";
    vec![Seed::new("mesh.obj", written), Seed::new("mesh.obj", hand)]
}

#[test]
fn obj_never_panics_or_overallocates() {
    let target = Target {
        name: "obj",
        seeds: obj_seeds(),
        tokens: OBJ_TOKENS,
        default_cases: CI_CASES,
        // tobj keeps a 104-byte face record for every `f` or `l` line, even an empty 2-byte
        // one (`l\n`), so its face list grows to 104 bytes per input byte (found by a long run:
        // 1025 `l` lines made a 212992-byte list, linear in the input, not an unchecked count).
        alloc_per_byte: 128,
        alloc_slack: 1 << 16,
    };
    let file = Path::new("scan/mesh.obj");
    fuzz(&target, |_, bytes| {
        obj_from_bytes(bytes, file, ObjVertices::Positions)?;
        obj_from_bytes(bytes, file, ObjVertices::Corners).map(drop)
    });
}

// ---------------------------------------------------------------------------------------------
// Regression tests: minimized inputs of the bugs found by the fuzz tests above.

/// `.npy` shapes whose element count overflows `usize` (found: `(9223372036854775807, 4)`).
/// Before: "attempt to multiply with overflow" (debug); in release the count wrapped, so that
/// `(2305843009213693953, 8)` passed the size check with 64 data bytes and the Fortran-order
/// transpose indexed out of bounds (a panic). Now: an error naming the array and the shape.
#[test]
fn npy_shape_whose_element_count_overflows_is_an_error() {
    for (fortran, shape) in [
        (false, "(9223372036854775807, 4)"),
        (true, "(2305843009213693953, 8)"),
        (false, "(4294967296, 4294967296)"),
    ] {
        let bytes = npy_with("<f8", fortran, shape, &[0u8; 64], 1);
        let e = format!("{:#}", parse_npy(&bytes, "world_mat_0.npy").unwrap_err());
        assert!(e.contains("world_mat_0.npy") && e.contains("shape"), "{e}");
    }
    // The largest shape the data holds still reads.
    let bytes = npy_with("<f8", true, "(2, 4)", &[0u8; 64], 1);
    assert_eq!(parse_npy(&bytes, "m.npy").unwrap().data.len(), 8);
}

/// OBJ face indices out of range: a relative index before the first vertex wrapped around
/// `usize` inside tobj (found: `f 1/-2147483648/1 …`). Before: "attempt to multiply with
/// overflow" in tobj (debug), tobj's bare "FaceTexCoordOutOfBounds" (release). Now: an error
/// naming the file, the line and the index.
#[test]
fn obj_face_index_out_of_range_is_an_error_naming_the_line() {
    let file = Path::new("scan/mesh.obj");
    let head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n";
    for face in [
        "f 1/-2147483648/1 2/1/1 3/1/1",
        "f 1//-9223372036854775808 2//1 3//1",
        "f 1 2 -4",
        "f 1/2 2/1 3/1",
        "f 0 1 2",
        "f 1 2 9223372036854775807",
    ] {
        let text = format!("{head}{face}\n");
        for mode in [ObjVertices::Positions, ObjVertices::Corners] {
            let e = format!(
                "{:#}",
                obj_from_bytes(text.as_bytes(), file, mode).unwrap_err()
            );
            assert!(
                e.contains("scan/mesh.obj") && e.contains("line 6"),
                "{face}: {e}"
            );
        }
    }
    // Relative indices and forward references in range still read.
    let ok = "v 0 0 0\nv 1 0 0\nf -2 -1 3\nv 0 1 0\nvt 0 0\nf 1/1 2/-1 3/1\n";
    let m = obj_from_bytes(ok.as_bytes(), file, ObjVertices::Positions).unwrap();
    assert_eq!(m.triangles.len(), 2);
}
