//! The chained fused op (`iron_neural::fused::chain`) against the two networks evaluated one
//! after the other on the generic candle path: stage 1's SDF → radiance shading (S, ∇ₓS,
//! colour) and the background's trunk → view head (density, colour), with every parameter
//! gradient of a loss on all of them, for the shapes of every preset.
//!
//! Errors are measured per tensor as max|fused − candle| / max|candle| (normwise relative).

mod common;

use candle_core::{DType, Device, Result, Tensor};
use common::{rel_err, var_grads};
use iron_neural::config::RunConfig;
use iron_neural::params::HostRng;
use iron_neural::stage1::Stage1Model;
use iron_neural::{BackgroundOutput, SdfShading};
use iron_neural::{Parameters, renderers::neus::NeusFields};

/// Outputs (S, ∇ₓS, colour, background density, background colour) and the gradient of every
/// variable of a loss with random linear terms on each output and an eikonal term.
fn run(model: &Stage1Model, x: &Tensor, d: &Tensor, bx: &Tensor) -> Result<Vec<Tensor>> {
    let to = |e: anyhow::Error| candle_core::Error::Msg(format!("{e:#}"));
    let params = model.params().map_err(to)?;
    let fields = model.fields(&params);
    let SdfShading {
        sdf: s,
        gradient: g,
        rgb,
        ..
    } = fields.shade(x, d).map_err(to)?;
    let BackgroundOutput {
        density,
        rgb: bg_rgb,
    } = fields.background(bx, d).map_err(to)?;
    let mut loss = (g.sqr()?.sum_keepdim(1)?.sqrt()? - 1.0)?.sqr()?.sum_all()?;
    for (k, t) in [&s, &g, &rgb, &density, &bg_rgb].into_iter().enumerate() {
        let c = HostRng::for_param(10 + k as u64, "c").normal_tensor(
            t.dims(),
            0.0,
            1.0,
            t.dtype(),
            t.device(),
        )?;
        loss = (loss + (t * c)?.sum_all()?)?;
    }
    let grads = loss.backward()?;
    let mut out = vec![s, g, rgb, density, bg_rgb];
    out.extend(var_grads(model, &grads)?);
    Ok(out)
}

/// Largest relative error between the chained and the separate evaluation for `preset`.
fn compare(preset: &str, dtype: DType, n: usize) -> Result<f64> {
    let dev = Device::Cpu;
    let mut cfg = RunConfig::named(preset).map_err(candle_core::Error::wrap)?;
    let mut build = |fused: bool| {
        cfg.stage1.nn.fused = fused;
        Stage1Model::new(&cfg, dtype, &dev).map_err(candle_core::Error::wrap)
    };
    // The same networks (same seed) on the fused kernels and on candle's ops.
    let (model, unfused) = (build(true)?, build(false)?);
    let x = HostRng::for_param(1, "x").uniform_tensor(&[n, 3], -0.8, 0.8, dtype, &dev)?;
    let d = HostRng::for_param(2, "d").normal_tensor(&[n, 3], 0.0, 1.0, dtype, &dev)?;
    let d = d.broadcast_div(&d.sqr()?.sum_keepdim(1)?.sqrt()?)?;
    let bx = HostRng::for_param(3, "bx").uniform_tensor(&[n, 3], 1.0, 4.0, dtype, &dev)?;
    let fused = run(&model, &x, &d, &bx)?;
    let plain = run(&unfused, &x, &d, &bx)?;
    let names: Vec<String> = ["sdf", "gradient", "rgb", "bg density", "bg rgb"]
        .into_iter()
        .map(String::from)
        .chain(model.named_vars().into_iter().map(|v| v.name))
        .collect();
    let mut worst = (0.0, String::new());
    for ((a, b), nm) in fused.iter().zip(&plain).zip(&names) {
        let e = rel_err(a, b)?;
        if e > worst.0 {
            worst = (e, nm.clone());
        }
    }
    eprintln!(
        "{preset} ({dtype:?}, N {n}): worst {:.1e} ({})",
        worst.0, worst.1
    );
    Ok(worst.0)
}

/// Within `tol`, and not bit-identical: identical results would mean that the fused run did
/// not take the chained op (its products are summed in another order).
fn assert_close_but_distinct(err: f64, tol: f64) {
    assert!(err < tol, "relative error {err:.2e} over {tol:.0e}");
    assert!(
        err > 0.0,
        "the fused run gave bit-identical results: chain not used?"
    );
}

#[test]
fn chained_shading_matches_separate_networks_for_the_cpu_preset() -> Result<()> {
    // 700 points: three blocks, two backward chunks, a partial last block.
    assert_close_but_distinct(compare("cpu", DType::F64, 700)?, 1e-10);
    assert_close_but_distinct(compare("cpu", DType::F32, 700)?, 1e-5);
    Ok(())
}

#[test]
fn chained_shading_matches_separate_networks_for_the_paper_preset() -> Result<()> {
    assert_close_but_distinct(compare("paper", DType::F64, 600)?, 1e-10);
    assert_close_but_distinct(compare("paper", DType::F32, 600)?, 1e-5);
    Ok(())
}
