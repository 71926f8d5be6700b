//! Compact pixel samples: an image as its file stores it — 8- or 16-bit gamma-2.2 codes (PNG,
//! JPEG) or half / single-precision linear values (EXR) — turned into linear f32 only for the
//! values that are read.
//!
//! The decoders of the image formats iron reads live here. [`crate::image::read_png`],
//! [`crate::image::read_exr`], the photo reader of the importers and the training image store
//! ([`crate::dataset::store`]) all decode through them, and one function gives the linear value
//! of a code ([`linear_u8`] / [`linear_u16`]: `(v / max)^2.2`, computed in f64 with the exponent
//! 2.2 exactly and rounded once to f32), so a pixel read from the store is bit for bit the pixel
//! of a full decode.
//!
//! Values are interleaved, row-major: value `c` of pixel `(x, y)` is at
//! `(y * width + x) * channels + c`, as in [`Image`].

use std::io::Write;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use exr::prelude::f16;

use crate::image::{ChannelMode, Image, decode_error, decode_limits, extension_lower};

/// The sample type of a decoded file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleKind {
    /// 8-bit gamma-2.2 codes (8-bit PNG, JPEG).
    U8,
    /// 16-bit gamma-2.2 codes (16-bit PNG).
    U16,
    /// Linear half floats (half EXR).
    F16,
    /// Linear single-precision floats (float or uint EXR).
    F32,
}

impl SampleKind {
    /// Bytes of one value.
    pub fn bytes(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::U16 | Self::F16 => 2,
            Self::F32 => 4,
        }
    }

    /// Bytes of a `width x height` RGB image of this type.
    pub fn rgb_bytes(self, width: usize, height: usize) -> u64 {
        width as u64 * height as u64 * 3 * self.bytes() as u64
    }

    /// A short name for messages: `8-bit`, `16-bit`, `half`, `float`.
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "8-bit",
            Self::U16 => "16-bit",
            Self::F16 => "half",
            Self::F32 => "float",
        }
    }
}

/// The values of an image, in the type its file stores.
#[derive(Clone, Debug, PartialEq)]
pub enum SampleData {
    /// 8-bit gamma-2.2 codes.
    U8(Vec<u8>),
    /// 16-bit gamma-2.2 codes.
    U16(Vec<u16>),
    /// Linear half floats.
    F16(Vec<f16>),
    /// Linear floats.
    F32(Vec<f32>),
}

impl SampleData {
    /// The sample type.
    pub fn kind(&self) -> SampleKind {
        match self {
            Self::U8(_) => SampleKind::U8,
            Self::U16(_) => SampleKind::U16,
            Self::F16(_) => SampleKind::F16,
            Self::F32(_) => SampleKind::F32,
        }
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Self::U8(v) => v.len(),
            Self::U16(v) => v.len(),
            Self::F16(v) => v.len(),
            Self::F32(v) => v.len(),
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The linear value of value `i`.
    pub fn linear(&self, i: usize) -> f32 {
        match self {
            Self::U8(v) => linear_u8(v[i]),
            Self::U16(v) => linear_u16(v[i]),
            Self::F16(v) => v[i].to_f32(),
            Self::F32(v) => v[i],
        }
    }

    /// Appends the linear values of `range` to `out`.
    pub fn extend_linear(&self, range: std::ops::Range<usize>, out: &mut Vec<f32>) {
        match self {
            Self::U8(v) => out.extend(v[range].iter().map(|&c| linear_u8(c))),
            Self::U16(v) => out.extend(v[range].iter().map(|&c| linear_u16(c))),
            Self::F16(v) => out.extend(v[range].iter().map(|h| h.to_f32())),
            Self::F32(v) => out.extend_from_slice(&v[range]),
        }
    }

    /// Writes the values little-endian ([`extend_linear_le`] reads them back).
    pub fn write_le(&self, w: &mut impl Write) -> std::io::Result<()> {
        match self {
            Self::U8(v) => w.write_all(v),
            Self::U16(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes())),
            Self::F16(v) => v
                .iter()
                .try_for_each(|x| w.write_all(&x.to_bits().to_le_bytes())),
            Self::F32(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes())),
        }
    }
}

/// Appends the linear values of little-endian samples of `kind` (as [`SampleData::write_le`]
/// writes them) to `out`.
pub fn extend_linear_le(kind: SampleKind, bytes: &[u8], out: &mut Vec<f32>) {
    match kind {
        SampleKind::U8 => out.extend(bytes.iter().map(|&c| linear_u8(c))),
        SampleKind::U16 => out.extend(
            bytes
                .chunks_exact(2)
                .map(|b| linear_u16(u16::from_le_bytes([b[0], b[1]]))),
        ),
        SampleKind::F16 => out.extend(
            bytes
                .chunks_exact(2)
                .map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()),
        ),
        SampleKind::F32 => out.extend(
            bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        ),
    }
}

fn gamma_table(max: u32) -> Vec<f32> {
    // Computed in f64 (2.2 exactly, not the f32 GAMMA) and rounded once.
    (0..=max)
        .map(|v| ((v as f64 / max as f64).powf(2.2f64)) as f32)
        .collect()
}

/// The linear value of an 8-bit gamma-2.2 code: `(v / 255)^2.2`.
pub fn linear_u8(v: u8) -> f32 {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    TABLE.get_or_init(|| gamma_table(255))[v as usize]
}

/// The linear value of a 16-bit gamma-2.2 code: `(v / 65535)^2.2`.
pub fn linear_u16(v: u16) -> f32 {
    static TABLE: OnceLock<Vec<f32>> = OnceLock::new();
    TABLE.get_or_init(|| gamma_table(65535))[v as usize]
}

/// A decoded image in its file's sample type.
#[derive(Clone, Debug, PartialEq)]
pub struct Samples {
    /// Columns.
    pub width: usize,
    /// Rows (row 0 at the top).
    pub height: usize,
    /// Values per pixel: 3 (RGB) or 1 (grey).
    pub channels: usize,
    /// `width * height * channels` values, interleaved.
    pub data: SampleData,
}

impl Samples {
    /// Checks the value count against the size (the decoders' output, or caller data).
    pub fn new(width: usize, height: usize, channels: usize, data: SampleData) -> Result<Self> {
        crate::image::check_value_count(width, height, channels, data.len())?;
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// The sample type.
    pub fn kind(&self) -> SampleKind {
        self.data.kind()
    }

    /// Bytes the values take.
    pub fn bytes(&self) -> u64 {
        (self.data.len() * self.kind().bytes()) as u64
    }

    /// The image of linear values (what [`crate::image::read_image`] returns).
    pub fn to_image(&self) -> Image {
        let mut data = Vec::with_capacity(self.data.len());
        self.data.extend_linear(0..self.data.len(), &mut data);
        Image {
            width: self.width,
            height: self.height,
            channels: self.channels,
            data,
        }
    }

    /// The first non-finite value as `(x, y, channel, value)` (only floats can have one).
    pub fn first_non_finite(&self) -> Option<(usize, usize, usize, f32)> {
        let i = match &self.data {
            SampleData::U8(_) | SampleData::U16(_) => None,
            SampleData::F16(v) => v.iter().position(|h| !h.to_f32().is_finite()),
            SampleData::F32(v) => v.iter().position(|x| !x.is_finite()),
        }?;
        let (c, p) = (i % self.channels, i / self.channels);
        Some((p % self.width, p / self.width, c, self.data.linear(i)))
    }
}

/// Reads an image file in its own sample type, by extension: `.png` (8 or 16 bit, gamma 2.2),
/// `.jpg` / `.jpeg` (8 bit, gamma 2.2), `.exr` (linear half or float). Alpha is dropped; grey
/// is replicated to RGB with [`ChannelMode::Rgb`].
pub fn read_samples(path: &Path, mode: ChannelMode) -> Result<Samples> {
    match extension_lower(path).as_deref() {
        Some("png") => read_png_samples(path, mode),
        Some("jpg" | "jpeg") => read_decoded(path, image::ImageFormat::Jpeg, "JPEG", mode),
        Some("exr") => read_exr_samples(path, mode),
        _ => bail!(
            "{}: unsupported image extension (expected .png, .jpg or .exr)",
            path.display()
        ),
    }
}

/// Reads a PNG (8- or 16-bit; grey, grey+alpha, RGB or RGBA; alpha dropped) as its codes.
pub fn read_png_samples(path: &Path, mode: ChannelMode) -> Result<Samples> {
    read_decoded(path, image::ImageFormat::Png, "PNG", mode)
}

/// Reads any image the `image` crate decodes (the format guessed from the content) as 8-bit
/// RGB codes: the photos of an import in other formats.
pub fn read_any_as_rgb8(path: &Path) -> Result<Samples> {
    let img = decode_file(path, None, "the photo")?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    Samples::new(w, h, 3, SampleData::U8(img.to_rgb8().into_raw()))
        .with_context(|| path.display().to_string())
}

/// Decodes a file with the `image` crate within iron's size bounds: as `format`, or as the
/// format its content says when `None`. `name` names the format in messages.
fn decode_file(
    path: &Path,
    format: Option<image::ImageFormat>,
    name: &str,
) -> Result<image::DynamicImage> {
    let reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?;
    let mut reader = match format {
        Some(f) => {
            let mut r = reader;
            r.set_format(f);
            r
        }
        None => reader
            .with_guessed_format()
            .with_context(|| format!("cannot read image {}", path.display()))?,
    };
    reader.limits(decode_limits());
    reader.decode().map_err(|e| decode_error(name, path, &e))
}

fn read_decoded(
    path: &Path,
    format: image::ImageFormat,
    name: &str,
    mode: ChannelMode,
) -> Result<Samples> {
    use image::ColorType;
    let img = decode_file(path, Some(format), name)?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let color = img.color();
    let grey = matches!(
        color,
        ColorType::L8 | ColorType::La8 | ColorType::L16 | ColorType::La16
    );
    let sixteen = matches!(
        color,
        ColorType::L16 | ColorType::La16 | ColorType::Rgb16 | ColorType::Rgba16
    );
    let eight = matches!(
        color,
        ColorType::L8 | ColorType::La8 | ColorType::Rgb8 | ColorType::Rgba8
    );
    if !sixteen && !eight {
        bail!(
            "{name} {} has an unsupported pixel format {color:?}",
            path.display()
        );
    }
    let keep_grey = grey && mode == ChannelMode::AsStored;
    let (channels, data) = match (keep_grey, sixteen) {
        (true, false) => (1, SampleData::U8(img.to_luma8().into_raw())),
        (true, true) => (1, SampleData::U16(img.to_luma16().into_raw())),
        (false, false) => (3, SampleData::U8(img.to_rgb8().into_raw())),
        (false, true) => (3, SampleData::U16(img.to_rgb16().into_raw())),
    };
    Samples::new(width, height, channels, data)
        .with_context(|| format!("{name} {}", path.display()))
}

/// Reads a linear EXR (half, float or uint samples; first valid layer, its data window) as
/// half (all chosen channels half) or float values.
///
/// Channels are found by name, ignoring a layer prefix (`"diffuse.R"` counts as `R`): R, G, B
/// give a colour image; otherwise Y, or the only non-alpha channel, gives a grey one. With
/// [`ChannelMode::Rgb`] grey is replicated. Values are returned as stored: NaN and inf are not
/// rejected here ([`Samples::first_non_finite`]).
pub fn read_exr_samples(path: &Path, mode: ChannelMode) -> Result<Samples> {
    use exr::prelude::*;
    let meta = exr::meta::MetaData::read_from_file(path, false)
        .map_err(|e| anyhow!("cannot read EXR {}: {e}", path.display()))?;
    for header in &meta.headers {
        let size = header.layer_size;
        crate::limits::check_image_size(
            size.width() as u64,
            size.height() as u64,
            &format!("EXR {}", path.display()),
        )?;
    }
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .non_parallel()
        .from_file(path)
        .map_err(|e| anyhow!("cannot read EXR {}: {e}", path.display()))?;
    let layer = &image.layer_data;
    let (width, height) = (layer.size.width(), layer.size.height());
    let list = &layer.channel_data.list;
    let base = |c: &AnyChannel<FlatSamples>| {
        let name = String::from_utf8_lossy(c.name.bytes()).into_owned();
        match name.rsplit_once('.') {
            Some((_, b)) => b.to_owned(),
            None => name,
        }
    };
    let names: Vec<String> = list.iter().map(base).collect();
    let find = |n: &str| names.iter().position(|m| m == n);
    let picked: Vec<usize> = if let (Some(r), Some(g), Some(b)) = (find("R"), find("G"), find("B"))
    {
        vec![r, g, b]
    } else {
        let non_alpha: Vec<usize> = (0..names.len()).filter(|&i| names[i] != "A").collect();
        match find("Y") {
            Some(y) => vec![y],
            None if non_alpha.len() == 1 => non_alpha,
            None => bail!(
                "EXR {} has channels {names:?}: expected R, G, B or a single channel (Y)",
                path.display()
            ),
        }
    };
    for &i in &picked {
        let ch = &list[i];
        if ch.sampling != Vec2(1, 1) {
            bail!(
                "EXR {}: channel {} is subsampled, not supported",
                path.display(),
                names[i]
            );
        }
        if ch.sample_data.len() != width * height {
            bail!(
                "EXR {}: channel {} has {} samples for {width}x{height}",
                path.display(),
                names[i],
                ch.sample_data.len()
            );
        }
    }
    let out_channels = if picked.len() == 1 && mode == ChannelMode::Rgb {
        3
    } else {
        picked.len()
    };
    let plane = |c: usize| &list[picked[c.min(picked.len() - 1)]].sample_data;
    let all_half = picked
        .iter()
        .all(|&i| matches!(list[i].sample_data, FlatSamples::F16(_)));
    let n = width * height * out_channels;
    let data = if all_half {
        let planes: Vec<&Vec<f16>> = (0..out_channels)
            .map(|c| match plane(c) {
                FlatSamples::F16(v) => v,
                _ => unreachable!("checked: every picked channel is half"),
            })
            .collect();
        let mut data = Vec::with_capacity(n);
        for p in 0..width * height {
            data.extend(planes.iter().map(|v| v[p]));
        }
        SampleData::F16(data)
    } else {
        let planes: Vec<Vec<f32>> = (0..out_channels)
            .map(|c| plane(c).values_as_f32().collect())
            .collect();
        let mut data = Vec::with_capacity(n);
        for p in 0..width * height {
            data.extend(planes.iter().map(|v| v[p]));
        }
        SampleData::F32(data)
    };
    Samples::new(width, height, out_channels, data)
        .with_context(|| format!("EXR {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn little_endian_round_trip_gives_the_linear_values() {
        let data = [
            SampleData::U8(vec![0, 7, 128, 255]),
            SampleData::U16(vec![0, 700, 40000, 65535]),
            SampleData::F16([0.0f32, 0.25, 3.5, 1e4].map(f16::from_f32).to_vec()),
            SampleData::F32(vec![0.0, 0.125, 2.5, 1e9]),
        ];
        for d in data {
            let mut bytes = Vec::new();
            d.write_le(&mut bytes).unwrap();
            assert_eq!(bytes.len(), d.len() * d.kind().bytes());
            let mut back = Vec::new();
            extend_linear_le(d.kind(), &bytes, &mut back);
            let mut direct = Vec::new();
            d.extend_linear(0..d.len(), &mut direct);
            assert_eq!(back, direct, "{:?}", d.kind());
            assert_eq!(direct[3], d.linear(3));
        }
        assert_eq!(linear_u8(255), 1.0);
        assert_eq!(linear_u16(65535), 1.0);
        assert_eq!(linear_u8(128), (128.0f64 / 255.0).powf(2.2) as f32);
    }
}
