//! Camera refinement (docs/method.md §9, `calibration/pose.rs`): the gradient of a stage-2
//! render with respect to a camera's correction against finite differences of renders of the
//! corrected camera (new intersections), poses recovered from renders of the true cameras, and
//! the gradient of stage 1's volume render (opacity and depth) against finite differences on a
//! plane, whose SDF the first-order motion of the samples follows exactly.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use iron_core::camera::Camera;
use iron_core::synth::capture::rotation_error_deg;
use iron_core::{DMat3, DVec3};
use iron_neural::brdf::TensorRoughPlastic;
use iron_neural::calibration::PoseCorrections;
use iron_neural::calibration::pose::{CorrectedView, PoseCorrection};
use iron_neural::config::RunConfig;
use iron_neural::fields::{Field, SdfField};
use iron_neural::optim::{Adam, AdamConfig};
use iron_neural::params::Parameters;
use iron_neural::renderers::edges::PixelWindow;
use iron_neural::renderers::patch::{PatchOptions, render_patch};
use iron_neural::renderers::{NeusFields, NeusRenderer};
use iron_neural::stage2::{FlashShader, Stage2Model, ViewLight};
use iron_neural::{BackgroundOutput, Sdf, SdfOutput, SdfRequest, SdfShading};

fn camera(from: DVec3, size: u32) -> Camera {
    Camera::look_at(from, DVec3::ZERO, DVec3::Z, 30.0, size, size)
}

/// The linear colours `[P, 3]` of `window` seen by `view`'s corrected camera, differentiable in
/// the correction (edge sampling off).
fn render(
    m: &Stage2Model,
    brdf: &TensorRoughPlastic,
    view: &CorrectedView,
    window: &PixelWindow,
) -> Result<Tensor> {
    let mut cfg = RunConfig::named("cpu")?.stage2;
    // Hits on the surface to rounding, so that finite differences see only the rays' motion.
    cfg.intersect.converge_eps = 1e-10;
    cfg.intersect.max_steps = 200;
    let mut edges = cfg.edges.clone();
    edges.enabled = false;
    let params = m.params()?;
    let frozen = m.sdf.detached(&params.sdf)?;
    let shader = FlashShader {
        model: m,
        params: &params,
        brdf,
        view: ViewLight {
            camera: Some(&view.camera),
            gain: None,
            motion: view.motion.as_ref(),
        },
    };
    let options = PatchOptions {
        intersect: &cfg.intersect,
        skip: None,
        edges: &edges,
        blend_edges: false,
        chunk: None,
        pose: view.motion.as_ref(),
    };
    let r = render_patch(
        &m.sdf.bind(&params.sdf),
        &m.sdf.bind(&frozen),
        &shader,
        &view.camera,
        window,
        &options,
    )?;
    Ok(r.color)
}

/// The gradient of `Σ w · colour` over pixels whose rays all hit the initial sphere, with the
/// learned flash offset on (so that the flash moves with the camera), against central
/// differences of renders of the corrected camera.
#[test]
fn the_render_gradient_of_a_pose_correction_matches_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let mut c = RunConfig::named("cpu")?;
    c.stage2.flash.offset = true;
    let m = Stage2Model::new(&c, 8.0, DType::F64, &dev)?;
    m.flash
        .as_ref()
        .unwrap()
        .set_offset(DVec3::new(0.04, -0.05, 0.0))?;
    let brdf = TensorRoughPlastic::iron(DType::F64, &dev)?;
    let cam = camera(DVec3::new(0.4, -2.5, 0.8), 32);
    // The middle of the image: every ray meets the sphere of radius 0.5 well inside its rim.
    let window = PixelWindow {
        x0: 12,
        y0: 12,
        width: 8,
        height: 8,
    };
    let w: Vec<f64> = (0..window.len() * 3)
        .map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.4)
        .collect();
    let w = Tensor::from_vec(w, (window.len(), 3), &dev)?;
    let loss = |view: &CorrectedView| -> Result<Tensor> {
        Ok((render(&m, &brdf, view, &window)? * &w)?.sum_all()?)
    };
    assert_pose_gradient(&cam, loss, 1e-4)
}

/// Training cameras written with errors of 0.15-0.3° and 0.003-0.006 units, from renders by the
/// true cameras of a fixed scene (the initial stage-2 model): refinement alone brings them
/// back.
#[test]
fn poses_are_recovered_from_renders_of_the_true_cameras() -> Result<()> {
    let dev = Device::Cpu;
    let c = RunConfig::named("cpu")?;
    let m = Stage2Model::new(&c, 8.0, DType::F32, &dev)?;
    let brdf = TensorRoughPlastic::iron(DType::F32, &dev)?;
    let truth: Vec<Camera> = [
        DVec3::new(0.4, -2.5, 0.8),
        DVec3::new(-2.2, -1.0, 0.9),
        DVec3::new(1.8, 1.6, -0.6),
        DVec3::new(-0.5, 2.4, 0.9),
    ]
    .map(|p| camera(p, 32))
    .to_vec();
    let errors = [
        (
            DVec3::new(1.0, 0.3, -0.5),
            0.2,
            DVec3::new(0.0, 1.0, 0.4),
            0.004,
        ),
        (
            DVec3::new(-0.2, 1.0, 0.7),
            0.3,
            DVec3::new(1.0, 0.2, 0.0),
            0.003,
        ),
        (
            DVec3::new(0.5, -0.5, 1.0),
            0.15,
            DVec3::new(-0.3, 0.0, 1.0),
            0.006,
        ),
        (
            DVec3::new(0.0, 0.8, -1.0),
            0.25,
            DVec3::new(0.6, -1.0, 0.2),
            0.005,
        ),
    ];
    let written: Vec<Camera> = truth
        .iter()
        .zip(errors)
        .map(|(cam, (axis, deg, dir, t))| {
            let turn = DMat3::from_axis_angle(axis.normalize(), f64::to_radians(deg));
            cam.with_pose_change(turn, dir.normalize() * t)
        })
        .collect();
    let window = PixelWindow {
        x0: 0,
        y0: 0,
        width: 32,
        height: 32,
    };
    let none = PoseCorrections::new(1, DType::F32, &dev)?;
    let targets: Vec<Tensor> = truth
        .iter()
        .map(|cam| Ok(render(&m, &brdf, &none.view(0, cam)?, &window)?.detach()))
        .collect::<Result<_>>()?;
    let poses = PoseCorrections::new(truth.len(), DType::F32, &dev)?;
    let mut adam = Adam::new(vec![poses.param_group(2e-4)], AdamConfig::default())?;
    for s in 0..600 {
        let k = s % truth.len();
        let pred = render(&m, &brdf, &poses.view(k, &written[k])?, &window)?;
        let loss = (pred - &targets[k])?.sqr()?.mean_all()?;
        adam.step(&loss.backward()?, 1.0)?;
    }
    let corrected: Vec<Camera> = (0..truth.len())
        .map(|k| Ok(poses.view(k, &written[k])?.camera))
        .collect::<Result<_>>()?;
    for (k, (c, t)) in corrected.iter().zip(&truth).enumerate() {
        let (before, after) = (rotation_error_deg(&written[k], t), rotation_error_deg(c, t));
        let (px_before, px_after) = (reprojection_px(&written[k], t), reprojection_px(c, t));
        let moved = (c.center() - t.center()).length();
        eprintln!(
            "camera {k}: {before:.3}° -> {after:.3}°, centre {moved:.4}, reprojection \
             {px_before:.3} -> {px_after:.3} px"
        );
        // What the images pin down is where the camera sees the object: a turn of the camera and
        // a shift across its view nearly cancel there, and the pair is only partly recovered.
        assert!(
            px_after < 0.03 && px_after < 0.2 * px_before,
            "camera {k}: reprojection {px_before:.3} -> {px_after:.3} px"
        );
        assert!(
            after < 0.6 * before,
            "camera {k}: {before:.3}° -> {after:.3}°"
        );
    }
    Ok(())
}

/// The largest distance in pixels between the projections by `a` and by `b` of points of the
/// sphere of radius 0.5 that `b` sees.
fn reprojection_px(a: &Camera, b: &Camera) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..12 {
        for j in 0..6 {
            let (phi, theta) = (
                i as f64 * std::f64::consts::FRAC_PI_6,
                0.3 + j as f64 * 0.45,
            );
            let u = DVec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            if u.dot((b.center()).normalize()) < 0.3 {
                continue;
            }
            let p = u * 0.5;
            if let (Some((pa, _)), Some((pb, _))) = (a.project(p), b.project(p)) {
                worst = worst.max((pa - pb).length());
            }
        }
    }
    worst
}

/// The plane `S(x) = n·x − c` (unit `n`), a constant colour and an empty background.
struct PlaneFields {
    normal: DVec3,
    offset: f64,
}

impl PlaneFields {
    fn sdf(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.row(x)?;
        x.broadcast_mul(&n)?
            .sum_keepdim(1)?
            .affine(1.0, -self.offset)
    }

    fn row(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.normal;
        Tensor::new(&[[n.x, n.y, n.z]], x.device())?.to_dtype(x.dtype())
    }

    fn gradient(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.row(x)?.broadcast_as(x.shape())?.contiguous()
    }
}

impl Sdf for PlaneFields {
    fn eval(&self, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        Ok(SdfOutput {
            sdf: self.sdf(x)?,
            feature: None,
            gradient: request.gradient.then(|| self.gradient(x)).transpose()?,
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

impl NeusFields for PlaneFields {
    fn shade(&self, x: &Tensor, _dirs: &Tensor) -> Result<SdfShading> {
        Ok(SdfShading {
            sdf: self.sdf(x)?,
            gradient: self.gradient(x)?,
            rgb: Tensor::full(0.6f64, (x.dim(0)?, 3), x.device())?,
            laplacian: None,
        })
    }

    fn sdf_gradient(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.gradient(x)?)
    }

    fn background(&self, x: &Tensor, _dirs: &Tensor) -> Result<BackgroundOutput> {
        let n = x.dim(0)?;
        Ok(BackgroundOutput {
            density: Tensor::zeros((n, 1), DType::F64, x.device())?,
            rgb: Tensor::zeros((n, 3), DType::F64, x.device())?,
        })
    }

    fn inv_s(&self) -> Result<Tensor> {
        Ok(Tensor::new(&[[20.0f64]], &Device::Cpu)?)
    }
}

/// Stage 1: the gradient of `Σ a · opacity + Σ b · depth` of a volume render with respect to the
/// camera's correction, against central differences of renders of the corrected camera at the
/// same sample depths.
#[test]
fn the_volume_render_gradient_of_a_pose_correction_matches_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let plane = PlaneFields {
        normal: DVec3::new(0.3, -0.2, 0.9).normalize(),
        offset: 0.1,
    };
    let cam = Camera::look_at(
        plane.normal * 2.6 + DVec3::new(0.2, 0.1, 0.0),
        DVec3::ZERO,
        DVec3::Z,
        30.0,
        16,
        16,
    );
    let rays: Vec<_> = (0..16u32)
        .flat_map(|j| (0..16u32).map(move |i| (i, j)))
        .filter(|(i, j)| (i + j) % 5 == 0)
        .map(|(i, j)| cam.pixel_ray(i, j))
        .collect();
    let renderer = NeusRenderer::new(RunConfig::named("cpu")?.stage1.renderer)?;
    let base = renderer.sample(&plane, &rays, None)?;
    let n = rays.len();
    let weights = |k: usize| -> Result<Tensor> {
        let v: Vec<f64> = (0..n)
            .map(|r| ((r * 31 + k) % 7) as f64 / 7.0 - 0.3)
            .collect();
        Ok(Tensor::from_vec(v, (n, 1), &dev)?)
    };
    let (a, b) = (weights(1)?, weights(4)?);
    let loss = |view: &CorrectedView| -> Result<Tensor> {
        let mut samples = base.clone();
        for (r, s) in rays.iter().enumerate() {
            let (i, j) = {
                let (p, _) = cam.project(s.at(1.0)).expect("in front of the camera");
                (p.x - 0.5, p.y - 0.5)
            };
            let moved = view.camera.ray(i + 0.5, j + 0.5);
            samples.origins[r] = moved.origin;
            samples.dirs[r] = moved.dir;
        }
        let out = renderer.render_samples(&plane, samples, 1_000_000, view.motion.as_ref())?;
        Ok(((out.weight_sum * &a)?.sum_all()? + (out.depth * &b)?.sum_all()?)?)
    };
    assert_pose_gradient(&cam, loss, 1e-3)
}

/// The gradient of `loss` of camera `cam`'s corrected view with respect to the correction, at 0,
/// against central differences of `loss` at corrections of ±1e-6 in each component (relative
/// tolerance 1e-5); each component must change the loss by more than `min_effect` per unit.
fn assert_pose_gradient(
    cam: &Camera,
    loss: impl Fn(&CorrectedView) -> Result<Tensor>,
    min_effect: f64,
) -> Result<()> {
    let poses = PoseCorrections::new(1, DType::F64, &Device::Cpu)?;
    let grads = loss(&poses.view(0, cam)?)?.backward()?;
    let var = &poses.named_pairs()[0].1;
    let analytic = grads.get(var).expect("a pose gradient").to_vec2::<f64>()?[0].clone();
    let eps = 1e-6;
    for i in 0..6 {
        let at = |h: f64| -> Result<f64> {
            let mut v = [0.0; 6];
            v[i] = h;
            poses.set(&[PoseCorrection {
                rotation: DVec3::new(v[0], v[1], v[2]),
                translation: DVec3::new(v[3], v[4], v[5]),
            }])?;
            Ok(loss(&poses.view(0, cam)?)?.to_scalar::<f64>()?)
        };
        let fd = (at(eps)? - at(-eps)?) / (2.0 * eps);
        assert!(
            (analytic[i] - fd).abs() <= 1e-5 * (1.0 + fd.abs()),
            "component {i}: analytic {} vs finite differences {fd}",
            analytic[i]
        );
        assert!(
            fd.abs() > min_effect,
            "component {i} has no effect on the render"
        );
    }
    Ok(())
}
