//! Parameter gradients of losses of ∇ₓS: the hand-written reverse sweep + first-order backward
//! against candle's own double backward. Candle detaches gradients unless
//! `CANDLE_GRAD_DO_NOT_DETACH` is set; the variable is process-wide (read once per thread), so this
//! file holds a single test and no other test shares its process.

mod common;

use candle_core::{DType, Device, Result, Var};
use common::*;
use iron_neural::{Field, MlpBackend, Parameters, SdfField, SdfNetwork, SdfRequest};

#[test]
fn sweep_gradients_match_candle_double_backward() -> Result<()> {
    // SAFETY: set before any other thread of this test binary reads the environment; this
    // file contains only this test.
    unsafe { std::env::set_var("CANDLE_GRAD_DO_NOT_DETACH", "1") };
    let dev = Device::Cpu;
    let build = |backend| -> Result<SdfNetwork> {
        let net = SdfNetwork::new("sdf", &small_sdf_config(), backend, 8, DType::F64, &dev)?;
        perturb(&net, 21, 0.3, 0.05)?;
        Ok(net)
    };
    let net = build(MlpBackend::Fused)?;
    let x0 = points(5, 32, -1.0, 1.0)?;

    // Ours: reverse sweep, one backward.
    let g_sweep = sdf_gradient(&net, &x0)?;
    let ours = sweep_loss(&net, &x0)?.backward()?;

    // Candle: ∇ₓS by a first backward that keeps its graph, then a backward of the loss of it.
    // This needs candle's own ops: the fused kernels' backward is not differentiable again. The
    // same network on the candle backend (same seed and perturbation, so the same values).
    let unfused = build(MlpBackend::Candle)?;
    let x = Var::from_tensor(&x0)?;
    let request = SdfRequest {
        feature: true,
        gradient: false,
    };
    let out = unfused.eval(&unfused.params()?, x.as_tensor(), request)?;
    let (s, f) = (out.sdf, out.feature.unwrap());
    let first = s.sum_all()?.backward()?;
    let g_candle = first
        .get(x.as_tensor())
        .ok_or_else(|| candle_core::Error::Msg("no dS/dx".into()))?
        .clone();
    let theirs = loss_of(&s, &f, &g_candle)?.backward()?;

    let gx_err = ((&g_sweep - &g_candle)?.sqr()?.sum_all()?.sqrt()?
        / g_candle.sqr()?.sum_all()?.sqrt()?)?
    .to_scalar::<f64>()?;
    let (mut worst_name, mut worst, mut num, mut den) = (String::new(), 0f64, 0f64, 0f64);
    for (p, q) in net.named_vars().into_iter().zip(unfused.named_vars()) {
        assert_eq!(p.name, q.name);
        let a = ours
            .get(p.var.as_tensor())
            .ok_or_else(|| candle_core::Error::Msg(format!("sweep: no gradient for {}", p.name)))?;
        let b = theirs.get(q.var.as_tensor()).ok_or_else(|| {
            candle_core::Error::Msg(format!("candle: no gradient for {}", p.name))
        })?;
        let d2 = (a - b)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
        let b2 = b.sqr()?.sum_all()?.to_scalar::<f64>()?;
        let rel = (d2 / b2.max(1e-300)).sqrt();
        if rel > worst {
            worst = rel;
            worst_name = p.name.clone();
        }
        num += d2;
        den += b2;
    }
    let total = (num / den).sqrt();
    eprintln!(
        "sweep vs candle double backward: grad_x rel {gx_err:.2e}; dL/dtheta rel over all params {total:.2e}, worst single tensor {worst:.2e} ({worst_name})"
    );
    assert!(gx_err <= 1e-10, "grad_x differs: {gx_err:e}");
    assert!(worst <= 1e-5, "{worst_name}: relative error {worst:e}");
    assert!(total <= 1e-5, "relative error {total:e}");
    Ok(())
}
