//! Helpers shared by the CLI tests: run the `iron` binary and check how it ended.
#![allow(dead_code)] // each test file uses its own subset

use std::path::Path;
use std::process::{Command, Output};

/// Runs the `iron` binary built for these tests with `args` (or the binary named by
/// `IRON_PROBE_BIN`, to run the same cases against another build).
pub fn iron(args: &[&str]) -> Output {
    let bin =
        std::env::var_os("IRON_PROBE_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_iron").into());
    Command::new(bin)
        .args(args)
        .output()
        .expect("running the iron binary")
}

/// Asserts that `out` succeeded (showing its stderr if not) and returns its stdout.
pub fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "iron failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Asserts that `out` failed and returns its stderr (the error message).
pub fn fails(out: &Output) -> String {
    assert!(!out.status.success(), "iron should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Stage-1 networks and sampling small enough that a few hundred iterations take seconds on
/// 2 cores (`--set` values; each test adds its iteration counts and outputs).
pub const TINY_STAGE1: &[&str] = &[
    "stage1.sdf.hidden_layers=3",
    "stage1.sdf.width=32",
    "stage1.sdf.skips=[]",
    "stage1.sdf.feature_size=16",
    "stage1.radiance.hidden_layers=2",
    "stage1.radiance.width=32",
    "stage1.background.hidden_layers=1",
    "stage1.background.width=16",
    "stage1.background.view_width=8",
    "stage1.renderer.n_samples=16",
    "stage1.renderer.n_importance=16",
    "stage1.renderer.n_outside=4",
    "stage1.renderer.anneal_end=100",
    "stage1.train.rays_per_batch=128",
    "stage1.train.lr=2e-3",
    "stage1.train.schedule.warm_up=20",
];

/// Synthesizes the sphere scene into `dir`: `train_views` training views and one test view,
/// `width` pixels square, no supersampling (a dataset the CLI tests make in well under a second).
pub fn synth_sphere(dir: &Path, train_views: usize, width: u32) {
    ok(&iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        dir.to_str().unwrap(),
        "--train-views",
        &train_views.to_string(),
        "--test-views",
        "1",
        "--width",
        &width.to_string(),
        "--supersample",
        "1",
    ]));
}
