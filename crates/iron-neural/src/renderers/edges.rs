//! Edge-aware sampling of IRON's stage 2 (docs/method.md §4, steps 1–4): what makes silhouettes
//! sharp without masks, by giving the silhouette position a gradient.
//!
//! On a patch (a [`PixelWindow`] of one camera) whose pixel rays were intersected with
//! [`crate::renderers::surface::intersect`]:
//! 1. [`edge_candidates`]: the Sobel magnitude ([`sobel_magnitude`]: kernel / 8, replicate
//!    padding, `√(gx² + gy² + 1e-6)`) of the patch z-depth (camera-space z of the hit, 0 at
//!    misses) exceeds `τ` ([`EdgeConfig::depth_threshold`], 1e-2) at a hit pixel.
//! 2. [`surface_walk`] (no gradient) from each candidate's hit point `p`, at most `K` = 16 steps:
//!    `v` = unit vector to the camera, `q = n̂·v`; if `|q| ≤ δ` (5e-2) `p` is an edge point; else
//!    `w = normalize(n̂ − v/q)` (the direction in the tangent plane along which `q` goes to 0),
//!    `w ← w − S(p) n̂` (pulls the walk back onto the surface), `p ← p + ε w`, `ε` = 1e-3.
//!    Points not found within `K` steps are dropped.
//! 3. [`edge_pixels`]: edge points are projected; those inside the window are kept, one per
//!    pixel — **the one whose projection lies closest to the pixel centre** wins (ties: the
//!    earlier candidate in row-major order), since it gives the best local straight-line model of
//!    the silhouette at the centre. Those pixels are the edge pixels.
//! 4. [`blend_weights`]: each edge point is re-parametrized, `x_θ = x − n/(nᵀn) · S_θ(x)`
//!    (value `x`, `n = ∇S` detached; implemented as `S_θ − sg[S_θ]` so that the value is exactly
//!    `x` even where the walk left `S` slightly off 0), and projected with the camera's K, R, t as
//!    tensors to a differentiable image position `u_e`. `n2` is the unit image-plane direction of
//!    the normal (the projection's Jacobian at `x` applied to `n̂`; it points from the inside of
//!    the silhouette to the outside). With the pixel centre `c_p` and disk radius `r` (0.707), the
//!    inside ray goes through `c_p − r n2` and the outside ray through `c_p + r n2`, and the pixel
//!    colour is `w c_in + (1 − w) c_out` with `d = (u_e − c_p)·n2` and `w` the area fraction of
//!    the disk of radius `r` around `c_p` on the inside of the line through `u_e` normal to `n2`
//!    ([`disk_coverage`], the exact circular-segment area: `w(d) + w(−d) = 1`, `w(0) = 1/2`,
//!    0 / 1 beyond `∓r`; IRON's code saturates `w` at 1/2 for `d < 0`, which this does not).
//!
//! Image coordinates are continuous OpenCV pixel coordinates of the full image (x right, y down,
//! pixel `(i, j)` covers `[i, i+1) × [j, j+1)`, centre `(i + 0.5, j + 0.5)`), not of the patch.
//! [`sample_edges`] runs all four steps and returns the edge pixels, their inside/outside rays and
//! the differentiable weights; [`blend`] mixes the two shaded colours. [`EdgeConfig::enabled`]
//! (`--no-edge-sampling` sets it to false) turns the whole thing off.

use anyhow::{Result, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::camera::{Camera, Ray};
use iron_core::{DMat3, DVec2, DVec3};
use serde::{Deserialize, Serialize};

use crate::fields::{Sdf, SdfRequest};
use crate::pixel_sampler::PatchDraw;
use crate::renderers::surface::{SurfaceHits, check_points, eval_sdf_gradient, points_tensor};

/// Settings of edge-aware sampling (docs/method.md §4; `stage2.edges` of the run's config, whose
/// `paper` preset holds IRON's values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EdgeConfig {
    /// Edge sampling on (true); `--no-edge-sampling` turns it off: every pixel is then shaded by
    /// its own centre ray only.
    pub enabled: bool,
    /// Sobel-magnitude threshold `τ` on the z-depth (1e-2, scene units per pixel).
    pub depth_threshold: f64,
    /// Walk steps at most, `K` (16).
    pub max_steps: usize,
    /// Tangency threshold `δ` on `|n̂·v|` (5e-2).
    pub tangency: f64,
    /// Walk step length `ε` (1e-3, scene units).
    pub step: f64,
    /// Radius `r` of the pixel disk, in pixels (0.707 ≈ half the pixel diagonal).
    pub disk_radius: f64,
    /// Largest number of points per SDF evaluation of the walk.
    pub max_points_per_eval: usize,
}

impl EdgeConfig {
    /// Checks that the settings can run.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.depth_threshold.is_finite() && self.depth_threshold >= 0.0,
            "depth_threshold must be finite and non-negative, got {}",
            self.depth_threshold
        );
        ensure!(
            self.tangency.is_finite() && (0.0..1.0).contains(&self.tangency),
            "tangency must lie in [0, 1), got {}",
            self.tangency
        );
        ensure!(
            self.step.is_finite() && self.step > 0.0,
            "step must be positive, got {}",
            self.step
        );
        ensure!(
            self.disk_radius.is_finite() && self.disk_radius > 0.0,
            "disk_radius must be positive, got {}",
            self.disk_radius
        );
        ensure!(
            self.max_points_per_eval >= 1,
            "max_points_per_eval must be at least 1"
        );
        Ok(())
    }
}

/// A rectangle of pixels of one image: columns `x0..x0 + width`, rows `y0..y0 + height`.
/// Per-pixel data of the window is row-major (row `y0` first, left to right), as
/// [`PatchDraw::pixels`] orders it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PixelWindow {
    /// Column of the top-left pixel.
    pub x0: u32,
    /// Row of the top-left pixel.
    pub y0: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl PixelWindow {
    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Whether the window has no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The window's pixels `[column, row]`, row-major.
    pub fn pixels(&self) -> Vec<[u32; 2]> {
        let mut out = Vec::with_capacity(self.len());
        for j in self.y0..self.y0 + self.height {
            for i in self.x0..self.x0 + self.width {
                out.push([i, j]);
            }
        }
        out
    }

    /// The rays through the window's pixel centres, row-major.
    pub fn rays(&self, camera: &Camera) -> Vec<Ray> {
        self.pixels()
            .into_iter()
            .map(|[i, j]| camera.pixel_ray(i, j))
            .collect()
    }

    /// The row-major index of the pixel containing the continuous image point `u`, if inside.
    pub fn index_of(&self, u: DVec2) -> Option<usize> {
        let (fi, fj) = (u.x.floor(), u.y.floor());
        let (i, j) = (fi - self.x0 as f64, fj - self.y0 as f64);
        (i >= 0.0 && j >= 0.0 && i < self.width as f64 && j < self.height as f64)
            .then(|| j as usize * self.width as usize + i as usize)
    }

    /// The image pixel `[column, row]` of row-major index `k`.
    pub fn pixel(&self, k: usize) -> [u32; 2] {
        let w = self.width as usize;
        [self.x0 + (k % w) as u32, self.y0 + (k / w) as u32]
    }
}

impl From<&PatchDraw> for PixelWindow {
    fn from(p: &PatchDraw) -> Self {
        Self {
            x0: p.x0,
            y0: p.y0,
            width: p.size,
            height: p.size,
        }
    }
}

/// Sobel gradient magnitude `√(gx² + gy² + 1e-6)` of a row-major `width x height` image, with
/// the kernels `[[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]] / 8` (and its transpose) and replicate
/// padding. With the /8 normalization a linear ramp of slope `a` per pixel gives `|g| = a`.
pub fn sobel_magnitude(img: &[f64], width: usize, height: usize) -> Result<Vec<f64>> {
    ensure!(
        img.len() == width * height,
        "image of {} values is not {width}x{height}",
        img.len()
    );
    let at = |i: isize, j: isize| {
        let i = i.clamp(0, width as isize - 1) as usize;
        let j = j.clamp(0, height as isize - 1) as usize;
        img[j * width + i]
    };
    let mut out = Vec::with_capacity(img.len());
    for j in 0..height as isize {
        for i in 0..width as isize {
            let gx = (at(i + 1, j - 1) + 2.0 * at(i + 1, j) + at(i + 1, j + 1)
                - at(i - 1, j - 1)
                - 2.0 * at(i - 1, j)
                - at(i - 1, j + 1))
                / 8.0;
            let gy = (at(i - 1, j + 1) + 2.0 * at(i, j + 1) + at(i + 1, j + 1)
                - at(i - 1, j - 1)
                - 2.0 * at(i, j - 1)
                - at(i + 1, j - 1))
                / 8.0;
            out.push((gx * gx + gy * gy + 1e-6).sqrt());
        }
    }
    Ok(out)
}

/// Step 1: row-major indices of the hit pixels whose z-depth Sobel magnitude exceeds `tau`.
/// `depth` is the camera-space z of each pixel's hit, 0 at misses; `hit` the hit mask.
pub fn edge_candidates(
    depth: &[f64],
    hit: &[bool],
    width: usize,
    height: usize,
    tau: f64,
) -> Result<Vec<usize>> {
    ensure!(
        hit.len() == depth.len(),
        "{} hit flags for {} depths",
        hit.len(),
        depth.len()
    );
    let mag = sobel_magnitude(depth, width, height)?;
    Ok((0..depth.len())
        .filter(|&k| hit[k] && mag[k] > tau)
        .collect())
}

/// A point found by the surface walk, with the quantities of its last step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgePoint {
    /// The point (scene units).
    pub point: DVec3,
    /// Unit SDF normal `n̂` at the point.
    pub normal: DVec3,
    /// `q = n̂·v` at the point, `|q| ≤ δ`.
    pub cos: f64,
    /// SDF value at the point.
    pub sdf: f64,
    /// Walk steps taken (0 when the start already was an edge point).
    pub steps: usize,
}

/// Step 2: walks each start point (no gradient) towards the silhouette seen from `eye` (the
/// camera centre); `None` where no edge point was reached within [`EdgeConfig::max_steps`]
/// steps (or the walk direction is undefined: a normal exactly along the view vector, or a
/// degenerate gradient). All active points are evaluated in one batched call per step.
pub fn surface_walk(
    field: &dyn Sdf,
    eye: DVec3,
    starts: &[DVec3],
    cfg: &EdgeConfig,
) -> Result<Vec<Option<EdgePoint>>> {
    cfg.validate()?;
    let mut out = vec![None; starts.len()];
    let mut active: Vec<(usize, DVec3)> = starts.iter().copied().enumerate().collect();
    for step in 0..=cfg.max_steps {
        if active.is_empty() {
            break;
        }
        let pts: Vec<DVec3> = active.iter().map(|&(_, p)| p).collect();
        let (s, g) = eval_sdf_gradient(field, &pts, cfg.max_points_per_eval)?;
        let mut next = Vec::with_capacity(active.len());
        for (k, &(idx, p)) in active.iter().enumerate() {
            let (gn, to_eye) = (g[k].length(), (eye - p).length());
            if !(gn > 1e-12 && to_eye > 1e-12 && s[k].is_finite()) {
                continue;
            }
            let n = g[k] / gn;
            let v = (eye - p) / to_eye;
            let q = n.dot(v);
            if q.abs() <= cfg.tangency {
                out[idx] = Some(EdgePoint {
                    point: p,
                    normal: n,
                    cos: q,
                    sdf: s[k],
                    steps: step,
                });
                continue;
            }
            if step == cfg.max_steps {
                continue;
            }
            let w = n - v / q;
            let wl = w.length();
            if wl.is_nan() || wl <= 1e-12 {
                continue;
            }
            let w = w / wl - s[k] * n;
            next.push((idx, p + cfg.step * w));
        }
        active = next;
    }
    Ok(out)
}

/// An edge pixel (step 3) with everything step 4 needs, on the host.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgePixel {
    /// The pixel `[column, row]` in the full image.
    pub pixel: [u32; 2],
    /// Its row-major index in the window.
    pub index: usize,
    /// The edge point that won the pixel.
    pub edge: EdgePoint,
    /// The edge point's projection (continuous image coordinates).
    pub image_pos: DVec2,
    /// Unit image-plane direction `n2` of the normal: from the inside of the silhouette outwards.
    pub normal_2d: DVec2,
    /// The pixel centre `c_p = (i + 0.5, j + 0.5)`.
    pub center: DVec2,
}

impl EdgePixel {
    /// Image point of the inside ray, `c_p − r n2`.
    pub fn inside_point(&self, r: f64) -> DVec2 {
        self.center - r * self.normal_2d
    }

    /// Image point of the outside ray, `c_p + r n2`.
    pub fn outside_point(&self, r: f64) -> DVec2 {
        self.center + r * self.normal_2d
    }
}

/// The image-plane direction of the world direction `dir` at world point `p`: the Jacobian of
/// the projection at `p` applied to `dir`, normalized; `None` when `p` is behind the camera or
/// the direction projects to (almost) nothing.
pub fn image_direction(camera: &Camera, p: DVec3, dir: DVec3) -> Option<DVec2> {
    let pc = camera.rotation * p + camera.translation;
    if pc.z <= 1e-12 {
        return None;
    }
    let q = camera.k * pc;
    let dq = camera.k * (camera.rotation * dir);
    let du = DVec2::new(dq.x * q.z - q.x * dq.z, dq.y * q.z - q.y * dq.z) / (q.z * q.z);
    let l = du.length();
    (l > 1e-12 * (1.0 + q.truncate().length() / q.z)).then(|| du / l)
}

/// Step 3: projects the edge points into `window` and keeps one per pixel (the one whose
/// projection is closest to the pixel centre; ties go to the earlier point). Returned in
/// row-major pixel order.
pub fn edge_pixels(
    camera: &Camera,
    window: &PixelWindow,
    points: &[Option<EdgePoint>],
) -> Vec<EdgePixel> {
    let mut best: Vec<Option<(f64, EdgePixel)>> = vec![None; window.len()];
    for e in points.iter().flatten() {
        let Some((u, _)) = camera.project(e.point) else {
            continue;
        };
        let Some(index) = window.index_of(u) else {
            continue;
        };
        let Some(n2) = image_direction(camera, e.point, e.normal) else {
            continue;
        };
        let pixel = window.pixel(index);
        let center = DVec2::new(pixel[0] as f64 + 0.5, pixel[1] as f64 + 0.5);
        let dist = (u - center).length();
        if best[index].is_none_or(|(d, _)| dist < d) {
            best[index] = Some((
                dist,
                EdgePixel {
                    pixel,
                    index,
                    edge: *e,
                    image_pos: u,
                    normal_2d: n2,
                    center,
                },
            ));
        }
    }
    best.into_iter().flatten().map(|(_, e)| e).collect()
}

/// Area fraction of the disk of radius `r` lying on the inside of a line at signed distance `d`
/// from its centre (inside = the half-plane `s < d` along the line's normal), i.e. the exact
/// circular-segment formula `w = (acos(−ρ) + ρ √(1 − ρ²)) / π`, `ρ = clamp(d / r, −1, 1)`.
/// `w(d) + w(−d) = 1`, `w(0) = 1/2`, `w = 0` for `d ≤ −r` and `1` for `d ≥ r`.
pub fn disk_coverage(d: f64, r: f64) -> f64 {
    let rho = (d / r).clamp(-1.0, 1.0);
    ((-rho).acos() + rho * (1.0 - rho * rho).max(0.0).sqrt()) / std::f64::consts::PI
}

/// `dw/dd` of [`disk_coverage`]: the chord length over the disk area, `2 √(1 − ρ²) / (π r)`
/// (0 beyond `±r`).
pub fn disk_coverage_derivative(d: f64, r: f64) -> f64 {
    let rho = d / r;
    if rho.abs() >= 1.0 {
        0.0
    } else {
        2.0 * (1.0 - rho * rho).sqrt() / (std::f64::consts::PI * r)
    }
}

/// The camera's K, R, t as tensors, for differentiable projection.
#[derive(Clone, Debug)]
pub struct CameraTensors {
    /// Intrinsics transposed, `Kᵀ` `[3, 3]` (points are rows).
    pub k_t: Tensor,
    /// World-to-camera rotation transposed, `Rᵀ` `[3, 3]`.
    pub r_t: Tensor,
    /// Translation `t` `[1, 3]`.
    pub t: Tensor,
}

impl CameraTensors {
    /// The tensors of `camera` in `dtype` on `device`.
    pub fn new(camera: &Camera, dtype: DType, device: &Device) -> Result<Self> {
        let mat = |m: DMat3| -> Result<Tensor> {
            // Row-major Mᵀ: its rows are the columns of M.
            let cols = m.to_cols_array();
            Ok(Tensor::from_vec(cols.to_vec(), (3, 3), device)?.to_dtype(dtype)?)
        };
        Ok(Self {
            k_t: mat(camera.k)?,
            r_t: mat(camera.rotation)?,
            t: Tensor::from_vec(camera.translation.to_array().to_vec(), (1, 3), device)?
                .to_dtype(dtype)?,
        })
    }

    /// Differentiable projection of world points `x` `[N, 3]` to continuous image coordinates
    /// `[N, 2]` (OpenCV axes, pixel centres at +0.5): `u = (K (R x + t))_{xy} / (K (R x + t))_z`.
    pub fn project(&self, x: &Tensor) -> Result<Tensor> {
        check_points("projected points", x)?;
        let pc = x.matmul(&self.r_t)?.broadcast_add(&self.t)?;
        let q = pc.matmul(&self.k_t)?;
        Ok(q.narrow(1, 0, 2)?.broadcast_div(&q.narrow(1, 2, 1)?)?)
    }
}

/// The edge-point re-parametrization `x_θ = x − n/(nᵀn) · (S_θ(x) − sg[S_θ(x)])`, `n = ∇S(x)`
/// detached: value `x` `[N, 3]`, derivative the normal motion of the level set through `x`.
pub fn reparametrize_edge_points(field: &dyn Sdf, x: &Tensor) -> Result<Tensor> {
    check_points("edge points", x)?;
    let x = x.detach();
    let out = field.eval(&x, SdfRequest::GRADIENT)?;
    let (s, n) = (&out.sdf, out.gradient()?.detach());
    let nn = n.sqr()?.sum_keepdim(1)?;
    let shift = (s - s.detach())?.broadcast_div(&nn)?;
    Ok((x - n.broadcast_mul(&shift)?)?)
}

/// Step 4 for `edges`: the differentiable image positions `u_e` `[E, 2]`, signed distances
/// `d = (u_e − c_p)·n2` `[E, 1]` (pixels, positive when the centre lies inside the silhouette)
/// and blend weights `w` `[E, 1]` (the inside ray's share).
///
/// `w` carries the exact first derivative of [`disk_coverage`] through `d` (candle has no
/// `acos`, so it is built as `w(d₀) + w'(d₀) (d − sg[d])`: value and gradient exact, second
/// derivatives not). `n2` and `c_p` are constants.
pub fn blend_weights(
    field: &dyn Sdf,
    camera: &Camera,
    edges: &[EdgePixel],
    disk_radius: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (dtype, device) = (field.dtype(), field.device());
    let device = &device;
    let e = edges.len();
    let x = points_tensor(
        &edges.iter().map(|p| p.edge.point).collect::<Vec<_>>(),
        dtype,
        device,
    )?;
    let x_theta = reparametrize_edge_points(field, &x)?;
    let u_e = CameraTensors::new(camera, dtype, device)?.project(&x_theta)?;
    let flat2 = |f: &dyn Fn(&EdgePixel) -> DVec2| -> Result<Tensor> {
        let v: Vec<f64> = edges.iter().flat_map(|p| f(p).to_array()).collect();
        Ok(Tensor::from_vec(v, (e, 2), device)?.to_dtype(dtype)?)
    };
    let centers = flat2(&|p| p.center)?;
    let n2 = flat2(&|p| p.normal_2d)?;
    let d = (u_e.broadcast_sub(&centers)?.mul(&n2))?.sum_keepdim(1)?;
    let d0: Vec<f64> = d.detach().to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let col = |v: Vec<f64>| -> Result<Tensor> {
        Ok(Tensor::from_vec(v, (e, 1), device)?.to_dtype(dtype)?)
    };
    let w0 = col(d0.iter().map(|&d| disk_coverage(d, disk_radius)).collect())?;
    let dw = col(d0
        .iter()
        .map(|&d| disk_coverage_derivative(d, disk_radius))
        .collect())?;
    let w = (w0 + dw.mul(&(&d - d.detach())?)?)?;
    Ok((u_e, d, w))
}

/// What [`sample_edges`] returns for one window: `E` edge pixels.
#[derive(Clone, Debug)]
pub struct EdgeSamples {
    /// The edge pixels, row-major.
    pub pixels: Vec<EdgePixel>,
    /// Per edge pixel the ray through `c_p − r n2` (inside the silhouette).
    pub inside_rays: Vec<Ray>,
    /// Per edge pixel the ray through `c_p + r n2` (outside the silhouette).
    pub outside_rays: Vec<Ray>,
    /// Differentiable image positions `u_e` of the edge points `[E, 2]`.
    pub image_pos: Tensor,
    /// Signed distances `d = (u_e − c_p)·n2` `[E, 1]` (pixels).
    pub signed_distance: Tensor,
    /// Blend weights `w` `[E, 1]`: colour = `w c_in + (1 − w) c_out`.
    pub weights: Tensor,
    /// Number of Sobel candidates (step 1).
    pub candidates: usize,
    /// Number of candidates whose walk reached an edge point (step 2).
    pub found: usize,
}

impl EdgeSamples {
    /// No edge pixels (edge sampling off, or nothing found).
    pub fn empty(dtype: DType, device: &Device) -> Result<Self> {
        Ok(Self {
            pixels: Vec::new(),
            inside_rays: Vec::new(),
            outside_rays: Vec::new(),
            image_pos: Tensor::zeros((0, 2), dtype, device)?,
            signed_distance: Tensor::zeros((0, 1), dtype, device)?,
            weights: Tensor::zeros((0, 1), dtype, device)?,
            candidates: 0,
            found: 0,
        })
    }

    /// Number of edge pixels.
    pub fn len(&self) -> usize {
        self.pixels.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    /// Row-major window indices of the edge pixels.
    pub fn indices(&self) -> Vec<usize> {
        self.pixels.iter().map(|p| p.index).collect()
    }
}

/// Steps 1–4 on one window. `hits` are the intersections of the window's pixel-centre rays
/// ([`PixelWindow::rays`], row-major). The walk (step 2) queries `frozen`, the SDF bound to
/// detached parameter values; the re-parametrization (step 4) queries `field`, bound to the
/// differentiable ones (pass the same SDF twice where no gradient is wanted). Returns
/// [`EdgeSamples::empty`] when [`EdgeConfig::enabled`] is false.
pub fn sample_edges(
    field: &dyn Sdf,
    frozen: &dyn Sdf,
    camera: &Camera,
    window: &PixelWindow,
    hits: &SurfaceHits,
    cfg: &EdgeConfig,
) -> Result<EdgeSamples> {
    let (dtype, device) = (field.dtype(), field.device());
    let device = &device;
    cfg.validate()?;
    ensure!(
        hits.len() == window.len(),
        "{} hits for a window of {} pixels",
        hits.len(),
        window.len()
    );
    if !cfg.enabled {
        return EdgeSamples::empty(dtype, device);
    }
    let mask = hits.mask();
    let depth: Vec<f64> = (0..hits.len())
        .map(|k| {
            if mask[k] {
                camera.depth(hits.points[k])
            } else {
                0.0
            }
        })
        .collect();
    let cand = edge_candidates(
        &depth,
        &mask,
        window.width as usize,
        window.height as usize,
        cfg.depth_threshold,
    )?;
    let starts: Vec<DVec3> = cand.iter().map(|&k| hits.points[k]).collect();
    let walked = surface_walk(frozen, camera.center(), &starts, cfg)?;
    let found = walked.iter().flatten().count();
    let pixels = edge_pixels(camera, window, &walked);
    if pixels.is_empty() {
        return Ok(EdgeSamples {
            candidates: cand.len(),
            found,
            ..EdgeSamples::empty(dtype, device)?
        });
    }
    let r = cfg.disk_radius;
    let ray = |u: DVec2| camera.ray(u.x, u.y);
    let inside_rays = pixels.iter().map(|p| ray(p.inside_point(r))).collect();
    let outside_rays = pixels.iter().map(|p| ray(p.outside_point(r))).collect();
    let (image_pos, signed_distance, weights) = blend_weights(field, camera, &pixels, r)?;
    Ok(EdgeSamples {
        pixels,
        inside_rays,
        outside_rays,
        image_pos,
        signed_distance,
        weights,
        candidates: cand.len(),
        found,
    })
}

/// The blended edge-pixel colours `w c_in + (1 − w) c_out` `[E, C]` from weights `[E, 1]` and
/// the inside / outside colours `[E, C]`.
pub fn blend(weights: &Tensor, c_in: &Tensor, c_out: &Tensor) -> Result<Tensor> {
    ensure!(
        c_in.dims() == c_out.dims() && c_in.rank() == 2 && weights.dims() == [c_in.dim(0)?, 1],
        "blend: weights {:?}, inside {:?}, outside {:?}",
        weights.dims(),
        c_in.dims(),
        c_out.dims()
    );
    Ok((c_out + weights.broadcast_mul(&(c_in - c_out)?)?)?)
}
