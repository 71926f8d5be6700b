//! Stage-2 ray–surface intersection (docs/method.md §4): the batched sphere tracer with its dense
//! sampling / bisection fallback against analytic spheres, and the differentiable intersection
//! x_θ against central finite differences of re-intersecting (and re-shading), for a sphere whose
//! radius is a variable and for a small SDF network.

mod common;

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use iron_core::DVec3;
use iron_core::camera::{Camera, Ray};
use iron_neural::config::RunConfig;
use iron_neural::occupancy::OccupancyGrid;
use iron_neural::params::HostRng;
use iron_neural::renderers::surface::{
    HitKind, IntersectConfig, SphereField, SurfaceHits, differentiable_surface_points, intersect,
    intersect_skipping, points_tensor, tensor_points,
};
use iron_neural::{
    Field, MlpBackend, Parameters, Sdf, SdfField, SdfNetwork, SdfOutput, SdfRequest,
};

const CENTER: DVec3 = DVec3::new(0.1, -0.05, 0.02);

fn camera(w: u32) -> Camera {
    Camera::look_at(
        DVec3::new(0.4, -2.0, 1.2),
        DVec3::ZERO,
        DVec3::Z,
        45.0,
        w,
        w,
    )
}

fn all_rays(cam: &Camera) -> Vec<Ray> {
    let mut rays = Vec::new();
    for j in 0..cam.height {
        for i in 0..cam.width {
            rays.push(cam.pixel_ray(i, j));
        }
    }
    rays
}

/// Analytic first hit of a ray with the sphere (c, r).
fn sphere_hit(ray: &Ray, c: DVec3, r: f64) -> Option<f64> {
    let oc = ray.origin - c;
    let m = -oc.dot(ray.dir);
    let disc = r * r - (oc.length_squared() - m * m);
    (disc >= 0.0).then(|| m - disc.sqrt())
}

/// Length of the chord of a ray through the sphere (c, r) (0 when it misses).
fn sphere_chord(ray: &Ray, c: DVec3, r: f64) -> f64 {
    let oc = ray.origin - c;
    let m = -oc.dot(ray.dir);
    2.0 * (r * r - (oc.length_squared() - m * m)).max(0.0).sqrt()
}

/// Length of the chord of a ray through the unit sphere.
fn unit_chord(ray: &Ray) -> f64 {
    sphere_chord(ray, DVec3::ZERO, 1.0)
}

/// A sphere SDF multiplied by `scale` > 1: it overestimates distances, so sphere tracing
/// overshoots the surface and the dense-sampling / bisection fallback must find it.
struct Overestimating(SphereField, f64);

impl Sdf for Overestimating {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        let out = self.0.eval(x, request)?;
        Ok(SdfOutput {
            sdf: out.sdf.affine(self.1, 0.0)?,
            feature: None,
            gradient: match out.gradient {
                Some(g) => Some(g.affine(self.1, 0.0)?),
                None => None,
            },
            laplacian: None,
        })
    }
    fn dtype(&self) -> DType {
        self.0.dtype()
    }
    fn device(&self) -> Device {
        self.0.device()
    }
}

/// An SDF network that reads its parameters' current values at every evaluation, so that the
/// finite differences below see each change of the variables.
struct Live<'a>(&'a SdfNetwork);

impl Sdf for Live<'_> {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        Ok(self.0.eval(&self.0.params()?, x, request)?)
    }
    fn dtype(&self) -> DType {
        self.0.dtype_device().0
    }
    fn device(&self) -> Device {
        self.0.dtype_device().1
    }
}

/// The paper preset's intersection with the exhaustive search of traces that leave the unit
/// sphere (`exit_search = true`; the preset, as IDR/IRON, has it off).
fn exhaustive() -> IntersectConfig {
    IntersectConfig {
        exit_search: true,
        ..RunConfig::paper().stage2.intersect
    }
}

/// ∇ₓS of `field` at `x`.
fn gradient(field: &dyn Sdf, x: &Tensor) -> Result<Tensor> {
    Ok(field.eval(x, SdfRequest::GRADIENT)?.gradient()?.clone())
}

/// What [`check_hits`] counted.
struct HitCounts {
    traced: usize,
    bisected: usize,
    grazing_missed: usize,
}

/// Checks `hits` of `rays` against the analytic first hits `truth` (depth and chord length of
/// the object along the ray) of the SDF `sdf` (the traced field, maybe overestimating): the
/// mask exactly except grazing chords shorter than two dense-sampling intervals, traced hits
/// within `converge_eps` of S = 0, bisected ones within half the bisection bracket.
fn check_hits(
    name: &str,
    hits: &SurfaceHits,
    rays: &[Ray],
    truth: impl Fn(&Ray) -> Option<(f64, f64)>,
    sdf: impl Fn(DVec3) -> f64,
    cfg: &IntersectConfig,
) -> HitCounts {
    let mut n = HitCounts {
        traced: 0,
        bisected: 0,
        grazing_missed: 0,
    };
    let (mut max_err_t, mut max_err_b) = (0.0f64, 0.0f64);
    for (k, ray) in rays.iter().enumerate() {
        let truth = truth(ray);
        if hits.is_hit(k) != truth.is_some() {
            // Only a grazing chord shorter than two dense-sampling intervals may be missed
            // (after an overshoot the fallback cannot see a sign change it steps over).
            let chord = truth.map_or(0.0, |(_, c)| c);
            let spacing = unit_chord(ray) / (cfg.dense_samples - 1) as f64;
            assert!(
                !hits.is_hit(k) && chord < 2.0 * spacing,
                "{name}: ray {k} mask {} vs chord {chord:.2e} (spacing {spacing:.2e})",
                hits.is_hit(k)
            );
            n.grazing_missed += 1;
            continue;
        }
        let Some((t, _)) = truth else { continue };
        let err = (hits.t[k] - t).abs();
        assert!((hits.points[k] - ray.at(hits.t[k])).length() < 1e-12);
        match hits.kind[k] {
            HitKind::Traced => {
                n.traced += 1;
                let s = sdf(ray.at(hits.t[k]));
                assert!(s.abs() <= cfg.converge_eps, "{name}: |S| = {s}");
                max_err_t = max_err_t.max(err);
            }
            HitKind::Bisected => {
                n.bisected += 1;
                assert!(
                    err <= 0.5 * cfg.bisect_tol + 1e-12,
                    "{name}: ray {k} err {err}"
                );
                max_err_b = max_err_b.max(err);
            }
            HitKind::Miss => unreachable!(),
        }
    }
    eprintln!(
        "{name}: {} traced (max |t - t*| {max_err_t:.2e}), {} bisected (max {max_err_b:.2e}), {} misses, of which {} grazing hits missed",
        n.traced,
        n.bisected,
        rays.len() - n.traced - n.bisected,
        n.grazing_missed
    );
    n
}

/// Paper settings: hits agree with the analytic sphere (mask exactly, depth within the
/// tolerances: |S| ≤ 5e-5 for traced hits, half the bisection bracket for bisected ones).
#[test]
fn paper_intersection_matches_analytic_sphere() -> Result<()> {
    let dev = Device::Cpu;
    let cam = camera(48);
    let rays = all_rays(&cam);
    let r = 0.5;
    let cfg = exhaustive();
    for (name, scale) in [("exact", 1.0), ("overestimating x3", 3.0)] {
        let field = Overestimating(SphereField::new(CENTER, r, DType::F64, &dev)?, scale);
        let hits = intersect(&field, &rays, &cfg)?;
        let n = check_hits(
            name,
            &hits,
            &rays,
            |ray| sphere_hit(ray, CENTER, r).map(|t| (t, sphere_chord(ray, CENTER, r))),
            |x| ((x - CENTER).length() - r) * scale,
            &cfg,
        );
        assert!(n.grazing_missed <= 3);
        assert!(n.traced + n.bisected > 200);
        if scale > 1.0 {
            assert!(
                n.bisected > 0,
                "the overestimating SDF must use the fallback"
            );
        }
    }
    Ok(())
}

/// Two spheres apart, S = the smaller of their distances (exact outside), scaled by `scale`.
struct TwoSpheres {
    a: (DVec3, f64),
    b: (DVec3, f64),
    scale: f64,
}

impl TwoSpheres {
    fn at(&self, x: DVec3) -> f64 {
        let d = |(c, r): (DVec3, f64)| (x - c).length() - r;
        d(self.a).min(d(self.b)) * self.scale
    }

    /// The first hit and the chord of the sphere hit first.
    fn truth(&self, ray: &Ray) -> Option<(f64, f64)> {
        [self.a, self.b]
            .into_iter()
            .filter_map(|(c, r)| sphere_hit(ray, c, r).map(|t| (t, sphere_chord(ray, c, r))))
            .min_by(|p, q| p.0.total_cmp(&q.0))
    }
}

impl Sdf for TwoSpheres {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        anyhow::ensure!(!request.gradient && !request.feature, "values only");
        let v: Vec<f64> = tensor_points(x)?.into_iter().map(|p| self.at(p)).collect();
        let n = v.len();
        Ok(SdfOutput {
            sdf: Tensor::from_vec(v, (n, 1), &Device::Cpu)?,
            feature: None,
            gradient: None,
            laplacian: None,
        })
    }
    fn dtype(&self) -> DType {
        DType::F64
    }
    fn device(&self) -> Device {
        Device::Cpu
    }
}

/// Empty-space skipping (stage 2's grid: half-diagonal margin, one cell of dilation, from the
/// exact SDF) finds the analytic hits of two spheres apart, with the gap between them and the
/// space around them skipped, for an exact and an overestimating SDF, with and without the
/// search of traces that leave the unit sphere; it evaluates far fewer points, and rays that
/// cross no occupied cell get no evaluation.
#[test]
fn skipping_empty_cells_finds_the_same_hits() -> Result<()> {
    let cam = camera(48);
    let rays = all_rays(&cam);
    let exact = TwoSpheres {
        a: (DVec3::new(-0.45, 0.1, 0.0), 0.3),
        b: (DVec3::new(0.4, -0.1, 0.1), 0.25),
        scale: 1.0,
    };
    let res = 64;
    let values: Vec<f32> = OccupancyGrid::cell_centres(res)
        .iter()
        .map(|c| exact.at(DVec3::new(c[0].into(), c[1].into(), c[2].into())) as f32)
        .collect();
    let grid = OccupancyGrid::from_sdf(res, &values, OccupancyGrid::margin(res, f64::INFINITY), 1)?;
    // An overestimating trace that leaves the unit sphere may have jumped over a part: only
    // the exhaustive search finds every hit then.
    let cases = [
        (1.0, RunConfig::paper().stage2.intersect),
        (1.0, exhaustive()),
        (3.0, exhaustive()),
    ];
    for (scale, cfg) in cases {
        let field = TwoSpheres { scale, ..exact };
        let name = format!("x{scale}, exit search {}", cfg.exit_search);
        let all = intersect(&field, &rays, &cfg)?;
        let skipped = intersect_skipping(&field, &rays, &cfg, Some(&grid))?;
        let truth = |ray: &Ray| field.truth(ray);
        let a = check_hits(&name, &all, &rays, truth, |x| field.at(x), &cfg);
        let b = check_hits(&name, &skipped, &rays, truth, |x| field.at(x), &cfg);
        assert!(a.grazing_missed <= 3 && b.grazing_missed <= 3);
        assert!(b.traced + b.bisected > 200);
        let (na, nb) = (all.queries.total(), skipped.queries.total());
        eprintln!(
            "{name}: {na} points without skipping, {nb} with ({} rays without an evaluation)",
            skipped.queries.empty_rays
        );
        assert!(skipped.queries.empty_rays > 100, "{name}");
        assert!((nb as f64) < 0.7 * na as f64, "{name}: {nb} vs {na}");
        assert_eq!(all.queries.empty_rays, 0);
    }
    Ok(())
}

/// Rays that meet the unit sphere but not the object, and rays that miss the unit sphere, are
/// background; bad rays and configurations are errors.
#[test]
fn misses_and_errors() -> Result<()> {
    let dev = Device::Cpu;
    let field = SphereField::new(DVec3::ZERO, 0.3, DType::F64, &dev)?;
    let o = DVec3::new(0.0, 0.0, -3.0);
    let rays = [
        Ray {
            origin: o,
            dir: DVec3::Z,
        },
        Ray {
            origin: o,
            dir: DVec3::new(0.25, 0.0, 1.0).normalize(), // inside the unit sphere, misses
        },
        Ray {
            origin: o,
            dir: DVec3::new(1.0, 0.0, 1.0).normalize(), // misses the unit sphere
        },
    ];
    let hits = intersect(&field, &rays, &exhaustive())?;
    assert_eq!(hits.mask(), [true, false, false]);
    assert!((hits.t[0] - 2.7).abs() < 1e-4);
    assert!(hits.t[1].is_infinite());
    let m = hits.mask_tensor(DType::F32, &dev)?;
    assert_eq!(m.dims(), [3, 1]);
    let bad = [Ray {
        origin: o,
        dir: DVec3::new(0.0, 0.0, 2.0),
    }];
    assert!(intersect(&field, &bad, &exhaustive()).is_err());
    let cfg = IntersectConfig {
        dense_samples: 1,
        ..exhaustive()
    };
    assert!(intersect(&field, &rays, &cfg).is_err());
    let empty = intersect(&field, &[], &exhaustive())?;
    assert!(empty.is_empty());
    Ok(())
}

/// Intersection settings precise enough for finite differences (f64).
fn precise() -> IntersectConfig {
    IntersectConfig {
        max_steps: 200,
        converge_eps: 1e-13,
        dense_samples: 128,
        bisect_tol: 1e-13,
        ..exhaustive()
    }
}

/// A simple differentiable shading of a point and its (unnormalized) SDF gradient seen from
/// `eye`: Lambertian n̂·v times a position-dependent albedo, `[N, 1]`.
fn shade(x: &Tensor, grad: &Tensor, eye: DVec3) -> Result<Tensor> {
    let dev = x.device();
    let e = Tensor::new(&[eye.to_array()], dev)?;
    let to_eye = e.broadcast_sub(x)?;
    let v = to_eye.broadcast_div(&to_eye.sqr()?.sum_keepdim(1)?.sqrt()?)?;
    let n = grad.broadcast_div(&grad.sqr()?.sum_keepdim(1)?.sqrt()?)?;
    let cos = (n * v)?.sum_keepdim(1)?;
    let a = Tensor::new(&[[2.0f64], [-3.0], [1.5]], dev)?;
    let albedo = (x.matmul(&a)?.affine(1.0, 0.4)?.sin()?.affine(0.3, 0.6))?;
    Ok((albedo * cos)?)
}

/// The hitting rays among a seeded sample of the camera's pixels (some near the silhouette).
fn test_rays(field: &dyn Sdf, cam: &Camera, n: usize) -> Result<Vec<Ray>> {
    let rays = all_rays(cam);
    let hits = intersect(field, &rays, &precise())?;
    let idx = hits.hit_indices();
    assert!(idx.len() > n);
    let mut rng = HostRng::for_param(3, "ray-pick");
    let u = rng.uniform_tensor(&[n], 0.0, 1.0, DType::F64, &Device::Cpu)?;
    Ok(u.to_vec1::<f64>()?
        .into_iter()
        .map(|u| rays[idx[(u * idx.len() as f64) as usize]])
        .collect())
}

/// `(x0, shade)` of re-intersecting `rays` with the field as it is now (host, f64).
fn reintersect(field: &dyn Sdf, rays: &[Ray]) -> Result<(Vec<DVec3>, Vec<f64>)> {
    let dev = Device::Cpu;
    let hits = intersect(field, rays, &precise())?;
    assert!(hits.mask().iter().all(|&h| h), "a test ray lost its hit");
    let x = points_tensor(&hits.points, DType::F64, &dev)?;
    let g = gradient(field, &x)?;
    let s = shade(&x, &g, rays[0].origin)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    Ok((hits.points, s))
}

/// Per ray: autodiff derivatives of (x_θ, shade(x_θ, ∇S(x_θ))) along the parameter direction
/// `dir` (pairs of variable and direction tensor), as (dx [3], dshade).
fn autodiff(field: &dyn Sdf, rays: &[Ray], dir: &[(Var, Tensor)]) -> Result<Vec<(DVec3, f64)>> {
    let dev = Device::Cpu;
    let hits = intersect(field, rays, &precise())?;
    let x0 = points_tensor(&hits.points, DType::F64, &dev)?;
    let d = points_tensor(
        &rays.iter().map(|r| r.dir).collect::<Vec<_>>(),
        DType::F64,
        &dev,
    )?;
    let x = differentiable_surface_points(field, &x0, &d, None)?;
    // The value of x_θ is x0.
    let back = tensor_points(&x)?;
    for (a, b) in back.iter().zip(&hits.points) {
        assert!((*a - *b).length() < 1e-15);
    }
    let g = gradient(field, &x)?;
    let s = shade(&x, &g, rays[0].origin)?;
    let directional = |scalar: &Tensor| -> Result<f64> {
        let grads = scalar.backward()?;
        let mut acc = 0.0;
        for (v, t) in dir {
            if let Some(gv) = grads.get(v.as_tensor()) {
                acc += (gv * t)?.sum_all()?.to_scalar::<f64>()?;
            }
        }
        Ok(acc)
    };
    let mut out = Vec::new();
    for i in 0..rays.len() {
        let mut dx = [0.0; 3];
        for (c, slot) in dx.iter_mut().enumerate() {
            *slot = directional(&x.narrow(0, i, 1)?.narrow(1, c, 1)?.sum_all()?)?;
        }
        let ds = directional(&s.narrow(0, i, 1)?.sum_all()?)?;
        out.push((DVec3::from_array(dx), ds));
    }
    Ok(out)
}

/// Central differences of re-intersecting and re-shading along `dir` with step `h`.
fn finite_differences(
    field: &dyn Sdf,
    rays: &[Ray],
    dir: &[(Var, Tensor)],
    h: f64,
) -> Result<Vec<(DVec3, f64)>> {
    let base = dir
        .iter()
        .map(|(v, _)| v.as_tensor().copy())
        .collect::<candle_core::Result<Vec<Tensor>>>()?;
    let set = |sign: f64| -> Result<()> {
        for ((v, t), b) in dir.iter().zip(&base) {
            v.set(&(b + t.affine(sign * h, 0.0)?)?)?;
        }
        Ok(())
    };
    set(1.0)?;
    let (xp, sp) = reintersect(field, rays)?;
    set(-1.0)?;
    let (xm, sm) = reintersect(field, rays)?;
    for ((v, _), b) in dir.iter().zip(&base) {
        v.set(b)?;
    }
    Ok((0..rays.len())
        .map(|i| ((xp[i] - xm[i]) / (2.0 * h), (sp[i] - sm[i]) / (2.0 * h)))
        .collect())
}

/// Largest relative error `|a − b| / max(|b|, floor)` over the rays, for points and shades.
fn compare(name: &str, ad: &[(DVec3, f64)], fd: &[(DVec3, f64)], floor: f64) -> (f64, f64) {
    let (mut ex, mut es) = (0.0f64, 0.0f64);
    for ((ax, as_), (fx, fs)) in ad.iter().zip(fd) {
        ex = ex.max((*ax - *fx).length() / fx.length().max(floor));
        es = es.max((as_ - fs).abs() / fs.abs().max(floor));
    }
    eprintln!(
        "{name}: {} rays, max relative error d(x)/dθ {ex:.2e}, d(shade)/dθ {es:.2e} (e.g. AD {:?} vs FD {:?})",
        ad.len(),
        ad[0],
        fd[0]
    );
    (ex, es)
}

#[test]
fn differentiable_intersection_sphere_radius_matches_fd() -> Result<()> {
    let dev = Device::Cpu;
    let field = SphereField::new(CENTER, 0.5, DType::F64, &dev)?;
    let cam = camera(40);
    let rays = test_rays(&field, &cam, 10)?;
    let dir = vec![(field.radius.clone(), Tensor::new(&[1.0f64], &dev)?)];
    let ad = autodiff(&field, &rays, &dir)?;
    let fd = finite_differences(&field, &rays, &dir, 1e-5)?;
    // Analytic: t = m − √(r² − ρ²) gives dt/dr = −r/√(r² − ρ²) = r / (d·(x − c)).
    for (ray, (dx, _)) in rays.iter().zip(&ad) {
        let x = ray.at(sphere_hit(ray, CENTER, 0.5).unwrap());
        let dt = 0.5 / ray.dir.dot(x - CENTER);
        assert!((*dx - ray.dir * dt).length() <= 1e-9 * dt.abs());
    }
    let (ex, es) = compare("sphere radius", &ad, &fd, 1e-3);
    assert!(ex <= 1e-4 && es <= 1e-4);
    Ok(())
}

#[test]
fn differentiable_intersection_mlp_matches_fd() -> Result<()> {
    let dev = Device::Cpu;
    let net = SdfNetwork::new(
        "sdf",
        &common::small_sdf_config(),
        MlpBackend::Fused,
        11,
        DType::F64,
        &dev,
    )?;
    common::perturb(&net, 4, 0.05, 0.01)?;
    let cam = camera(40);
    let live = Live(&net);
    let rays = test_rays(&live, &cam, 8)?;
    // A seeded random direction in parameter space.
    let dir: Vec<(Var, Tensor)> = net
        .named_vars()
        .into_iter()
        .map(|p| {
            let t = p.var.as_tensor();
            let d = HostRng::for_param(21, &p.name).normal_tensor(
                t.dims(),
                0.0,
                1.0,
                DType::F64,
                &dev,
            )?;
            Ok((p.var.clone(), d))
        })
        .collect::<Result<_>>()?;
    let ad = autodiff(&live, &rays, &dir)?;
    let fd = finite_differences(&live, &rays, &dir, 1e-6)?;
    let (ex, es) = compare("small SDF MLP", &ad, &fd, 1e-3);
    assert!(ex <= 1e-4 && es <= 1e-4);
    Ok(())
}

/// Counts the points a field is evaluated at.
struct Counting<F>(F, std::sync::atomic::AtomicUsize);

impl<F: Sdf> Sdf for Counting<F> {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        self.1
            .fetch_add(x.dim(0)?, std::sync::atomic::Ordering::Relaxed);
        self.0.eval(x, request)
    }
    fn dtype(&self) -> DType {
        self.0.dtype()
    }
    fn device(&self) -> Device {
        self.0.device()
    }
}

/// `exit_search = false` (IDR/IRON: a trace that leaves the unit sphere is a miss) finds the same
/// hits of an exact SDF with a fraction of the evaluations; with an SDF that overestimates
/// distances it loses the hits whose trace jumped over the object.
#[test]
fn exit_search_off_is_cheaper_and_exact_for_exact_sdfs() -> Result<()> {
    let dev = Device::Cpu;
    let rays = all_rays(&camera(48));
    let off = RunConfig::paper().stage2.intersect;
    assert!(!off.exit_search);
    let run = |scale: f64, cfg: &IntersectConfig| -> Result<(SurfaceHits, usize)> {
        let field = Counting(
            Overestimating(SphereField::new(CENTER, 0.5, DType::F64, &dev)?, scale),
            std::sync::atomic::AtomicUsize::new(0),
        );
        let hits = intersect(&field, &rays, cfg)?;
        Ok((hits, field.1.into_inner()))
    };
    let (with, n_with) = run(1.0, &exhaustive())?;
    let (without, n_without) = run(1.0, &off)?;
    assert_eq!(with.mask(), without.mask());
    assert_eq!(with.t, without.t);
    assert!(
        2 * n_without < n_with,
        "evaluations: {n_without} without exit search, {n_with} with"
    );
    let (with3, _) = run(3.0, &exhaustive())?;
    let (without3, _) = run(3.0, &off)?;
    let count = |h: &SurfaceHits| h.mask().iter().filter(|&&m| m).count();
    assert!(count(&without3) <= count(&with3));
    Ok(())
}

/// The query record of [`intersect`] (what `iron bench stage2` reports) agrees with an
/// independent count of the field's evaluations, and with the hits: the first tracing step
/// evaluates every ray that meets the unit sphere, the steps and bisection batches only shrink,
/// the dense search evaluates at most `dense_samples` points per ray it was handed, and every
/// bracket it found ends as a bisected hit.
#[test]
fn query_record_matches_the_evaluations() -> Result<()> {
    let dev = Device::Cpu;
    let rays = all_rays(&camera(48));
    let in_sphere = rays.iter().filter(|r| unit_chord(r) > 0.0).count();
    // Exact, and overestimating by 3x (overshoots: dense search and bisection).
    for scale in [1.0, 3.0] {
        let field = Counting(
            Overestimating(SphereField::new(CENTER, 0.5, DType::F64, &dev)?, scale),
            std::sync::atomic::AtomicUsize::new(0),
        );
        let cfg = exhaustive();
        let hits = intersect(&field, &rays, &cfg)?;
        let q = &hits.queries;
        assert_eq!(q.total(), field.1.into_inner(), "scale {scale}: {q:?}");
        assert_eq!(q.tracing.first(), Some(&in_sphere), "scale {scale}");
        assert!(q.tracing.len() <= cfg.max_steps + 1);
        assert!(
            q.tracing.windows(2).all(|w| w[1] <= w[0]),
            "{:?}",
            q.tracing
        );
        assert!(
            q.bisection.windows(2).all(|w| w[1] <= w[0]),
            "{:?}",
            q.bisection
        );
        assert!(q.dense_points <= q.dense_rays * cfg.dense_samples);
        let bisected = hits
            .kind
            .iter()
            .filter(|&&k| k == HitKind::Bisected)
            .count();
        assert_eq!(
            q.bisection.first().copied().unwrap_or(0),
            bisected,
            "scale {scale}"
        );
        if scale > 1.0 {
            assert!(
                bisected > 0 && q.dense_rays >= bisected,
                "scale {scale}: {q:?}"
            );
        }
    }
    Ok(())
}
