//! OBJ and PLY reading and writing, including malformed files.

use iron_core::brdf::Material;
use iron_core::geometry::*;
use iron_core::{DVec2, DVec3};
use std::path::{Path, PathBuf};

fn write(dir: &Path, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Panics with the first difference between two meshes (a full `assert_eq!` dump is unreadable).
fn assert_same(a: &TriMesh, b: &TriMesh) {
    fn first<T: PartialEq + std::fmt::Debug>(name: &str, x: &[T], y: &[T]) {
        assert_eq!(x.len(), y.len(), "{name}: lengths differ");
        if let Some(i) = (0..x.len()).find(|&i| x[i] != y[i]) {
            panic!("{name}[{i}]: {:?} != {:?}", x[i], y[i]);
        }
    }
    first("positions", &a.positions, &b.positions);
    first("triangles", &a.triangles, &b.triangles);
    assert_eq!(a.normals.is_some(), b.normals.is_some(), "normals presence");
    assert_eq!(a.uvs.is_some(), b.uvs.is_some(), "uvs presence");
    assert_eq!(
        a.materials.is_some(),
        b.materials.is_some(),
        "materials presence"
    );
    first(
        "normals",
        a.normals.as_deref().unwrap_or(&[]),
        b.normals.as_deref().unwrap_or(&[]),
    );
    first(
        "uvs",
        a.uvs.as_deref().unwrap_or(&[]),
        b.uvs.as_deref().unwrap_or(&[]),
    );
    first(
        "materials",
        a.materials.as_deref().unwrap_or(&[]),
        b.materials.as_deref().unwrap_or(&[]),
    );
}

/// Like [`assert_same`] after renumbering `b`'s vertices to match `a`'s by position (OBJ reading
/// numbers vertices in order of first use).
fn assert_same_up_to_vertex_order(a: &TriMesh, b: &TriMesh) {
    let key = |p: &DVec3| p.to_array().map(f64::to_bits);
    let index: std::collections::HashMap<_, usize> = a
        .positions
        .iter()
        .enumerate()
        .map(|(i, p)| (key(p), i))
        .collect();
    let perm: Vec<usize> = b.positions.iter().map(|p| index[&key(p)]).collect();
    let mut c = a.clone();
    fn permute<T: Copy>(v: &[T], perm: &[usize]) -> Vec<T> {
        perm.iter().map(|&i| v[i]).collect()
    }
    c.positions = permute(&a.positions, &perm);
    c.normals = a.normals.as_deref().map(|v| permute(v, &perm));
    c.uvs = a.uvs.as_deref().map(|v| permute(v, &perm));
    c.materials = a.materials.as_deref().map(|v| permute(v, &perm));
    let mut to_b = vec![0u32; a.positions.len()];
    for (new, &old) in perm.iter().enumerate() {
        to_b[old] = new as u32;
    }
    c.triangles = a
        .triangles
        .iter()
        .map(|t| t.map(|v| to_b[v as usize]))
        .collect();
    assert_same(&c, b);
}

fn textured_sphere() -> TriMesh {
    let mut m = icosphere(0.7, 2);
    m.uvs = Some(
        m.positions
            .iter()
            .map(|p| DVec2::new(p.x * 0.5 + 0.5, p.y * 0.25 + 0.5))
            .collect(),
    );
    m.materials = Some(
        m.positions
            .iter()
            .enumerate()
            .map(|(i, p)| Material {
                diffuse: [p.x.abs(), 0.25, 1.0 / 3.0],
                specular: [0.04 * i as f64, 0.5, 0.5],
                roughness: 0.1 + p.z.abs(),
            })
            .collect(),
    );
    m
}

#[test]
fn ply_round_trips_exactly_with_normals_uvs_and_materials() {
    let dir = tempfile::tempdir().unwrap();
    let m = textured_sphere();
    let path = dir.path().join("gt_mesh.ply");
    write_mesh(&path, &m).unwrap();
    let back = read_mesh(&path).unwrap();
    assert_same(&back, &m);
    // Without attributes.
    let plain = TriMesh::new(m.positions.clone(), m.triangles);
    write_ply(&path, &plain).unwrap();
    assert_same(&read_ply(&path).unwrap(), &plain);
}

#[test]
fn obj_round_trips_and_writes_material_lines() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = textured_sphere();
    m.materials = None; // OBJ has no per-vertex materials
    let path = dir.path().join("a.obj");
    let opts = ObjWriteOptions {
        mtllib: Some("a.mtl".into()),
        usemtl: Some("skin".into()),
    };
    write_obj(&path, &m, &opts).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("mtllib a.mtl\n") && text.contains("usemtl skin\n"));
    assert!(text.contains("f 1/1/1 "));
    assert_same_up_to_vertex_order(&m, &read_obj(&path).unwrap());
    assert_eq!(
        read_obj_with(&path, ObjVertices::Corners)
            .unwrap()
            .num_triangles(),
        m.num_triangles()
    );
    // Positions only.
    let plain = TriMesh::new(m.positions.clone(), m.triangles);
    write_mesh(&path, &plain).unwrap();
    assert_same_up_to_vertex_order(&plain, &read_mesh(&path).unwrap());
}

#[test]
fn obj_quads_objects_and_inconsistent_attributes() {
    let dir = tempfile::tempdir().unwrap();
    // Two objects sharing nothing, a quad and a triangle; vertex 1 has two different uvs.
    let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n\
                vn 0 0 1\no quad\nf 1/1/1 2/2/1 3/3/1 4/4/1\no tri\nf 1/1/1 2/5/1 5/4/1\n";
    let p = write(dir.path(), "q.obj", text);
    let m = read_obj(&p).unwrap();
    assert_eq!(m.num_triangles(), 3);
    assert_eq!(
        m.num_vertices(),
        5,
        "objects share vertices: one mesh, positions welded"
    );
    assert_eq!(triangle_components(&m).1, 1);
    assert!(m.normals.is_some(), "one normal everywhere is consistent");
    assert!(
        m.uvs.is_none(),
        "vertex 2 has two uvs: dropped in Positions mode"
    );
    let c = read_obj_with(&p, ObjVertices::Corners).unwrap();
    assert!(c.uvs.is_some() && c.normals.is_some());
    assert_eq!(c.num_triangles(), 3);
    // Geometry is the same either way.
    let area = |m: &TriMesh| m.surface_area();
    assert!((area(&m) - area(&c)).abs() < 1e-12);
}

#[test]
fn ply_ascii_binary_endianness_and_foreign_properties() {
    let dir = tempfile::tempdir().unwrap();
    // ASCII, float colours (linear), extra element and properties, vertex_index with uint.
    let ascii = "ply\nformat ascii 1.0\ncomment hi\nelement vertex 3\nproperty double x\nproperty double y\n\
                 property double z\nproperty float confidence\nproperty float red\nproperty float green\n\
                 property float blue\nelement face 1\nproperty list uchar uint vertex_index\n\
                 property uchar flags\nelement edge 1\nproperty int vertex1\nproperty int vertex2\nend_header\n\
                 0 0 0 0.5 0.25 0.5 1\n1 0 0 1 0 0 0\n0 1 0 1 0 0 0\n3 0 1 2 7\n0 1\n";
    let m = read_ply(&write(dir.path(), "a.ply", ascii)).unwrap();
    assert_eq!(m.triangles, vec![[0, 1, 2]]);
    let mat = m.materials.as_ref().unwrap();
    assert_eq!(mat[0].diffuse, [0.25, 0.5, 1.0]);
    assert_eq!(mat[0].specular, Material::default().specular);
    // The same mesh in both binary byte orders, with int indices and a ushort list count.
    for big in [false, true] {
        let fmt = if big {
            "binary_big_endian"
        } else {
            "binary_little_endian"
        };
        let mut b = format!(
            "ply\nformat {fmt} 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
             property uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n\
             property list ushort int vertex_indices\nend_header\n"
        )
        .into_bytes();
        let f32b = |v: f32| {
            if big {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        for (p, c) in [
            ([0.0f32, 0.0, 0.0], [255u8, 0, 51]),
            ([1.0, 0.0, 0.0], [0, 0, 0]),
            ([0.0, 1.0, 0.0], [0, 0, 0]),
        ] {
            for v in p {
                b.extend(f32b(v));
            }
            b.extend(c);
        }
        b.extend(if big {
            3u16.to_be_bytes()
        } else {
            3u16.to_le_bytes()
        });
        for i in [0i32, 1, 2] {
            b.extend(if big {
                i.to_be_bytes()
            } else {
                i.to_le_bytes()
            });
        }
        let m = read_ply(&write(dir.path(), "b.ply", &b)).unwrap();
        assert_eq!(m.positions[1], DVec3::X);
        assert_eq!(m.triangles, vec![[0, 1, 2]]);
        let d = m.materials.as_ref().unwrap()[0].diffuse;
        assert_eq!(d[0], 1.0);
        assert!(
            (d[2] - 0.2f64.powf(2.2)).abs() < 1e-12,
            "uchar colours are linearized with gamma 2.2"
        );
    }
}

#[test]
fn malformed_files_give_errors_naming_file_and_problem() {
    let dir = tempfile::tempdir().unwrap();
    let head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                element face 1\nproperty list uchar int vertex_indices\nend_header\n";
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("not_ply.ply", b"hello\n".to_vec(), "not a PLY file"),
        ("no_end.ply", b"ply\nformat ascii 1.0\nelement vertex 1\n".to_vec(), "end_header"),
        ("bad_format.ply", b"ply\nformat xml 1.0\nend_header\n".to_vec(), "unknown format"),
        ("bad_type.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n".to_vec(), "line 4"),
        ("short_line.ply", format!("{head}0 0 0\n1 0\n0 1 0\n3 0 1 2\n").into_bytes(), "line 11"),
        ("nan_token.ply", format!("{head}0 0 0\n1 0 zz\n0 1 0\n3 0 1 2\n").into_bytes(), "`zz` is not a number"),
        ("index_range.ply", format!("{head}0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n").into_bytes(), "vertex 7"),
        ("neg_index.ply", format!("{head}0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n").into_bytes(), "invalid vertex index"),
        ("two_gon.ply", format!("{head}0 0 0\n1 0 0\n0 1 0\n2 0 1\n").into_bytes(), "at least 3"),
        ("truncated.ply", format!("{head}0 0 0\n1 0 0\n").into_bytes(), "end of file"),
        (
            "no_xyz.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n".to_vec(),
            "x, y, z",
        ),
        (
            "huge_binary.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0".to_vec(),
            "truncated",
        ),
        ("binary_cut.ply", {
            let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty double x\nproperty double y\nproperty double z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
            b.extend([0u8; 24]);
            b.push(200); // a 200-gon with no indices
            b
        }, "end of file"),
        (
            "huge_ascii.ply",
            b"ply\nformat ascii 1.0\nelement vertex 999999999999\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n".to_vec(),
            "end of file",
        ),
        (
            "bad_count.ply",
            b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n".to_vec(),
            "bad element count",
        ),
        ("garbage.obj", b"v 0 0 0\nv 1 0 zz\nf 1 2 3\n".to_vec(), "invalid OBJ"),
        ("range.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n".to_vec(), "invalid OBJ"),
    ];
    for (name, bytes, expected) in cases {
        let p = write(dir.path(), name, bytes);
        let err = read_mesh(&p)
            .map(|m| format!("{} triangles", m.num_triangles()))
            .unwrap_err();
        let msg = format!("{err:#}");
        assert!(
            msg.contains(name),
            "{name}: message does not name the file: {msg}"
        );
        assert!(
            msg.contains(expected),
            "{name}: expected `{expected}` in: {msg}"
        );
    }
    let missing = read_mesh(&dir.path().join("missing.ply")).unwrap_err();
    assert!(format!("{missing:#}").contains("missing.ply"));
    assert!(
        format!("{:#}", read_mesh(Path::new("x.stl")).unwrap_err()).contains("unknown mesh format")
    );
}
