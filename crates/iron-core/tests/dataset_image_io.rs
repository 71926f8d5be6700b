//! Image files: PNG bit depths and channel layouts, the gamma-2.2 decoding, EXR channels and
//! precisions, masks, and error messages.

use iron_core::image::{
    ChannelMode, ExrPrecision, Image, PngDepth, encode_u8, read_exr, read_image, read_mask,
    read_png, write_exr, write_image, write_mask, write_png,
};

#[test]
fn png8_rgba_drops_alpha_and_decodes_gamma_2_2() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("rgba.png");
    let raw: Vec<u8> = (0..4 * 5 * 4).map(|i| (i * 13 % 256) as u8).collect();
    image::RgbaImage::from_raw(5, 4, raw.clone())
        .unwrap()
        .save(&p)
        .unwrap();
    let img = read_png(&p, ChannelMode::Rgb).unwrap();
    assert_eq!((img.width, img.height, img.channels), (5, 4, 3));
    for (k, px) in raw.chunks_exact(4).enumerate() {
        for c in 0..3 {
            // IRON's pure power law, not the piecewise sRGB curve.
            let expect = (px[c] as f64 / 255.0).powf(2.2) as f32;
            assert_eq!(img.data[3 * k + c], expect);
        }
    }
    // 128/255 decodes to 0.2195 under gamma 2.2 (sRGB would give 0.2159).
    assert!((((128.0f64 / 255.0).powf(2.2)) - 0.21952).abs() < 1e-5);
}

#[test]
fn png16_grey_alpha_keeps_or_replicates_one_channel() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("la16.png");
    let raw: Vec<u16> = (0..2 * 3 * 2).map(|i| (i * 6007 % 65536) as u16).collect();
    image::ImageBuffer::<image::LumaA<u16>, Vec<u16>>::from_raw(3, 2, raw.clone())
        .unwrap()
        .save(&p)
        .unwrap();
    let grey = read_png(&p, ChannelMode::AsStored).unwrap();
    assert_eq!(grey.channels, 1);
    let rgb = read_png(&p, ChannelMode::Rgb).unwrap();
    assert_eq!(rgb.channels, 3);
    for (k, px) in raw.chunks_exact(2).enumerate() {
        let expect = (px[0] as f64 / 65535.0).powf(2.2) as f32;
        assert_eq!(grey.data[k], expect);
        assert_eq!(&rgb.data[3 * k..3 * k + 3], &[expect; 3]);
    }
}

#[test]
fn png_writer_uses_the_reference_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let img = Image::from_fn(9, 7, 3, |x, y, c| {
        (x as f32 * 0.13 + y as f32 * 0.07 + c as f32 * 0.3) - 0.2
    });
    let p8 = dir.path().join("a.png");
    write_png(&p8, &img, PngDepth::Eight).unwrap();
    let raw = image::open(&p8).unwrap().to_rgb8().into_raw();
    for (v, code) in img.data.iter().zip(&raw) {
        let reference = ((v.max(0.0).powf(1.0 / 2.2)).min(1.0) * 255.0 + 0.5) as u8;
        assert_eq!(*code, reference);
    }
    let p16 = dir.path().join("b.png");
    write_png(&p16, &img, PngDepth::Sixteen).unwrap();
    let raw16 = image::open(&p16).unwrap().to_rgb16().into_raw();
    for (v, code) in img.data.iter().zip(&raw16) {
        let reference = ((v.max(0.0).powf(1.0 / 2.2)).min(1.0) * 65535.0 + 0.5) as u16;
        assert_eq!(*code, reference);
    }
    // Grey images give grey PNGs; other channel counts are refused with the file named.
    let grey = img.channel(0).unwrap();
    write_png(dir.path().join("g.png"), &grey, PngDepth::Eight).unwrap();
    assert_eq!(
        read_png(dir.path().join("g.png"), ChannelMode::AsStored)
            .unwrap()
            .channels,
        1
    );
    let two = Image::new(4, 4, 2);
    let e = write_png(dir.path().join("two.png"), &two, PngDepth::Eight)
        .unwrap_err()
        .to_string();
    assert!(e.contains("two.png") && e.contains("2 channels"), "{e}");
    // read_image/write_image dispatch on the extension and stay linear.
    write_image(dir.path().join("c.png"), &img).unwrap();
    let back = read_image(dir.path().join("c.png"), ChannelMode::Rgb).unwrap();
    for (p, q) in back.data.iter().zip(&img.data) {
        assert_eq!(encode_u8(*p), encode_u8(*q));
    }
}

#[test]
fn exr_round_trips_in_half_and_float_rgb_and_single_channel() {
    let dir = tempfile::tempdir().unwrap();
    let img = Image::from_fn(13, 6, 3, |x, y, c| (x * 7 + y * 3 + c) as f32 * 0.37 + 1e-3);
    let f32p = dir.path().join("f.exr");
    write_exr(&f32p, &img, ExrPrecision::F32).unwrap();
    assert_eq!(read_exr(&f32p, ChannelMode::Rgb).unwrap(), img);
    let f16p = dir.path().join("h.exr");
    write_exr(&f16p, &img, ExrPrecision::F16).unwrap();
    let h = read_exr(&f16p, ChannelMode::Rgb).unwrap();
    for (p, q) in h.data.iter().zip(&img.data) {
        assert!((p - q).abs() <= q * 4.9e-4, "{p} vs {q}");
    }
    // Depth: one channel, written as Y; replicated on request.
    let depth = img.channel(2).unwrap();
    let dp = dir.path().join("depth.exr");
    write_exr(&dp, &depth, ExrPrecision::F32).unwrap();
    assert_eq!(read_exr(&dp, ChannelMode::AsStored).unwrap(), depth);
    let rep = read_exr(&dp, ChannelMode::Rgb).unwrap();
    assert_eq!(rep.channel(1).unwrap(), depth);
    // RGBA: alpha dropped when reading.
    let rgba = Image::from_fn(4, 3, 4, |x, _, c| (x + c) as f32);
    let ap = dir.path().join("rgba.exr");
    write_exr(&ap, &rgba, ExrPrecision::F32).unwrap();
    let rgb = read_exr(&ap, ChannelMode::Rgb).unwrap();
    assert_eq!(rgb.channels, 3);
    assert_eq!(rgb.pixel(2, 1), &[2.0, 3.0, 4.0]);
}

#[test]
fn exr_channels_are_found_by_name_with_layer_prefixes() {
    use exr::prelude::*;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("layered.exr");
    // Channels stored in alphabetical order (B, G, R) with a layer prefix, as many tools do.
    let plane = |k: f32| FlatSamples::F32((0..6).map(|i| i as f32 + k).collect());
    let channels = AnyChannels::sort(SmallVec::from_vec(vec![
        AnyChannel::new("beauty.R", plane(0.0)),
        AnyChannel::new("beauty.G", plane(10.0)),
        AnyChannel::new("beauty.B", plane(20.0)),
    ]));
    exr::prelude::Image::from_channels((3, 2), channels)
        .write()
        .to_file(&p)
        .unwrap();
    let img = read_exr(&p, ChannelMode::Rgb).unwrap();
    assert_eq!(img.pixel(1, 1), &[4.0, 14.0, 24.0]);
    // Two unrelated channels: refused with the channel names.
    let q = dir.path().join("uv.exr");
    let channels = AnyChannels::sort(SmallVec::from_vec(vec![
        AnyChannel::new("U", plane(0.0)),
        AnyChannel::new("V", plane(1.0)),
    ]));
    exr::prelude::Image::from_channels((3, 2), channels)
        .write()
        .to_file(&q)
        .unwrap();
    let e = read_exr(&q, ChannelMode::Rgb).unwrap_err().to_string();
    assert!(e.contains("uv.exr") && e.contains("\"U\""), "{e}");
}

#[test]
fn masks_are_plain_values_without_gamma() {
    let dir = tempfile::tempdir().unwrap();
    let m = Image::from_fn(6, 5, 1, |x, y, _| if x > y { 0.9 } else { 0.2 });
    let p = dir.path().join("m.png");
    write_mask(&p, &m).unwrap();
    let raw = image::open(&p).unwrap().to_luma8().into_raw();
    assert!(raw.iter().all(|&v| v == 0 || v == 255));
    let back = read_mask(&p).unwrap();
    assert_eq!(back, m.map(|v| if v > 0.5 { 1.0 } else { 0.0 }));
    // An RGB mask (as some tools write) is read as the channel mean, linearly.
    let q = dir.path().join("rgb.png");
    image::RgbImage::from_raw(1, 1, vec![255, 255, 0])
        .unwrap()
        .save(&q)
        .unwrap();
    assert!((read_mask(&q).unwrap().data[0] - 2.0 / 3.0).abs() < 1e-6);
}

#[test]
fn errors_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.png");
    let e = format!("{:#}", read_png(&missing, ChannelMode::Rgb).unwrap_err());
    assert!(e.contains("nope.png") && e.contains("cannot open"), "{e}");
    let bad = dir.path().join("bad.exr");
    std::fs::write(&bad, b"garbage").unwrap();
    let e = format!("{:#}", read_exr(&bad, ChannelMode::Rgb).unwrap_err());
    assert!(
        e.contains("bad.exr") && e.contains("cannot read EXR"),
        "{e}"
    );
    let e = format!(
        "{:#}",
        read_image(dir.path().join("x.tif"), ChannelMode::Rgb).unwrap_err()
    );
    assert!(e.contains("x.tif") && e.contains("unsupported"), "{e}");
    let e = write_exr(
        dir.path().join("e.exr"),
        &Image::new(0, 3, 3),
        ExrPrecision::F16,
    )
    .unwrap_err();
    assert!(e.to_string().contains("empty"), "{e}");
    let e = write_png(
        dir.path().join("no/such/dir.png"),
        &Image::new(2, 2, 3),
        PngDepth::Eight,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("dir.png"), "{e}");
}
