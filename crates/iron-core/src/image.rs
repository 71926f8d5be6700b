//! Images in memory: row-major, interleaved channels, **linear** f32 values; and their files.
//!
//! Files on disk are gamma-2.2 encoded PNG or JPEG (`linear = (v / max)^2.2`, IRON's convention:
//! a pure power law, *not* the piecewise sRGB curve) or linear EXR, decoded by
//! [`crate::samples`]; an [`Image`] holds linear radiance (colour images), 0/1 coverage (masks) or
//! world units (depth). Training keeps its photos compact instead
//! ([`crate::dataset::store`]).
//!
//! Encoding to 8-bit PNG is exactly the one the reference data uses:
//! `uint8(clip(linear^(1/2.2), 0, 1) * 255 + 0.5)` (see [`encode_u8`]).
//!
//! Masks are stored as plain (not gamma-encoded) PNG: 255 = inside, read as 1.0.
//!
//! Every fallible function returns an error whose message names the file and the problem.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};

use crate::samples::SampleData;

/// The display gamma of IRON's PNG files: `linear = encoded^GAMMA`.
pub const GAMMA: f32 = 2.2;

/// A row-major image with `channels` interleaved f32 values per pixel (linear radiance for
/// colour images; masks are 0/1; depth in world units).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Columns (pixels).
    pub width: usize,
    /// Rows (pixels); row 0 is the top of the image (OpenCV y down).
    pub height: usize,
    /// Interleaved values per pixel (3 for RGB, 1 for masks and depth).
    pub channels: usize,
    /// `height * width * channels` values, row-major: pixel (x, y) channel c at
    /// `(y * width + x) * channels + c`.
    pub data: Vec<f32>,
}

impl Image {
    /// A black image.
    pub fn new(width: usize, height: usize, channels: usize) -> Self {
        Self {
            width,
            height,
            channels,
            data: vec![0.0; width * height * channels],
        }
    }

    /// An image from existing interleaved data; fails when `data.len()` is not
    /// `width * height * channels` or `channels` is 0.
    pub fn from_data(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Result<Self> {
        check_value_count(width, height, channels, data.len())?;
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// An image whose every pixel has the value `pixel` (its length is the channel count).
    pub fn filled(width: usize, height: usize, pixel: &[f32]) -> Self {
        let mut data = Vec::with_capacity(width * height * pixel.len());
        for _ in 0..width * height {
            data.extend_from_slice(pixel);
        }
        Self {
            width,
            height,
            channels: pixel.len(),
            data,
        }
    }

    /// An image computed per pixel: `f(x, y, channel)`.
    pub fn from_fn(
        width: usize,
        height: usize,
        channels: usize,
        mut f: impl FnMut(usize, usize, usize) -> f32,
    ) -> Self {
        let mut data = Vec::with_capacity(width * height * channels);
        for y in 0..height {
            for x in 0..width {
                for c in 0..channels {
                    data.push(f(x, y, c));
                }
            }
        }
        Self {
            width,
            height,
            channels,
            data,
        }
    }

    /// Index of the first channel of pixel (column `x`, row `y`) in `data`.
    pub fn index(&self, x: usize, y: usize) -> usize {
        (y * self.width + x) * self.channels
    }

    /// The channels of pixel (x, y).
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let i = self.index(x, y);
        &self.data[i..i + self.channels]
    }

    /// Mutable channels of pixel (x, y).
    pub fn pixel_mut(&mut self, x: usize, y: usize) -> &mut [f32] {
        let i = self.index(x, y);
        let c = self.channels;
        &mut self.data[i..i + c]
    }

    /// Value of channel `c` of pixel (x, y).
    pub fn get(&self, x: usize, y: usize, c: usize) -> f32 {
        self.data[self.index(x, y) + c]
    }

    /// Number of pixels.
    pub fn len_pixels(&self) -> usize {
        self.width * self.height
    }

    /// `(width, height)` in pixels.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Whether both images have the same width, height and channel count.
    pub fn same_shape(&self, other: &Self) -> bool {
        self.width == other.width && self.height == other.height && self.channels == other.channels
    }

    /// The same image with every value mapped through `f`.
    pub fn map(&self, f: impl Fn(f32) -> f32) -> Self {
        let data = self.data.iter().map(|&v| f(v)).collect();
        Self {
            width: self.width,
            height: self.height,
            channels: self.channels,
            data,
        }
    }

    /// Channel `c` as a one-channel image; fails when `c` is out of range.
    pub fn channel(&self, c: usize) -> Result<Self> {
        if c >= self.channels {
            bail!(
                "channel {c} requested from an image with {} channels",
                self.channels
            );
        }
        let data = self
            .data
            .iter()
            .skip(c)
            .step_by(self.channels)
            .copied()
            .collect();
        Ok(Self {
            width: self.width,
            height: self.height,
            channels: 1,
            data,
        })
    }

    /// A three-channel version: grey is replicated, RGB is kept, extra channels (alpha) are
    /// dropped; two channels (grey + alpha) keep the grey one.
    pub fn to_rgb(&self) -> Self {
        match self.channels {
            3 => self.clone(),
            1 | 2 => Self::from_fn(self.width, self.height, 3, |x, y, _| self.get(x, y, 0)),
            _ => Self::from_fn(self.width, self.height, 3, |x, y, c| self.get(x, y, c)),
        }
    }

    /// The gamma-2.2 encoded values `clip(linear, 0, 1)^(1/2.2)` in [0, 1], as floats (what
    /// IRON compares its predictions against, and what PSNR on "the PNG" means). NaN becomes 0.
    pub fn to_gamma(&self) -> Self {
        self.map(encode_gamma)
    }

    /// The linear values of a gamma-encoded image: `max(v, 0)^2.2`.
    pub fn from_gamma(&self) -> Self {
        self.map(decode_gamma)
    }

    /// The first non-finite value (NaN or ±inf) as `(x, y, channel, value)`, if any.
    pub fn first_non_finite(&self) -> Option<(usize, usize, usize, f32)> {
        let i = self.data.iter().position(|v| !v.is_finite())?;
        let c = i % self.channels;
        let p = i / self.channels;
        Some((p % self.width, p / self.width, c, self.data[i]))
    }
}

/// Checks that `len` interleaved values make a `width x height` image of `channels` (at least
/// one) channels.
pub fn check_value_count(width: usize, height: usize, channels: usize, len: usize) -> Result<()> {
    if channels == 0 {
        bail!("an image needs at least one channel");
    }
    let expected = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .ok_or_else(|| anyhow!("image size {width}x{height}x{channels} overflows"))?;
    if len != expected {
        bail!("image data has {len} values, expected {width}x{height}x{channels} = {expected}");
    }
    Ok(())
}

/// Gamma-2.2 decoding of one value in [0, 1]: `max(v, 0)^2.2`.
pub fn decode_gamma(v: f32) -> f32 {
    v.max(0.0).powf(GAMMA)
}

/// Gamma-2.2 encoding of one linear value: `clip(linear, 0, 1)^(1/2.2)`, in [0, 1]; NaN → 0.
pub fn encode_gamma(linear: f32) -> f32 {
    if linear.is_nan() || linear <= 0.0 {
        return 0.0;
    }
    linear.powf(1.0 / GAMMA).min(1.0)
}

/// The reference 8-bit encoding of a linear value: `uint8(clip(linear^(1/2.2)) * 255 + 0.5)`
/// (computed in f32 like the reference's numpy float32 arrays; negatives and NaN give 0).
pub fn encode_u8(linear: f32) -> u8 {
    (encode_gamma(linear) * 255.0 + 0.5) as u8
}

/// The 16-bit analogue of [`encode_u8`]: `uint16(clip(linear^(1/2.2)) * 65535 + 0.5)`.
pub fn encode_u16(linear: f32) -> u16 {
    (encode_gamma(linear) * 65535.0 + 0.5) as u16
}

/// How many channels a reader returns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChannelMode {
    /// Always three channels: grey is replicated to RGB, alpha is dropped.
    Rgb,
    /// One channel for grey files, three for colour files; alpha is dropped.
    AsStored,
}

/// Bit depth of a written PNG.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PngDepth {
    /// 8 bits per channel, [`encode_u8`].
    #[default]
    Eight,
    /// 16 bits per channel, [`encode_u16`].
    Sixteen,
}

/// Sample type of a written EXR.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ExrPrecision {
    /// 16-bit half floats (what Mitsuba writes; 3 significant digits, max 65504).
    #[default]
    F16,
    /// 32-bit floats.
    F32,
}

/// The decoder limits of every image iron reads: [`crate::limits::MAX_IMAGE_SIDE`] a side and
/// the memory of [`crate::limits::MAX_IMAGE_PIXELS`] 16-bit RGBA pixels, checked from the
/// file's header before the pixels are allocated.
pub fn decode_limits() -> image::Limits {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(crate::limits::MAX_IMAGE_SIDE);
    limits.max_image_height = Some(crate::limits::MAX_IMAGE_SIDE);
    limits.max_alloc = Some(crate::limits::MAX_IMAGE_PIXELS * 8);
    limits
}

/// The error of a failed decode, saying so when the file is beyond iron's size bound.
pub fn decode_error(format: &str, path: &Path, e: &image::ImageError) -> anyhow::Error {
    if matches!(e, image::ImageError::Limits(_)) {
        anyhow!(
            "cannot decode {format} {}: it is larger than iron reads ({} pixels a side, {} \
             megapixels); downscale it",
            path.display(),
            crate::limits::MAX_IMAGE_SIDE,
            crate::limits::MAX_IMAGE_PIXELS >> 20
        )
    } else {
        anyhow!("cannot decode {format} {}: {e}", path.display())
    }
}

/// Reads a PNG (8- or 16-bit; grey, grey+alpha, RGB or RGBA; alpha dropped) and decodes the
/// gamma-2.2 values to linear: `linear = (v / max)^2.2` with max = 255 or 65535.
pub fn read_png(path: impl AsRef<Path>, mode: ChannelMode) -> Result<Image> {
    Ok(crate::samples::read_png_samples(path.as_ref(), mode)?.to_image())
}

/// Reads a mask PNG (8- or 16-bit, any channel layout): one channel `v / max` with **no** gamma
/// curve, so 255 (inside) is 1.0 and 0 is 0.0; colour masks use the mean of R, G, B. Consumers
/// treat values > 0.5 as inside.
pub fn read_mask(path: impl AsRef<Path>) -> Result<Image> {
    let path = path.as_ref();
    let raw = crate::samples::read_png_samples(path, ChannelMode::AsStored)?;
    let (codes, max): (Vec<f32>, f32) = match raw.data {
        SampleData::U8(v) => (v.into_iter().map(f32::from).collect(), 255.0),
        SampleData::U16(v) => (v.into_iter().map(f32::from).collect(), 65535.0),
        SampleData::F16(_) | SampleData::F32(_) => unreachable!("PNG holds integer codes"),
    };
    let scale = 1.0 / max;
    let data = codes
        .chunks_exact(raw.channels)
        .map(|p| p.iter().sum::<f32>() / raw.channels as f32 * scale)
        .collect();
    Image::from_data(raw.width, raw.height, 1, data)
        .with_context(|| format!("mask {}", path.display()))
}

/// Writes a mask as an 8-bit grey PNG: 255 where channel 0 is > 0.5, else 0.
pub fn write_mask(path: impl AsRef<Path>, mask: &Image) -> Result<()> {
    let path = path.as_ref();
    let (w, h) = dims_u32(mask, path)?;
    let bytes: Vec<u8> = mask
        .data
        .chunks_exact(mask.channels)
        .map(|p| if p[0] > 0.5 { 255 } else { 0 })
        .collect();
    let buf = image::GrayImage::from_raw(w, h, bytes)
        .ok_or_else(|| anyhow!("mask {}: inconsistent buffer", path.display()))?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| anyhow!("cannot write mask {}: {e}", path.display()))
}

fn dims_u32(img: &Image, path: &Path) -> Result<(u32, u32)> {
    if img.data.len() != img.width * img.height * img.channels || img.channels == 0 {
        bail!(
            "cannot write {}: image data has {} values for {}x{}x{}",
            path.display(),
            img.data.len(),
            img.width,
            img.height,
            img.channels
        );
    }
    if img.width == 0 || img.height == 0 {
        bail!(
            "cannot write {}: image is empty ({}x{})",
            path.display(),
            img.width,
            img.height
        );
    }
    let w = u32::try_from(img.width).map_err(|_| anyhow!("{}: too wide", path.display()))?;
    let h = u32::try_from(img.height).map_err(|_| anyhow!("{}: too tall", path.display()))?;
    Ok((w, h))
}

/// Writes a linear image as a gamma-2.2 PNG ([`encode_u8`] / [`encode_u16`]). One channel gives
/// a grey PNG, three an RGB PNG; other channel counts are an error (use [`Image::to_rgb`]).
pub fn write_png(path: impl AsRef<Path>, img: &Image, depth: PngDepth) -> Result<()> {
    use image::{ImageBuffer, Luma, Rgb};
    let path = path.as_ref();
    let (w, h) = dims_u32(img, path)?;
    let err = |e: image::ImageError| anyhow!("cannot write PNG {}: {e}", path.display());
    let fmt = image::ImageFormat::Png;
    let bad = || anyhow!("PNG {}: inconsistent buffer", path.display());
    match (img.channels, depth) {
        (1, PngDepth::Eight) => {
            let v = img.data.iter().map(|&x| encode_u8(x)).collect();
            ImageBuffer::<Luma<u8>, Vec<u8>>::from_raw(w, h, v)
                .ok_or_else(bad)?
                .save_with_format(path, fmt)
                .map_err(err)
        }
        (1, PngDepth::Sixteen) => {
            let v = img.data.iter().map(|&x| encode_u16(x)).collect();
            ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(w, h, v)
                .ok_or_else(bad)?
                .save_with_format(path, fmt)
                .map_err(err)
        }
        (3, PngDepth::Eight) => {
            let v = img.data.iter().map(|&x| encode_u8(x)).collect();
            ImageBuffer::<Rgb<u8>, Vec<u8>>::from_raw(w, h, v)
                .ok_or_else(bad)?
                .save_with_format(path, fmt)
                .map_err(err)
        }
        (3, PngDepth::Sixteen) => {
            let v = img.data.iter().map(|&x| encode_u16(x)).collect();
            ImageBuffer::<Rgb<u16>, Vec<u16>>::from_raw(w, h, v)
                .ok_or_else(bad)?
                .save_with_format(path, fmt)
                .map_err(err)
        }
        (c, _) => bail!(
            "cannot write PNG {}: {c} channels (expected 1 or 3)",
            path.display()
        ),
    }
}

/// Writes a linear image as an 8-bit gamma-2.2 JPEG of `quality` (1-100; grey replicated to
/// RGB), the codes of [`encode_u8`].
pub fn write_jpeg(path: impl AsRef<Path>, img: &Image, quality: u8) -> Result<()> {
    let path = path.as_ref();
    let (w, h) = dims_u32(img, path)?;
    if !(1..=100).contains(&quality) {
        bail!(
            "cannot write JPEG {}: quality {quality} is outside 1-100",
            path.display()
        );
    }
    let rgb = if img.channels == 3 {
        img.clone()
    } else {
        img.to_rgb()
    };
    let bytes: Vec<u8> = rgb.data.iter().map(|&v| encode_u8(v)).collect();
    let file = std::fs::File::create(path)
        .map_err(|e| anyhow!("cannot write JPEG {}: {e}", path.display()))?;
    image::codecs::jpeg::JpegEncoder::new_with_quality(std::io::BufWriter::new(file), quality)
        .encode(&bytes, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| anyhow!("cannot write JPEG {}: {e}", path.display()))
}

/// Writes 8-bit RGB pixels (`width * height * 3` bytes, row-major) as a PNG whose `Software`
/// text chunk is `software`, so that [`png_software`] can tell the file apart from one iron did
/// not write (a picture iron may overwrite, [`crate::paths::ensure_writable_file`]).
pub fn write_tagged_rgb8_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[u8],
    software: &str,
) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| anyhow!("cannot write PNG {}: {e}", path.display());
    let file = std::fs::File::create(path).map_err(|e| err(&e))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder
        .add_text_chunk("Software".into(), software.into())
        .map_err(|e| err(&e))?;
    let mut writer = encoder.write_header().map_err(|e| err(&e))?;
    writer.write_image_data(rgb).map_err(|e| err(&e))?;
    writer.finish().map_err(|e| err(&e))
}

/// Writes a linear image as an 8-bit gamma-2.2 RGB PNG (grey replicated) tagged like
/// [`write_tagged_rgb8_png`].
pub fn write_tagged_png(path: &Path, img: &Image, software: &str) -> Result<()> {
    let (w, h) = dims_u32(img, path)?;
    let rgb = if img.channels == 3 {
        img.clone()
    } else {
        img.to_rgb()
    };
    let bytes: Vec<u8> = rgb.data.iter().map(|&v| encode_u8(v)).collect();
    write_tagged_rgb8_png(path, w, h, &bytes, software)
}

/// The `Software` text of a PNG file, when it is a readable PNG that has one.
pub fn png_software(path: &Path) -> Option<String> {
    let file = std::fs::File::open(path).ok()?;
    let reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .ok()?;
    reader
        .info()
        .uncompressed_latin1_text
        .iter()
        .find(|t| t.keyword == "Software")
        .map(|t| t.text.clone())
}

/// Reads a linear EXR (half, float or uint samples; first valid layer, its data window).
///
/// Channels are found by name, ignoring a layer prefix (`"diffuse.R"` counts as `R`): R, G, B
/// give a colour image; otherwise Y, or the only non-alpha channel, gives a grey one. With
/// [`ChannelMode::Rgb`] grey is replicated. Values are returned as stored: NaN and inf are not
/// rejected here (use [`Image::first_non_finite`]); the dataset loader rejects them.
pub fn read_exr(path: impl AsRef<Path>, mode: ChannelMode) -> Result<Image> {
    Ok(crate::samples::read_exr_samples(path.as_ref(), mode)?.to_image())
}

/// Writes a linear EXR (ZIP-compressed scan lines): one channel is written as `Y` (depth,
/// masks), three as `R`, `G`, `B`, four as `R`, `G`, `B`, `A`; values are written unchanged.
pub fn write_exr(path: impl AsRef<Path>, img: &Image, precision: ExrPrecision) -> Result<()> {
    use exr::prelude::*;
    let path = path.as_ref();
    dims_u32(img, path)?;
    let names: &[&str] = match img.channels {
        1 => &["Y"],
        3 => &["R", "G", "B"],
        4 => &["R", "G", "B", "A"],
        c => bail!(
            "cannot write EXR {}: {c} channels (expected 1, 3 or 4)",
            path.display()
        ),
    };
    let channels: Vec<AnyChannel<FlatSamples>> = names
        .iter()
        .enumerate()
        .map(|(c, &name)| {
            let plane = img.data.iter().skip(c).step_by(img.channels).copied();
            let samples = match precision {
                ExrPrecision::F16 => FlatSamples::F16(plane.map(f16::from_f32).collect()),
                ExrPrecision::F32 => FlatSamples::F32(plane.collect()),
            };
            AnyChannel::new(name, samples)
        })
        .collect();
    let layer = Layer::new(
        (img.width, img.height),
        LayerAttributes::default(),
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(channels)),
    );
    exr::prelude::Image::from_layer(layer)
        .write()
        .non_parallel()
        .to_file(path)
        .map_err(|e| anyhow!("cannot write EXR {}: {e}", path.display()))
}

/// Reads a colour image by extension: `.png` or `.jpg` / `.jpeg` (gamma-decoded) or `.exr`
/// (linear), through [`crate::samples::read_samples`]; the result is linear.
pub fn read_image(path: impl AsRef<Path>, mode: ChannelMode) -> Result<Image> {
    Ok(crate::samples::read_samples(path.as_ref(), mode)?.to_image())
}

/// Writes a linear image by extension: `.png` (8-bit gamma 2.2) or `.exr` (half float).
pub fn write_image(path: impl AsRef<Path>, img: &Image) -> Result<()> {
    let path = path.as_ref();
    match extension_lower(path).as_deref() {
        Some("png") => write_png(path, img, PngDepth::Eight),
        Some("exr") => write_exr(path, img, ExrPrecision::F16),
        _ => bail!(
            "{}: unsupported image extension (expected .png or .exr)",
            path.display()
        ),
    }
}

pub(crate) fn extension_lower(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

#[cfg(test)]
mod tests {

    #[test]
    fn images_beyond_the_size_bound_are_refused_from_their_header() {
        let dir = tempfile::tempdir().unwrap();
        let wide = dir.path().join("wide.png");
        image::GrayImage::new(crate::limits::MAX_IMAGE_SIDE + 1, 1)
            .save(&wide)
            .unwrap();
        let err = read_mask(&wide).unwrap_err().to_string();
        assert!(err.contains("larger than iron reads"), "{err}");
        let wide_exr = dir.path().join("wide.exr");
        let img = Image::new(crate::limits::MAX_IMAGE_SIDE as usize + 1, 1, 3);
        write_exr(&wide_exr, &img, ExrPrecision::F16).unwrap();
        let err = read_exr(&wide_exr, ChannelMode::Rgb)
            .unwrap_err()
            .to_string();
        assert!(err.contains("exceeds iron's bound"), "{err}");
    }

    use super::*;

    #[test]
    fn encode_matches_reference_formula_at_boundaries() {
        assert_eq!(encode_u8(0.0), 0);
        assert_eq!(encode_u8(-1.0), 0);
        assert_eq!(encode_u8(f32::NAN), 0);
        assert_eq!(encode_u8(1.0), 255);
        assert_eq!(encode_u8(7.0), 255);
        assert_eq!(encode_u16(1.0), 65535);
        // Every code decodes to a value that encodes back to itself.
        for v in 0..=255u8 {
            let lin = decode_gamma(v as f32 / 255.0);
            assert_eq!(encode_u8(lin), v);
        }
    }

    #[test]
    fn rgb_conversion_and_non_finite_lookup() {
        let g = Image::from_fn(3, 2, 1, |x, y, _| (x + 10 * y) as f32);
        let rgb = g.to_rgb();
        assert_eq!(rgb.channels, 3);
        assert_eq!(rgb.pixel(2, 1), &[12.0, 12.0, 12.0]);
        assert_eq!(rgb.channel(1).unwrap(), g);
        let mut bad = rgb;
        bad.pixel_mut(1, 1)[2] = f32::INFINITY;
        assert_eq!(
            bad.first_non_finite().map(|t| (t.0, t.1, t.2)),
            Some((1, 1, 2))
        );
        assert!(Image::from_data(2, 2, 3, vec![0.0; 11]).is_err());
    }
}
