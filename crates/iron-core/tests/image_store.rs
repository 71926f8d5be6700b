//! The training image store: the same linear values as a full decode for every file type
//! (8- and 16-bit PNG, JPEG, half and float EXR), in memory or in the spill file; the training
//! views of a dataset folder validated like `IronDataset::load`.

use std::path::{Path, PathBuf};

use iron_core::dataset::store::{ImageStore, StoreOptions, StoreSource};
use iron_core::dataset::training::TrainingViews;
use iron_core::dataset::{
    ImageFileFormat, IronDataset, NoFlash, SplitWriter, View, WriteOptions, write_split,
};
use iron_core::image::{
    ChannelMode, ExrPrecision, Image, PngDepth, read_image, write_exr, write_png,
};
use iron_core::samples::SampleKind;
use iron_core::synth::{CameraRig, Layout};

/// A linear RGB test picture with every code of an 8-bit channel, values above 1 (EXR keeps
/// them) and fine structure.
fn picture(w: usize, h: usize, seed: usize) -> Image {
    Image::from_fn(w, h, 3, |x, y, c| {
        let v = ((x * 31 + y * 17 + c * 7 + seed * 13) % 256) as f32 / 255.0;
        if c == 2 && (x + y) % 5 == 0 {
            1.5 * v
        } else {
            v.powf(2.2)
        }
    })
}

/// Writes one file of each kind; returns (path, kind) pairs.
fn files(dir: &Path, w: usize, h: usize) -> Vec<(PathBuf, SampleKind)> {
    let mut out = Vec::new();
    let png8 = dir.join("a.png");
    write_png(&png8, &picture(w, h, 0), PngDepth::Eight).unwrap();
    out.push((png8, SampleKind::U8));
    let png16 = dir.join("b.png");
    write_png(&png16, &picture(w, h, 1), PngDepth::Sixteen).unwrap();
    out.push((png16, SampleKind::U16));
    let jpg = dir.join("c.jpg");
    let rgb: Vec<u8> = picture(w, h, 2)
        .data
        .iter()
        .map(|&v| iron_core::image::encode_u8(v))
        .collect();
    image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .unwrap()
        .save(&jpg)
        .unwrap();
    out.push((jpg, SampleKind::U8));
    let half = dir.join("d.exr");
    write_exr(&half, &picture(w, h, 3), ExrPrecision::F16).unwrap();
    out.push((half, SampleKind::F16));
    let float = dir.join("e.exr");
    write_exr(&float, &picture(w, h, 4), ExrPrecision::F32).unwrap();
    out.push((float, SampleKind::F32));
    // Grey (replicated to RGB), grey 16-bit, RGBA (alpha dropped), a single-channel EXR (Y).
    let code = |x: u32, y: u32| ((x * 37 + y * 11) % 256) as u8;
    let grey = dir.join("f.png");
    image::GrayImage::from_fn(w as u32, h as u32, |x, y| image::Luma([code(x, y)]))
        .save(&grey)
        .unwrap();
    out.push((grey, SampleKind::U8));
    let grey16 = dir.join("g.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w as u32, h as u32, |x, y| {
        image::Luma([u16::from(code(x, y)) * 257 + 3])
    })
    .save(&grey16)
    .unwrap();
    out.push((grey16, SampleKind::U16));
    let rgba = dir.join("h.png");
    image::RgbaImage::from_fn(w as u32, h as u32, |x, y| {
        image::Rgba([code(x, y), code(y, x), 7, code(x + 1, y)])
    })
    .save(&rgba)
    .unwrap();
    out.push((rgba, SampleKind::U8));
    let y_only = dir.join("i.exr");
    let depth = Image::from_fn(w, h, 1, |x, y, _| (x * 3 + y) as f32 * 0.01);
    write_exr(&y_only, &depth, ExrPrecision::F16).unwrap();
    out.push((y_only, SampleKind::F16));
    out
}

fn sources(files: &[(PathBuf, SampleKind)], w: usize, h: usize) -> Vec<StoreSource> {
    files
        .iter()
        .map(|(p, _)| StoreSource {
            path: p.clone(),
            size: (w, h),
            key: p.file_name().unwrap().to_string_lossy().into_owned(),
            mask: None,
            noflash: None,
        })
        .collect()
}

fn options(budget: u64) -> StoreOptions {
    StoreOptions {
        memory_budget: budget,
        spill_dir: None,
    }
}

#[test]
fn the_store_returns_the_pixels_of_a_full_decode_for_every_file_type_and_budget() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (37, 23);
    let files = files(dir.path(), w, h);
    let full: Vec<Image> = files
        .iter()
        .map(|(p, _)| read_image(p, ChannelMode::Rgb).unwrap())
        .collect();
    let pixels: Vec<[u32; 2]> = (0..200u32)
        .map(|k| [(k * 7919) % w as u32, (k * 104_729) % h as u32])
        .collect();
    // Everything in memory, the first two photos only (8 + 16-bit PNG: 3 + 6 bytes a pixel),
    // nothing.
    let px = (w * h) as u64;
    for budget in [u64::MAX, 9 * px, 0] {
        let store = ImageStore::from_files(&sources(&files, w, h), &options(budget)).unwrap();
        let stats = store.stats();
        let resident = match budget {
            0 => 0,
            b if b == u64::MAX => files.len(),
            _ => 2,
        };
        assert_eq!(stats.resident_images, resident, "budget {budget}");
        let bytes: u64 = files.iter().map(|(_, k)| px * 3 * k.bytes() as u64).sum();
        assert_eq!(stats.resident_bytes + stats.spilled_bytes, bytes);
        for (k, ((path, kind), img)) in files.iter().zip(&full).enumerate() {
            assert_eq!(store.kind(k), *kind, "{}", path.display());
            assert_eq!(store.size(k), (w, h));
            assert_eq!(&store.image(k).unwrap(), img, "{}", path.display());
            let got = store.gather(k, &pixels).unwrap();
            for (n, &[i, j]) in pixels.iter().enumerate() {
                assert_eq!(&got[3 * n..3 * n + 3], img.pixel(i as usize, j as usize));
            }
            let win = store.window(k, 5, 3, 20, 11).unwrap();
            assert_eq!(win.pixel(0, 0), img.pixel(5, 3));
            assert_eq!(win.pixel(19, 10), img.pixel(24, 13));
            assert!(store.window(k, 30, 0, 8, 1).is_err());
            assert!(store.gather(k, &[[w as u32, 0]]).is_err());
        }
    }
}

#[test]
fn photos_that_do_not_fit_their_camera_or_hold_non_finite_values_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let files = files(dir.path(), 8, 6);
    let mut src = sources(&files, 8, 6);
    src[1].size = (8, 7);
    let e = format!(
        "{:#}",
        ImageStore::from_files(&src, &options(0)).unwrap_err()
    );
    assert!(e.contains("b.png") && e.contains("img_size"), "{e}");
    let nan = dir.path().join("nan.exr");
    let mut img = picture(8, 6, 0);
    img.pixel_mut(2, 3)[1] = f32::NAN;
    write_exr(&nan, &img, ExrPrecision::F32).unwrap();
    let src = vec![StoreSource {
        path: nan,
        size: (8, 6),
        key: "nan.png".into(),
        mask: None,
        noflash: None,
    }];
    let e = format!(
        "{:#}",
        ImageStore::from_files(&src, &options(0)).unwrap_err()
    );
    assert!(e.contains("non-finite") && e.contains("(2, 3)"), "{e}");
}

/// Cameras on a sphere around the origin, 12x10 pixels.
fn small_rig() -> CameraRig {
    CameraRig {
        layout: Layout::Sphere,
        distance: 2.5,
        fov_x_deg: 40.0,
        width: 12,
        height: 10,
    }
}

#[test]
fn training_views_of_a_folder_match_the_loaded_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig();
    let views: Vec<View> = rig
        .cameras(3, 0.0)
        .into_iter()
        .enumerate()
        .map(|(k, camera)| View {
            name: format!("{k}.png"),
            camera,
            image: picture(12, 10, k),
            mask: None,
        })
        .collect();
    write_split(dir.path().join("train"), &views, &WriteOptions::default()).unwrap();
    write_split(
        dir.path().join("test"),
        &views[..1],
        &WriteOptions::default(),
    )
    .unwrap();
    let loaded = IronDataset::load(dir.path()).unwrap();
    for budget in [u64::MAX, 0] {
        let views = TrainingViews::open(dir.path(), &options(budget), NoFlash::Subtract).unwrap();
        assert_eq!(views.len(), 3);
        for (k, v) in loaded.train.views.iter().enumerate() {
            assert_eq!(views.keys[k], v.name);
            assert_eq!(views.cameras[k], v.camera);
            assert_eq!(views.store.image(k).unwrap(), v.image);
        }
        let val = views.validation_view(0, "val_view").unwrap();
        assert_eq!(val.image, loaded.test.as_ref().unwrap().views[0].image);
        let e = views
            .validation_view(1, "stage1.output.val_view")
            .unwrap_err();
        assert!(format!("{e}").contains("stage1.output.val_view = 1"), "{e}");
    }
    // A photo of another size than its camera fails as IronDataset::load does.
    let bad = Image::new(5, 5, 3);
    write_png(dir.path().join("train/image/1.png"), &bad, PngDepth::Eight).unwrap();
    let e = format!(
        "{:#}",
        TrainingViews::open(dir.path(), &options(0), NoFlash::Subtract).unwrap_err()
    );
    assert!(e.contains("1.png") && e.contains("img_size"), "{e}");
}

/// A split with no-flash photos: the store and the validation views hold each photo minus its
/// no-flash photo (exactly, in float EXR), or the photos as they are with `NoFlash::Ignore`.
#[test]
fn training_views_subtract_the_noflash_photos_unless_told_not_to() {
    let dir = tempfile::tempdir().unwrap();
    let rig = small_rig();
    let cameras: Vec<(String, _)> = rig
        .cameras(3, 0.0)
        .into_iter()
        .enumerate()
        .map(|(k, c)| (format!("{k}.png"), c))
        .collect();
    let exr = WriteOptions {
        image: ImageFileFormat::Exr(ExrPrecision::F32),
        linear_copy: None,
        noflash: true,
    };
    let split = dir.path().join("train");
    let writer = SplitWriter::plan(&split, &cameras, false, &exr).unwrap();
    writer.create().unwrap();
    let dark = |k: usize| picture(12, 10, k + 5).map(|v| 0.25 * v);
    for k in 0..3 {
        writer.write_view(k, &picture(12, 10, k), None).unwrap();
        writer.write_noflash(k, &dark(k)).unwrap();
    }
    writer.finish().unwrap();
    for (policy, subtracted) in [(NoFlash::Subtract, true), (NoFlash::Ignore, false)] {
        let views = TrainingViews::open(dir.path(), &options(0), policy).unwrap();
        assert_eq!(views.noflash_subtracted, subtracted);
        for k in 0..3 {
            let want = if subtracted {
                iron_core::dataset::subtract_noflash(&picture(12, 10, k), &dark(k)).unwrap()
            } else {
                picture(12, 10, k)
            };
            assert_eq!(views.store.image(k).unwrap(), want, "{policy:?} view {k}");
            assert_eq!(views.validation_view(k, "val_view").unwrap().image, want);
        }
    }
    // A no-flash photo of another size than its camera is refused, naming it.
    write_exr(
        split.join("image_noflash/2.exr"),
        &Image::new(5, 5, 3),
        ExrPrecision::F32,
    )
    .unwrap();
    let e = format!(
        "{:#}",
        TrainingViews::open(dir.path(), &options(0), NoFlash::Subtract).unwrap_err()
    );
    assert!(
        e.contains("image_noflash/2.exr") && e.contains("img_size"),
        "{e}"
    );
    TrainingViews::open(dir.path(), &options(0), NoFlash::Ignore).unwrap();
}
