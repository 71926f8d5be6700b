//! `iron train --stage 1` end to end on a tiny configuration (seconds), and `iron bench stage1`.

use iron_core::geometry::{chamfer_l1, icosphere, read_mesh};
use iron_neural::checkpoint::Checkpoint;
use iron_neural::logging::read_metrics;
use std::path::Path;
use std::process::Output;

mod common;
use common::{TINY_STAGE1, fails, iron, ok, synth_sphere};

/// On top of [`TINY_STAGE1`]: 200 iterations with validation and checkpoints.
const TINY: &[&str] = &[
    "stage1.train.schedule.end=200",
    "stage1.output.log_every=10",
    "stage1.output.checkpoint_every=50",
    "stage1.output.validate_every=100",
    "stage1.output.val_downscale=2",
    "stage1.output.val_mesh_resolution=16",
    "stage1.output.mesh_resolution=48",
];

fn train(data: &Path, run: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--stage",
        "1",
    ];
    for s in TINY_STAGE1.iter().chain(TINY) {
        args.extend(["--set", s]);
    }
    args.extend(extra);
    iron(&args)
}

fn model(run: &Path, iteration: u64) -> Vec<(String, Vec<f32>)> {
    let ck = Checkpoint::load(
        run.join(format!("stage1/ckpt_{iteration}.safetensors")),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    ck.model
        .iter()
        .map(|(n, t)| {
            (
                n.clone(),
                t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            )
        })
        .collect()
}

#[test]
fn stage1_trains_a_sphere_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sphere");
    synth_sphere(&data, 8, 32);
    let run = tmp.path().join("run");
    ok(&train(&data, &run, &["--iters", "200"]));

    for f in [
        "config.toml",
        "metrics.jsonl",
        "mesh.ply",
        "stage1/mesh.ply",
        "stage1/ckpt_200.safetensors",
        "stage1/val/000100_color.png",
        "stage1/val/000100_normal.png",
        "stage1/val/000100_depth.png",
        "stage1/val/000100_mesh.ply",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    // The loss falls.
    let recs = read_metrics(run.join("metrics.jsonl")).unwrap();
    assert_eq!(recs.last().unwrap().iteration, 200);
    let loss = |r: &[iron_neural::logging::MetricsRecord]| {
        r.iter().map(|r| r.loss["total"]).sum::<f64>() / r.len() as f64
    };
    let (first, last) = (loss(&recs[..3]), loss(&recs[recs.len() - 3..]));
    assert!(last < 0.7 * first, "loss {first} -> {last}");
    // The surface moves from the initial sphere (radius 0.5) toward the true one (radius 0.6).
    let gt = read_mesh(&data.join("gt_mesh.ply")).unwrap();
    let initial = chamfer_l1(&icosphere(0.5, 5), &gt).unwrap().chamfer_l1;
    let trained = chamfer_l1(&read_mesh(&run.join("mesh.ply")).unwrap(), &gt)
        .unwrap()
        .chamfer_l1;
    assert!(
        trained < 0.5 * initial,
        "Chamfer to the truth: initial sphere {initial}, trained {trained}"
    );

    // The run folder is protected; a resumed run continues it exactly.
    let err = fails(&train(&data, &run, &["--iters", "200"]));
    assert!(err.contains("--resume") && err.contains("--force"), "{err}");
    let half = tmp.path().join("half");
    ok(&train(&data, &half, &["--iters", "100"]));
    ok(&iron(&[
        "train",
        data.to_str().unwrap(),
        "--out",
        half.to_str().unwrap(),
        "--stage",
        "1",
        "--resume",
        "--iters",
        "200",
    ]));
    assert_eq!(model(&half, 200), model(&run, 200));
    let recs = read_metrics(half.join("metrics.jsonl")).unwrap();
    assert_eq!(recs.last().unwrap().iteration, 200);
}

#[test]
fn train_refuses_what_it_cannot_do() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let data = tmp.path().join("missing");
    let (d, r) = (data.to_str().unwrap(), run.to_str().unwrap());
    let err = fails(&iron(&["train", d, "--out", r, "--stage", "3"]));
    assert!(err.contains("expected 1, 2 or all"), "{err}");
    let err = fails(&train(&data, &run, &["--set", "train.learning_rate=1"]));
    assert!(err.contains("unknown key"), "{err}");
    let err = fails(&iron(&[
        "train",
        "x",
        "--out",
        run.to_str().unwrap(),
        "--stage",
        "1",
        "--resume",
    ]));
    assert!(err.contains("nothing to resume"), "{err}");
}

#[test]
fn bench_stage1_prints_json() {
    let out = ok(&iron(&[
        "bench",
        "stage1",
        "--iters",
        "2",
        "--json",
        "--set",
        "stage1.sdf.width=48",
        "--set",
        "stage1.train.rays_per_batch=64",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["seconds_per_iter_median"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["peak_rss_mb"].as_f64().unwrap() > 0.0, "{v}");
    // Every sample is shaded by the foreground fields or by the background field.
    let samples = v["rays_per_batch"].as_u64().unwrap() * v["samples_per_ray"].as_u64().unwrap();
    let shaded = v["shaded_samples"].as_array().unwrap();
    assert_eq!(shaded.len(), 2, "{v}");
    for n in shaded {
        let count = |k: &str| n[k].as_u64().unwrap();
        assert_eq!(count("foreground") + count("background"), samples, "{n}");
        assert!(
            count("foreground") > 0 && count("shell") <= count("background"),
            "{n}"
        );
    }
}

/// `iron bench mlp` on a small problem: every timing and rate positive and finite, for the
/// fused path and the unfused one, next to a positive peak.
#[test]
fn bench_mlp_prints_json() {
    let out = ok(&iron(&[
        "bench", "mlp", "--preset", "cpu", "--points", "600", "--reps", "1", "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["sgemm_peak_gflops"].as_f64().unwrap() > 0.0, "{v}");
    for path in ["fused", "unfused"] {
        for key in [
            "forward_s",
            "normals_s",
            "backward_s",
            "query_s",
            "forward_gflops",
            "step_gflops",
            "query_gflops",
        ] {
            let x = v[path][key].as_f64().unwrap_or(f64::NAN);
            assert!(x.is_finite() && x > 0.0, "{path}.{key} = {x}: {v}");
        }
    }
}
