//! ∇ₓS from the reverse sweep, and parameter gradients of losses of ∇ₓS, against central finite
//! differences (f64). Run with `--nocapture` to see the measured errors.

mod common;

use candle_core::{DType, Device, Result, Tensor};
use common::*;
use iron_neural::config::RunConfig;
use iron_neural::{MlpBackend, Parameters, SdfNetwork};

/// max over points of ‖∇S_sweep − ∇S_fd‖ / ‖∇S_fd‖.
fn spatial_gradient_error(net: &SdfNetwork, x: &Tensor, h: f64) -> Result<f64> {
    let n = x.dim(0)?;
    let grad = sdf_gradient(net, x)?.to_vec2::<f64>()?;
    let mut fd = vec![[0f64; 3]; n];
    for j in 0..3 {
        let mut e = vec![0f64; 3];
        e[j] = h;
        let e = Tensor::new(e.as_slice(), x.device())?.unsqueeze(0)?;
        let sp = sdf_value(net, &x.broadcast_add(&e)?)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let sm = sdf_value(net, &x.broadcast_sub(&e)?)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        for i in 0..n {
            fd[i][j] = (sp[i] - sm[i]) / (2.0 * h);
        }
    }
    let mut worst = 0f64;
    for i in 0..n {
        let diff: f64 = (0..3)
            .map(|j| (grad[i][j] - fd[i][j]).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm: f64 = (0..3).map(|j| fd[i][j].powi(2)).sum::<f64>().sqrt();
        worst = worst.max(diff / norm);
    }
    Ok(worst)
}

#[test]
fn spatial_gradient_matches_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let h = 1e-6;
    // Small net at geometric init, then with random (non-init) weights.
    let small = SdfNetwork::new(
        "sdf",
        &small_sdf_config(),
        MlpBackend::Fused,
        3,
        DType::F64,
        &dev,
    )?;
    let x = points(1, 64, -1.2, 1.2)?;
    let e_init = spatial_gradient_error(&small, &x, h)?;
    perturb(&small, 11, 0.3, 0.05)?;
    let e_rand = spatial_gradient_error(&small, &x, h)?;
    // Paper-size net, a few points, at init and perturbed.
    let paper = SdfNetwork::new(
        "sdf",
        &RunConfig::paper().stage1.sdf,
        MlpBackend::Fused,
        4,
        DType::F64,
        &dev,
    )?;
    let xp = points(2, 6, -1.0, 1.0)?;
    let e_paper_init = spatial_gradient_error(&paper, &xp, h)?;
    perturb(&paper, 12, 0.2, 0.01)?;
    let e_paper_rand = spatial_gradient_error(&paper, &xp, h)?;
    eprintln!(
        "grad_x S vs central FD (h = {h}): small init {e_init:.2e}, small random {e_rand:.2e}, paper init {e_paper_init:.2e}, paper random {e_paper_rand:.2e}"
    );
    for e in [e_init, e_rand, e_paper_init, e_paper_rand] {
        assert!(e <= 1e-6, "relative error {e:e}");
    }
    Ok(())
}

/// Gradient of L(θ) (eikonal + normal term + S and f terms) with respect to v, g and b of every
/// layer: backward through the sweep vs central differences of L.
///
/// L is evaluated with ∇ₓS from the sweep, which the test above shows to be ∇ₓS to ~1e-9; this
/// test shows that first-order autodiff differentiates it exactly. (A wrong sweep would still
/// pass here; `spatial_gradient_matches_finite_differences` and `tests/double_backward.rs`
/// catch it.)
#[test]
fn weight_gradient_of_normal_losses_matches_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let net = SdfNetwork::new(
        "sdf",
        &small_sdf_config(),
        MlpBackend::Fused,
        5,
        DType::F64,
        &dev,
    )?;
    perturb(&net, 13, 0.3, 0.05)?;
    let x = points(3, 24, -1.0, 1.0)?;
    let grads = sweep_loss(&net, &x)?.backward()?;
    let h = 1e-6;
    let (mut worst, mut num, mut den, mut checked) = (0f64, 0f64, 0f64, 0usize);
    for p in net.named_vars() {
        let g = grads
            .get(p.var.as_tensor())
            .ok_or_else(|| candle_core::Error::Msg(format!("no gradient for {}", p.name)))?;
        for i in pick_entries(&p.var, &p.name, 4) {
            let a = entry(g, i)?;
            let f = || sweep_loss(&net, &x)?.to_scalar::<f64>();
            let b = fd_entry(&p.var, i, h, &f)?;
            worst = worst.max((a - b).abs() / b.abs().max(1e-3));
            num += (a - b).powi(2);
            den += b.powi(2);
            checked += 1;
        }
    }
    let rel = (num / den).sqrt();
    eprintln!(
        "dL/dtheta (sweep + backward) vs central FD (h = {h}) on {checked} entries: max entrywise {worst:.2e} (|fd| floored at 1e-3), vector relative {rel:.2e}"
    );
    assert!(worst <= 1e-5, "max entrywise relative error {worst:e}");
    assert!(rel <= 1e-5, "vector relative error {rel:e}");
    Ok(())
}
