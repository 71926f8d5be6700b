//! Conformance of the reference renderer with Mitsuba 3 on `reference/mitsuba3_sphere`.

use iron_core::brdf::Material;
use iron_core::dataset::IronDataset;
use iron_core::geometry::read_mesh;
use iron_core::image::{Image, encode_u8};
use iron_core::metrics::psnr;
use iron_core::render::{Light, MaterialSource, RenderSettings, Scene};
use iron_core::testing::reference_dir;

/// Mask eroded by a (2r+1)^2 square: a pixel stays only if all its neighbours within r do.
fn erode(mask: &Image, r: usize) -> Image {
    let mut out = Image::new(mask.width, mask.height, 1);
    for y in 0..mask.height {
        for x in 0..mask.width {
            let inside = (y.saturating_sub(r)..=(y + r).min(mask.height - 1)).all(|yy| {
                (x.saturating_sub(r)..=(x + r).min(mask.width - 1))
                    .all(|xx| mask.pixel(xx, yy)[0] > 0.5)
            });
            let border = x < r || y < r || x + r >= mask.width || y + r >= mask.height;
            out.pixel_mut(x, y)[0] = if inside && !border { 1.0 } else { 0.0 };
        }
    }
    out
}

/// PNG values as the file stores them: v / 255 of the 8-bit gamma encoding.
fn encoded(img: &Image) -> Image {
    img.map(|v| encode_u8(v) as f32 / 255.0)
}

#[test]
fn renders_the_mitsuba_sphere_within_45_db_inside_the_eroded_mask() {
    let root = reference_dir().join("mitsuba3_sphere");
    let data = IronDataset::load(&root).unwrap();
    let light = data.light.unwrap();
    let mesh = read_mesh(&root.join("gt_mesh.obj")).unwrap();
    let material = Material {
        diffuse: [0.5, 0.3, 0.2],
        specular: [1.0; 3],
        roughness: 0.3,
    };
    let scene = Scene::new(mesh, MaterialSource::Constant(material)).unwrap();
    let test = data.test.unwrap();
    assert_eq!(test.len(), 4);
    for view in &test.views {
        let r = scene.render(
            &view.camera,
            &Light::flash(light),
            &RenderSettings::default(),
        );
        let mask = view.mask.as_ref().unwrap();
        // Pixel-centre hits agree with Mitsuba's mask except on the silhouette.
        let disagree = r
            .aovs
            .mask
            .data
            .iter()
            .zip(&mask.data)
            .filter(|(a, b)| (**a > 0.5) != (**b > 0.5))
            .count();
        assert!(
            disagree <= mask.width,
            "{}: {disagree} mask pixels disagree",
            view.name
        );
        let eroded = erode(mask, 2);
        let inside = eroded.data.iter().filter(|&&v| v > 0.5).count();
        assert!(
            inside > 1000,
            "{}: only {inside} interior pixels",
            view.name
        );
        let ours = encoded(&r.color);
        let theirs = encoded(&view.image);
        let db = psnr(&ours, &theirs, Some(&eroded)).unwrap();
        eprintln!(
            "{}: PSNR {db:.2} dB over {inside} interior pixels",
            view.name
        );
        assert!(db >= 45.0, "{}: PSNR {db:.2} dB < 45 dB", view.name);
    }
}
