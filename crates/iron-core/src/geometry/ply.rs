//! PLY (Stanford polygon format) reading and writing.
//!
//! # Reading
//! Formats `ascii`, `binary_little_endian` and `binary_big_endian`, any scalar type (`char`,
//! `uchar`, `short`, `ushort`, `int`, `uint`, `float`, `double` and the `int8`...`float64`
//! spellings). Recognised vertex properties (all optional except `x y z`):
//! - `nx ny nz`: normals (normalized on reading unless already of unit length or zero);
//! - `s t`, `u v`, `texture_u texture_v` or `texture_s texture_t`: texture coordinates;
//! - `red green blue` (or `r g b`): vertex colours, used as **diffuse albedo**. Integer colours
//!   are display-encoded: `uchar` is divided by 255 (`ushort` by 65535, other integer types by
//!   255) and then **linearized with gamma 2.2** (`c^2.2`); `float`/`double` colours are taken as
//!   linear values already;
//! - iron's own per-vertex material, linear, any scalar type: `diffuse_r diffuse_g diffuse_b
//!   specular_r specular_g specular_b roughness` (GGX alpha). These take precedence over colours;
//!   missing components take [`Material::default`] values.
//!
//! Faces: element `face` with a list property `vertex_indices` (or `vertex_index`) of any
//! integer types; polygons are fan-triangulated (`[0, k, k + 1]`). Other elements and properties
//! are skipped. Every problem is an error naming the element, and the line for ASCII files;
//! nothing panics on malformed input.
//!
//! # Writing
//! Always `binary_little_endian`: `double x y z`, then when present `double nx ny nz`, `double
//! s t`, and for materials `uchar red green blue` (the diffuse albedo encoded with gamma 1/2.2,
//! for viewers) plus the exact `double` material properties above, so iron's files (e.g.
//! `gt_mesh.ply`) round-trip bit for bit. Faces as `list uchar uint vertex_indices`.

use super::TriMesh;
use crate::brdf::Material;
use anyhow::{Context, Result, anyhow, bail};
use glam::{DVec2, DVec3};
use std::io::Write;
use std::path::Path;

/// Reads a PLY mesh (see the module docs for what is understood). Errors name the file.
pub fn read_ply(path: &Path) -> Result<TriMesh> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    ply_from_bytes(&bytes, path)
}

/// Parses the bytes of a PLY file (what [`read_ply`] does after reading it); `file` names it in
/// errors.
pub fn ply_from_bytes(bytes: &[u8], file: &Path) -> Result<TriMesh> {
    parse_ply(bytes).with_context(|| format!("invalid PLY file {}", file.display()))
}

/// Writes `mesh` as binary little-endian PLY (see the module docs).
pub fn write_ply(path: &Path, mesh: &TriMesh) -> Result<()> {
    let bytes = encode_ply(mesh)?;
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Self::F32 | Self::F64)
    }
}

#[derive(Clone, Debug)]
enum Property {
    Scalar {
        name: String,
        ty: Scalar,
    },
    List {
        name: String,
        count: Scalar,
        item: Scalar,
    },
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    /// Byte offset of the body.
    body: usize,
    /// Number of header lines (the body's first line is `lines + 1`).
    lines: usize,
}

fn parse_header(bytes: &[u8]) -> Result<Header> {
    if !(bytes.starts_with(b"ply\n") || bytes.starts_with(b"ply\r\n")) {
        bail!("not a PLY file (the first line is not `ply`)");
    }
    let mut pos = 0;
    let mut line_no = 0;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let Some(len) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            bail!("header has no end_header line");
        };
        let raw = &bytes[pos..pos + len];
        pos += len + 1;
        line_no += 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| anyhow!("line {line_no}: header is not ASCII text"))?
            .trim();
        let words: Vec<&str> = line.split_whitespace().collect();
        let at = |what: &str| anyhow!("line {line_no}: {what}: `{line}`");
        if line_no == 1 {
            if line != "ply" {
                bail!("not a PLY file (the first line is not `ply`)");
            }
            continue;
        }
        match words.first().copied() {
            None | Some("comment" | "obj_info") => {}
            Some("format") => {
                format = Some(match words.get(1).copied() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::BinaryLe,
                    Some("binary_big_endian") => Format::BinaryBe,
                    _ => return Err(at("unknown format")),
                });
            }
            Some("element") => {
                let [_, name, count] = words[..] else {
                    return Err(at("expected `element NAME COUNT`"));
                };
                let count = count.parse().map_err(|_| at("bad element count"))?;
                elements.push(Element {
                    name: name.to_owned(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element"))?;
                let prop = match words[..] {
                    [_, "list", count, item, name] => Property::List {
                        name: name.to_owned(),
                        count: Scalar::parse(count).ok_or_else(|| at("unknown list count type"))?,
                        item: Scalar::parse(item).ok_or_else(|| at("unknown list item type"))?,
                    },
                    [_, ty, name] => Property::Scalar {
                        name: name.to_owned(),
                        ty: Scalar::parse(ty).ok_or_else(|| at("unknown property type"))?,
                    },
                    _ => {
                        return Err(at(
                            "expected `property TYPE NAME` or `property list T T NAME`",
                        ));
                    }
                };
                element.props.push(prop);
            }
            Some("end_header") => break,
            Some(_) => return Err(at("unknown header line")),
        }
    }
    let format = format.ok_or_else(|| anyhow!("header has no format line"))?;
    Ok(Header {
        format,
        elements,
        body: pos,
        lines: line_no,
    })
}

/// Where element values come from: ASCII lines (one element per line) or binary bytes.
enum Source<'a> {
    Ascii {
        lines: std::str::Lines<'a>,
        line_no: usize,
        tokens: Vec<&'a str>,
        next: usize,
    },
    Binary {
        data: &'a [u8],
        pos: usize,
        big_endian: bool,
    },
}

impl<'a> Source<'a> {
    /// Starts an element instance (ASCII: moves to the next non-empty line).
    fn begin(&mut self) -> Result<()> {
        if let Source::Ascii {
            lines,
            line_no,
            tokens,
            next,
        } = self
        {
            loop {
                let line = lines
                    .next()
                    .ok_or_else(|| anyhow!("unexpected end of file"))?;
                *line_no += 1;
                tokens.clear();
                tokens.extend(line.split_whitespace());
                *next = 0;
                if !tokens.is_empty() {
                    break;
                }
            }
        }
        Ok(())
    }

    /// Ends an element instance (ASCII: no values may be left on the line).
    fn end(&mut self) -> Result<()> {
        if let Source::Ascii { tokens, next, .. } = self
            && *next != tokens.len()
        {
            bail!(
                "{} values left over at the end of the line",
                tokens.len() - *next
            );
        }
        Ok(())
    }

    fn read(&mut self, ty: Scalar) -> Result<f64> {
        match self {
            Source::Ascii { tokens, next, .. } => {
                let tok = tokens
                    .get(*next)
                    .ok_or_else(|| anyhow!("too few values on the line"))?;
                *next += 1;
                let v: f64 = tok
                    .parse()
                    .map_err(|_| anyhow!("`{tok}` is not a number"))?;
                if !ty.is_float() && v.fract() != 0.0 {
                    bail!("`{tok}` is not an integer");
                }
                Ok(v)
            }
            Source::Binary {
                data,
                pos,
                big_endian,
            } => {
                let n = ty.size();
                let b = data
                    .get(*pos..*pos + n)
                    .ok_or_else(|| anyhow!("unexpected end of file"))?;
                *pos += n;
                let mut a = [0u8; 8];
                a[..n].copy_from_slice(b);
                if *big_endian {
                    a[..n].reverse();
                }
                Ok(match ty {
                    Scalar::I8 => a[0] as i8 as f64,
                    Scalar::U8 => a[0] as f64,
                    Scalar::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
                    Scalar::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
                    Scalar::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    Scalar::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    Scalar::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
                    Scalar::F64 => f64::from_le_bytes(a),
                })
            }
        }
    }

    fn read_count(&mut self, ty: Scalar) -> Result<usize> {
        let v = self.read(ty)?;
        if !(v >= 0.0 && v.fract() == 0.0 && v < 1e9) {
            bail!("invalid list length {v}");
        }
        Ok(v as usize)
    }

    /// Where the reader is, for error messages.
    fn location(&self) -> String {
        match self {
            Source::Ascii { line_no, .. } => format!("line {line_no}: "),
            Source::Binary { pos, .. } => format!("byte {pos}: "),
        }
    }
}

/// Column indices of the vertex properties iron understands.
#[derive(Default)]
struct VertexLayout {
    pos: [Option<usize>; 3],
    normal: [Option<usize>; 3],
    uv: [Option<usize>; 2],
    color: [Option<(usize, Scalar)>; 3],
    diffuse: [Option<usize>; 3],
    specular: [Option<usize>; 3],
    roughness: Option<usize>,
}

impl VertexLayout {
    fn new(props: &[Property]) -> Self {
        let find = |names: &[&str]| {
            names.iter().find_map(|n| {
                props
                    .iter()
                    .position(|p| matches!(p, Property::Scalar { name, .. } if name == n))
            })
        };
        let find_typed = |names: &[&str]| {
            find(names).and_then(|i| match &props[i] {
                Property::Scalar { ty, .. } => Some((i, *ty)),
                Property::List { .. } => None,
            })
        };
        let uv_pairs = [
            ["s", "t"],
            ["u", "v"],
            ["texture_u", "texture_v"],
            ["texture_s", "texture_t"],
        ];
        let uv = uv_pairs
            .iter()
            .map(|[a, b]| [find(&[a]), find(&[b])])
            .find(|[a, b]| a.is_some() && b.is_some())
            .unwrap_or([None, None]);
        Self {
            pos: [find(&["x"]), find(&["y"]), find(&["z"])],
            normal: [find(&["nx"]), find(&["ny"]), find(&["nz"])],
            uv,
            color: [
                find_typed(&["red", "r"]),
                find_typed(&["green", "g"]),
                find_typed(&["blue", "b"]),
            ],
            diffuse: [
                find(&["diffuse_r"]),
                find(&["diffuse_g"]),
                find(&["diffuse_b"]),
            ],
            specular: [
                find(&["specular_r"]),
                find(&["specular_g"]),
                find(&["specular_b"]),
            ],
            roughness: find(&["roughness"]),
        }
    }

    fn has_normals(&self) -> bool {
        self.normal.iter().all(Option::is_some)
    }

    fn has_materials(&self) -> bool {
        self.color.iter().any(Option::is_some)
            || self.diffuse.iter().any(Option::is_some)
            || self.specular.iter().any(Option::is_some)
            || self.roughness.is_some()
    }
}

/// Normalizes a normal read from a file when it is clearly not of unit length (and not zero);
/// unit normals are kept bit for bit so files round-trip exactly.
pub(crate) fn fix_length(n: DVec3) -> DVec3 {
    if (n.length_squared() - 1.0).abs() > 1e-9 {
        n.try_normalize().unwrap_or(n)
    } else {
        n
    }
}

/// Display-encoded integer colour to linear albedo (see the module docs).
fn linear_from_encoded(v: f64, ty: Scalar) -> f64 {
    if ty.is_float() {
        return v;
    }
    let max = if ty == Scalar::U16 { 65535.0 } else { 255.0 };
    (v / max).clamp(0.0, 1.0).powf(2.2)
}

fn parse_ply(bytes: &[u8]) -> Result<TriMesh> {
    let header = parse_header(bytes)?;
    let body = &bytes[header.body..];
    let mut src = match header.format {
        Format::Ascii => Source::Ascii {
            lines: std::str::from_utf8(body)
                .map_err(|_| anyhow!("ASCII body is not text"))?
                .lines(),
            line_no: header.lines,
            tokens: Vec::new(),
            next: 0,
        },
        Format::BinaryLe | Format::BinaryBe => Source::Binary {
            data: body,
            pos: 0,
            big_endian: header.format == Format::BinaryBe,
        },
    };
    let mut mesh = TriMesh::default();
    let mut saw_vertex = false;
    for element in &header.elements {
        // Never trust a count for allocation: bound the reservation by what the file can hold.
        // An element takes at least the sizes of its scalars and list counts (binary), or two
        // characters per property (ASCII: a digit and a separator).
        let min_size: usize = element
            .props
            .iter()
            .map(|p| match (header.format, p) {
                (Format::Ascii, _) => 2,
                (_, Property::Scalar { ty, .. }) => ty.size(),
                (_, Property::List { count, .. }) => count.size(),
            })
            .sum::<usize>()
            .max(1);
        if header.format != Format::Ascii && element.count.saturating_mul(min_size) > body.len() {
            bail!(
                "file truncated: {} {} elements need at least {} bytes, the body has {}",
                element.count,
                element.name,
                element.count.saturating_mul(min_size),
                body.len()
            );
        }
        let reserve = element.count.min(body.len() / min_size);
        match element.name.as_str() {
            "vertex" if !saw_vertex => {
                saw_vertex = true;
                read_vertices(&mut src, element, reserve, &mut mesh)?;
            }
            "face" => read_faces(&mut src, element, reserve, &mut mesh.triangles)?,
            _ => {
                for i in 0..element.count {
                    skip_element(&mut src, element)
                        .map_err(|e| anyhow!("{}{} {i}: {e}", src.location(), element.name))?;
                }
            }
        }
    }
    if !saw_vertex {
        bail!("no vertex element");
    }
    let n = mesh.positions.len();
    for (f, tri) in mesh.triangles.iter().enumerate() {
        if let Some(v) = tri.iter().find(|&&v| v as usize >= n) {
            bail!(
                "a triangle of face element (triangle {f}) refers to vertex {v}, but there are {n} vertices"
            );
        }
    }
    mesh.validate()?;
    Ok(mesh)
}

fn skip_element(src: &mut Source, element: &Element) -> Result<()> {
    src.begin()?;
    for p in &element.props {
        match p {
            Property::Scalar { ty, .. } => {
                src.read(*ty)?;
            }
            Property::List { count, item, .. } => {
                for _ in 0..src.read_count(*count)? {
                    src.read(*item)?;
                }
            }
        }
    }
    src.end()
}

fn read_vertices(
    src: &mut Source,
    element: &Element,
    reserve: usize,
    mesh: &mut TriMesh,
) -> Result<()> {
    let layout = VertexLayout::new(&element.props);
    let [Some(ix), Some(iy), Some(iz)] = layout.pos else {
        bail!("the vertex element lacks one of the properties x, y, z");
    };
    let mut normals = layout.has_normals().then(|| Vec::with_capacity(reserve));
    let mut uvs = layout.uv[0].is_some().then(|| Vec::with_capacity(reserve));
    let mut materials = layout.has_materials().then(|| Vec::with_capacity(reserve));
    mesh.positions.reserve(reserve);
    let mut row = vec![0.0; element.props.len()];
    for i in 0..element.count {
        let read_row = |src: &mut Source, row: &mut [f64]| -> Result<()> {
            src.begin()?;
            for (p, slot) in element.props.iter().zip(row.iter_mut()) {
                match p {
                    Property::Scalar { ty, .. } => *slot = src.read(*ty)?,
                    Property::List { count, item, .. } => {
                        for _ in 0..src.read_count(*count)? {
                            src.read(*item)?;
                        }
                    }
                }
            }
            src.end()
        };
        read_row(src, &mut row).map_err(|e| anyhow!("{}vertex {i}: {e}", src.location()))?;
        mesh.positions.push(DVec3::new(row[ix], row[iy], row[iz]));
        if let Some(normals) = &mut normals {
            let n = DVec3::from_array(layout.normal.map(|k| row[k.unwrap_or(0)]));
            normals.push(fix_length(n));
        }
        if let Some(uvs) = &mut uvs {
            uvs.push(DVec2::new(
                row[layout.uv[0].unwrap_or(0)],
                row[layout.uv[1].unwrap_or(0)],
            ));
        }
        if let Some(materials) = &mut materials {
            let mut m = Material::default();
            for c in 0..3 {
                if let Some(k) = layout.diffuse[c] {
                    m.diffuse[c] = row[k];
                } else if let Some((k, ty)) = layout.color[c] {
                    m.diffuse[c] = linear_from_encoded(row[k], ty);
                }
                if let Some(k) = layout.specular[c] {
                    m.specular[c] = row[k];
                }
            }
            if let Some(k) = layout.roughness {
                m.roughness = row[k];
            }
            materials.push(m);
        }
    }
    mesh.normals = normals;
    mesh.uvs = uvs;
    mesh.materials = materials;
    Ok(())
}

fn read_faces(
    src: &mut Source,
    element: &Element,
    reserve: usize,
    triangles: &mut Vec<[u32; 3]>,
) -> Result<()> {
    let list = element
        .props
        .iter()
        .position(|p| matches!(p, Property::List { name, .. } if name == "vertex_indices" || name == "vertex_index"))
        .ok_or_else(|| anyhow!("the face element has no list property vertex_indices or vertex_index"))?;
    triangles.reserve(reserve);
    let mut poly: Vec<u32> = Vec::new();
    for f in 0..element.count {
        let mut read_face = |src: &mut Source| -> Result<()> {
            src.begin()?;
            poly.clear();
            for (k, p) in element.props.iter().enumerate() {
                match p {
                    Property::Scalar { ty, .. } => {
                        src.read(*ty)?;
                    }
                    Property::List { count, item, .. } => {
                        let n = src.read_count(*count)?;
                        for _ in 0..n {
                            let v = src.read(*item)?;
                            if k == list {
                                if item.is_float() || !(v >= 0.0 && v <= u32::MAX as f64) {
                                    bail!("invalid vertex index {v}");
                                }
                                poly.push(v as u32);
                            }
                        }
                    }
                }
            }
            src.end()?;
            if poly.len() < 3 {
                bail!(
                    "a face needs at least 3 vertices, this one has {}",
                    poly.len()
                );
            }
            Ok(())
        };
        read_face(src).map_err(|e| anyhow!("{}face {f}: {e}", src.location()))?;
        for k in 1..poly.len() - 1 {
            triangles.push([poly[0], poly[k], poly[k + 1]]);
        }
    }
    Ok(())
}

fn encode_ply(mesh: &TriMesh) -> Result<Vec<u8>> {
    mesh.validate().context("cannot write an invalid mesh")?;
    let n = mesh.positions.len();
    let mut out = Vec::with_capacity(64 * n + 13 * mesh.triangles.len() + 512);
    writeln!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment written by iron"
    )?;
    writeln!(out, "element vertex {n}")?;
    for p in ["x", "y", "z"] {
        writeln!(out, "property double {p}")?;
    }
    if mesh.normals.is_some() {
        for p in ["nx", "ny", "nz"] {
            writeln!(out, "property double {p}")?;
        }
    }
    if mesh.uvs.is_some() {
        writeln!(out, "property double s\nproperty double t")?;
    }
    if mesh.materials.is_some() {
        for p in ["red", "green", "blue"] {
            writeln!(out, "property uchar {p}")?;
        }
        for p in [
            "diffuse_r",
            "diffuse_g",
            "diffuse_b",
            "specular_r",
            "specular_g",
            "specular_b",
            "roughness",
        ] {
            writeln!(out, "property double {p}")?;
        }
    }
    writeln!(out, "element face {}", mesh.triangles.len())?;
    writeln!(out, "property list uchar uint vertex_indices\nend_header")?;
    let put = |out: &mut Vec<u8>, v: f64| out.extend_from_slice(&v.to_le_bytes());
    for i in 0..n {
        for v in mesh.positions[i].to_array() {
            put(&mut out, v);
        }
        if let Some(normals) = &mesh.normals {
            for v in normals[i].to_array() {
                put(&mut out, v);
            }
        }
        if let Some(uvs) = &mesh.uvs {
            put(&mut out, uvs[i].x);
            put(&mut out, uvs[i].y);
        }
        if let Some(materials) = &mesh.materials {
            let m = &materials[i];
            for c in m.diffuse {
                out.push((c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8);
            }
            for v in m.diffuse.into_iter().chain(m.specular).chain([m.roughness]) {
                put(&mut out, v);
            }
        }
    }
    for tri in &mesh.triangles {
        out.push(3);
        for v in tri {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ascii_with_uchar_colours_and_quads() {
        let text = "ply\nformat ascii 1.0\ncomment x\nelement vertex 4\nproperty float x\nproperty float y\n\
                    property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
                    element face 1\nproperty list uchar int vertex_indices\nend_header\n\
                    0 0 0 255 0 128\n1 0 0 0 0 0\n1 1 0 0 0 0\n0 1 0 0 0 0\n4 0 1 2 3\n";
        let m = parse_ply(text.as_bytes()).unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        let d = m.materials.unwrap()[0].diffuse;
        assert_eq!(d[0], 1.0);
        assert_eq!(d[1], 0.0);
        assert!((d[2] - (128.0f64 / 255.0).powf(2.2)).abs() < 1e-12);
    }

    #[test]
    fn ascii_errors_name_the_line() {
        let text = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
                    property float z\nend_header\n0 0 0\n1 0\n";
        let e = format!("{:#}", parse_ply(text.as_bytes()).unwrap_err());
        assert!(e.contains("line 9") && e.contains("vertex 1"), "{e}");
    }
}
