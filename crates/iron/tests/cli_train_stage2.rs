//! `iron train --stage 2` / `--stage all` end to end on a tiny configuration (seconds): the run
//! folder's files, a falling loss, bit-exact resume, and the refusal without a finished stage 1;
//! `iron eval` on the trained run and its refusals; `iron bench stage2`.

use iron_core::dataset::read_cam_dict;
use iron_core::geometry::{chamfer_l1, read_mesh};
use iron_core::image::{ChannelMode, read_exr, read_mask, read_png};
use iron_core::metrics::psnr;
use iron_neural::checkpoint::Checkpoint;
use iron_neural::logging::read_metrics;
use std::path::Path;
use std::process::Output;

mod common;
use common::{TINY_STAGE1, fails, iron, ok, synth_sphere};

/// Stage 1 on top of [`TINY_STAGE1`]: 150 iterations, no validation.
const TINY1: &[&str] = &[
    "stage1.train.iterations=150",
    "stage1.train.schedule.end=150",
    "stage1.output.log_every=50",
    "stage1.output.checkpoint_every=0",
    "stage1.output.validate_every=0",
    "stage1.output.mesh_resolution=32",
];

/// Stage 2: 32x32 patches of a 48x48 dataset, one-layer heads.
const TINY2: &[&str] = &[
    "stage2.train.patch_size=32",
    "stage2.train.sdf_warmup=20",
    "stage2.train.eikonal_points=256",
    "stage2.specular.head.hidden_layers=1",
    "stage2.specular.head.width=16",
    "stage2.roughness.hidden_layers=1",
    "stage2.roughness.width=16",
    "stage2.intersect.dense_samples=32",
    "stage2.output.log_every=5",
    "stage2.output.checkpoint_every=10",
    "stage2.output.validate_every=20",
    "stage2.output.val_downscale=1",
    "stage2.output.mesh_resolution=32",
];

fn synth(dir: &Path) {
    synth_sphere(dir, 8, 48);
}

fn train(data: &Path, run: &Path, stage: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--stage",
        stage,
    ];
    if stage != "2" {
        for s in TINY_STAGE1.iter().chain(TINY1) {
            args.extend(["--set", s]);
        }
    }
    for s in TINY2 {
        args.extend(["--set", s]);
    }
    args.extend(extra);
    iron(&args)
}

/// Every model and optimizer tensor of a checkpoint, as f32 values (bit patterns compared).
fn tensors(path: &Path) -> Vec<(String, Vec<u32>)> {
    let ck = Checkpoint::load(path, &candle_core::Device::Cpu).unwrap();
    let mut out: Vec<(String, Vec<u32>)> = ck
        .model
        .iter()
        .chain(ck.optimizer.iter())
        .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
        .map(|(n, t)| {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (n.clone(), v.into_iter().map(f32::to_bits).collect())
        })
        .collect();
    out.sort();
    out
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

#[test]
fn stage_all_trains_both_stages_and_stage2_resumes_bit_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sphere");
    synth(&data);
    let run = tmp.path().join("run");
    let out = ok(&train(
        &data,
        &run,
        "all",
        &["--set", "stage2.train.iterations=40"],
    ));
    assert!(
        out.contains("stage 1 finished") && out.contains("stage 2 finished"),
        "{out}"
    );
    for f in [
        "config.toml",
        "metrics.jsonl",
        "mesh.ply",
        "stage1/mesh.ply",
        "stage1/ckpt_150.safetensors",
        "stage2/mesh.ply",
        "stage2/ckpt_40.safetensors",
        "stage2/ckpt_30.safetensors",
        "stage2/val/000020_grid.png",
        "stage2/val/000040_grid.png",
    ] {
        assert!(run.join(f).is_file(), "missing {f}");
    }
    // RUN/mesh.ply is stage 2's.
    assert_eq!(
        std::fs::read(run.join("mesh.ply")).unwrap(),
        std::fs::read(run.join("stage2/mesh.ply")).unwrap()
    );
    // The run's one config holds both stages with the overrides.
    let cfg = iron_neural::config::RunConfig::from_toml(
        "run",
        &std::fs::read_to_string(run.join("config.toml")).unwrap(),
    )
    .unwrap();
    assert_eq!(cfg.stage2.train.patch_size, 32);
    assert_eq!(cfg.stage1.train.iterations, 150);
    assert!(cfg.stage2.edges.enabled);
    // The validation grid is 3 x 3 tiles of the 48x48 view.
    let grid = image::open(run.join("stage2/val/000040_grid.png")).unwrap();
    assert_eq!((grid.width(), grid.height()), (144, 144));

    // Metrics: stage-1 lines, then stage-2 lines up to 40, with a falling loss.
    let recs = read_metrics(run.join("metrics.jsonl")).unwrap();
    let s2: Vec<_> = recs.iter().filter(|r| r.stage == 2).collect();
    assert!(recs.iter().any(|r| r.stage == 1));
    assert_eq!(s2.last().unwrap().iteration, 40);
    assert!(s2.iter().all(|r| r.extra.contains_key("hit_fraction")));
    let mean = |r: &[&iron_neural::logging::MetricsRecord]| {
        r.iter().map(|r| r.loss["total"]).sum::<f64>() / r.len() as f64
    };
    let (first, last) = (mean(&s2[..2]), mean(&s2[s2.len() - 2..]));
    assert!(last < 0.8 * first, "stage-2 loss {first} -> {last}");

    // Render the test camera: an image and the AOVs, a mask that matches the true silhouette.
    let rend = tmp.path().join("render");
    let test = data.join("test");
    let render = |out: &Path, light: &str| {
        ok(&iron(&[
            "render",
            run.to_str().unwrap(),
            "--cameras",
            test.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--light",
            light,
        ]))
    };
    let report = render(&rend, "collocated");
    // The synthetic split has images and true materials: the render reports against them.
    assert!(
        report.contains("PSNR against the images") && report.contains("diffuse albedo PSNR"),
        "{report}"
    );
    for kind in [
        "normal",
        "depth",
        "mask",
        "diffuse_albedo",
        "specular_albedo",
        "roughness",
    ] {
        assert!(
            rend.join(format!("aov/0_{kind}.exr")).is_file(),
            "missing {kind}"
        );
    }
    let flash = read_png(rend.join("image/0.png"), ChannelMode::Rgb).unwrap();
    assert_eq!((flash.width, flash.height), (48, 48));
    let mask = read_exr(rend.join("aov/0_mask.exr"), ChannelMode::AsStored).unwrap();
    let gt = read_mask(test.join("mask/0.png")).unwrap();
    let (mut inter, mut union) = (0.0, 0.0);
    for (a, b) in mask.data.iter().zip(&gt.data) {
        let (a, b) = (*a > 0.5, *b > 0.5);
        inter += f64::from(u8::from(a && b));
        union += f64::from(u8::from(a || b));
    }
    // (The initial sphere of radius 0.5 has IoU 0.69 with the true one of radius 0.6.)
    assert!(inter / union > 0.75, "silhouette IoU {}", inter / union);
    // Stage 2 starts from stage 1's surface and refines it (20 SDF steps at lr 5e-5 move it a
    // little; a restart from the initial sphere would be ~0.05 away).
    let mesh = |m: &str| read_mesh(&run.join(m)).unwrap();
    let moved = chamfer_l1(&mesh("stage1/mesh.ply"), &mesh("stage2/mesh.ply"))
        .unwrap()
        .chamfer_l1;
    assert!(
        moved > 0.0 && moved < 0.03,
        "stage 1 -> stage 2 surface Chamfer {moved}"
    );
    // Relighting with a point light at the camera centre and the learned intensity reproduces
    // the flash render (general-direction BRDF == collocated one; no false shadows).
    let eye = read_cam_dict(test.join("cam_dict_norm.json")).unwrap()[0]
        .1
        .center();
    let ck = Checkpoint::load(
        run.join("stage2/ckpt_40.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let l = ck.model["light.intensity"].to_vec1::<f32>().unwrap()[0];
    let at_eye = tmp.path().join("at_eye");
    render(&at_eye, &format!("point:{},{},{}:{l}", eye.x, eye.y, eye.z));
    let relit = read_png(at_eye.join("image/0.png"), ChannelMode::Rgb).unwrap();
    let mse = relit
        .data
        .iter()
        .zip(&flash.data)
        .map(|(a, b)| f64::from(a - b).powi(2))
        .sum::<f64>()
        / flash.data.len() as f64;
    assert!(
        mse < 1e-5,
        "point light at the eye vs flash: linear MSE {mse}"
    );
    // A light behind the object leaves the side the camera sees dark.
    let behind = tmp.path().join("behind");
    render(
        &behind,
        &format!("point:{},{},{}:{l}", -eye.x, -eye.y, -eye.z),
    );
    let dark = read_png(behind.join("image/0.png"), ChannelMode::Rgb).unwrap();
    let mean = |i: &iron_core::image::Image| i.data.iter().map(|&v| f64::from(v)).sum::<f64>();
    assert!(
        mean(&dark) < 0.2 * mean(&flash),
        "behind {} vs flash {}",
        mean(&dark),
        mean(&flash)
    );
    let err = fails(&iron(&[
        "render",
        run.to_str().unwrap(),
        "--cameras",
        test.to_str().unwrap(),
        "--out",
        behind.to_str().unwrap(),
        "--light",
        "point:1,2:3",
    ]));
    assert!(err.contains("three"), "{err}");

    // Export the asset; it renders (reference mesh renderer) within 1 dB of the networks.
    let asset = tmp.path().join("asset");
    let export = |extra: &[&str]| {
        let mut args = vec![
            "export",
            run.to_str().unwrap(),
            "--out",
            asset.to_str().unwrap(),
            "--resolution",
            "64",
            "--texture-size",
            "256",
            "--cameras",
            test.to_str().unwrap(),
        ];
        args.extend(extra);
        iron(&args)
    };
    ok(&export(&[]));
    for f in [
        "asset.json",
        "mesh.obj",
        "mesh.mtl",
        "model.glb",
        "scene.xml",
        "mesh.ply",
        "diffuse_albedo.png",
        "diffuse_albedo.exr",
        "specular_albedo.png",
        "roughness.png",
        "roughness_alpha.exr",
    ] {
        assert!(asset.join(f).is_file(), "asset lacks {f}");
    }
    let err = fails(&export(&[]));
    assert!(err.contains("--force"), "{err}");
    ok(&export(&["--force"]));
    let asset_render = tmp.path().join("asset_render");
    ok(&iron(&[
        "render",
        asset.to_str().unwrap(),
        "--cameras",
        test.to_str().unwrap(),
        "--out",
        asset_render.to_str().unwrap(),
    ]));
    let truth = read_png(test.join("image/0.png"), ChannelMode::Rgb).unwrap();
    let from_asset = read_png(asset_render.join("image/0.png"), ChannelMode::Rgb).unwrap();
    let (p_net, p_asset) = (
        psnr(&flash, &truth, None).unwrap(),
        psnr(&from_asset, &truth, None).unwrap(),
    );
    assert!(
        (p_net - p_asset).abs() <= 1.0,
        "test view PSNR: networks {p_net:.2} dB, asset {p_asset:.2} dB"
    );
    // A folder that is not ours is never overwritten, and a run without stage 2 cannot export.
    let err = fails(&iron(&[
        "export",
        run.to_str().unwrap(),
        "--out",
        test.to_str().unwrap(),
        "--force",
    ]));
    assert!(err.contains("not an iron asset"), "{err}");

    // Evaluate the test split: metrics.json with finite, plausible values, the per-view images.
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            run.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
        ];
        args.extend(extra);
        iron(&args)
    };
    let table = ok(&eval(&[]));
    assert!(
        table.contains("PSNR") && table.contains("Chamfer L1") && table.contains("all"),
        "{table}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval/metrics.json")).unwrap())
            .unwrap();
    let num = |v: &serde_json::Value, k: &str| -> f64 {
        let x = v[k]
            .as_f64()
            .unwrap_or_else(|| panic!("metrics.json: `{k}` is not a number: {v}"));
        assert!(x.is_finite(), "metrics.json: `{k}` = {x}");
        x
    };
    let chamfer = num(&m, "chamfer_l1");
    assert!(chamfer > 0.0 && chamfer < 0.2, "Chamfer {chamfer}");
    let s = &m["summary"];
    assert_eq!(s["views"].as_u64(), Some(1));
    let views = m["views"].as_array().unwrap();
    assert_eq!(views.len(), 1);
    for v in [s, &views[0]] {
        for k in [
            "psnr",
            "psnr_masked",
            "diffuse_albedo_psnr",
            "diffuse_albedo_psnr_scaled",
        ] {
            let p = num(v, k);
            assert!(p > 5.0 && p < 60.0, "{k} = {p}");
        }
        let ssim = num(v, "ssim");
        assert!(ssim > 0.0 && ssim <= 1.0, "SSIM {ssim}");
        let iou = num(v, "mask_iou");
        assert!(iou > 0.75 && iou <= 1.0, "IoU {iou}");
        let normal = num(v, "normal_error_deg");
        assert!(normal > 0.0 && normal < 45.0, "normal error {normal}");
        for k in [
            "specular_albedo_mae",
            "roughness_median_abs_error",
            "roughness_mean_abs_error",
        ] {
            let e = num(v, k);
            assert!((0.0..=1.0).contains(&e), "{k} = {e}");
        }
        assert!(v["surface_pixels"].as_u64().unwrap() > 100, "{v}");
    }
    // One global scale can only improve the albedo fit.
    assert!(num(s, "diffuse_albedo_psnr_scaled") >= num(s, "diffuse_albedo_psnr") - 1e-9);
    // The image metrics are those `iron render` wrote above.
    let p_gamma = psnr(&flash.to_gamma(), &truth.to_gamma(), None).unwrap();
    assert!((num(s, "psnr") - p_gamma).abs() < 0.05, "{p_gamma}");
    for f in ["0_prediction.png", "0_truth.png", "0_side_by_side.png"] {
        assert!(run.join("eval").join(f).is_file(), "eval lacks {f}");
    }
    let sbs = image::open(run.join("eval/0_side_by_side.png")).unwrap();
    assert_eq!((sbs.width(), sbs.height()), (96, 48));
    let pred = read_png(run.join("eval/0_prediction.png"), ChannelMode::Rgb).unwrap();
    assert_eq!(pred.data, flash.data);
    // Bad input: a dataset without the split, an output folder that cannot be created.
    let err = fails(&eval(&["--split", "val"]));
    assert!(err.contains("no `val` split"), "{err}");
    std::fs::rename(run.join("eval"), tmp.path().join("eval_ok")).unwrap();
    std::fs::write(run.join("eval"), b"in the way").unwrap();
    let err = fails(&eval(&[]));
    assert!(err.contains("cannot create the output folder"), "{err}");
    std::fs::remove_file(run.join("eval")).unwrap();

    // Stage 2 again: refused without --resume/--force.
    let err = fails(&train(&data, &run, "2", &[]));
    assert!(err.contains("--resume") && err.contains("--force"), "{err}");

    // Resume: 20 iterations, then continue to 40 == 40 straight (weights and Adam state).
    let straight = tmp.path().join("straight");
    let half = tmp.path().join("half");
    for r in [&straight, &half] {
        copy_dir(&run, r);
        std::fs::remove_dir_all(r.join("stage2")).unwrap();
    }
    ok(&train(&data, &straight, "2", &["--iters", "40"]));
    ok(&train(&data, &half, "2", &["--iters", "20"]));
    assert!(!half.join("stage2/ckpt_40.safetensors").exists());
    ok(&iron(&[
        "train",
        data.to_str().unwrap(),
        "--out",
        half.to_str().unwrap(),
        "--stage",
        "2",
        "--resume",
        "--iters",
        "40",
    ]));
    let (a, b) = (
        tensors(&straight.join("stage2/ckpt_40.safetensors")),
        tensors(&half.join("stage2/ckpt_40.safetensors")),
    );
    assert!(
        a.iter().any(|(n, _)| n.contains("light")),
        "{:?}",
        a.iter().map(|x| &x.0).collect::<Vec<_>>()
    );
    assert_eq!(a.len(), b.len());
    for ((na, va), (nb, vb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(va == vb, "tensor {na} differs after resume");
    }
    // The fresh stage 2 above started from stage 1, not from the earlier stage 2: its weights
    // equal those of the first run's (same seed, same stage 1).
    assert_eq!(
        tensors(&straight.join("stage2/ckpt_40.safetensors")),
        tensors(&run.join("stage2/ckpt_40.safetensors"))
    );
    let recs = read_metrics(half.join("metrics.jsonl")).unwrap();
    let its: Vec<u64> = recs
        .iter()
        .filter(|r| r.stage == 2)
        .map(|r| r.iteration)
        .collect();
    assert_eq!(its, (1..=8).map(|k| 5 * k).collect::<Vec<_>>());

    // `--stage all --resume` on a finished run trains neither stage again.
    let out = train(&data, &straight, "all", &["--resume"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    let stdout = ok(&out);
    assert!(err.contains("has finished: resuming with stage 2"), "{err}");
    assert!(
        !stdout.contains("stage 1 finished") && stdout.contains("stage 2 finished: 40 iterations"),
        "{stdout}"
    );

    // A diverging light (absurd learning rate) stops training with a message naming the
    // iteration and the last checkpoint, which stays loadable.
    let err = fails(&train(
        &data,
        &half,
        "2",
        &[
            "--force",
            "--iters",
            "5",
            "--set",
            "stage2.train.lr_light=1e30",
            "--set",
            "stage2.output.checkpoint_every=1",
        ],
    ));
    assert!(
        err.contains("loss became") && err.contains("iteration 1") && err.contains("ckpt_1"),
        "{err}"
    );
    assert!(!half.join("stage2/ckpt_40.safetensors").exists());
    tensors(&half.join("stage2/ckpt_1.safetensors"));
}

#[test]
fn stage2_without_stage1_fails_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sphere");
    let run = tmp.path().join("run");
    // Before the dataset is even read.
    let err = fails(&train(&data, &run, "2", &[]));
    assert!(
        err.contains("finished stage 1") && err.contains("--stage 1"),
        "{err}"
    );
    // Stage-1 keys cannot change in --stage 2; stage-2 keys are part of a stage-1 run's config
    // (it remembers both stages), so this run gets as far as the missing dataset.
    let err = fails(&iron(&[
        "train",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--stage",
        "2",
        "--set",
        "stage1.train.lr=1",
    ]));
    assert!(err.contains("stage2.KEY"), "{err}");
    let err = fails(&iron(&[
        "train",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--stage",
        "1",
        "--set",
        "stage2.train.lr_sdf=1",
    ]));
    assert!(err.contains("loading the dataset"), "{err}");
}

#[test]
fn eval_without_stage2_fails_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sphere");
    synth(&data);
    let eval = |run: &Path| {
        fails(&iron(&[
            "eval",
            run.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
        ]))
    };
    let run = tmp.path().join("run");
    let err = eval(&run);
    assert!(
        err.contains("not a run folder") && err.contains("iron train"),
        "{err}"
    );
    // A run with stage 1 only names the command that trains stage 2.
    std::fs::create_dir_all(run.join("stage1")).unwrap();
    let err = eval(&run);
    assert!(
        err.contains("stage 1 only")
            && err.contains("--stage 2")
            && err.contains("no stage-2 checkpoint"),
        "{err}"
    );
    assert!(!run.join("eval").exists());
}

#[test]
fn bench_stage2_prints_json() {
    let out = ok(&iron(&[
        "bench",
        "stage2",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--json",
        "--set",
        "stage2.train.patch_size=32",
        "--set",
        "stage2.train.eikonal_points=128",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!(v["seconds_per_iter_median"].as_f64().unwrap() > 0.0, "{v}");
    let h = v["hit_fraction_mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&h), "{v}");
    assert_eq!(v["patch_size"].as_u64(), Some(32));
    // The intersection's query record of the one timed iteration: its first sphere-tracing
    // step evaluates the rays of the patch that meet the unit sphere (at most 32 x 32).
    let q = &v["intersect_queries"][0];
    let first = q["tracing"][0].as_u64().unwrap();
    assert!(first > 0 && first <= 32 * 32, "{v}");
    assert!(
        q["dense_points"].as_u64().is_some() && q["bisection"].is_array(),
        "{v}"
    );
    assert!(v["edge_ray_queries"][0]["tracing"].is_array(), "{v}");
}

/// Asserts that stage 2 of a copy of `straight` (whose stage-2 checkpoint at 30 holds
/// `tensors_30`), stopped at 10 and resumed to 30 in `half`, equals it bit for bit.
fn assert_stage2_resumes_bit_for_bit(
    data: &Path,
    straight: &Path,
    tensors_30: &[(String, Vec<u32>)],
    half: &Path,
) {
    copy_dir(straight, half);
    std::fs::remove_dir_all(half.join("stage2")).unwrap();
    ok(&train(data, half, "2", &["--iters", "10"]));
    ok(&train(data, half, "2", &["--resume", "--iters", "30"]));
    let b = tensors(&half.join("stage2/ckpt_30.safetensors"));
    assert_eq!(tensors_30.len(), b.len());
    for ((na, va), (nb, vb)) in tensors_30.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(va == vb, "tensor {na} differs after resume");
    }
}

/// A checkpoint's tensors by name, as raw `f32` bits ([`tensors`]).
type Tensors = Vec<(String, Vec<u32>)>;

/// Each stage of `run` wrote its corrected cameras: every centre moved by the checkpoint's `τ`
/// and every rotation turned by `|ω|` from the written camera.
fn assert_corrected_cameras(data: &Path, run: &Path, stages: &[(u32, &Tensors)]) {
    let written = iron_core::dataset::read_cam_dict(data.join("train/cam_dict_norm.json")).unwrap();
    // Training order is the natural order of the keys.
    let mut keys: Vec<&String> = written.iter().map(|(k, _)| k).collect();
    keys.sort_by_key(|k| k.trim_end_matches(".png").parse::<u32>().unwrap());
    for &(stage, ckpt) in stages {
        let path = run.join(format!("stage{stage}/cam_dict_corrected.json"));
        let corrected = iron_core::dataset::read_cam_dict(&path).unwrap();
        let (_, bits) = ckpt.iter().find(|(n, _)| n == "pose.correction").unwrap();
        let rows: Vec<f64> = bits.iter().map(|&b| f64::from(f32::from_bits(b))).collect();
        assert_eq!(corrected.len(), keys.len());
        for (row, key) in keys.iter().enumerate() {
            let w = &written.iter().find(|(k, _)| k == *key).unwrap().1;
            let c = &corrected.iter().find(|(k, _)| k == *key).unwrap().1;
            let r = &rows[6 * row..6 * row + 6];
            let tau = iron_core::DVec3::new(r[3], r[4], r[5]);
            let omega = iron_core::DVec3::new(r[0], r[1], r[2]).length();
            let turn = c.rotation * w.rotation.transpose();
            let angle = ((turn.x_axis.x + turn.y_axis.y + turn.z_axis.z - 1.0) / 2.0)
                .clamp(-1.0, 1.0)
                .acos();
            assert!(
                (c.center() - w.center() - tau).length() < 1e-5 && (angle - omega).abs() < 1e-4,
                "stage {stage} {key}: {} vs {tau}, {angle} vs {omega}",
                c.center() - w.center()
            );
        }
        assert!(rows.iter().any(|&v| v != 0.0));
    }
}

/// The `fast` preset end to end at a tiny size: a hash-grid SDF with empty-space skipping, the
/// hash texture in stage 2 (its tensors in the checkpoint), a stage 2 that resumes bit for
/// bit, and an export that bakes the textured materials.
#[test]
fn fast_preset_trains_resumes_and_exports() {
    const FAST: &[&str] = &[
        "--preset",
        "fast",
        "--set",
        "stage1.sdf.hash.levels=4",
        "--set",
        "stage1.sdf.hash.log2_table=10",
        "--set",
        "stage1.sdf.hash.max_resolution=32",
        "--set",
        "stage1.sdf.hash.level_every=30",
        "--set",
        "stage1.occupancy.resolution=32",
        "--set",
        "stage1.occupancy.start=50",
        "--set",
        "stage1.occupancy.refresh_every=25",
        "--set",
        "stage2.texture.hash.levels=4",
        "--set",
        "stage2.texture.hash.log2_table=10",
        "--set",
        "stage2.texture.hash.max_resolution=64",
        "--set",
        "stage1.train.curvature_weight=1e-3",
        "--set",
        "stage2.train.curvature_weight=1e-3",
        "--set",
        "stage2.train.schedule.hold=15",
        "--set",
        "stage2.train.schedule.end=30",
        "--set",
        "stage2.train.schedule.alpha=0.05",
    ];
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("sphere");
    synth(&data);
    let straight = tmp.path().join("straight");
    let mut args = FAST.to_vec();
    args.extend(["--set", "stage2.train.iterations=30"]);
    ok(&train(&data, &straight, "all", &args));
    let cfg = iron_neural::config::RunConfig::from_toml(
        "run",
        &std::fs::read_to_string(straight.join("config.toml")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        cfg.stage1.sdf.field,
        iron_neural::fields::SdfFieldKind::Hash
    );
    assert!(cfg.stage1.occupancy.enabled && cfg.stage2.texture.enabled);
    // The curvature term is in both stages' losses, and stage 2's schedule holds the rates
    // for 15 iterations, then decays them to 5% at the end.
    let recs = iron_neural::logging::read_metrics(straight.join("metrics.jsonl")).unwrap();
    assert!(
        recs.iter().all(|r| r.loss["curvature"] > 0.0),
        "no curvature"
    );
    let s2: Vec<_> = recs.iter().filter(|r| r.stage == 2).collect();
    let t = &cfg.stage2.train;
    for r in &s2 {
        // A record follows its iteration's step, made at 0-based iteration `iteration - 1`.
        let want = t.lr_materials * t.schedule.factor(r.iteration - 1);
        let got = r.extra["lr_materials"].as_f64().unwrap();
        assert!((got - want).abs() <= 1e-12 * want, "{got} vs {want}");
    }
    let end = s2.last().unwrap().extra["lr_materials"].as_f64().unwrap();
    assert!(end < 0.07 * t.lr_materials, "{end}");
    let a = tensors(&straight.join("stage2/ckpt_30.safetensors"));
    for name in ["sdf.hash.table", "texture.hash.table", "texture.head.w"] {
        assert!(a.iter().any(|(n, _)| n == name), "no {name}");
    }
    // No pose refinement, no corrected cameras.
    assert!(!straight.join("stage1/cam_dict_corrected.json").exists());
    assert_stage2_resumes_bit_for_bit(&data, &straight, &a, &tmp.path().join("half"));
    // The export bakes the textured materials.
    let asset = tmp.path().join("asset");
    ok(&iron(&[
        "export",
        straight.to_str().unwrap(),
        "--out",
        asset.to_str().unwrap(),
        "--resolution",
        "32",
        "--texture-size",
        "256",
    ]));
    assert!(asset.join("model.glb").is_file());
}

/// Capture calibration end to end at a tiny size: a capture with a flash offset and exposure
/// jitter, both stages learning the exposures and stage 2 the flash offset and the ambient
/// light (their tensors in the checkpoint), a stage 2 that resumes bit for bit, and `iron eval`
/// reporting the learned values against the capture's truth.
#[test]
fn calibration_trains_resumes_and_is_reported_against_the_truth() {
    const CALIBRATED: &[&str] = &[
        "--set",
        "stage1.exposure.enabled=true",
        "--set",
        "stage1.exposure.warmup=150",
        "--set",
        "stage2.exposure.enabled=true",
        "--set",
        "stage2.flash.offset=true",
        "--set",
        "stage2.ambient.enabled=true",
        "--set",
        "stage1.pose.enabled=true",
        "--set",
        "stage1.pose.warmup=0",
        "--set",
        "stage2.pose.enabled=true",
        "--set",
        "stage2.pose.warmup=0",
    ];
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("capture");
    let d = data.to_str().unwrap();
    ok(&iron(&[
        "synth",
        "--scene",
        "sphere",
        "--out",
        d,
        "--train-views",
        "8",
        "--test-views",
        "1",
        "--width",
        "48",
        "--supersample",
        "1",
        "--light-offset",
        "0.04,-0.05,0",
        "--exposure-jitter",
        "0.2",
        "--pose-noise",
        "0.2,0.003",
        "--seed",
        "2",
    ]));
    let straight = tmp.path().join("straight");
    let mut args = CALIBRATED.to_vec();
    args.extend(["--set", "stage2.train.iterations=30"]);
    ok(&train(&data, &straight, "all", &args));
    let s1 = tensors(&straight.join("stage1/ckpt_150.safetensors"));
    // Stage 1's gains wait out their warm-up (the whole stage here) exactly at 0.
    let (_, gains) = s1.iter().find(|(n, _)| n == "exposure.log2_gain").unwrap();
    assert!(gains.iter().all(|&b| f32::from_bits(b) == 0.0));
    assert!(s1.iter().any(|(n, _)| n == "pose.correction"));
    // Both stages log the size of the corrections.
    let log = std::fs::read_to_string(straight.join("metrics.jsonl")).unwrap();
    for stage in [1, 2] {
        let tag = format!("\"stage\":{stage},");
        assert!(
            log.lines()
                .any(|l| l.contains(&tag) && l.contains("pose_rotation_rms_deg")),
            "stage {stage} logs no pose metrics"
        );
    }
    let a = tensors(&straight.join("stage2/ckpt_30.safetensors"));
    for name in [
        "exposure.log2_gain",
        "flash.offset",
        "ambient.radiance",
        "pose.correction",
    ] {
        let (_, v) = a.iter().find(|(n, _)| n == name).expect(name);
        assert!(
            v.iter().any(|&b| f32::from_bits(b) != 0.0),
            "{name} did not move"
        );
    }
    assert_corrected_cameras(&data, &straight, &[(1, &s1), (2, &a)]);
    assert_stage2_resumes_bit_for_bit(&data, &straight, &a, &tmp.path().join("half"));
    // iron eval prints the calibration with the truth and writes it to metrics.json.
    let text = ok(&iron(&["eval", straight.to_str().unwrap(), "--data", d]));
    assert!(
        text.contains("calibration: flash offset")
            && text.contains("true (0.0400, -0.0500, 0.0000)"),
        "{text}"
    );
    assert!(
        text.contains("calibration: exposures of 8 training images"),
        "{text}"
    );
    assert!(
        text.contains("calibration: camera poses corrected by")
            && text.contains("error against the true cameras"),
        "{text}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(straight.join("eval/metrics.json")).unwrap())
            .unwrap();
    let c = &m["calibration"];
    assert_eq!(c["exposure_truth_stops"].as_array().unwrap().len(), 8);
    assert!(
        c["flash_offset_relative_error"]
            .as_f64()
            .unwrap()
            .is_finite()
    );
    assert_eq!(c["ambient_truth"].as_f64(), Some(0.0));
    // The truth at the run's light scale (0 here, so no relative error).
    assert!(c["light_intensity"].as_f64().unwrap() > 0.0);
    assert!(c["light_intensity_truth"].as_f64().unwrap() > 0.0);
    assert_eq!(c["ambient_truth_scaled"].as_f64(), Some(0.0));
    assert!(c["ambient_relative_error"].is_null());
    let before = c["pose_error_before"]["rotation_max_deg"].as_f64().unwrap();
    assert!(before > 0.0 && before < 1.0, "{before}");
}
