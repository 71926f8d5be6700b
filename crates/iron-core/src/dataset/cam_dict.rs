//! `cam_dict_norm.json`: `{"<name>.png": {"K": [16], "W2C": [16], "img_size": [W, H]}}`, K and
//! W2C row-major 4x4, W2C world → camera in the OpenCV convention.

use std::fmt;
use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde::de::{MapAccess, Visitor};

use crate::camera::Camera;

use super::natural::natural_cmp;

/// One entry as it stands in the file (unknown extra fields are ignored).
#[derive(Deserialize)]
struct RawEntry {
    #[serde(rename = "K")]
    k: Vec<f64>,
    #[serde(rename = "W2C")]
    w2c: Vec<f64>,
    img_size: Vec<f64>,
}

/// The entries in file order; duplicate keys are kept so that they can be reported.
struct RawDict(Vec<(String, RawEntry)>);

impl<'de> Deserialize<'de> for RawDict {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawDict;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object mapping image names to {K, W2C, img_size}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<RawDict, A::Error> {
                let mut v = Vec::new();
                while let Some(e) = m.next_entry::<String, RawEntry>()? {
                    v.push(e);
                }
                Ok(RawDict(v))
            }
        }
        d.deserialize_map(V)
    }
}

/// Finds a bare `NaN` / `Infinity` / `-Infinity` / `inf` token outside strings (what Python's
/// `json.dump` writes for non-finite floats, and what JSON does not allow); returns its 1-based
/// line and column.
fn find_non_finite_token(text: &str) -> Option<(usize, usize, String)> {
    let (mut line, mut col) = (1usize, 0usize);
    let (mut in_str, mut escaped) = (false, false);
    let mut chars = text.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        col += 1;
        if c == '\n' {
            line += 1;
            col = 0;
            continue;
        }
        if in_str {
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_str = false;
            }
            continue;
        }
        if c == '"' {
            in_str = true;
            continue;
        }
        if c.is_ascii_alphabetic() || (c == '-' || c == '+') {
            let rest = &text[i..];
            let word: String = rest
                .chars()
                .enumerate()
                .take_while(|&(k, ch)| {
                    ch.is_ascii_alphabetic() || (k == 0 && (ch == '-' || ch == '+'))
                })
                .map(|(_, ch)| ch)
                .collect();
            let bare = word.trim_start_matches(['-', '+']).to_ascii_lowercase();
            if matches!(bare.as_str(), "nan" | "infinity" | "inf") {
                return Some((line, col, word));
            }
            // Skip the rest of the word (true, false, null, exponents...).
            for _ in 1..word.chars().count() {
                chars.next();
                col += 1;
            }
        }
    }
    None
}

fn as_array16(v: &[f64], what: &str) -> Result<[f64; 16]> {
    if v.len() != 16 {
        bail!(
            "{what} has {} values, expected 16 (a row-major 4x4 matrix)",
            v.len()
        );
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        bail!("{what}[{i}] is not finite ({})", v[i]);
    }
    let mut a = [0.0; 16];
    a.copy_from_slice(v);
    Ok(a)
}

fn as_size(v: &[f64]) -> Result<(u32, u32)> {
    if v.len() != 2 {
        bail!("img_size has {} values, expected [W, H]", v.len());
    }
    let mut out = [0u32; 2];
    for (o, &x) in out.iter_mut().zip(v) {
        if !(x.is_finite() && x >= 1.0 && x.fract() == 0.0 && x <= u32::MAX as f64) {
            bail!("img_size {v:?} must be two positive integers [W, H]");
        }
        *o = x as u32;
    }
    Ok((out[0], out[1]))
}

/// Parses the text of a `cam_dict_norm.json` (`file` only names it in messages) into
/// `(key, camera)` pairs in natural order of the keys.
///
/// Fails, naming the file (and the key where there is one), on malformed JSON (with serde's
/// line and column), NaN/Infinity tokens or non-finite values, matrices without 16 values,
/// bad `img_size`, duplicate keys, an empty dictionary, and cameras that
/// [`Camera::from_iron`] rejects (non-pinhole K, non-invertible or non-rigid W2C).
pub fn parse_cam_dict(text: &str, file: &Path) -> Result<Vec<(String, Camera)>> {
    let raw: RawDict = match serde_json::from_str(text) {
        Ok(r) => r,
        Err(e) => {
            if let Some((line, col, tok)) = find_non_finite_token(text) {
                bail!(
                    "{}: non-finite number `{tok}` at line {line} column {col} (NaN/Infinity are \
                     not valid JSON nor a valid camera)",
                    file.display()
                );
            }
            bail!("{}: malformed camera dictionary: {e}", file.display());
        }
    };
    if raw.0.is_empty() {
        bail!("{}: the camera dictionary is empty", file.display());
    }
    let mut out = Vec::with_capacity(raw.0.len());
    for (key, e) in raw.0 {
        let cam = (|| -> Result<Camera> {
            let k = as_array16(&e.k, "K")?;
            let w2c = as_array16(&e.w2c, "W2C")?;
            let (w, h) = as_size(&e.img_size)?;
            Camera::from_iron(&k, &w2c, w, h)
        })()
        .with_context(|| format!("{}: camera \"{key}\"", file.display()))?;
        out.push((key, cam));
    }
    out.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    if let Some(w) = out.windows(2).find(|w| w[0].0 == w[1].0) {
        bail!("{}: duplicate key \"{}\"", file.display(), w[0].0);
    }
    Ok(out)
}

/// Reads and parses a `cam_dict_norm.json` file ([`parse_cam_dict`]).
pub fn read_cam_dict(path: impl AsRef<Path>) -> Result<Vec<(String, Camera)>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow!("cannot read camera dictionary {}: {e}", path.display()))?;
    parse_cam_dict(&text, path)
}

/// The text of a `cam_dict_norm.json` for `(key, camera)` pairs, in the given order, with
/// exact (shortest round-trip) f64 values. Fails on non-finite camera values.
pub fn format_cam_dict<'a>(
    entries: impl IntoIterator<Item = (&'a str, &'a Camera)>,
) -> Result<String> {
    let mut s = String::from("{\n");
    let mut first = true;
    for (key, cam) in entries {
        let k = cam.k_row_major();
        let w = cam.w2c_row_major();
        if k.iter().chain(w.iter()).any(|v| !v.is_finite()) {
            bail!("camera \"{key}\" has non-finite values");
        }
        if !first {
            s.push_str(",\n");
        }
        first = false;
        s.push_str(&format!(
            "  {}: {{\n    \"K\": {},\n    \"W2C\": {},\n    \"img_size\": [{}, {}]\n  }}",
            serde_json::to_string(key)?,
            serde_json::to_string(&k.to_vec())?,
            serde_json::to_string(&w.to_vec())?,
            cam.width,
            cam.height
        ));
    }
    s.push_str("\n}\n");
    Ok(s)
}

/// Writes a `cam_dict_norm.json` ([`format_cam_dict`]).
pub fn write_cam_dict<'a>(
    path: impl AsRef<Path>,
    entries: impl IntoIterator<Item = (&'a str, &'a Camera)>,
) -> Result<()> {
    let path = path.as_ref();
    let text = format_cam_dict(entries).with_context(|| format!("{}", path.display()))?;
    std::fs::write(path, text).map_err(|e| anyhow!("cannot write {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_python_non_finite_tokens_outside_strings() {
        assert_eq!(find_non_finite_token("{\"NaN\": [1, true]}"), None);
        assert_eq!(
            find_non_finite_token("{\"a\": [1,\n  NaN]}").map(|t| (t.0, t.1)),
            Some((2, 3))
        );
        assert_eq!(
            find_non_finite_token("[-Infinity]").map(|t| t.2),
            Some("-Infinity".into())
        );
        assert_eq!(find_non_finite_token("[1e-5, null]"), None);
    }
}
