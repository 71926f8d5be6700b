//! Capture calibration (docs/method.md §9): the gradients of the flash offset and falloff, the
//! ambient light and the exposure gain through stage 2's shading against finite differences,
//! and each one recovered from renders that have it alone, starting from the ideal value, with
//! everything else fixed at the truth.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_neural::brdf::TensorRoughPlastic;
use iron_neural::calibration::ExposureGains;
use iron_neural::config::RunConfig;
use iron_neural::fields::{Field, SdfField};
use iron_neural::optim::{Adam, AdamConfig, ParamGroup};
use iron_neural::params::Parameters;
use iron_neural::renderers::edges::PixelWindow;
use iron_neural::renderers::patch::{PatchOptions, render_patch};
use iron_neural::stage2::{FlashShader, ShadedRays, Stage2Model, ViewLight};

/// The cpu preset with the flash offset and falloff and the ambient light learned.
fn config() -> RunConfig {
    let mut c = RunConfig::named("cpu").unwrap();
    c.stage2.flash.offset = true;
    c.stage2.flash.cone = true;
    c.stage2.ambient.enabled = true;
    c
}

fn camera(from: DVec3, size: u32) -> Camera {
    Camera::look_at(from, DVec3::ZERO, DVec3::Z, 30.0, size, size)
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// The initial model of [`config`] in f64, and one camera with two points of the initial SDF
/// (about the sphere of radius 0.5) that it sees and their rays.
struct ShadingScene {
    m: Stage2Model,
    brdf: TensorRoughPlastic,
    cam: Camera,
    x: Tensor,
    dirs: Tensor,
    origins: Tensor,
}

impl ShadingScene {
    fn new(dev: &Device) -> Result<Self> {
        let cam = camera(DVec3::new(0.4, -2.5, 0.8), 64);
        let targets = [DVec3::new(0.1, -0.45, 0.15), DVec3::new(-0.2, -0.4, -0.1)];
        let c = cam.center();
        let rows = |v: &[DVec3]| {
            let flat: Vec<f64> = v.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
            Tensor::from_vec(flat, (v.len(), 3), dev)
        };
        Ok(Self {
            m: Stage2Model::new(&config(), 8.0, DType::F64, dev)?,
            brdf: TensorRoughPlastic::iron(DType::F64, dev)?,
            x: rows(&targets)?,
            dirs: rows(&targets.map(|t| (t - c).normalize()))?,
            origins: rows(&[c, c])?,
            cam,
        })
    }

    /// The scene's rays.
    fn rays(&self) -> ShadedRays<'_> {
        ShadedRays {
            x: &self.x,
            dirs: &self.dirs,
            origins: &self.origins,
        }
    }
}

#[test]
fn calibration_gradients_match_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let scene = ShadingScene::new(&dev)?;
    let (m, brdf, cam) = (&scene.m, &scene.brdf, &scene.cam);
    let p = m.params()?;
    let gains = ExposureGains::new(2, DType::F64, &dev)?;
    let w = Tensor::new(&[[0.3f64, -0.2, 0.5], [0.7, 0.1, -0.4]], &dev)?;
    let loss = || -> Result<Tensor> {
        let g = gains.gain(1, 1.0)?;
        let view = ViewLight {
            camera: Some(cam),
            gain: Some(&g),
            motion: None,
        };
        Ok(m.shade(&p, brdf, &scene.rays(), &view)?
            .rgb
            .mul(&w)?
            .sum_all()?)
    };
    let flash = m.flash.as_ref().unwrap();
    let ambient = m.ambient.as_ref().unwrap();
    let start = [0.03, -0.04, 1.5, 0.05, 0.03, 0.02, 0.2];
    let set = |v: &[f64]| -> Result<()> {
        flash.set_offset(DVec3::new(v[0], v[1], 0.0))?;
        flash.set_cone_exponent(v[2])?;
        ambient.set_rgb([v[3], v[4], v[5]])?;
        gains.set_stops(&[0.0, v[6]])?;
        Ok(())
    };
    set(&start)?;
    let grads = loss()?.backward()?;
    let mut analytic = Vec::new();
    for n in flash.named_vars().iter().chain(&ambient.named_vars()) {
        let g = grads.get(n.var.as_tensor()).expect("a gradient");
        analytic.extend(g.flatten_all()?.to_vec1::<f64>()?);
    }
    let g = grads.get(gains.named_vars()[0].var.as_tensor()).unwrap();
    analytic.push(g.to_vec1::<f64>()?[1]);
    let h = 1e-6;
    for i in 0..start.len() {
        let (mut a, mut b) = (start, start);
        a[i] += h;
        b[i] -= h;
        set(&a)?;
        let fa = scalar(&loss()?);
        set(&b)?;
        let fb = scalar(&loss()?);
        let fd = (fa - fb) / (2.0 * h);
        assert!(
            (analytic[i] - fd).abs() <= 1e-6 * (1.0 + fd.abs()),
            "parameter {i}: analytic {} vs finite differences {fd}",
            analytic[i]
        );
        assert!(
            fd.abs() > 1e-6,
            "parameter {i} has no effect on the shading"
        );
    }
    Ok(())
}

/// Renders of the model under `views` (camera, exposure index), as targets without gradient.
fn render_all(
    m: &Stage2Model,
    brdf: &TensorRoughPlastic,
    cams: &[Camera],
    gains: Option<&ExposureGains>,
) -> Result<Vec<Tensor>> {
    cams.iter()
        .enumerate()
        .map(|(k, cam)| Ok(render(m, brdf, cam, gains, k)?.detach()))
        .collect()
}

fn render(
    m: &Stage2Model,
    brdf: &TensorRoughPlastic,
    cam: &Camera,
    gains: Option<&ExposureGains>,
    view: usize,
) -> Result<Tensor> {
    let cfg = RunConfig::named("cpu")?.stage2;
    let mut edges = cfg.edges.clone();
    edges.enabled = false;
    let params = m.params()?;
    let frozen = m.sdf.detached(&params.sdf)?;
    let g = gains.map(|g| g.gain(view, 1.0)).transpose()?;
    let shader = FlashShader {
        model: m,
        params: &params,
        brdf,
        view: ViewLight {
            camera: Some(cam),
            gain: g.as_ref(),
            motion: None,
        },
    };
    let window = PixelWindow {
        x0: 0,
        y0: 0,
        width: cam.width,
        height: cam.height,
    };
    let options = PatchOptions {
        intersect: &cfg.intersect,
        skip: None,
        edges: &edges,
        blend_edges: false,
        chunk: None,
        pose: None,
    };
    let r = render_patch(
        &m.sdf.bind(&params.sdf),
        &m.sdf.bind(&frozen),
        &shader,
        cam,
        &window,
        &options,
    )?;
    Ok(r.color)
}

/// Adam on `group` alone for `steps` steps of the L2 loss against `targets`, the views in turn.
fn fit(
    m: &Stage2Model,
    brdf: &TensorRoughPlastic,
    cams: &[Camera],
    gains: Option<&ExposureGains>,
    targets: &[Tensor],
    group: ParamGroup,
    steps: usize,
) -> Result<()> {
    let mut adam = Adam::new(vec![group], AdamConfig::default())?;
    for s in 0..steps {
        let k = s % cams.len();
        let pred = render(m, brdf, &cams[k], gains, k)?;
        let loss = (pred - &targets[k])?.sqr()?.mean_all()?;
        adam.step(&loss.backward()?, 1.0)?;
    }
    Ok(())
}

/// Renders targets with the truth set (`truth`), goes back to the ideal value (`ideal`) and fits
/// `group` alone ([`fit`]).
#[allow(clippy::too_many_arguments)]
fn recover(
    m: &Stage2Model,
    brdf: &TensorRoughPlastic,
    cams: &[Camera],
    gains: Option<&ExposureGains>,
    truth: impl Fn() -> Result<()>,
    ideal: impl Fn() -> Result<()>,
    group: ParamGroup,
    steps: usize,
) -> Result<()> {
    truth()?;
    let targets = render_all(m, brdf, cams, gains)?;
    ideal()?;
    fit(m, brdf, cams, gains, &targets, group, steps)
}

fn cameras() -> Vec<Camera> {
    [
        DVec3::new(0.4, -2.5, 0.8),
        DVec3::new(-2.2, -1.0, 0.9),
        DVec3::new(1.8, 1.6, -0.6),
        DVec3::new(-0.5, 2.4, 0.9),
    ]
    .map(|c| camera(c, 32))
    .to_vec()
}

#[test]
fn each_calibration_is_recovered_from_renders_that_have_it() -> Result<()> {
    let dev = Device::Cpu;
    let brdf = TensorRoughPlastic::iron(DType::F32, &dev)?;
    let cams = cameras();

    // The flash offset of the acceptance capture, (0.04, -0.05, 0), to within 20%.
    let mut c = RunConfig::named("cpu")?;
    c.stage2.flash.offset = true;
    let m = Stage2Model::new(&c, 8.0, DType::F32, &dev)?;
    let flash = m.flash.as_ref().unwrap();
    let truth = DVec3::new(0.04, -0.05, 0.0);
    recover(
        &m,
        &brdf,
        &cams,
        None,
        || flash.set_offset(truth),
        || flash.set_offset(DVec3::ZERO),
        ParamGroup::new("flash", 2e-3, flash.named_pairs()),
        160,
    )?;
    let got = flash.offset()?;
    let rel = (got - truth).length() / truth.length();
    assert!(
        rel < 0.2,
        "flash offset {got} against {truth}: {:.0}% off",
        100.0 * rel
    );

    // The falloff of a flash whose intensity halves 30° off the axis (k = 4.8), to 10%.
    let mut c = RunConfig::named("cpu")?;
    c.stage2.flash.cone = true;
    let m = Stage2Model::new(&c, 8.0, DType::F32, &dev)?;
    let flash = m.flash.as_ref().unwrap();
    let k = 0.5f64.ln() / 30f64.to_radians().cos().ln();
    recover(
        &m,
        &brdf,
        &cams,
        None,
        || flash.set_cone_exponent(k),
        || flash.set_cone_exponent(0.0),
        ParamGroup::new("flash", 5e-2, flash.named_pairs()),
        160,
    )?;
    let got = flash.cone_exponent()?;
    assert!(
        (got / k - 1.0).abs() < 0.1,
        "falloff exponent {got} against {k}"
    );

    // An ambient radiance of 3% of the flash's irradiance at the object (L / d² ≈ 8 / 6.25),
    // coloured, to 5%.
    let mut c = RunConfig::named("cpu")?;
    c.stage2.ambient.enabled = true;
    let m = Stage2Model::new(&c, 8.0, DType::F32, &dev)?;
    let ambient = m.ambient.as_ref().unwrap();
    let truth = [0.04, 0.03, 0.05];
    recover(
        &m,
        &brdf,
        &cams,
        None,
        || ambient.set_rgb(truth),
        || ambient.set_rgb([0.0; 3]),
        ParamGroup::new("ambient", 2e-3, ambient.named_pairs()),
        120,
    )?;
    let got = ambient.rgb()?;
    for (g, t) in got.iter().zip(truth) {
        assert!(
            (g / t - 1.0).abs() < 0.05,
            "ambient {got:?} against {truth:?}"
        );
    }

    // Exposures of ±0.2 stops, to 0.01 stops.
    let m = Stage2Model::new(&RunConfig::named("cpu")?, 8.0, DType::F32, &dev)?;
    let gains = ExposureGains::new(cams.len(), DType::F32, &dev)?;
    let truth = [0.0, 0.2, -0.15, 0.25];
    recover(
        &m,
        &brdf,
        &cams,
        Some(&gains),
        || Ok(gains.set_stops(&truth)?),
        || Ok(gains.set_stops(&[0.0; 4])?),
        gains.param_group(1e-2),
        160,
    )?;
    let got = gains.stops()?;
    for (g, t) in got.iter().zip(truth) {
        assert!((g - t).abs() < 0.01, "exposures {got:?} against {truth:?}");
    }
    Ok(())
}

/// A negative ambient radiance, which the learned `A` may reach, darkens the diffuse lobe down
/// to 0 and no further: the shading stays finite and non-negative, so the gamma curve of the
/// loss never sees a negative value (a NaN), and a moderate `A` still shades as `β·A` adds.
#[test]
fn a_negative_ambient_never_makes_negative_light() -> Result<()> {
    let dev = Device::Cpu;
    let scene = ShadingScene::new(&dev)?;
    let (m, brdf) = (&scene.m, &scene.brdf);
    let p = m.params()?;
    let view = ViewLight {
        camera: Some(&scene.cam),
        gain: None,
        motion: None,
    };
    let rays = scene.rays();
    let ambient = m.ambient.as_ref().unwrap();
    let diffuse = |a: f64| -> Result<Vec<f64>> {
        ambient.set_rgb([a; 3])?;
        let s = m.shade(&p, brdf, &rays, &view)?;
        Ok(s.diffuse.flatten_all()?.to_vec1::<f64>()?)
    };
    let dark = diffuse(0.0)?;
    let lit = diffuse(0.01)?;
    assert!(
        dark.iter().zip(&lit).all(|(d, l)| l > d),
        "{dark:?} {lit:?}"
    );
    let s = {
        ambient.set_rgb([-10.0; 3])?;
        m.shade(&p, brdf, &rays, &view)?
    };
    assert!(
        s.diffuse
            .flatten_all()?
            .to_vec1::<f64>()?
            .iter()
            .all(|&v| v == 0.0)
    );
    let rgb = s.rgb.flatten_all()?.to_vec1::<f64>()?;
    let spec = s.specular.flatten_all()?.to_vec1::<f64>()?;
    assert!(
        rgb.iter()
            .zip(&spec)
            .all(|(r, s)| r.is_finite() && r == s && *r >= 0.0)
    );
    Ok(())
}
