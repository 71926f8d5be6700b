//! `iron bench unwrap` on a built-in scene without the xatlas feature: iron's atlas metrics on
//! a marching-cubes blob (the figures of the xatlas comparison in the closing note of issue 5).

mod common;
use common::{iron, ok};
use serde_json::Value;

/// `iron bench unwrap --scene SCENE --samples 32 --json [extra]`: the whole report and the
/// metrics of iron's row.
fn bench_iron(scene: &str, extra: &[&str]) -> (Value, Value) {
    let mut args = vec![
        "bench",
        "unwrap",
        "--scene",
        scene,
        "--samples",
        "32",
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = ok(&iron(&args));
    let v: Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    let m = rows.iter().find(|r| r["unwrapper"] == "iron").unwrap()["metrics"].clone();
    (v, m)
}

#[test]
fn bench_unwrap_reports_a_dense_atlas_with_the_gutter_kept() {
    let (v, m) = bench_iron("blob", &[]);
    // xatlas-rs 0.1.3 packs this mesh to 0.519 with a 7-texel gap (closing note of issue 5);
    // iron's raster packer to 0.69.
    let packing = m["packing_efficiency"].as_f64().unwrap();
    assert!(packing > 0.6, "packing {packing}");
    assert_eq!(m["flipped"], 0);
    assert!(m["min_gap_texels"].as_f64().unwrap() >= 6.0, "{m}");
    assert!(m["stretch_l2"].as_f64().unwrap() < 1.1, "{m}");
    if cfg!(not(feature = "xatlas-compare")) {
        assert_eq!(v["xatlas"], false);
    }
}

#[test]
fn bench_unwrap_packs_the_frame_denser_than_xatlas() {
    let (_, m) = bench_iron("frame", &["--no-xatlas"]);
    // xatlas-rs 0.1.3: 0.408 with a 7-texel gap, L2 stretch 1.22, 8 flipped triangles.
    let packing = m["packing_efficiency"].as_f64().unwrap();
    assert!(packing > 0.5, "packing {packing}");
    assert_eq!(m["flipped"], 0);
    assert!(m["min_gap_texels"].as_f64().unwrap() >= 6.0, "{m}");
    assert!(m["stretch_l2"].as_f64().unwrap() < 1.02, "{m}");
}
