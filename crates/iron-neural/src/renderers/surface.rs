//! Ray–surface intersection of IRON's stage 2 (docs/method.md §4, "Intersection" and
//! "Differentiable intersection").
//!
//! 1. [`intersect`] finds the first zero crossing of the SDF along each ray **without
//!    gradient**: ray vs unit sphere; sphere tracing from the entry point (at most
//!    [`IntersectConfig::max_steps`] steps, converged when `|S| ≤ converge_eps`); rays that did
//!    not converge get [`IntersectConfig::dense_samples`] uniform samples on the remaining segment
//!    (from the last point with `S > 0` to the sphere exit; for a ray whose trace left the unit
//!    sphere, the whole chord, since a learned SDF that overestimates distances can make the
//!    trace jump over a thin part), the first sign change `+ → −` is bracketed and bisected until
//!    the bracket is at most
//!    [`IntersectConfig::bisect_tol`] long (the returned depth is the bracket midpoint, so it lies
//!    within `bisect_tol / 2` of the sign change along the ray). Rays that miss the unit sphere or
//!    show no sign change are background. All rays are processed at once: every SDF evaluation is
//!    one batched tensor call over the active rays (split in chunks of
//!    [`IntersectConfig::max_points_per_eval`]); the bookkeeping is on the host in `f64`.
//! 2. [`differentiable_surface_points`] turns the constant hits `x0` into
//!    `x_θ = x0 + d · (S_θ(x0) − sg[S_θ(x0)]) / max(−d·∇S, 1e-4)`: its value is `x0`, its first
//!    derivative with respect to the SDF parameters moves the point along the ray by exactly the
//!    amount the surface crossing moves (implicit function theorem on `S(o + t d; θ) = 0`:
//!    `dt/dθ = −(∂S/∂θ)/(d·∇S) = (∂S/∂θ)/(−d·∇S)`).
//!
//!    **Sign**: the form `x0 − d · (…)/max(−d·∇S, 1e-4)` seen in write-ups of the method moves
//!    the point the wrong way with the positive denominator `−d·∇S` (a sphere whose radius
//!    grows would push its hit away from the camera); it is `x0 − d (…)/(d·∇S)` with the signed
//!    denominator rewritten without flipping the sign. This module uses the correct sign
//!    (docs/method.md §4), which the finite-difference tests of `tests/stage2_intersection.rs`
//!    check.
//!
//! Everything is written against [`Sdf`]: a network bound to parameter values
//! ([`crate::fields::BoundSdf`]) or the analytic [`SphereField`] (a sphere whose radius may be a
//! trainable [`Var`], used by tests).
//! Points are `[N, 3]` rows in world (normalized scene) coordinates; depths `t` are distances
//! along unit ray directions.

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor, Var};
use iron_core::DVec3;
use iron_core::camera::Ray;
use serde::{Deserialize, Serialize};

use crate::fields::{Sdf, SdfOutput, SdfRequest};
use crate::occupancy::{OccupancyGrid, Span};

/// Smallest value of the denominator `−d·∇S` of the differentiable intersection (docs/method.md
/// §4): keeps grazing hits from producing huge derivatives.
pub const MIN_RAY_COS: f64 = 1e-4;

/// The exact SDF of a sphere, `S(x) = ‖x − c‖ − r`, with a radius that may be a trainable
/// variable (a one-element [`Var`], `[]` or `[1]`) so that tests can differentiate through the
/// renderer with respect to it. The gradient is `(x − c)/‖x − c‖` (undefined at the centre).
pub struct SphereField {
    /// Centre of the sphere (constant).
    pub center: DVec3,
    /// Radius, a one-element variable of the dtype the field is evaluated in.
    pub radius: Var,
}

impl SphereField {
    /// A sphere of radius `radius` at `center`, the radius a `[1]` variable of `dtype`.
    pub fn new(center: DVec3, radius: f64, dtype: DType, device: &Device) -> Result<Self> {
        let radius = Var::from_tensor(&Tensor::new(&[radius], device)?.to_dtype(dtype)?)?;
        Ok(Self { center, radius })
    }

    /// The current radius.
    pub fn radius_value(&self) -> Result<f64> {
        Ok(self
            .radius
            .as_tensor()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?[0])
    }

    fn offset(&self, x: &Tensor) -> Result<Tensor> {
        let c = Tensor::new(&[self.center.to_array()], x.device())?.to_dtype(x.dtype())?;
        Ok(x.broadcast_sub(&c)?)
    }

    fn radius_row(&self) -> Result<Tensor> {
        Ok(self.radius.as_tensor().reshape((1, 1))?)
    }
}

impl Sdf for SphereField {
    /// S and ∇ₓS, differentiable with respect to the radius; the sphere has no feature.
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        check_points("sphere SDF input", x)?;
        ensure!(!request.feature, "the analytic sphere has no feature");
        let off = self.offset(x)?;
        let len = off.sqr()?.sum_keepdim(1)?.sqrt()?;
        let gradient = if request.gradient {
            Some(off.broadcast_div(&len)?)
        } else {
            None
        };
        Ok(SdfOutput {
            sdf: len.broadcast_sub(&self.radius_row()?)?,
            feature: None,
            gradient,
            laplacian: None,
        })
    }

    fn dtype(&self) -> DType {
        self.radius.dtype()
    }

    fn device(&self) -> Device {
        self.radius.device().clone()
    }
}

/// Checks that `x` is an `[N, 3]` point tensor.
pub(crate) fn check_points(what: &str, x: &Tensor) -> Result<usize> {
    match x.dims() {
        &[n, 3] => Ok(n),
        dims => anyhow::bail!("{what}: expected [N, 3], got {dims:?}"),
    }
}

/// Settings of the intersection (docs/method.md §4; `stage2.intersect` of the run's config, whose
/// `paper` preset holds IRON's values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IntersectConfig {
    /// Sphere-tracing steps `t ← t + S` at most (16).
    pub max_steps: usize,
    /// A ray has converged when `|S(o + t d)| ≤ converge_eps` (5e-5).
    pub converge_eps: f64,
    /// Uniform samples on the remaining segment of a ray that did not converge (128), including
    /// both ends of the segment.
    pub dense_samples: usize,
    /// Bisection stops when the bracket around the sign change is at most this long along the
    /// ray (1e-4, scene units); the depth returned is the bracket's midpoint, i.e. within
    /// `bisect_tol / 2` of the crossing of the piecewise-monotone SDF.
    pub bisect_tol: f64,
    /// Largest number of points per SDF evaluation (memory bound of the dense sampling).
    pub max_points_per_eval: usize,
    /// Rays whose sphere trace leaves the unit sphere without a crossing get the dense search
    /// of their whole chord (true): robust to SDFs that overestimate distances, but every ray
    /// that passes beside the object then costs `dense_samples` evaluations, which dominates
    /// an iteration on a CPU (`iron bench stage2`). False: such rays are background, as in
    /// IDR/IRON's tracer (which treats a trace that reaches the far end as a miss).
    pub exit_search: bool,
}

impl IntersectConfig {
    /// Checks that the settings can run.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.converge_eps.is_finite() && self.converge_eps >= 0.0,
            "converge_eps must be finite and non-negative, got {}",
            self.converge_eps
        );
        ensure!(
            self.dense_samples >= 2,
            "dense_samples must be at least 2, got {}",
            self.dense_samples
        );
        ensure!(
            self.bisect_tol.is_finite() && self.bisect_tol > 0.0,
            "bisect_tol must be positive, got {}",
            self.bisect_tol
        );
        ensure!(
            self.max_points_per_eval >= 1,
            "max_points_per_eval must be at least 1"
        );
        Ok(())
    }
}

/// How a ray's hit was found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HitKind {
    /// The ray misses the unit sphere, or shows no `+ → −` sign change of S on it: background.
    Miss,
    /// Sphere tracing converged (`|S| ≤ converge_eps`).
    Traced,
    /// Dense sampling found a sign change, bisected to `bisect_tol`.
    Bisected,
}

/// The SDF evaluations one [`intersect`] call made, by phase: the workload of its no-gradient
/// network queries (`iron bench stage2` reports it, and `scripts/pytorch_reference.py` replays
/// it in the original's batches).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct IntersectQueries {
    /// Points of each sphere-tracing step: the rays still marching.
    pub tracing: Vec<usize>,
    /// Rays handed to the dense search (those that did not converge, overshoots included).
    pub dense_rays: usize,
    /// Points the dense search evaluated (each ray up to the end of the round of samples that
    /// holds its first sign change).
    pub dense_points: usize,
    /// Points of each bisection step: the brackets still open.
    pub bisection: Vec<usize>,
    /// Rays through the unit sphere whose path crosses no occupied cell of the skipping grid:
    /// background without an evaluation ([`intersect_skipping`]).
    pub empty_rays: usize,
}

impl IntersectQueries {
    /// Points evaluated by sphere tracing, all steps.
    pub fn tracing_points(&self) -> usize {
        self.tracing.iter().sum()
    }

    /// Points evaluated by bisection, all steps.
    pub fn bisection_points(&self) -> usize {
        self.bisection.iter().sum()
    }

    /// All points evaluated.
    pub fn total(&self) -> usize {
        self.tracing_points() + self.dense_points + self.bisection_points()
    }
}

/// The result of [`intersect`] for `R` rays (host, `f64`, no gradient).
#[derive(Clone, Debug, PartialEq)]
pub struct SurfaceHits {
    /// How each ray ended.
    pub kind: Vec<HitKind>,
    /// Depth along the unit direction of each hit; `f64::INFINITY` for misses.
    pub t: Vec<f64>,
    /// Hit points `o + t d`; `DVec3::ZERO` for misses.
    pub points: Vec<DVec3>,
    /// The SDF evaluations that found them.
    pub queries: IntersectQueries,
}

impl SurfaceHits {
    /// Number of rays.
    pub fn len(&self) -> usize {
        self.kind.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.kind.is_empty()
    }

    /// Whether ray `r` hit the surface.
    pub fn is_hit(&self, r: usize) -> bool {
        self.kind[r] != HitKind::Miss
    }

    /// The hit mask, one `bool` per ray.
    pub fn mask(&self) -> Vec<bool> {
        self.kind.iter().map(|k| *k != HitKind::Miss).collect()
    }

    /// Indices of the rays that hit.
    pub fn hit_indices(&self) -> Vec<usize> {
        (0..self.len()).filter(|&r| self.is_hit(r)).collect()
    }

    /// The hit mask as an `[R, 1]` tensor of 0/1 in `dtype`.
    pub fn mask_tensor(&self, dtype: DType, device: &Device) -> Result<Tensor> {
        let m: Vec<f64> = self
            .mask()
            .iter()
            .map(|&h| f64::from(u8::from(h)))
            .collect();
        Ok(Tensor::from_vec(m, (self.len(), 1), device)?.to_dtype(dtype)?)
    }
}

/// Points as an `[N, 3]` tensor of `dtype` on `device`.
pub fn points_tensor(points: &[DVec3], dtype: DType, device: &Device) -> Result<Tensor> {
    let flat: Vec<f64> = points.iter().flat_map(|p| p.to_array()).collect();
    Ok(Tensor::from_vec(flat, (points.len(), 3), device)?.to_dtype(dtype)?)
}

/// An `[N, 3]` tensor as host points (detached, converted to `f64`).
pub fn tensor_points(x: &Tensor) -> Result<Vec<DVec3>> {
    check_points("points", x)?;
    Ok(x.detach()
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?
        .into_iter()
        .map(|r| DVec3::new(r[0], r[1], r[2]))
        .collect())
}

/// S at host points, without gradient, in chunks of at most `chunk` points.
pub(crate) fn eval_sdf(field: &dyn Sdf, points: &[DVec3], chunk: usize) -> Result<Vec<f64>> {
    let (dtype, device) = (field.dtype(), field.device());
    let mut out = Vec::with_capacity(points.len());
    for part in points.chunks(chunk.max(1)) {
        let s = field
            .eval(&points_tensor(part, dtype, &device)?, SdfRequest::VALUE)?
            .sdf;
        ensure!(
            s.dims() == [part.len(), 1],
            "SDF returned {:?} for {} points",
            s.dims(),
            part.len()
        );
        out.extend(
            s.detach()
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?,
        );
    }
    Ok(out)
}

/// S and ∇S at host points, without gradient, in chunks of at most `chunk` points.
pub(crate) fn eval_sdf_gradient(
    field: &dyn Sdf,
    points: &[DVec3],
    chunk: usize,
) -> Result<(Vec<f64>, Vec<DVec3>)> {
    let (dtype, device) = (field.dtype(), field.device());
    let mut s_out = Vec::with_capacity(points.len());
    let mut g_out = Vec::with_capacity(points.len());
    for part in points.chunks(chunk.max(1)) {
        let out = field.eval(&points_tensor(part, dtype, &device)?, SdfRequest::GRADIENT)?;
        let (s, g) = (&out.sdf, out.gradient()?);
        ensure!(
            s.dims() == [part.len(), 1] && g.dims() == [part.len(), 3],
            "SDF with gradient returned {:?} and {:?} for {} points",
            s.dims(),
            g.dims(),
            part.len()
        );
        s_out.extend(
            s.detach()
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?,
        );
        g_out.extend(tensor_points(g)?);
    }
    Ok((s_out, g_out))
}

/// The segment `[t_in, t_out]` of a ray (unit `dir`) inside the unit sphere, `t_in ≥ 0`;
/// `None` when the ray misses the sphere or the sphere lies behind the origin.
pub fn unit_sphere_segment(ray: &Ray) -> Option<(f64, f64)> {
    let m = -ray.origin.dot(ray.dir);
    let closest2 = ray.origin.length_squared() - m * m;
    let disc = 1.0 - closest2;
    if disc.is_nan() || disc <= 0.0 {
        return None;
    }
    let h = disc.sqrt();
    let (t_in, t_out) = ((m - h).max(0.0), m + h);
    (t_out > t_in).then_some((t_in, t_out))
}

/// Ray–surface intersection without gradient (module docs), for rays with unit directions.
///
/// Bind `field` to detached parameter values: its values only place the hits (and the dozens of
/// small calls of the trace then share one snapshot). Errors when a configuration is invalid, a
/// ray direction is not of unit length, or the field fails or returns values of the wrong shape.
pub fn intersect(field: &dyn Sdf, rays: &[Ray], cfg: &IntersectConfig) -> Result<SurfaceHits> {
    intersect_skipping(field, rays, cfg, None)
}

/// [`intersect`] that evaluates S only in the occupied cells of `skip` (stage 2's empty-space
/// skipping; `None`: everywhere, exactly [`intersect`]). Along each ray the stretches in
/// occupied cells are found first ([`OccupancyGrid::occupied_spans`]): a ray with none is
/// background without an evaluation, sphere tracing starts at the first stretch and a step
/// that lands in empty space jumps to the next one, and the dense search evaluates only its
/// samples inside the stretches, a sign change being looked for between consecutive evaluated
/// samples. When every cell the surface passes through is occupied and S > 0 in the empty
/// cells a ray crosses before reaching the surface, the hits are those of [`intersect`] (the
/// dense search's bracket may be longer, so bisection may take more steps to the same
/// tolerance).
pub fn intersect_skipping(
    field: &dyn Sdf,
    rays: &[Ray],
    cfg: &IntersectConfig,
    skip: Option<&OccupancyGrid>,
) -> Result<SurfaceHits> {
    cfg.validate()?;
    for (r, ray) in rays.iter().enumerate() {
        ensure!(
            (ray.dir.length() - 1.0).abs() < 1e-6 && ray.origin.is_finite(),
            "ray {r}: direction must be of unit length and the origin finite ({ray:?})"
        );
    }
    intersect_checked(field, rays, cfg, skip)
}

/// [`intersect_skipping`] on checked rays.
fn intersect_checked(
    field: &dyn Sdf,
    rays: &[Ray],
    cfg: &IntersectConfig,
    skip: Option<&OccupancyGrid>,
) -> Result<SurfaceHits> {
    let n = rays.len();
    let mut hits = SurfaceHits {
        kind: vec![HitKind::Miss; n],
        t: vec![f64::INFINITY; n],
        points: vec![DVec3::ZERO; n],
        queries: IntersectQueries::default(),
    };
    let segments: Vec<Option<(f64, f64)>> = rays.iter().map(unit_sphere_segment).collect();
    // Where S may be evaluated along each ray: everywhere without a grid.
    let spans: Vec<Vec<Span>> = rays
        .iter()
        .zip(&segments)
        .map(|(ray, seg)| match (seg, skip) {
            (None, _) => Vec::new(),
            (Some((t0, t1)), Some(grid)) => grid.occupied_spans(ray.origin, ray.dir, *t0, *t1),
            (Some(_), None) => vec![(f64::NEG_INFINITY, f64::INFINITY)],
        })
        .collect();
    let chunk = cfg.max_points_per_eval;

    // Sphere tracing: (ray, current t, last evaluated t with S > 0, its stretch).
    let mut active: Vec<(usize, f64, f64, usize)> = Vec::new();
    for (r, seg) in segments.iter().enumerate() {
        match (*seg, spans[r].first()) {
            (Some((t0, _)), Some(&(start, _))) => {
                let t = t0.max(start);
                active.push((r, t, t, 0));
            }
            (Some(_), None) => hits.queries.empty_rays += 1,
            (None, _) => {}
        }
    }
    // Rays left for dense sampling, with the start of their remaining segment.
    let mut unconverged: Vec<(usize, f64)> = Vec::new();
    for step in 0..=cfg.max_steps {
        if active.is_empty() {
            break;
        }
        let pts: Vec<DVec3> = active.iter().map(|&(r, t, _, _)| rays[r].at(t)).collect();
        let s = eval_sdf(field, &pts, chunk)?;
        hits.queries.tracing.push(pts.len());
        let mut next = Vec::with_capacity(active.len());
        for (i, (&(r, t, t_pos, span), &sv)) in active.iter().zip(&s).enumerate() {
            let far = segments[r].map_or(t, |seg| seg.1);
            // The stretch the next point falls in or before: steps through empty cells jump.
            let ahead = &spans[r];
            let next_span = span + ahead[span..].partition_point(|&(_, end)| end <= t + sv);
            ensure!(sv.is_finite(), "SDF is not finite at {:?}", pts[i]);
            if sv.abs() <= cfg.converge_eps {
                hits.kind[r] = HitKind::Traced;
                hits.t[r] = t;
                hits.points[r] = rays[r].at(t);
            } else if sv < 0.0 {
                // Overshot (or started inside): the crossing lies after the last positive point.
                unconverged.push((r, t_pos));
            } else if step == cfg.max_steps {
                unconverged.push((r, t));
            } else if t + sv >= far || next_span == ahead.len() {
                // Leaving the unit sphere without a crossing: with an SDF that overestimates
                // distances (a learned one) the trace may have jumped over a thin part, so the
                // whole chord is searched (`exit_search`). For an exact SDF nothing is there to
                // find; without `exit_search` the ray is background, as in IDR/IRON's tracer.
                if cfg.exit_search {
                    unconverged.push((r, segments[r].map_or(t, |seg| seg.0)));
                }
            } else {
                next.push((r, (t + sv).max(ahead[next_span].0), t, next_span));
            }
        }
        active = next;
    }

    // Dense sampling of the remaining segments: first sign change + → −, searched front to back
    // in rounds of `DENSE_ROUND` samples per ray; a ray leaves the search at its first sign
    // change, so a crossing near the start of its segment costs a few evaluations instead of
    // `dense_samples` (the samples, and so the bracket found, are those of one full pass).
    let ns = cfg.dense_samples;
    hits.queries.dense_rays = unconverged.len();
    let (mut brackets, dense_points) =
        first_sign_changes(field, rays, &segments, &spans, &unconverged, ns, chunk)?;
    hits.queries.dense_points = dense_points;
    // Batched bisection: S(lo) > 0, S(hi) ≤ 0.
    while !brackets.is_empty() {
        let (done, open): (Vec<_>, Vec<_>) = brackets
            .into_iter()
            .partition(|&(_, lo, hi)| hi - lo <= cfg.bisect_tol);
        for (r, lo, hi) in done {
            let t = 0.5 * (lo + hi);
            hits.kind[r] = HitKind::Bisected;
            hits.t[r] = t;
            hits.points[r] = rays[r].at(t);
        }
        if open.is_empty() {
            break;
        }
        let pts: Vec<DVec3> = open
            .iter()
            .map(|&(r, lo, hi)| rays[r].at(0.5 * (lo + hi)))
            .collect();
        let s = eval_sdf(field, &pts, chunk)?;
        hits.queries.bisection.push(pts.len());
        brackets = open
            .into_iter()
            .zip(s)
            .map(|((r, lo, hi), sv)| {
                let mid = 0.5 * (lo + hi);
                if sv > 0.0 { (r, mid, hi) } else { (r, lo, mid) }
            })
            .collect();
    }
    Ok(hits)
}

/// A sign change `+ → −` of S along a ray: `(ray, t with S > 0, t with S ≤ 0)`.
type Bracket = (usize, f64, f64);

/// Samples evaluated per ray and round of the dense search.
const DENSE_ROUND: usize = 16;

/// For each `(ray, a)`, the first pair of consecutive evaluated samples among the `ns` uniform
/// samples of `[a, sphere exit]` with `S > 0 ≥ S(next)`, as `(ray, t, t_next)`; only the
/// samples inside the ray's `spans` are evaluated (all of them with the unbounded span). Rays
/// without a sign change are left out; also returns the number of points evaluated. Rounds of
/// [`DENSE_ROUND`] evaluated samples go front to back over the rays still searching, so each
/// ray is evaluated only up to its first sign change.
fn first_sign_changes(
    field: &dyn Sdf,
    rays: &[Ray],
    segments: &[Option<(f64, f64)>],
    spans: &[Vec<Span>],
    starts: &[(usize, f64)],
    ns: usize,
    chunk: usize,
) -> Result<(Vec<Bracket>, usize)> {
    /// A ray still searching: samples `k..` of `[a, b]` are left, `span` is the first stretch
    /// that may hold them, `prev` the last evaluated sample `(t, S)`.
    struct Search {
        r: usize,
        a: f64,
        b: f64,
        k: usize,
        span: usize,
        prev: Option<(f64, f64)>,
    }
    let mut open: Vec<Search> = starts
        .iter()
        .map(|&(r, a)| Search {
            r,
            a,
            b: segments[r].map_or(a, |seg| seg.1).max(a),
            k: 0,
            span: 0,
            prev: None,
        })
        .collect();
    let tk = |a: f64, b: f64, k: usize| a + (b - a) * k as f64 / (ns - 1) as f64;
    let mut found = Vec::new();
    let mut evaluated = 0;
    while !open.is_empty() {
        // This round's samples of each ray: up to DENSE_ROUND inside its stretches.
        let mut pts = Vec::new();
        let mut round_t: Vec<Vec<f64>> = Vec::with_capacity(open.len());
        for q in &mut open {
            let ahead = &spans[q.r];
            let mut ts = Vec::with_capacity(DENSE_ROUND);
            while q.k < ns && ts.len() < DENSE_ROUND {
                let t = tk(q.a, q.b, q.k);
                q.span += ahead[q.span..].partition_point(|&(_, end)| end < t);
                if q.span == ahead.len() {
                    q.k = ns;
                    break;
                }
                if t >= ahead[q.span].0 {
                    ts.push(t);
                }
                q.k += 1;
            }
            pts.extend(ts.iter().map(|&t| rays[q.r].at(t)));
            round_t.push(ts);
        }
        let s = eval_sdf(field, &pts, chunk)?;
        evaluated += pts.len();
        let mut next = Vec::with_capacity(open.len());
        let mut off = 0;
        for (mut q, ts) in open.into_iter().zip(round_t) {
            let mut hit = None;
            for (&t, &sv) in ts.iter().zip(&s[off..off + ts.len()]) {
                if let Some((tp, sp)) = q.prev
                    && sp > 0.0
                    && sv <= 0.0
                {
                    hit = Some((tp, t));
                    break;
                }
                q.prev = Some((t, sv));
            }
            off += ts.len();
            match hit {
                Some((lo, hi)) => found.push((q.r, lo, hi)),
                None if q.k < ns => next.push(q),
                None => {}
            }
        }
        open = next;
    }
    Ok((found, evaluated))
}

/// The differentiable intersection `x_θ = x0 + d · (S_θ(x0) − sg[S_θ(x0)]) / max(−d·∇S, 1e-4)`
/// (see the module docs for the sign).
///
/// `x0` `[N, 3]` are hits found by [`intersect`] (treated as constants), `dirs` `[N, 3]` the unit
/// ray directions. The value of the result is `x0`; its derivative with respect to the field's
/// parameters is `dx/dθ = d (∂S/∂θ) / max(−d·∇S, 1e-4)`, the motion of the ray's first crossing.
/// The denominator is detached: it multiplies a term whose value is 0, so it would not change the
/// first derivative. Evaluate normals and materials at the returned points (so that they also
/// follow the moving point).
///
/// `ray_motion` `[N, 3]`, when the rays themselves move (camera refinement,
/// [`crate::calibration::pose`]), is the zero-valued motion `m = δo + t·δd` of each ray's point
/// at the hit's depth `t`. The hit then slides on the surface's tangent plane:
/// `x += m + d (∇S·m) / max(−d·∇S, 1e-4)`, the first-order motion of the crossing of the moved
/// ray (`S(x0 + m + d δt) = 0` gives `δt = −∇S·m / (d·∇S)`).
pub fn differentiable_surface_points(
    field: &dyn Sdf,
    x0: &Tensor,
    dirs: &Tensor,
    ray_motion: Option<&Tensor>,
) -> Result<Tensor> {
    let n = check_points("surface points", x0)?;
    ensure!(
        dirs.dims() == [n, 3],
        "ray directions: expected [{n}, 3], got {:?}",
        dirs.dims()
    );
    let x0 = x0.detach();
    let dirs = dirs.detach();
    let out = field
        .eval(&x0, SdfRequest::GRADIENT)
        .context("SDF at the surface points")?;
    let (s, g) = (&out.sdf, out.gradient()?.detach());
    let cos = (dirs.mul(&g)?.sum_keepdim(1)?.neg()?).maximum(MIN_RAY_COS)?;
    let mut shift = (s - s.detach())?;
    let mut x = x0;
    if let Some(m) = ray_motion {
        ensure!(
            m.dims() == [n, 3],
            "ray motion: expected [{n}, 3], got {:?}",
            m.dims()
        );
        shift = (shift + m.mul(&g)?.sum_keepdim(1)?)?;
        x = (x + m)?;
    }
    Ok((x + dirs.broadcast_mul(&shift.broadcast_div(&cos)?)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The front-to-back dense search finds the bracket of one full pass over every sample, for
    /// crossings early, late and absent, with the rounds splitting pairs of samples.
    #[test]
    fn dense_search_matches_one_full_pass() -> Result<()> {
        let dev = Device::Cpu;
        let field = SphereField::new(DVec3::new(0.1, -0.05, 0.0), 0.45, DType::F64, &dev)?;
        let o = DVec3::new(0.0, 0.0, -3.0);
        let rays: Vec<Ray> = (0..60)
            .map(|i| {
                let u = -0.25 + 0.5 * i as f64 / 59.0;
                Ray {
                    origin: o,
                    dir: DVec3::new(u, 0.3 * u, 1.0).normalize(),
                }
            })
            .collect();
        let segments: Vec<Option<(f64, f64)>> = rays.iter().map(unit_sphere_segment).collect();
        // Starts at the sphere entry and part-way in (some past the first crossing).
        let starts: Vec<(usize, f64)> = (0..rays.len())
            .filter_map(|r| segments[r].map(|(a, b)| (r, a + (b - a) * (r % 5) as f64 / 8.0)))
            .collect();
        let unbounded = vec![vec![(f64::NEG_INFINITY, f64::INFINITY)]; rays.len()];
        for ns in [2, 17, 40, 128] {
            let (found, evaluated) =
                first_sign_changes(&field, &rays, &segments, &unbounded, &starts, ns, 1000)?;
            let mut reference = Vec::new();
            // A ray is evaluated in whole rounds, up to the round holding sample k + 1 of its
            // first sign change (k, k + 1), or to the last sample.
            let mut reference_evaluated = 0;
            for &(r, a) in &starts {
                let b = segments[r].map_or(a, |seg| seg.1).max(a);
                let tk = |k: usize| a + (b - a) * k as f64 / (ns - 1) as f64;
                let pts: Vec<DVec3> = (0..ns).map(|k| rays[r].at(tk(k))).collect();
                let s = eval_sdf(&field, &pts, 1000)?;
                let crossing = (0..ns - 1).find(|&k| s[k] > 0.0 && s[k + 1] <= 0.0);
                if let Some(k) = crossing {
                    reference.push((r, tk(k), tk(k + 1)));
                }
                reference_evaluated += crossing.map_or(ns, |k| {
                    ((k + 1) / DENSE_ROUND + 1)
                        .saturating_mul(DENSE_ROUND)
                        .min(ns)
                });
            }
            assert_eq!(evaluated, reference_evaluated, "{ns} samples");
            let mut found = found;
            found.sort_by_key(|f| f.0);
            assert_eq!(found, reference, "{ns} samples");
            // Two samples are the segment's ends, both outside: nothing to find.
            let hits = found.len();
            if ns > 2 {
                assert!(
                    hits > 10 && hits < starts.len(),
                    "{hits} of {} rays cross",
                    starts.len()
                );
            }
        }
        Ok(())
    }
}
