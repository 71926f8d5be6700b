//! Wavefront OBJ reading (through `tobj`) and writing.
//!
//! Reading triangulates polygons (fans) and ignores materials (`mtllib` files are not opened).
//! Objects and groups (`o`, `g`) and `usemtl` are ignored too, so the whole file is one mesh and
//! a vertex shared by two groups stays one vertex (tobj would otherwise split the file into
//! models with their own vertex numbering, breaking watertightness). Vertices are numbered in
//! the order faces first use them (tobj's numbering), and vertices no face uses are dropped.
//! OBJ indexes positions, texture coordinates and normals separately; [`ObjVertices`] chooses how
//! they become per-vertex attributes.

use super::TriMesh;
use anyhow::{Context, Result, anyhow};
use glam::{DVec2, DVec3};
use std::fmt::Write as _;
use std::path::Path;

/// How OBJ corners (`v/vt/vn` triples) become mesh vertices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ObjVertices {
    /// One vertex per `v` line, so the topology is that of the positions (what geometry needs:
    /// watertightness, components, Chamfer). Normals and uvs are kept only where they are
    /// consistent: if some position is used with two different normals (or uvs), that attribute
    /// is dropped for the whole mesh.
    #[default]
    Positions,
    /// One vertex per distinct `v/vt/vn` triple, so every attribute is kept, at the price of
    /// duplicated positions along seams (what texturing needs).
    Corners,
}

/// Options of [`write_obj`].
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ObjWriteOptions {
    /// Written as `mtllib NAME` (a path relative to the OBJ file).
    pub mtllib: Option<String>,
    /// Written as `usemtl NAME` before the faces.
    pub usemtl: Option<String>,
}

/// Reads an OBJ file with [`ObjVertices::Positions`].
pub fn read_obj(path: &Path) -> Result<TriMesh> {
    read_obj_with(path, ObjVertices::Positions)
}

/// Reads an OBJ file, choosing how corners become vertices. Errors name the file.
pub fn read_obj_with(path: &Path, vertices: ObjVertices) -> Result<TriMesh> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    obj_from_bytes(&bytes, path, vertices)
}

/// Parses the bytes of an OBJ file (what [`read_obj_with`] does after reading it); `file` names
/// it in errors.
pub fn obj_from_bytes(bytes: &[u8], file: &Path, vertices: ObjVertices) -> Result<TriMesh> {
    parse_obj(bytes, vertices).with_context(|| format!("invalid OBJ file {}", file.display()))
}

fn parse_obj(bytes: &[u8], vertices: ObjVertices) -> Result<TriMesh> {
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: vertices == ObjVertices::Corners,
        ignore_points: true,
        ignore_lines: true,
    };
    // One model for the whole file: drop the lines that would start a new tobj model.
    let text = std::str::from_utf8(bytes).map_err(|e| anyhow!("not UTF-8 text ({e})"))?;
    // Numbers of `v`, `vt` and `vn` lines: in the whole file and so far.
    let kind = |l: &str| match l.split_whitespace().next() {
        Some("v") => Some(0),
        Some("vt") => Some(1),
        Some("vn") => Some(2),
        _ => None,
    };
    let mut total = [0usize; 3];
    for k in text.lines().filter_map(kind) {
        total[k] += 1;
    }
    let mut so_far = [0usize; 3];
    let mut filtered = String::with_capacity(text.len() + 1);
    for (i, l) in text.lines().enumerate() {
        let mut words = l.split_whitespace();
        match words.next() {
            Some("o" | "g" | "usemtl" | "mtllib") => {}
            Some("f") => {
                check_face(words, total, so_far).map_err(|e| anyhow!("line {}: {e}", i + 1))?;
                filtered.push_str(l);
            }
            _ => {
                if let Some(k) = kind(l) {
                    so_far[k] += 1;
                }
                filtered.push_str(l);
            }
        }
        filtered.push('\n');
    }
    let mut reader = std::io::BufReader::new(filtered.as_bytes());
    let (models, _materials) = tobj::load_obj_buf(&mut reader, &options, |_| {
        Err(tobj::LoadError::GenericFailure)
    })
    .map_err(|e| anyhow!("{e}"))?;
    let mut mesh = TriMesh::default();
    let mut normals: Option<Vec<DVec3>> = Some(Vec::new());
    let mut uvs: Option<Vec<DVec2>> = Some(Vec::new());
    for model in &models {
        let m = &model.mesh;
        let base = mesh.positions.len();
        let n = m.positions.len() / 3;
        mesh.positions.extend(
            m.positions
                .chunks_exact(3)
                .map(|p| DVec3::new(p[0], p[1], p[2])),
        );
        if m.indices.len() % 3 != 0 {
            return Err(anyhow!("object `{}` did not triangulate", model.name));
        }
        let offset = |i: u32| -> Result<u32> {
            if (i as usize) < n {
                u32::try_from(base + i as usize).map_err(|_| anyhow!("too many vertices"))
            } else {
                Err(anyhow!(
                    "object `{}` refers to vertex {i} of {n}",
                    model.name
                ))
            }
        };
        for t in m.indices.chunks_exact(3) {
            mesh.triangles
                .push([offset(t[0])?, offset(t[1])?, offset(t[2])?]);
        }
        let nv: Vec<DVec3> = m
            .normals
            .chunks_exact(3)
            .map(|v| DVec3::new(v[0], v[1], v[2]))
            .collect();
        let tv: Vec<DVec2> = m
            .texcoords
            .chunks_exact(2)
            .map(|v| DVec2::new(v[0], v[1]))
            .collect();
        match vertices {
            ObjVertices::Corners => {
                // Attributes come aligned with the positions (or absent).
                normals = normals.filter(|_| nv.len() == n).map(|mut a| {
                    a.extend(&nv);
                    a
                });
                uvs = uvs.filter(|_| tv.len() == n).map(|mut a| {
                    a.extend(&tv);
                    a
                });
            }
            ObjVertices::Positions => {
                normals =
                    normals.and_then(|a| per_position(a, n, &m.indices, &m.normal_indices, &nv));
                uvs = uvs.and_then(|a| per_position(a, n, &m.indices, &m.texcoord_indices, &tv));
            }
        }
    }
    mesh.normals = normals.map(|a| a.into_iter().map(super::ply::fix_length).collect());
    mesh.uvs = uvs;
    if mesh.positions.is_empty() {
        mesh.normals = None;
        mesh.uvs = None;
    }
    mesh.validate()?;
    Ok(mesh)
}

/// Checks the `v/vt/vn` corners of a face line: an index `i >= 1` must be at most the number of
/// positions, texture coordinates or normals in the file (`total`), a negative one counts back
/// from the last defined before the face (`so_far`); 0 is invalid. tobj would wrap an
/// out-of-range index around `usize` (an arithmetic overflow).
fn check_face<'a>(
    corners: impl Iterator<Item = &'a str>,
    total: [usize; 3],
    so_far: [usize; 3],
) -> Result<()> {
    const KINDS: [&str; 3] = ["position", "texture coordinate", "normal"];
    for corner in corners {
        for (k, idx) in corner.split('/').enumerate() {
            if idx.is_empty() {
                continue;
            }
            if k >= 3 {
                return Err(anyhow!(
                    "face corner `{corner}` has more than three indices"
                ));
            }
            let v: i64 = idx
                .parse()
                .map_err(|_| anyhow!("face corner `{corner}`: `{idx}` is not an integer"))?;
            let (count, when) = if v < 0 {
                (so_far[k], "before the face")
            } else {
                (total[k], "in the file")
            };
            let in_range = usize::try_from(v.unsigned_abs()).is_ok_and(|a| v != 0 && a <= count);
            if !in_range {
                return Err(anyhow!(
                    "face corner `{corner}` refers to {} {v}, but {count} are defined {when} \
                     (indices start at 1, negative ones count back from the last)",
                    KINDS[k]
                ));
            }
        }
    }
    Ok(())
}

/// Appends to `acc` one attribute per position of a model, if every corner that uses a position
/// has the same attribute value; `None` otherwise (or if the attribute is missing anywhere).
fn per_position<T: Copy + PartialEq>(
    mut acc: Vec<T>,
    n: usize,
    indices: &[u32],
    attr_indices: &[u32],
    values: &[T],
) -> Option<Vec<T>> {
    if attr_indices.len() != indices.len() || (n > 0 && values.is_empty()) {
        return None;
    }
    let mut per: Vec<Option<T>> = vec![None; n];
    for (&v, &a) in indices.iter().zip(attr_indices) {
        let value = *values.get(a as usize)?;
        let slot = per.get_mut(v as usize)?;
        match slot {
            None => *slot = Some(value),
            Some(old) if *old == value => {}
            Some(_) => return None,
        }
    }
    // A position no face uses has no attribute: give it a neutral one rather than dropping all.
    let fallback = *values.first()?;
    acc.extend(per.into_iter().map(|v| v.unwrap_or(fallback)));
    Some(acc)
}

/// Writes `mesh` as OBJ: `v`, then `vt` and `vn` when present (one per vertex, same index as the
/// position), then `f` lines in the matching `v`, `v/vt`, `v//vn` or `v/vt/vn` form. Numbers are
/// written in Rust's shortest round-trip notation, so reading back gives the same values.
/// Materials (per-vertex) are not written: OBJ has no place for them.
pub fn write_obj(path: &Path, mesh: &TriMesh, options: &ObjWriteOptions) -> Result<()> {
    let text = encode_obj(mesh, options)?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

fn encode_obj(mesh: &TriMesh, options: &ObjWriteOptions) -> Result<String> {
    mesh.validate().context("cannot write an invalid mesh")?;
    let mut s = String::with_capacity(40 * mesh.positions.len() + 30 * mesh.triangles.len() + 64);
    s.push_str("# written by iron\n");
    if let Some(lib) = &options.mtllib {
        writeln!(s, "mtllib {lib}")?;
    }
    for p in &mesh.positions {
        writeln!(s, "v {} {} {}", p.x, p.y, p.z)?;
    }
    for t in mesh.uvs.iter().flatten() {
        writeln!(s, "vt {} {}", t.x, t.y)?;
    }
    for n in mesh.normals.iter().flatten() {
        writeln!(s, "vn {} {} {}", n.x, n.y, n.z)?;
    }
    if let Some(mtl) = &options.usemtl {
        writeln!(s, "usemtl {mtl}")?;
    }
    let (has_uv, has_n) = (mesh.uvs.is_some(), mesh.normals.is_some());
    for tri in &mesh.triangles {
        s.push('f');
        for &v in tri {
            let i = v + 1;
            match (has_uv, has_n) {
                (false, false) => write!(s, " {i}")?,
                (true, false) => write!(s, " {i}/{i}")?,
                (false, true) => write!(s, " {i}//{i}")?,
                (true, true) => write!(s, " {i}/{i}/{i}")?,
            }
        }
        s.push('\n');
    }
    Ok(s)
}
