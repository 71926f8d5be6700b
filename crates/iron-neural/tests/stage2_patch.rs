//! The stage-2 renderer (`renderers::patch`) on an analytic sphere with a shader of known colour:
//! every pixel takes its centre hit's colour (black for a miss), an edge pixel the blend of its
//! inside and outside rays, and a render in detached chunks gives the same colours without
//! gradient.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_neural::config::RunConfig;
use iron_neural::renderers::edges::PixelWindow;
use iron_neural::renderers::patch::{
    PatchOptions, PatchRender, SurfaceShader, SurfaceShading, render_patch,
};
use iron_neural::renderers::surface::SphereField;

/// A shader whose colour is the surface point's height above the sphere's lowest point, scaled:
/// known at every point, and different between the inside and outside rays of an edge pixel.
struct Height;

impl SurfaceShader for Height {
    fn shade(
        &self,
        x: &Tensor,
        _points: &[DVec3],
        _dirs: &Tensor,
        _origins: &Tensor,
    ) -> Result<SurfaceShading> {
        let n = x.dim(0)?;
        let z = x.narrow(1, 2, 1)?.affine(1.0, 1.0)?;
        let rgb = z.broadcast_as((n, 3))?.contiguous()?;
        let zeros = Tensor::zeros((n, 3), x.dtype(), x.device())?;
        Ok(SurfaceShading {
            rgb: rgb.clone(),
            diffuse: rgb,
            specular: zeros.clone(),
            albedo: zeros.clone(),
            specular_albedo: zeros.clone(),
            roughness: zeros.narrow(1, 0, 1)?,
            normal: zeros.clone(),
            gradient: zeros,
        })
    }
}

fn camera() -> Camera {
    Camera::look_at(
        DVec3::new(0.2, -2.2, 0.6),
        DVec3::ZERO,
        DVec3::Z,
        40.0,
        40,
        40,
    )
}

fn render(field: &SphereField, blend: bool, chunk: Option<usize>) -> Result<PatchRender> {
    let cfg = RunConfig::paper().stage2;
    let cam = camera();
    let window = PixelWindow {
        x0: 0,
        y0: 0,
        width: 40,
        height: 40,
    };
    let options = PatchOptions {
        intersect: &cfg.intersect,
        skip: None,
        edges: &cfg.edges,
        blend_edges: blend,
        chunk,
        pose: None,
    };
    render_patch(field, field, &Height, &cam, &window, &options)
}

fn rows(t: &Tensor) -> Vec<[f64; 3]> {
    t.to_vec2::<f64>()
        .unwrap()
        .into_iter()
        .map(|r| [r[0], r[1], r[2]])
        .collect()
}

#[test]
fn pixels_take_their_hits_colours_and_edge_pixels_the_blend() -> Result<()> {
    let field = SphereField::new(DVec3::ZERO, 0.6, DType::F64, &Device::Cpu)?;
    let cam = camera();
    let plain = render(&field, false, None)?;
    let colors = rows(&plain.color);
    let hits = plain.hits.mask();
    assert!(hits.iter().any(|&h| h) && hits.iter().any(|&h| !h));
    assert_eq!(plain.covered, hits);
    for (k, c) in colors.iter().enumerate() {
        let want = if hits[k] {
            plain.hits.points[k].z + 1.0
        } else {
            0.0
        };
        assert!(
            c.iter().all(|v| (v - want).abs() < 1e-12),
            "pixel {k}: {c:?} vs {want}"
        );
    }
    assert_eq!(plain.centre_hits, hits.iter().filter(|&&h| h).count());
    assert!(!plain.edges.is_empty(), "the silhouette is in view");

    // Blended: edge pixels take w c_in + (1 − w) c_out; the other pixels are unchanged.
    let blended = render(&field, true, None)?;
    let b = rows(&blended.color);
    let w = blended.edges.weights.flatten_all()?.to_vec1::<f64>()?;
    let at = |u: iron_core::DVec2| -> f64 {
        let ray = cam.ray(u.x, u.y);
        let m = -ray.origin.dot(ray.dir);
        let disc = 0.36 - (ray.origin.length_squared() - m * m);
        if m > 0.0 && disc > 0.0 {
            ray.at(m - disc.sqrt()).z + 1.0
        } else {
            0.0
        }
    };
    let r = RunConfig::paper().stage2.edges.disk_radius;
    let mut edge = vec![false; colors.len()];
    for (k, p) in blended.edges.pixels.iter().enumerate() {
        edge[p.index] = true;
        let want = w[k] * at(p.inside_point(r)) + (1.0 - w[k]) * at(p.outside_point(r));
        assert!(
            (b[p.index][0] - want).abs() < 1e-6,
            "edge pixel {}: {} vs {want}",
            p.index,
            b[p.index][0]
        );
        assert!(blended.covered[p.index]);
    }
    for k in (0..colors.len()).filter(|&k| !edge[k]) {
        assert_eq!(b[k], colors[k], "pixel {k}");
    }

    // In chunks: the same colours, detached.
    let chunked = render(&field, false, Some(7))?;
    assert!(!chunked.color.track_op());
    assert_eq!(rows(&chunked.color), colors);
    Ok(())
}
