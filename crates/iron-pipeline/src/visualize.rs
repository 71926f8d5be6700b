//! Display images of renders and AOVs, for the PNGs of `iron eval` and the report.
//!
//! [`iron_core::image::write_png`] gamma-encodes linear values. Photos and albedos are linear
//! quantities and are written as they are; normals and roughness are shown as display values
//! (normal `(n + 1) / 2`, roughness α as a grey level α), so those helpers return the linear
//! value whose gamma encoding is that display value. Pixels outside the mask are black.

use iron_core::image::{Image, decode_gamma};

/// `a | b`, side by side (the taller height; missing rows black; grey images shown in every
/// channel of an RGB neighbour).
pub fn side_by_side(a: &Image, b: &Image) -> Image {
    let w = a.width;
    let channels = a.channels.max(b.channels);
    Image::from_fn(
        a.width + b.width,
        a.height.max(b.height),
        channels,
        |x, y, c| {
            let (img, x) = if x < w { (a, x) } else { (b, x - w) };
            if y < img.height {
                img.get(x, y, c.min(img.channels - 1))
            } else {
                0.0
            }
        },
    )
}

/// Images in a row, left to right (the first one's height).
pub fn strip(frames: &[Image]) -> Image {
    let Some(first) = frames.first() else {
        return Image::new(0, 0, 3);
    };
    frames[1..]
        .iter()
        .fold(first.clone(), |acc, f| side_by_side(&acc, f))
}

fn inside(mask: &Image, x: usize, y: usize) -> bool {
    mask.get(x, y, 0) > 0.5
}

/// World normals (components in [-1, 1]) shown as RGB `(n + 1) / 2` inside `mask`.
pub fn normal_display(normal: &Image, mask: &Image) -> Image {
    Image::from_fn(normal.width, normal.height, 3, |x, y, c| {
        if inside(mask, x, y) {
            decode_gamma(0.5 * (normal.get(x, y, c) + 1.0))
        } else {
            0.0
        }
    })
}

/// A linear RGB quantity (albedo) times `scale`, inside `mask`.
pub fn linear_display(img: &Image, mask: &Image, scale: f32) -> Image {
    Image::from_fn(img.width, img.height, 3, |x, y, c| {
        if inside(mask, x, y) {
            scale * img.get(x, y, c.min(img.channels - 1))
        } else {
            0.0
        }
    })
}

/// A grey value in [0, 1] (roughness α) shown as that grey level inside `mask`.
pub fn grey_display(img: &Image, mask: &Image) -> Image {
    Image::from_fn(img.width, img.height, 1, |x, y, _| {
        if inside(mask, x, y) {
            decode_gamma(img.get(x, y, 0).clamp(0.0, 1.0))
        } else {
            0.0
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use iron_core::image::encode_gamma;

    #[test]
    fn display_values_survive_the_gamma_encoding_of_write_png() {
        let normal = Image::filled(2, 1, &[0.0, -1.0, 0.6]);
        let mask = Image::from_fn(2, 1, 1, |x, _, _| if x == 0 { 1.0 } else { 0.0 });
        let d = normal_display(&normal, &mask);
        for (c, want) in [0.5, 0.0, 0.8].into_iter().enumerate() {
            assert!((encode_gamma(d.get(0, 0, c)) - want).abs() < 1e-6);
            assert_eq!(d.get(1, 0, c), 0.0);
        }
        let rough = Image::filled(2, 1, &[0.3]);
        let g = grey_display(&rough, &mask);
        assert!((encode_gamma(g.get(0, 0, 0)) - 0.3).abs() < 1e-6);
        assert_eq!(g.get(1, 0, 0), 0.0);
        let a = linear_display(&Image::filled(2, 1, &[0.2, 0.4, 0.1]), &mask, 2.0);
        assert!((a.get(0, 0, 1) - 0.8).abs() < 1e-6);
    }

    #[test]
    fn strip_places_frames_left_to_right() {
        let frames: Vec<Image> = (0..3)
            .map(|i| Image::filled(2, 2, &[i as f32, 0.0, 0.0]))
            .collect();
        let s = strip(&frames);
        assert_eq!((s.width, s.height), (6, 2));
        for x in 0..6 {
            assert_eq!(s.get(x, 1, 0), (x / 2) as f32);
        }
    }
}
