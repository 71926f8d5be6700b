//! `iron chamfer` end to end on icospheres written to a temporary folder.

use iron_core::geometry::{icosphere, write_mesh};
use std::process::Command;

fn iron() -> Command {
    Command::new(env!("CARGO_BIN_EXE_iron"))
}

#[test]
fn chamfer_of_two_icospheres() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.obj");
    let b = dir.path().join("b.ply");
    write_mesh(&a, &icosphere(0.9, 4)).unwrap();
    write_mesh(&b, &icosphere(0.95, 4)).unwrap();

    let out = iron()
        .arg("chamfer")
        .arg(&a)
        .arg(&b)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("stdout is one JSON object");
    let c = v["chamfer_l1"].as_f64().unwrap();
    assert!((c - 0.05).abs() <= 1e-3, "{v}");
    assert!(v["a_to_b_mean"].is_f64() && v["b_to_a_mean"].is_f64());

    let out = iron().arg("chamfer").arg(&a).arg(&b).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("Chamfer L1") && text.contains("a.obj"),
        "{text}"
    );
}

#[test]
fn chamfer_reports_missing_and_unreadable_files() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.ply");
    write_mesh(&a, &icosphere(1.0, 1)).unwrap();
    let missing = dir.path().join("nope.obj");
    let out = iron()
        .arg("chamfer")
        .arg(&a)
        .arg(&missing)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope.obj"), "{err}");
    let junk = dir.path().join("junk.ply");
    std::fs::write(&junk, "not a mesh").unwrap();
    let out = iron().arg("chamfer").arg(&junk).arg(&a).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("junk.ply") && err.contains("not a PLY file"),
        "{err}"
    );
}
