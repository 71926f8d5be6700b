//! Paper-size parameter counts of every network, and the shapes, ranges and input checks of
//! the non-SDF fields. Run with `--nocapture` to see the counts.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;
use iron_neural::config::RunConfig;
use iron_neural::params::HostRng;
use iron_neural::*;

fn rows(seed: u64, n: usize, w: usize) -> Result<Tensor> {
    HostRng::for_param(seed, "rows").uniform_tensor(&[n, w], -1.0, 1.0, DType::F32, &Device::Cpu)
}

#[test]
fn paper_parameter_counts() -> Result<()> {
    let dev = Device::Cpu;
    let dt = DType::F32;
    let sdf = SdfNetwork::new(
        "sdf",
        &RunConfig::paper().stage1.sdf,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    let radiance = RadianceNetwork::new(
        "radiance",
        &RunConfig::paper().stage1.radiance,
        256,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    let spec = SpecularAlbedoNetwork::new(
        "specular_albedo",
        &RunConfig::paper().stage2.specular,
        256,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    let rough = RoughnessNetwork::new(
        "roughness",
        &RunConfig::paper().stage2.roughness,
        256,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    let bg = BackgroundNetwork::new(
        "background",
        &RunConfig::paper().stage1.background,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    let var = VarianceNetwork::new("variance", &RunConfig::paper().stage1.variance, dt, &dev)?;
    let light = PointLight::new("light", 5.0, dt, &dev)?;
    let counts = [
        ("sdf", sdf.param_count()),
        ("radiance / diffuse albedo", radiance.param_count()),
        ("specular albedo", spec.param_count()),
        ("roughness", rough.param_count()),
        ("background", bg.param_count()),
        ("variance", var.param_count()),
        ("light", light.param_count()),
    ];
    for (name, c) in &counts {
        eprintln!(
            "{name}: {} weights and biases + {} weight-norm gains + {} other",
            c.weights_and_biases, c.gains, c.other
        );
    }
    let pc = |w, g, o| ParamCount {
        weights_and_biases: w,
        gains: g,
        other: o,
    };
    assert_eq!(counts[0].1, pc(526_810, 2_266, 0));
    // 349→256, 3 × 256→256, (256+349)→256, 3 × 256→256, 256→3.
    assert_eq!(counts[1].1, pc(640_259, 2_051, 0));
    // 298→256, 3 × 256→256, 256→3 (κ) or 256→1 (α).
    assert_eq!(counts[2].1, pc(274_691, 1_027, 0));
    assert_eq!(counts[3].1, pc(274_177, 1_025, 0));
    // 84→256, 4 × 256→256, (84+256)→256, 2 × 256→256, 256→1+256; (256+27)→128→3.
    assert_eq!(counts[4].1, pc(606_596, 0, 0));
    assert_eq!(counts[5].1, pc(0, 0, 1));
    assert_eq!(counts[6].1, pc(0, 0, 1));
    assert_eq!(RunConfig::paper().stage1.radiance.input_dim(256), 349);
    assert_eq!(RunConfig::paper().stage2.roughness.input_dim(256), 298);

    // Every name is unique and all of them fit in one VarMap (the checkpoint's key space).
    let vm = VarMap::new();
    sdf.register(&vm)?;
    radiance.register(&vm)?;
    spec.register(&vm)?;
    rough.register(&vm)?;
    bg.register(&vm)?;
    var.register(&vm)?;
    light.register(&vm)?;
    assert!(
        sdf.register(&vm).is_err(),
        "duplicate names must be refused"
    );
    let names = vm
        .data()
        .lock()
        .unwrap()
        .keys()
        .cloned()
        .collect::<Vec<_>>();
    assert!(names.contains(&"sdf.lin3.g".to_owned()));
    assert!(names.contains(&"background.trunk.lin5.w".to_owned()));
    assert!(names.contains(&"variance.v".to_owned()));
    Ok(())
}

#[test]
fn field_outputs_have_their_shapes_and_ranges() -> Result<()> {
    let dev = Device::Cpu;
    let dt = DType::F32;
    let n = 17;
    let f = 8;
    let radiance_cfg = RadianceConfig {
        hidden_layers: 4,
        width: 32,
        skips: vec![2],
        ..RunConfig::paper().stage1.radiance
    };
    let radiance =
        RadianceNetwork::new("radiance", &radiance_cfg, f, MlpBackend::Fused, 1, dt, &dev)?;
    let (p, nrm, d, feat) = (
        rows(1, n, 3)?,
        rows(2, n, 3)?,
        rows(3, n, 3)?,
        rows(4, n, f)?,
    );
    let rgb = radiance.eval(&radiance.params()?, &p, &nrm, &d, &feat)?;
    assert_eq!(rgb.dims(), [n, 3]);
    let v = rgb.flatten_all()?.to_vec1::<f32>()?;
    assert!(v.iter().all(|&c| c > 0.0 && c < 1.0));
    assert!(
        radiance
            .eval(&radiance.params()?, &p, &nrm, &d, &rows(4, n, f + 1)?)
            .is_err()
    );
    assert!(
        radiance
            .eval(&radiance.params()?, &p, &rows(2, n - 1, 3)?, &d, &feat)
            .is_err()
    );

    let head = MaterialHeadConfig {
        hidden_layers: 2,
        width: 16,
        ..RunConfig::paper().stage2.roughness
    };
    let spec_cfg = SpecularAlbedoConfig {
        head: MaterialHeadConfig {
            output_bias: 0.4,
            output_offset: 0.0,
            ..head.clone()
        },
        metal: false,
    };
    let spec = SpecularAlbedoNetwork::new(
        "specular_albedo",
        &spec_cfg,
        f,
        MlpBackend::Fused,
        2,
        dt,
        &dev,
    )?;
    let k = spec
        .eval(&spec.params()?, &p, &nrm, &feat, None)?
        .to_vec2::<f32>()?;
    assert!(
        k.iter()
            .all(|r| r[0] >= 0.0 && r[0] == r[1] && r[1] == r[2]),
        "grey and non-negative"
    );
    let metal = SpecularAlbedoNetwork::new(
        "specular_albedo",
        &SpecularAlbedoConfig {
            metal: true,
            ..spec_cfg
        },
        f,
        MlpBackend::Fused,
        2,
        dt,
        &dev,
    )?;
    let km = metal
        .eval(&metal.params()?, &p, &nrm, &feat, None)?
        .to_vec2::<f32>()?;
    for (g, c) in k.iter().zip(&km) {
        assert!(
            (g[0] - (c[0] + c[1] + c[2]) / 3.0).abs() < 1e-6,
            "grey = channel mean of the metal output"
        );
    }
    let rough = RoughnessNetwork::new("roughness", &head, f, MlpBackend::Fused, 3, dt, &dev)?;
    let a = rough.eval(&rough.params()?, &p, &nrm, &feat, None)?;
    assert_eq!(a.dims(), [n, 1]);
    assert!(
        a.flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|&v| v >= 0.01)
    );

    let bg_cfg = BackgroundConfig {
        hidden_layers: 4,
        width: 32,
        skips: vec![3],
        view_width: 16,
        ..RunConfig::paper().stage1.background
    };
    let bg = BackgroundNetwork::new("background", &bg_cfg, MlpBackend::Fused, 4, dt, &dev)?;
    let far = (rows(5, n, 3)? * 4.0)?;
    let BackgroundOutput {
        density: sigma,
        rgb: col,
    } = bg.eval(&bg.params()?, &far, &d)?;
    assert_eq!(sigma.dims(), [n, 1]);
    assert_eq!(col.dims(), [n, 3]);
    assert!(
        sigma
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|&s| s >= 0.0)
    );
    assert!(
        col.flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .all(|&c| c > 0.0 && c < 1.0)
    );
    assert!(bg.eval(&bg.params()?, &far, &rows(3, n + 1, 3)?).is_err());
    Ok(())
}

#[test]
fn configs_round_trip_through_serde() {
    let cfg = RunConfig::paper().stage1.sdf;
    let s = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<SdfConfig>(&s).unwrap(), cfg);
    let b = RunConfig::paper().stage1.background;
    assert_eq!(
        serde_json::from_str::<BackgroundConfig>(&serde_json::to_string(&b).unwrap()).unwrap(),
        b
    );
    let m = MlpConfig {
        d_in: 3,
        d_out: 1,
        hidden_layers: 1,
        width: 4,
        skips: vec![],
        skip_style: SkipStyle::Nerf,
        activation: Activation::Softplus { beta: 100.0 },
        weight_norm: true,
    };
    let s = serde_json::to_string(&m).unwrap();
    assert_eq!(serde_json::from_str::<MlpConfig>(&s).unwrap(), m);
}

/// Empty batches give empty outputs, not errors or panics (candle's CPU reductions panic on
/// empty tensors, so the fields guard them).
#[test]
fn empty_batches() -> Result<()> {
    let dev = Device::Cpu;
    let dt = DType::F32;
    let f = 4;
    let e3 = Tensor::zeros((0, 3), dt, &dev)?;
    let ef = Tensor::zeros((0, f), dt, &dev)?;
    let rc = RadianceConfig {
        hidden_layers: 2,
        width: 8,
        skips: vec![1],
        ..RunConfig::paper().stage1.radiance
    };
    let r = RadianceNetwork::new("radiance", &rc, f, MlpBackend::Fused, 0, dt, &dev)?;
    assert_eq!(r.eval(&r.params()?, &e3, &e3, &e3, &ef)?.dims(), [0, 3]);
    let head = MaterialHeadConfig {
        hidden_layers: 1,
        width: 8,
        ..RunConfig::paper().stage2.roughness
    };
    let s = SpecularAlbedoNetwork::new(
        "specular_albedo",
        &SpecularAlbedoConfig {
            head: head.clone(),
            metal: false,
        },
        f,
        MlpBackend::Fused,
        0,
        dt,
        &dev,
    )?;
    assert_eq!(s.eval(&s.params()?, &e3, &e3, &ef, None)?.dims(), [0, 3]);
    let a = RoughnessNetwork::new("roughness", &head, f, MlpBackend::Fused, 0, dt, &dev)?;
    assert_eq!(a.eval(&a.params()?, &e3, &e3, &ef, None)?.dims(), [0, 1]);
    let bc = BackgroundConfig {
        hidden_layers: 2,
        width: 8,
        skips: vec![2],
        view_width: 4,
        ..RunConfig::paper().stage1.background
    };
    let b = BackgroundNetwork::new("background", &bc, MlpBackend::Fused, 0, dt, &dev)?;
    let BackgroundOutput { density: d, rgb: c } = b.eval(&b.params()?, &e3, &e3)?;
    assert_eq!((d.dims(), c.dims()), (&[0, 1][..], &[0, 3][..]));
    Ok(())
}
