//! `iron bench encoding`: the hash encoding alone (forward and table-gradient backward) against
//! the memory traffic it needs, next to this machine's measured copy bandwidth.

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Var};
use serde::Serialize;

use super::bench::{MAX_BENCH_ITERS, MAX_BENCH_POINTS, best_of};
use iron_core::limits::check_size;
use iron_neural::config::RunConfig;
use iron_neural::encodings::HashGrid;
use iron_neural::params::HostRng;

/// Arguments of `iron bench encoding`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchEncodingArgs {
    /// The encoding of the stage-1 SDF of this preset (`fast` or a TOML file); `stage1.sdf.hash`
    /// is read whatever its `field`.
    #[arg(long, default_value = "fast")]
    pub preset: String,
    /// Override one config key (repeatable), e.g. `stage1.sdf.hash.log2_table=19`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Points per evaluation, uniform in [−1, 1]³.
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Repetitions (the best is reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// The result of `iron bench encoding --json`.
#[derive(Debug, Serialize)]
pub struct EncodingBench {
    /// Levels L, features F, log₂ T, N_min, N_max.
    pub levels: usize,
    pub features: usize,
    pub log2_table: u32,
    pub resolutions: (u32, u32),
    /// Table entries E (all levels) and its MiB in f32.
    pub entries: usize,
    pub table_mib: f64,
    /// Points per evaluation.
    pub points: usize,
    /// Seconds of the forward and of the table's gradient (best of the repetitions).
    pub forward_s: f64,
    pub backward_s: f64,
    /// Million points per second, forward and backward.
    pub forward_mpts: f64,
    pub backward_mpts: f64,
    /// Bytes a point moves: forward 12 read for x, 8·L·F·4 table reads and L·F·4 written;
    /// backward 12 + L·F·4 read and 8·L·F·4 read and written in the gradient.
    pub forward_bytes_per_point: f64,
    pub backward_bytes_per_point: f64,
    /// Those bytes over the measured times, GB/s.
    pub forward_gbs: f64,
    pub backward_gbs: f64,
    /// A 256 MiB buffer copied (read + write) by every thread at once, GB/s: the streaming
    /// limit; table reads are gathers, so on levels that do not fit in the caches the encoding
    /// meets latency before bandwidth.
    pub copy_gbs: f64,
    /// Threads of the compute pool.
    pub threads: usize,
}

/// GB/s of copying `mib` MiB split across the pool's threads (read and write counted).
fn copy_bandwidth(mib: usize) -> f64 {
    use rayon::prelude::*;
    let n = mib << 18; // f32 values
    let src = vec![1.0f32; n];
    let mut dst = vec![0.0f32; n];
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        dst.par_chunks_mut(1 << 20)
            .zip(src.par_chunks(1 << 20))
            .for_each(|(d, s)| d.copy_from_slice(s));
        best = best.min(t.elapsed().as_secs_f64());
        std::hint::black_box(&dst);
    }
    2.0 * (n * 4) as f64 / best / 1e9
}

/// Runs `iron bench encoding`.
pub fn run(a: &BenchEncodingArgs) -> Result<()> {
    check_size("--points", a.points, MAX_BENCH_POINTS)?;
    check_size("--reps", a.reps, MAX_BENCH_ITERS)?;
    let config = RunConfig::resolve(RunConfig::preset(&a.preset)?, &a.overrides)?;
    let cfg = &config.stage1.sdf.hash;
    let grid = HashGrid::new(cfg)?;
    let dev = Device::Cpu;
    let table = Var::from_tensor(&grid.init_table("table", 0, DType::F32, &dev)?)?;
    let n = a.points;
    let x = HostRng::for_param(1, "x").uniform_tensor(&[n, 3], -1.0, 1.0, DType::F32, &dev)?;
    let cot = HostRng::for_param(2, "cot").normal_tensor(
        &[n, grid.out_dim()],
        0.0,
        1.0,
        DType::F32,
        &dev,
    )?;
    let levels = cfg.levels;
    let forward_s = best_of(a.reps, || {
        std::hint::black_box(grid.encode(&x, table.as_tensor(), levels)?);
        Ok(())
    })?;
    let mut backward_s = f64::INFINITY;
    for _ in 0..a.reps.max(1) {
        let y = grid.encode(&x, table.as_tensor(), levels)?;
        let loss = (y * &cot)?.sum_all()?;
        let t = Instant::now();
        std::hint::black_box(loss.backward()?);
        backward_s = backward_s.min(t.elapsed().as_secs_f64());
    }
    // The loss's own product and sum are part of the timed backward; they move L·F values a
    // point, as the encoding's output does, and are counted with it.
    let lf = (levels * cfg.features) as f64;
    let fwd_bytes = 12.0 + 8.0 * lf * 4.0 + lf * 4.0;
    let bwd_bytes = 12.0 + lf * 4.0 + 2.0 * 8.0 * lf * 4.0;
    let (entries, _) = grid.table_shape();
    let res = grid.resolutions();
    let report = EncodingBench {
        levels,
        features: cfg.features,
        log2_table: cfg.log2_table,
        resolutions: (res[0], res[res.len() - 1]),
        entries,
        table_mib: (entries * cfg.features * 4) as f64 / (1 << 20) as f64,
        points: n,
        forward_s,
        backward_s,
        forward_mpts: n as f64 / forward_s / 1e6,
        backward_mpts: n as f64 / backward_s / 1e6,
        forward_bytes_per_point: fwd_bytes,
        backward_bytes_per_point: bwd_bytes,
        forward_gbs: fwd_bytes * n as f64 / forward_s / 1e9,
        backward_gbs: bwd_bytes * n as f64 / backward_s / 1e9,
        copy_gbs: copy_bandwidth(256),
        threads: rayon::current_num_threads(),
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    let r = &report;
    println!(
        "hash encoding of `{}`: L = {}, F = {}, T = 2^{}, N = {}..{}; table {} entries ({:.1} MiB); {} points, {} threads",
        a.preset,
        r.levels,
        r.features,
        r.log2_table,
        r.resolutions.0,
        r.resolutions.1,
        r.entries,
        r.table_mib,
        r.points,
        r.threads
    );
    println!(
        "  forward  {:.4} s = {:.2} M points/s; {:.0} B a point = {:.2} GB/s",
        r.forward_s, r.forward_mpts, r.forward_bytes_per_point, r.forward_gbs
    );
    println!(
        "  backward {:.4} s = {:.2} M points/s; {:.0} B a point = {:.2} GB/s",
        r.backward_s, r.backward_mpts, r.backward_bytes_per_point, r.backward_gbs
    );
    println!(
        "  machine: copy {:.2} GB/s (forward at {:.0}%, backward at {:.0}% of it)",
        r.copy_gbs,
        100.0 * r.forward_gbs / r.copy_gbs,
        100.0 * r.backward_gbs / r.copy_gbs
    );
    Ok(())
}
