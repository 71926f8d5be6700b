//! Helpers shared by the CLI tests: run the `iron` binary and check how it ended.
#![allow(dead_code)] // each test file uses its own subset

use std::process::{Command, Output};

/// Runs the `iron` binary built for these tests with `args`.
pub fn iron(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_iron"))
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
