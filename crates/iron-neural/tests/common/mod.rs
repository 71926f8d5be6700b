//! Helpers shared by the gradient test files.
#![allow(dead_code)]

use candle_core::{DType, Device, Result, Tensor, Var};
use iron_neural::config::RunConfig;
use iron_neural::params::HostRng;
use iron_neural::{Field, Parameters, SdfConfig, SdfField, SdfNetwork, SdfRequest};

/// S of `net` at `x` with its current, differentiable parameter values.
pub fn sdf_value(net: &SdfNetwork, x: &Tensor) -> Result<Tensor> {
    Ok(net.eval(&net.params()?, x, SdfRequest::VALUE)?.sdf)
}

/// ∇ₓS of `net` at `x` with its current, differentiable parameter values.
pub fn sdf_gradient(net: &SdfNetwork, x: &Tensor) -> Result<Tensor> {
    Ok(sdf_all(net, x)?.2)
}

/// (S, f, ∇ₓS) of `net` at `x` with its current, differentiable parameter values.
pub fn sdf_all(net: &SdfNetwork, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let out = net.eval(&net.params()?, x, SdfRequest::ALL)?;
    match (out.feature, out.gradient) {
        (Some(f), Some(g)) => Ok((out.sdf, f, g)),
        _ => candle_core::bail!("the SDF did not return its feature and gradient"),
    }
}

/// A small but non-trivial SDF network: γ3, 4 hidden layers of 24, IDR skip at 2, 5 features,
/// Softplus β = 100 (the paper's sharpness), weight norm, geometric init.
pub fn small_sdf_config() -> SdfConfig {
    SdfConfig {
        n_freqs: 3,
        hidden_layers: 4,
        width: 24,
        skips: vec![2],
        feature_size: 5,
        ..RunConfig::paper().stage1.sdf
    }
}

/// Moves every parameter away from its initial value (so tests cannot pass on structure that
/// only holds at init, such as the zeroed encoding columns): p ← p (1 + a N) + b N.
pub fn perturb(net: &impl Parameters, seed: u64, a: f64, b: f64) -> Result<()> {
    for p in net.named_vars() {
        let t = p.var.as_tensor();
        let mut rng = HostRng::for_param(seed, &p.name);
        let n1 = rng.normal_tensor(t.dims(), 0.0, 1.0, t.dtype(), t.device())?;
        let n2 = rng.normal_tensor(t.dims(), 0.0, 1.0, t.dtype(), t.device())?;
        let new = ((t * (n1.affine(a, 1.0)?))? + n2.affine(b, 0.0)?)?;
        p.var.set(&new)?;
    }
    Ok(())
}

/// Seeded points in [-lo, hi]³, `[n, 3]` f64.
pub fn points(seed: u64, n: usize, lo: f64, hi: f64) -> Result<Tensor> {
    HostRng::for_param(seed, "test-points").uniform_tensor(
        &[n, 3],
        lo,
        hi,
        DType::F64,
        &Device::Cpu,
    )
}

/// The test loss: eikonal + a normal-dependent term + terms of S and f, so every path of
/// the network (value, feature and gradient) carries a derivative:
/// L = mean((‖∇S‖ − 1)²) + Σ ⟨∇S/‖∇S‖, d⟩ + 0.3 Σ S + 0.1 Σ f·c.
pub fn loss_of(sdf: &Tensor, feature: &Tensor, grad: &Tensor) -> Result<Tensor> {
    let dev = grad.device();
    let n = grad.dim(0)?;
    let d = Tensor::new(&[[0.3f64, -0.5, 0.81]], dev)?;
    let c = HostRng::for_param(77, "feature-cotangent").normal_tensor(
        feature.dims(),
        0.0,
        1.0,
        DType::F64,
        dev,
    )?;
    let norm = grad.sqr()?.sum_keepdim(1)?.sqrt()?;
    let eik = (norm.affine(1.0, -1.0)?.sqr()?.sum_all()? / n as f64)?;
    let normal_term = grad.broadcast_div(&norm)?.broadcast_mul(&d)?.sum_all()?;
    let s_term = sdf.sum_all()?.affine(0.3, 0.0)?;
    let f_term = (feature * c)?.sum_all()?.affine(0.1, 0.0)?;
    eik + normal_term + s_term + f_term
}

/// L(θ) with ∇ₓS from the reverse sweep.
pub fn sweep_loss(net: &SdfNetwork, x: &Tensor) -> Result<Tensor> {
    let (s, f, g) = sdf_all(net, x)?;
    loss_of(&s, &f, &g)
}

/// Indices of `k` seeded entries of a variable (all of them when it is small).
pub fn pick_entries(var: &Var, name: &str, k: usize) -> Vec<usize> {
    let n = var.elem_count();
    if n <= k {
        return (0..n).collect();
    }
    let mut rng = HostRng::for_param(4242, name);
    let mut out: Vec<usize> = Vec::with_capacity(k);
    while out.len() < k {
        let i = (rng.uniform(0.0, n as f64) as usize).min(n - 1);
        if !out.contains(&i) {
            out.push(i);
        }
    }
    out
}

/// Central finite difference of `f` with respect to entry `i` of `var` (restored afterwards).
pub fn fd_entry(var: &Var, i: usize, h: f64, f: &dyn Fn() -> Result<f64>) -> Result<f64> {
    let orig = var.as_tensor().copy()?;
    let shape = orig.dims().to_vec();
    let mut data = orig.flatten_all()?.to_vec1::<f64>()?;
    let x0 = data[i];
    data[i] = x0 + h;
    var.set(&Tensor::from_vec(
        data.clone(),
        shape.as_slice(),
        orig.device(),
    )?)?;
    let fp = f()?;
    data[i] = x0 - h;
    var.set(&Tensor::from_vec(data, shape.as_slice(), orig.device())?)?;
    let fm = f()?;
    var.set(&orig)?;
    Ok((fp - fm) / (2.0 * h))
}

/// Entry `i` of a tensor, as f64.
pub fn entry(t: &Tensor, i: usize) -> Result<f64> {
    Ok(t.flatten_all()?.to_vec1::<f64>()?[i])
}

/// max|a − b| / max|b| (normwise relative error; the absolute one when b is 0).
pub fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    let a = a.to_dtype(DType::F64)?.flatten_all()?;
    let b = b.to_dtype(DType::F64)?.flatten_all()?;
    let diff = (&a - &b)?.abs()?.max(0)?.to_scalar::<f64>()?;
    let scale = b.abs()?.max(0)?.to_scalar::<f64>()?;
    Ok(if scale > 0.0 { diff / scale } else { diff })
}

/// The gradient of every variable of `net` in `grads`, in `named_vars` order (zeros for a
/// variable the loss does not reach).
pub fn var_grads(
    net: &impl Parameters,
    grads: &candle_core::backprop::GradStore,
) -> Result<Vec<Tensor>> {
    net.named_vars()
        .iter()
        .map(|nv| match grads.get(nv.var.as_tensor()) {
            Some(g) => Ok(g.clone()),
            None => nv.var.zeros_like(),
        })
        .collect()
}
