//! A small reader and writer of NumPy `.npy` arrays and `.npz` archives (a zip of `.npy` files,
//! stored by `np.savez` or deflated by `np.savez_compressed`), enough for camera files.
//!
//! `.npy`: magic `\x93NUMPY`, version (1, 2 or 3), header length (u16 for v1, u32 after), a
//! Python dict literal `{'descr': '<f8', 'fortran_order': False, 'shape': (4, 4), }` padded with
//! spaces, then the raw data. Supported dtypes: little-endian float64/float32 and int32/int64
//! (read as f64).

use std::collections::BTreeMap;
use std::io::{Read, Seek, Write};
use std::path::Path;

use anyhow::{Result, anyhow, bail};

/// An array of f64 values in C (row-major) order with its shape.
#[derive(Clone, Debug, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    Some(rest)
}

/// Parses the bytes of a `.npy` file (`what` names it in messages).
pub fn parse_npy(bytes: &[u8], what: &str) -> Result<NpyArray> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        bail!("{what}: not a .npy array (bad magic)");
    }
    let major = bytes[6];
    let (hlen, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                bail!("{what}: truncated .npy header");
            }
            (
                u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize,
                12,
            )
        }
        v => bail!("{what}: unsupported .npy version {v}"),
    };
    let header = bytes
        .get(start..start + hlen)
        .ok_or_else(|| anyhow!("{what}: truncated .npy header"))?;
    let header =
        std::str::from_utf8(header).map_err(|_| anyhow!("{what}: .npy header is not text"))?;
    let descr = header_value(header, "descr")
        .and_then(|s| s.strip_prefix('\''))
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| anyhow!("{what}: .npy header without 'descr': {header}"))?;
    let fortran = header_value(header, "fortran_order")
        .map(|s| s.starts_with("True"))
        .ok_or_else(|| anyhow!("{what}: .npy header without 'fortran_order'"))?;
    let shape_s = header_value(header, "shape")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| anyhow!("{what}: .npy header without 'shape'"))?;
    let shape = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|e| anyhow!("{what}: bad shape ({shape_s}): {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .ok_or_else(|| anyhow!("{what}: shape {shape:?} has more elements than memory can hold"))?;
    let (size, conv): (usize, fn(&[u8]) -> f64) = match descr {
        "<f8" => (8, |b| f64::from_le_bytes(b.try_into().expect("8 bytes"))),
        "<f4" => (4, |b| {
            f32::from_le_bytes(b.try_into().expect("4 bytes")) as f64
        }),
        "<i8" => (8, |b| {
            i64::from_le_bytes(b.try_into().expect("8 bytes")) as f64
        }),
        "<i4" => (4, |b| {
            i32::from_le_bytes(b.try_into().expect("4 bytes")) as f64
        }),
        d => bail!("{what}: unsupported dtype '{d}' (expected little-endian float64/float32)"),
    };
    let body = &bytes[start + hlen..];
    let need = n
        .checked_mul(size)
        .filter(|&b| b <= body.len())
        .ok_or_else(|| {
            anyhow!(
                "{what}: {} data bytes for shape {shape:?} of '{descr}', need {} (truncated, or a \
             wrong shape)",
                body.len(),
                n as u128 * size as u128
            )
        })?;
    let mut data: Vec<f64> = body[..need].chunks_exact(size).map(conv).collect();
    if fortran && shape.len() == 2 {
        let (r, c) = (shape[0], shape[1]);
        data = (0..r * c).map(|i| data[(i % c) * r + i / c]).collect();
    } else if fortran && shape.len() > 2 {
        bail!("{what}: Fortran-order arrays of more than two dimensions are not supported");
    }
    Ok(NpyArray { shape, data })
}

/// The bytes of a version-1 `.npy` file holding `a` as little-endian float64, C order.
pub fn format_npy(a: &NpyArray) -> Vec<u8> {
    let shape = match a.shape.len() {
        1 => format!("({},)", a.shape[0]),
        _ => format!(
            "({})",
            a.shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut h = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    for v in &a.data {
        out.extend(v.to_le_bytes());
    }
    out
}

/// The largest `.npy` member of an `.npz` archive read, uncompressed (camera files hold a few
/// 4x4 matrices per image: 64 MiB is some 400 000 cameras). Bounds what a deflated member (or a
/// lying size field) can make the reader allocate.
pub const MAX_NPZ_MEMBER_BYTES: u64 = 64 << 20;

/// Reads every array of an `.npz` archive; keys are the member names without `.npy`.
pub fn read_npz(path: impl AsRef<Path>) -> Result<BTreeMap<String, NpyArray>> {
    let path = path.as_ref();
    let f =
        std::fs::File::open(path).map_err(|e| anyhow!("cannot open {}: {e}", path.display()))?;
    npz_from_reader(f, path)
}

/// Parses the bytes of an `.npz` archive ([`read_npz`]); `file` names it in errors.
pub fn parse_npz(bytes: &[u8], file: &Path) -> Result<BTreeMap<String, NpyArray>> {
    npz_from_reader(std::io::Cursor::new(bytes), file)
}

fn npz_from_reader<R: Read + Seek>(reader: R, path: &Path) -> Result<BTreeMap<String, NpyArray>> {
    let mut z = zip::ZipArchive::new(reader)
        .map_err(|e| anyhow!("{}: not an .npz (zip) archive: {e}", path.display()))?;
    let mut out = BTreeMap::new();
    for i in 0..z.len() {
        let file = z
            .by_index(i)
            .map_err(|e| anyhow!("{}: member {i}: {e}", path.display()))?;
        let name = file
            .name()
            .map_err(|e| anyhow!("{}: member {i}: {e}", path.display()))?
            .to_string();
        if file.size() > MAX_NPZ_MEMBER_BYTES {
            bail!(
                "{}: member {name} is {} bytes uncompressed, more than the {MAX_NPZ_MEMBER_BYTES} \
                 bytes a camera array may take",
                path.display(),
                file.size()
            );
        }
        let mut bytes = Vec::new();
        file.take(MAX_NPZ_MEMBER_BYTES + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| anyhow!("{}: cannot read {name}: {e}", path.display()))?;
        if bytes.len() as u64 > MAX_NPZ_MEMBER_BYTES {
            bail!(
                "{}: member {name} inflates to more than {MAX_NPZ_MEMBER_BYTES} bytes (its \
                 header says {})",
                path.display(),
                z.by_index(i).map(|f| f.size()).unwrap_or_default()
            );
        }
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_owned();
        out.insert(
            key,
            parse_npy(&bytes, &format!("{}: {name}", path.display()))?,
        );
    }
    Ok(out)
}

/// Writes an `.npz` archive (stored, like `np.savez`) of float64 arrays.
pub fn write_npz<'a>(
    path: impl AsRef<Path>,
    arrays: impl IntoIterator<Item = (&'a str, &'a NpyArray)>,
) -> Result<()> {
    let path = path.as_ref();
    let f = std::fs::File::create(path)
        .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
    let mut z = zip::ZipWriter::new(f);
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (k, a) in arrays {
        z.start_file(format!("{k}.npy"), opts)
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
        z.write_all(&format_npy(a))
            .map_err(|e| anyhow!("{}: {e}", path.display()))?;
    }
    z.finish().map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_and_fortran_order() {
        let a = NpyArray {
            shape: vec![2, 3],
            data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5],
        };
        let b = format_npy(&a);
        assert_eq!((b.len() - a.data.len() * 8) % 64, 0);
        assert_eq!(parse_npy(&b, "t").unwrap(), a);
        // The same matrix stored column-major as float32.
        let mut h = "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }".to_owned();
        h.push('\n');
        let mut f = b"\x93NUMPY\x01\x00".to_vec();
        f.extend((h.len() as u16).to_le_bytes());
        f.extend(h.as_bytes());
        for v in [1.0f32, 4.0, 2.0, 5.0, 3.0, 6.5] {
            f.extend(v.to_le_bytes());
        }
        assert_eq!(parse_npy(&f, "t").unwrap(), a);
        assert!(
            parse_npy(b"garbage...", "t")
                .unwrap_err()
                .to_string()
                .contains("magic")
        );
    }
}
