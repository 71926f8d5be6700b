//! The stage-2 renderer (docs/method.md §4): a window of pixels rendered by sphere tracing, edge-
//! aware sampling and shading at the differentiable surface points. The one implementation of
//! "a pixel's colour" in stage 2, shared by training (a random patch, edges blended,
//! differentiable) and by whole-view rendering for validation, `iron render` and `iron eval`
//! (no blending, shaded in chunks without gradient).
//!
//! Per window ([`render_patch`]):
//! 1. **Intersection** of every pixel-centre ray, without gradient ([`intersect`], with the SDF
//!    bound to its detached parameters).
//! 2. **Edge-aware sampling** ([`sample_edges`]): edge pixels, their inside/outside rays and the
//!    blend weights, differentiable through the edge points.
//! 3. With `blend_edges`, the **intersection of the inside/outside rays** of the edge pixels.
//! 4. **Shading**: every hit (the centre hits, then the hits of the inside/outside rays) is moved
//!    to its differentiable surface point ([`differentiable_surface_points`]) and shaded by a
//!    [`SurfaceShader`], in one call or, with `chunk`, in detached chunks.
//! 5. **Assembly**: a pixel's colour is its centre hit's (black where the ray misses) or, for an
//!    edge pixel, `w c_in + (1 − w) c_out` of its inside and outside rays' ([`blend`]).

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::{Camera, Ray};

use crate::calibration::pose::PoseMotion;
use crate::fields::Sdf;
use crate::occupancy::OccupancyGrid;
use crate::renderers::edges::{EdgeConfig, EdgeSamples, PixelWindow, blend, sample_edges};
use crate::renderers::surface::{
    IntersectConfig, IntersectQueries, SurfaceHits, differentiable_surface_points,
    intersect_skipping, points_tensor,
};

/// Everything the shading of `N` surface points produces, `[N, ·]` tensors (differentiable
/// unless shaded in detached chunks).
#[derive(Clone, Debug)]
pub struct SurfaceShading {
    /// Linear radiance towards the camera, diffuse + specular `[N, 3]`.
    pub rgb: Tensor,
    /// Diffuse lobe `[N, 3]` (linear).
    pub diffuse: Tensor,
    /// Specular lobe `[N, 3]` (linear).
    pub specular: Tensor,
    /// Diffuse albedo β `[N, 3]`.
    pub albedo: Tensor,
    /// Specular albedo κ `[N, 3]`.
    pub specular_albedo: Tensor,
    /// Roughness α `[N, 1]`.
    pub roughness: Tensor,
    /// Unit normal n̂ `[N, 3]`.
    pub normal: Tensor,
    /// Unnormalized ∇ₓS at the points `[N, 3]` (for the eikonal term).
    pub gradient: Tensor,
}

impl SurfaceShading {
    /// Every tensor detached.
    pub fn detach(&self) -> Self {
        Self {
            rgb: self.rgb.detach(),
            diffuse: self.diffuse.detach(),
            specular: self.specular.detach(),
            albedo: self.albedo.detach(),
            specular_albedo: self.specular_albedo.detach(),
            roughness: self.roughness.detach(),
            normal: self.normal.detach(),
            gradient: self.gradient.detach(),
        }
    }

    /// The rows of several shadings, in order.
    pub fn cat(parts: &[Self]) -> Result<Self> {
        let field = |f: fn(&Self) -> &Tensor| -> Result<Tensor> {
            let ts: Vec<&Tensor> = parts.iter().map(f).collect();
            Ok(Tensor::cat(&ts, 0)?)
        };
        Ok(Self {
            rgb: field(|s| &s.rgb)?,
            diffuse: field(|s| &s.diffuse)?,
            specular: field(|s| &s.specular)?,
            albedo: field(|s| &s.albedo)?,
            specular_albedo: field(|s| &s.specular_albedo)?,
            roughness: field(|s| &s.roughness)?,
            normal: field(|s| &s.normal)?,
            gradient: field(|s| &s.gradient)?,
        })
    }
}

/// How surface points are shaded: the materials and a light.
pub trait SurfaceShader {
    /// Shading of surface points `x` `[N, 3]` (differentiable) seen along unit ray directions
    /// `dirs` `[N, 3]` from the ray origins `origins` `[N, 3]`, with their host copy `points`.
    fn shade(
        &self,
        x: &Tensor,
        points: &[DVec3],
        dirs: &Tensor,
        origins: &Tensor,
    ) -> Result<SurfaceShading>;
}

/// Settings of a render.
#[derive(Clone, Copy, Debug)]
pub struct PatchOptions<'a> {
    /// The intersection.
    pub intersect: &'a IntersectConfig,
    /// Empty-space skipping of the intersections ([`intersect_skipping`]; `None`: none).
    pub skip: Option<&'a OccupancyGrid>,
    /// Edge-aware sampling (disabled: no edge pixels).
    pub edges: &'a EdgeConfig,
    /// Whether edge pixels take the blend of their inside and outside rays (training), or keep
    /// their centre ray's colour (whole-view renders, which only mark them).
    pub blend_edges: bool,
    /// Shade at most this many points per call, detaching each chunk (renders without
    /// gradient); `None`: one differentiable call.
    pub chunk: Option<usize>,
    /// The derivatives of the camera's pose correction, when it is learned (the camera passed
    /// to [`render_patch`] is then the corrected one): the shaded points slide on the surface
    /// as the rays move, and the shader sees the moving directions and origins. Edge pixels'
    /// blend weights do not follow the camera. Ignored with `chunk`.
    pub pose: Option<&'a PoseMotion>,
}

/// What [`render_patch`] returns for a window of `P` pixels (row-major).
#[derive(Clone, Debug)]
pub struct PatchRender {
    /// Linear colour of every pixel `[P, 3]`: its shaded centre hit, black where the centre ray
    /// misses, the blend of the inside and outside rays at edge pixels (with `blend_edges`).
    pub color: Tensor,
    /// Whether each pixel took a colour from the surface (a centre hit or a blended edge pixel).
    pub covered: Vec<bool>,
    /// The intersection of the pixel-centre rays.
    pub hits: SurfaceHits,
    /// The edge pixels.
    pub edges: EdgeSamples,
    /// SDF evaluations of the intersection of the edge pixels' inside/outside rays (empty
    /// without them).
    pub edge_ray_queries: IntersectQueries,
    /// The shaded points: the centre hits in pixel order (`centre_hits` of them), then the hits
    /// of the edge pixels' inside/outside rays. `None` when nothing was hit.
    pub shading: Option<SurfaceShading>,
    /// Number of centre hits, the first rows of `shading`.
    pub centre_hits: usize,
    /// Seconds of the phase without gradient (intersections and edge sampling).
    pub trace_seconds: f64,
}

impl PatchRender {
    /// The pixel (row-major index) of each centre hit, in the order of `shading`'s rows.
    pub fn centre_hit_pixels(&self) -> Vec<usize> {
        self.hits.hit_indices()
    }
}

/// Renders the pixels of `window` seen by `camera` (module docs). `sdf` is the SDF with its
/// differentiable parameters (the surface points and edge points move with it), `frozen` the
/// same SDF with their detached snapshot (intersections and the edge walk); pass the same SDF
/// twice where no gradient is wanted.
pub fn render_patch(
    sdf: &dyn Sdf,
    frozen: &dyn Sdf,
    shader: &dyn SurfaceShader,
    camera: &Camera,
    window: &PixelWindow,
    options: &PatchOptions<'_>,
) -> Result<PatchRender> {
    let start = Instant::now();
    let (dtype, dev) = (sdf.dtype(), sdf.device());
    let n_pix = window.len();
    let rays = window.rays(camera);
    let hits = intersect_skipping(frozen, &rays, options.intersect, options.skip)
        .context("intersecting the pixels")?;
    let edges = sample_edges(sdf, frozen, camera, window, &hits, options.edges)
        .context("edge-aware sampling")?;
    let extra_rays: Vec<Ray> = if options.blend_edges {
        edges
            .inside_rays
            .iter()
            .chain(&edges.outside_rays)
            .copied()
            .collect()
    } else {
        Vec::new()
    };
    let extra_hits = if extra_rays.is_empty() {
        None
    } else {
        Some(intersect_skipping(
            frozen,
            &extra_rays,
            options.intersect,
            options.skip,
        )?)
    };
    // Shaded points: the centre hits, then the hits of the inside/outside rays. Bank row 0 is
    // black (misses); row 1 + k is shaded point k.
    let mut shade_rays: Vec<Ray> = Vec::new();
    let mut shade_x0: Vec<DVec3> = Vec::new();
    let mut bank_row = |ray: &Ray, h: &SurfaceHits, r: usize| -> u32 {
        if h.is_hit(r) {
            shade_rays.push(*ray);
            shade_x0.push(h.points[r]);
            shade_rays.len() as u32
        } else {
            0
        }
    };
    let centre_rows: Vec<u32> = (0..n_pix).map(|p| bank_row(&rays[p], &hits, p)).collect();
    let e = if extra_hits.is_some() { edges.len() } else { 0 };
    let (in_rows, out_rows): (Vec<u32>, Vec<u32>) = match &extra_hits {
        Some(h) => (
            (0..e).map(|k| bank_row(&extra_rays[k], h, k)).collect(),
            (0..e)
                .map(|k| bank_row(&extra_rays[e + k], h, e + k))
                .collect(),
        ),
        None => (Vec::new(), Vec::new()),
    };
    let centre_hits = centre_rows.iter().filter(|&&r| r > 0).count();
    let trace_seconds = start.elapsed().as_secs_f64();

    let shading = if shade_x0.is_empty() {
        None
    } else {
        Some(shade_points(sdf, shader, &shade_rays, &shade_x0, options)?)
    };
    let zero = Tensor::zeros((1, 3), dtype, &dev)?;
    let bank = match &shading {
        Some(s) => Tensor::cat(&[&zero, &s.rgb], 0)?,
        None => zero,
    };
    let bank_len = bank.dim(0)? as u32;
    let mut pixel_rows = centre_rows;
    let full = if e > 0 {
        let idx = |v: &[u32]| Tensor::from_vec(v.to_vec(), v.len(), &dev);
        let c_in = bank.index_select(&idx(&in_rows)?, 0)?;
        let c_out = bank.index_select(&idx(&out_rows)?, 0)?;
        let blended = blend(&edges.weights, &c_in, &c_out)?;
        for (k, p) in edges.pixels.iter().enumerate() {
            pixel_rows[p.index] = bank_len + k as u32;
        }
        Tensor::cat(&[&bank, &blended], 0)?
    } else {
        bank
    };
    let covered = pixel_rows.iter().map(|&r| r > 0).collect();
    let rows = Tensor::from_vec(pixel_rows, n_pix, &dev)?;
    Ok(PatchRender {
        color: full.index_select(&rows, 0)?,
        covered,
        hits,
        edges,
        edge_ray_queries: extra_hits.map(|h| h.queries).unwrap_or_default(),
        shading,
        centre_hits,
        trace_seconds,
    })
}

/// Shading of hits `x0` of `rays`: at the differentiable surface points (moving with the
/// camera's `options.pose`), in one call; with `options.chunk`, at the hits themselves (the same
/// values; no gradient is kept) in detached chunks of at most that many points.
fn shade_points(
    sdf: &dyn Sdf,
    shader: &dyn SurfaceShader,
    rays: &[Ray],
    x0: &[DVec3],
    options: &PatchOptions<'_>,
) -> Result<SurfaceShading> {
    let (dtype, dev) = (sdf.dtype(), sdf.device());
    match options.chunk {
        None => {
            let (origins, dirs) = ray_tensors(rays, dtype, &dev)?;
            let x0_t = points_tensor(x0, dtype, &dev)?;
            match options.pose {
                None => {
                    let x = differentiable_surface_points(sdf, &x0_t, &dirs, None)?;
                    shader.shade(&x, x0, &dirs, &origins)
                }
                Some(motion) => {
                    let turn = motion.of_directions(&dirs)?;
                    let depth = (&x0_t - &origins)?.mul(&dirs)?.sum_keepdim(1)?;
                    let ray_motion = turn
                        .broadcast_mul(&depth)?
                        .broadcast_add(&motion.translation)?;
                    let x = differentiable_surface_points(sdf, &x0_t, &dirs, Some(&ray_motion))?;
                    let dirs = (&dirs + turn)?;
                    let origins = origins.broadcast_add(&motion.translation)?;
                    shader.shade(&x, x0, &dirs, &origins)
                }
            }
        }
        Some(c) => {
            let c = c.max(1);
            let parts = rays
                .chunks(c)
                .zip(x0.chunks(c))
                .map(|(r, x0)| {
                    let (origins, dirs) = ray_tensors(r, dtype, &dev)?;
                    let x = points_tensor(x0, dtype, &dev)?;
                    Ok(shader.shade(&x, x0, &dirs, &origins)?.detach())
                })
                .collect::<Result<Vec<_>>>()?;
            SurfaceShading::cat(&parts)
        }
    }
}

/// The origins and the unit directions of `rays` as `[N, 3]` tensors.
pub fn ray_tensors(rays: &[Ray], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
    let origins = points_tensor(
        &rays.iter().map(|r| r.origin).collect::<Vec<_>>(),
        dtype,
        dev,
    )?;
    let dirs = points_tensor(&rays.iter().map(|r| r.dir).collect::<Vec<_>>(), dtype, dev)?;
    Ok((origins, dirs))
}
