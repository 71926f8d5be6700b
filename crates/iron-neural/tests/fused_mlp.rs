//! The fused MLP kernels (`iron_neural::fused`) against the generic candle path: forward, the
//! ∇ₓ sweep, and every parameter and input gradient of a loss with an eikonal term and a
//! normal-dependent term, for the network shapes of every preset.
//!
//! Errors are measured per tensor as max|fused − candle| / max|candle| (normwise relative).

mod common;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::{rel_err, var_grads};
use iron_neural::config::RunConfig;
use iron_neural::params::HostRng;
use iron_neural::{Mlp, MlpBackend, MlpConfig, MlpInit, MlpOutput, MlpRequest, Parameters};

/// Loss of y and (optionally) g = ∂y_0/∂x: a random linear term of y, an eikonal term of g and a
/// random linear term of g. Returns (y, g, every gradient: variables in order, then x).
fn run(
    mlp: &Mlp,
    x: &Var,
    with_grad: bool,
    cy: &Tensor,
    cg: &Tensor,
) -> Result<(Tensor, Option<Tensor>, Vec<Tensor>)> {
    let request = if with_grad {
        MlpRequest::with_input_grad(mlp, 0)
    } else {
        MlpRequest::all(mlp)
    };
    let MlpOutput { y, input_grad: g } = mlp.eval(&mlp.params()?, x.as_tensor(), request)?;
    let mut loss = (&y * cy)?.sum_all()?;
    if let Some(g) = &g {
        let norm = g.sqr()?.sum_keepdim(1)?.sqrt()?;
        let eik = (norm - 1.0)?.sqr()?.sum_all()?;
        loss = (loss + (eik * 0.1)?)?;
        loss = (loss + (g * cg)?.sum_all()?)?;
    }
    let grads = loss.backward()?;
    let mut out = var_grads(mlp, &grads)?;
    out.push(grads.get(x.as_tensor()).cloned().unwrap());
    Ok((y, g, out))
}

/// Compares the two paths for `cfg` on `n` random points; returns the largest relative error.
fn compare(
    name: &str,
    cfg: &MlpConfig,
    init: MlpInit,
    n: usize,
    dtype: DType,
    with_grad: bool,
) -> Result<f64> {
    let dev = Device::Cpu;
    let build = |backend| Mlp::new("m", cfg, init, backend, 3, dtype, &dev);
    // The same network (same seed) on the fused kernels and on candle's ops.
    let (mlp, unfused) = (build(MlpBackend::Fused)?, build(MlpBackend::Candle)?);
    let x = Var::from_tensor(&HostRng::for_param(1, "x").uniform_tensor(
        &[n, cfg.d_in],
        -1.0,
        1.0,
        dtype,
        &dev,
    )?)?;
    let cy = HostRng::for_param(2, "cy").normal_tensor(&[n, cfg.d_out], 0.0, 1.0, dtype, &dev)?;
    let cg = HostRng::for_param(4, "cg").normal_tensor(&[n, cfg.d_in], 0.0, 1.0, dtype, &dev)?;
    let (yf, gf, df) = run(&mlp, &x, with_grad, &cy, &cg)?;
    let (yu, gu, du) = run(&unfused, &x, with_grad, &cy, &cg)?;
    let mut worst = rel_err(&yf, &yu)?;
    let mut report = format!("{name} ({dtype:?}, N {n}): y {worst:.1e}");
    if let (Some(gf), Some(gu)) = (&gf, &gu) {
        let e = rel_err(gf, gu)?;
        report += &format!(", grad_x {e:.1e}");
        worst = worst.max(e);
    }
    let names: Vec<String> = mlp
        .named_vars()
        .into_iter()
        .map(|v| v.name)
        .chain(["x".to_owned()])
        .collect();
    let mut worst_grad = (0.0, String::new());
    for ((a, b), nm) in df.iter().zip(&du).zip(&names) {
        let e = rel_err(a, b)?;
        if e > worst_grad.0 {
            worst_grad = (e, nm.clone());
        }
    }
    report += &format!(", gradients {:.1e} ({})", worst_grad.0, worst_grad.1);
    eprintln!("{report}");
    Ok(worst.max(worst_grad.0))
}

fn geometric() -> MlpInit {
    MlpInit::Geometric {
        radius: 0.5,
        xyz_dims: 3,
    }
}

/// The `cpu` preset's SDF network (config and an f32 network with the geometric init).
fn cpu_sdf() -> Result<(MlpConfig, Mlp)> {
    let s1 = RunConfig::named("cpu")
        .map_err(candle_core::Error::wrap)?
        .stage1;
    let cfg = s1.sdf.mlp_config();
    let mlp = Mlp::new(
        "m",
        &cfg,
        geometric(),
        MlpBackend::Fused,
        3,
        DType::F32,
        &Device::Cpu,
    )?;
    Ok((cfg, mlp))
}

/// Every network shape of the stage-1 and stage-2 presets.
fn preset_shapes(preset: &str) -> Result<Vec<(String, MlpConfig, MlpInit, bool)>> {
    let run = RunConfig::named(preset).map_err(candle_core::Error::wrap)?;
    let (s1, s2) = (&run.stage1, &run.stage2);
    let f = s1.sdf.feature_size;
    let (spec, rough) = (&s2.specular.head, &s2.roughness);
    Ok(vec![
        (
            format!("{preset} sdf"),
            s1.sdf.mlp_config(),
            geometric(),
            true,
        ),
        (
            format!("{preset} radiance"),
            s1.radiance.mlp_config(f),
            MlpInit::TorchDefault,
            false,
        ),
        (
            format!("{preset} background trunk"),
            s1.background.trunk_config(),
            MlpInit::TorchDefault,
            false,
        ),
        (
            format!("{preset} background view"),
            s1.background.view_config(),
            MlpInit::TorchDefault,
            false,
        ),
        (
            format!("{preset} specular"),
            spec.mlp_config(1, f),
            MlpInit::TorchDefault,
            false,
        ),
        (
            format!("{preset} roughness"),
            rough.mlp_config(1, f),
            MlpInit::TorchDefault,
            false,
        ),
    ])
}

#[test]
fn fused_matches_candle_for_the_paper_shapes_f32() -> Result<()> {
    for (name, cfg, init, with_grad) in preset_shapes("paper")? {
        let e = compare(&name, &cfg, init, 300, DType::F32, with_grad)?;
        assert!(e < 1e-5, "{name}: relative error {e:e}");
    }
    Ok(())
}

#[test]
fn fused_matches_candle_for_the_cpu_shapes_f32() -> Result<()> {
    // 1100 points: several blocks and several gradient chunks, the last ones partial.
    for (name, cfg, init, with_grad) in preset_shapes("cpu")? {
        let e = compare(&name, &cfg, init, 1100, DType::F32, with_grad)?;
        assert!(e < 1e-5, "{name}: relative error {e:e}");
    }
    Ok(())
}

#[test]
fn fused_matches_candle_in_f64() -> Result<()> {
    for (name, cfg, init, with_grad) in preset_shapes("cpu")? {
        let e = compare(&name, &cfg, init, 700, DType::F64, with_grad)?;
        assert!(e < 1e-11, "{name}: relative error {e:e}");
    }
    Ok(())
}

/// The sweep (and its second-order backward) for every skip style and both activations, with
/// the sweep on a ReLU network too.
#[test]
fn fused_sweep_for_every_skip_style() -> Result<()> {
    use iron_neural::{Activation, SkipStyle};
    for style in [SkipStyle::Idr, SkipStyle::IdrWide, SkipStyle::Nerf] {
        for act in [Activation::Relu, Activation::Softplus { beta: 100.0 }] {
            for skips in [vec![], vec![1], vec![2, 3]] {
                let cfg = MlpConfig {
                    d_in: 7,
                    d_out: 4,
                    hidden_layers: 3,
                    width: 24,
                    skips,
                    skip_style: style,
                    activation: act,
                    weight_norm: true,
                };
                for dtype in [DType::F32, DType::F64] {
                    let e = compare(
                        &format!("{style:?} {act:?} skips {:?}", cfg.skips),
                        &cfg,
                        MlpInit::TorchDefault,
                        150,
                        dtype,
                        true,
                    )?;
                    let tol = if dtype == DType::F32 { 1e-5 } else { 1e-11 };
                    assert!(e < tol, "relative error {e:e}");
                }
            }
        }
    }
    Ok(())
}

/// Results do not depend on the number of threads (fixed blocks, fixed reduction order).
#[test]
fn fused_gradients_do_not_depend_on_the_thread_count() -> Result<()> {
    let (cfg, mlp) = cpu_sdf()?;
    let dev = Device::Cpu;
    let x = Var::from_tensor(&HostRng::for_param(1, "x").uniform_tensor(
        &[2000, cfg.d_in],
        -1.0,
        1.0,
        DType::F32,
        &dev,
    )?)?;
    let cy = HostRng::for_param(2, "cy").normal_tensor(
        &[2000, cfg.d_out],
        0.0,
        1.0,
        DType::F32,
        &dev,
    )?;
    let cg =
        HostRng::for_param(4, "cg").normal_tensor(&[2000, cfg.d_in], 0.0, 1.0, DType::F32, &dev)?;
    let flat = |v: Vec<Tensor>| -> Result<Vec<Vec<f32>>> {
        v.iter()
            .map(|t| t.flatten_all()?.to_vec1::<f32>())
            .collect()
    };
    let (_, _, a) = run(&mlp, &x, true, &cy, &cg)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (_, _, b) = pool.install(|| run(&mlp, &x, true, &cy, &cg))?;
    assert_eq!(flat(a)?, flat(b)?);
    Ok(())
}

/// The backward from the forward's tape and the backward that recomputes it agree exactly.
#[test]
fn fused_backward_with_and_without_tape_agree() -> Result<()> {
    use iron_neural::fused::{FusedMlpOp, FusedMode, FusedPlan};
    use std::sync::Arc;
    let (cfg, mlp) = cpu_sdf()?;
    let p = mlp.flat_params()?.to_vec1::<f32>()?;
    let n = 1000;
    let x = HostRng::for_param(1, "x")
        .uniform_tensor(&[n * cfg.d_in], -1.0, 1.0, DType::F32, &Device::Cpu)?
        .to_vec1::<f32>()?;
    let plan = Arc::new(FusedPlan::new(&cfg));
    for mode in [FusedMode::Forward, FusedMode::WithInputGrad(0)] {
        let oc = cfg.d_out
            + if mode == FusedMode::Forward {
                0
            } else {
                cfg.d_in
            };
        let g = HostRng::for_param(2, "g")
            .normal_tensor(&[n * oc], 0.0, 1.0, DType::F32, &Device::Cpu)?
            .to_vec1::<f32>()?;
        let with = FusedMlpOp::new(plan.clone(), mode, true)?;
        let without = FusedMlpOp::new(plan.clone(), mode, false)?;
        let ya = with.forward_host(&x, &p)?;
        let yb = without.forward_host(&x, &p)?;
        assert_eq!(ya, yb);
        let ga = with.backward_host(&x, &p, &g)?;
        let gb = without.backward_host(&x, &p, &g)?;
        assert_eq!(ga, gb, "{mode:?}");
        // Without the input gradient: the same parameter gradient, no x̄.
        let no_x = FusedMlpOp::new(plan.clone(), mode, false)?.without_input_gradient();
        let (xc, pc) = no_x.backward_host(&x, &p, &g)?;
        assert!(xc.is_empty());
        assert_eq!(pc, ga.1, "{mode:?}");
        assert!(ga.0.iter().any(|v| *v != 0.0));
    }
    Ok(())
}

/// The kernels reading transposed weights (built by a large call itself, or handed over from a
/// frozen snapshot) give the same bits as with the row-major weights alone: forward, sweep and
/// every gradient, f32 and f64, the paper's SDF and its SDF-only head.
#[test]
fn transposed_weights_give_the_same_bits() -> Result<()> {
    use iron_neural::fused::{FusedMlpOp, FusedMode, FusedPlan, TransposedWeights};
    use std::sync::Arc;
    let s1 = RunConfig::paper().stage1;
    let cfg = s1.sdf.mlp_config();
    let dev = Device::Cpu;
    for dtype in [DType::F32, DType::F64] {
        let mlp = Mlp::new("m", &cfg, geometric(), MlpBackend::Fused, 3, dtype, &dev)?;
        let pt = mlp.flat_params()?.detach();
        let full = Arc::new(FusedPlan::new(&cfg));
        let cache = TransposedWeights::new(&full, &pt)?;
        for (plan, mode) in [
            (full.clone(), FusedMode::WithInputGrad(0)),
            (full.clone(), FusedMode::Forward),
            (Arc::new(full.with_outputs(1)?), FusedMode::Forward),
        ] {
            let oc = FusedMlpOp::new(plan.clone(), mode, false)?.out_cols();
            // 2100 points build their own transposed weights; 300 use the handed-over ones.
            for (n, cached) in [(2100, false), (300, true)] {
                let x = HostRng::for_param(1, "x").uniform_tensor(
                    &[n * cfg.d_in],
                    -1.0,
                    1.0,
                    dtype,
                    &dev,
                )?;
                let g =
                    HostRng::for_param(2, "g").normal_tensor(&[n * oc], 0.0, 1.0, dtype, &dev)?;
                let op = || FusedMlpOp::new(plan.clone(), mode, false);
                let fast = if cached {
                    op()?.with_transposed_weights(cache.clone())
                } else {
                    op()?
                };
                let plain = op()?.without_transposed_weights();
                if dtype == DType::F32 {
                    let (x, p, g) = (
                        x.to_vec1::<f32>()?,
                        pt.to_vec1::<f32>()?,
                        g.to_vec1::<f32>()?,
                    );
                    let y = fast.forward_host(&x, &p)?;
                    assert_eq!(y, plain.forward_host(&x, &p)?, "{dtype:?} {mode:?} n {n}");
                    assert!(y.iter().all(|v| v.is_finite()) && y.iter().any(|v| *v != 0.0));
                    let grads = fast.backward_host(&x, &p, &g)?;
                    assert_eq!(
                        grads,
                        plain.backward_host(&x, &p, &g)?,
                        "{dtype:?} {mode:?} n {n}"
                    );
                } else {
                    let (x, p, g) = (
                        x.to_vec1::<f64>()?,
                        pt.to_vec1::<f64>()?,
                        g.to_vec1::<f64>()?,
                    );
                    let y = fast.forward_host(&x, &p)?;
                    assert_eq!(y, plain.forward_host(&x, &p)?, "{dtype:?} {mode:?} n {n}");
                    let grads = fast.backward_host(&x, &p, &g)?;
                    assert_eq!(
                        grads,
                        plain.backward_host(&x, &p, &g)?,
                        "{dtype:?} {mode:?} n {n}"
                    );
                }
            }
        }
    }
    Ok(())
}

/// With no cotangent on the sweep's output (∇ₓS used detached) the backward of the op with the
/// sweep gives exactly the gradients of the op without it.
#[test]
fn detached_sweep_output_adds_nothing_to_the_backward() -> Result<()> {
    use iron_neural::fused::{FusedMlpOp, FusedMode, FusedPlan};
    use std::sync::Arc;
    let (cfg, mlp) = cpu_sdf()?;
    let dev = Device::Cpu;
    let p = mlp.flat_params()?.to_vec1::<f32>()?;
    let n = 700;
    let x = HostRng::for_param(1, "x")
        .uniform_tensor(&[n * cfg.d_in], -1.0, 1.0, DType::F32, &dev)?
        .to_vec1::<f32>()?;
    let gy = HostRng::for_param(2, "g")
        .normal_tensor(&[n * cfg.d_out], 0.0, 1.0, DType::F32, &dev)?
        .to_vec1::<f32>()?;
    // [ȳ | 0] for the op with the sweep.
    let mut g = vec![0f32; n * (cfg.d_out + cfg.d_in)];
    for r in 0..n {
        let row = r * (cfg.d_out + cfg.d_in);
        g[row..row + cfg.d_out].copy_from_slice(&gy[r * cfg.d_out..(r + 1) * cfg.d_out]);
    }
    let plan = Arc::new(FusedPlan::new(&cfg));
    for tape in [true, false] {
        let sweep = FusedMlpOp::new(plan.clone(), FusedMode::WithInputGrad(0), tape)?;
        let plain = FusedMlpOp::new(plan.clone(), FusedMode::Forward, tape)?;
        sweep.forward_host(&x, &p)?;
        plain.forward_host(&x, &p)?;
        let a = sweep.backward_host(&x, &p, &g)?;
        let b = plain.backward_host(&x, &p, &gy)?;
        assert_eq!(a, b, "tape {tape}");
        assert!(a.1.iter().any(|v| *v != 0.0));
    }
    Ok(())
}

/// Through candle: an MLP on a constant input (no gradient wanted for it) gives the same
/// parameter gradients as on a variable input, and no gradient for the input.
#[test]
fn constant_input_gets_no_gradient_and_the_same_parameter_gradients() -> Result<()> {
    let (cfg, mlp) = cpu_sdf()?;
    let n = 700;
    let x = HostRng::for_param(1, "x").uniform_tensor(
        &[n, cfg.d_in],
        -1.0,
        1.0,
        DType::F32,
        &Device::Cpu,
    )?;
    let xv = Var::from_tensor(&x)?;
    let loss_of = |x: &Tensor| -> Result<Tensor> {
        let out = mlp.eval(&mlp.params()?, x, MlpRequest::with_input_grad(&mlp, 0))?;
        let g = out.input_grad.unwrap();
        out.y.sum_all()? + g.sqr()?.sum_all()?
    };
    let with_x = loss_of(xv.as_tensor())?.backward()?;
    let without_x = loss_of(&x)?.backward()?;
    assert!(with_x.get(xv.as_tensor()).is_some());
    assert!(without_x.get(&x).is_none());
    for nv in mlp.named_vars() {
        let a = with_x.get(nv.var.as_tensor()).unwrap();
        let b = without_x.get(nv.var.as_tensor()).unwrap();
        assert_eq!(rel_err(b, a)?, 0.0, "{}", nv.name);
    }
    Ok(())
}
