//! Images in memory: row-major, interleaved channels, **linear** f32 values.
//!
//! Files on disk are gamma-2.2 encoded PNG (`linear = (v / max)^2.2`, IRON's convention) or
//! linear EXR; decoding happens once, at load time.

/// A row-major image with `channels` interleaved f32 values per pixel (linear radiance for
/// colour images; masks are 0/1; depth in world units).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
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

    /// Number of pixels.
    pub fn len_pixels(&self) -> usize {
        self.width * self.height
    }
}
