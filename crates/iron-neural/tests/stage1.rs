//! Stage 1: presets, config overrides, the run folder, bit-exact resume, non-finite losses.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use iron_core::dataset::store::StoreOptions;
use iron_core::dataset::training::TrainingViews;
use iron_core::dataset::{IronDataset, Split, View};
use iron_core::synth::{CameraRig, GroundTruth, Layout, scene_by_name};
use iron_neural::checkpoint::{Checkpoint, latest_checkpoint};
use iron_neural::config::RunConfig;
use iron_neural::engine::train::{Stages, TrainRequest, plan};
use iron_neural::engine::{Observer, RunFolder, RunMode, Silent, StepReport, run_stage};
use iron_neural::optim::AdamConfig;
use iron_neural::schedule::LrSchedule;
use iron_neural::stage1::Stage1Trainer;

/// A tiny in-memory dataset: the built-in sphere seen by `n` cameras at `w`x`w` pixels.
fn sphere_dataset(n: usize, w: u32) -> IronDataset {
    let gt = GroundTruth::builtin(scene_by_name("sphere").unwrap().as_ref()).unwrap();
    let rig = CameraRig {
        layout: Layout::Sphere,
        distance: 2.5,
        fov_x_deg: 40.0,
        width: w,
        height: w,
    };
    let cams: Vec<(String, _)> = rig
        .cameras(n, 0.0)
        .into_iter()
        .enumerate()
        .map(|(i, c)| (format!("{i}.png"), c))
        .collect();
    let renders = iron_core::synth::generate::render_views(&gt, &cams, 20.0, 1, &|| {});
    let views = cams
        .into_iter()
        .zip(renders)
        .map(|((name, camera), r)| View {
            name,
            camera,
            image: r.color,
            mask: None,
        })
        .collect();
    IronDataset {
        root: "memory".into(),
        light: Some(20.0),
        train: Split { views },
        test: None,
        warnings: Vec::new(),
    }
}

/// The training views of `data` with `budget` bytes of photos in memory (0: all in the spill
/// file).
fn views(data: &IronDataset, budget: u64) -> Arc<TrainingViews> {
    let options = StoreOptions {
        memory_budget: budget,
        spill_dir: None,
    };
    Arc::new(TrainingViews::from_dataset(data, &options).unwrap())
}

/// A config small enough that a few iterations take milliseconds.
fn tiny_config(iterations: u64) -> RunConfig {
    RunConfig::resolve(
        RunConfig::builtin("cpu").unwrap(),
        &tiny_overrides(iterations),
    )
    .unwrap()
}

/// The overrides of [`tiny_config`] on `cpu`.
fn tiny_overrides(iterations: u64) -> Vec<String> {
    let over = [
        "stage1.sdf.hidden_layers=2",
        "stage1.sdf.width=16",
        "stage1.sdf.skips=[1]",
        "stage1.sdf.feature_size=8",
        "stage1.sdf.n_freqs=2",
        "stage1.radiance.hidden_layers=1",
        "stage1.radiance.width=16",
        "stage1.radiance.pos_freqs=2",
        "stage1.radiance.dir_freqs=1",
        "stage1.background.hidden_layers=1",
        "stage1.background.width=8",
        "stage1.background.view_width=8",
        "stage1.background.pos_freqs=1",
        "stage1.background.dir_freqs=1",
        "stage1.renderer.n_samples=8",
        "stage1.renderer.n_importance=8",
        "stage1.renderer.n_outside=4",
        "stage1.renderer.anneal_end=10",
        "stage1.train.rays_per_batch=32",
        "stage1.train.schedule.warm_up=2",
        "stage1.train.schedule.end=8",
        "stage1.output.log_every=1",
        "stage1.output.checkpoint_every=2",
        "stage1.output.validate_every=3",
        "stage1.output.val_downscale=4",
        "stage1.output.val_mesh_resolution=12",
        "stage1.output.mesh_resolution=16",
        "stage1.output.chunk_rays=64",
        "stage1.output.chunk_points=1000",
    ];
    let mut over: Vec<String> = over.iter().map(|s| s.to_string()).collect();
    over.push(format!("stage1.train.iterations={iterations}"));
    over
}

#[test]
fn paper_preset_is_method_md() {
    let c = RunConfig::named("paper").unwrap().stage1;
    // The explicit numbers of docs/method.md §2-§3 (the networks' parameter counts are tested
    // against IRON's in tests/fields.rs):
    assert_eq!(
        (
            c.sdf.n_freqs,
            c.sdf.hidden_layers,
            c.sdf.width,
            &c.sdf.skips
        ),
        (6, 8, 256, &vec![4])
    );
    assert_eq!((c.sdf.softplus_beta, c.sdf.init_radius), (100.0, 0.5));
    assert_eq!((c.radiance.pos_freqs, c.radiance.dir_freqs), (10, 4));
    assert_eq!(c.radiance.input_dim(c.sdf.feature_size), 349);
    assert_eq!((c.variance.init, c.variance.scale), (0.3, 10.0));
    let r = &c.renderer;
    assert_eq!(
        (r.n_samples, r.n_importance, r.up_sample_steps, r.n_outside),
        (64, 64, 4, 32)
    );
    assert_eq!((r.up_sample_inv_s, r.anneal_end), (64.0, 50_000));
    let t = &c.train;
    assert_eq!((t.iterations, t.rays_per_batch), (100_000, 512));
    assert_eq!((t.lr, t.eikonal_weight), (5e-4, 0.1));
    assert_eq!(t.schedule, LrSchedule::neus(100_000));
    assert_eq!(t.adam, AdamConfig::default());
}

#[test]
fn bad_overrides_and_files_fail_clearly() {
    let cpu = || RunConfig::builtin("cpu").unwrap();
    let e = RunConfig::resolve(cpu(), &["stage1.train.learning_rate=1"]).unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("unknown key") && msg.contains("lr"), "{msg}");
    let e = RunConfig::resolve(cpu(), &["stage1.train.iterations=many"]).unwrap_err();
    assert!(format!("{e:#}").contains("train.iterations"), "{e:#}");
    // The feature width is the SDF's alone (stage1.sdf.feature_size).
    let e = RunConfig::resolve(cpu(), &["stage1.radiance.feature_size=7"]).unwrap_err();
    assert!(format!("{e:#}").contains("feature_size"), "{e:#}");
    // A typo in a config file (deny_unknown_fields, down to the network blocks).
    let text = RunConfig::named("cpu")
        .unwrap()
        .to_toml()
        .unwrap()
        .replace("n_freqs", "n_freq");
    let e = RunConfig::from_toml("typo.toml", &text).unwrap_err();
    assert!(format!("{e:#}").contains("n_freq"), "{e:#}");
    let e = RunConfig::preset("no-such-preset").unwrap_err();
    assert!(format!("{e:#}").contains("paper, cpu"), "{e:#}");
}

/// Sets the stop flag (as Ctrl-C does) once `at` iterations are done.
struct StopAt {
    at: u64,
    flag: Arc<AtomicBool>,
}
impl Observer for StopAt {
    fn step(&mut self, _stage: u32, s: &dyn StepReport) {
        if s.iteration() == self.at {
            self.flag.store(true, Ordering::SeqCst);
        }
    }
}

fn model_and_optimizer(dir: &Path) -> Checkpoint {
    let (_, path) = latest_checkpoint(dir.join("stage1")).unwrap().unwrap();
    Checkpoint::load(path, &candle_core::Device::Cpu).unwrap()
}

fn bytes(t: &candle_core::Tensor) -> Vec<u8> {
    let t = t.flatten_all().unwrap();
    match t.dtype() {
        candle_core::DType::I64 => t
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
        _ => t
            .to_dtype(candle_core::DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    }
}

/// The interrupted run and its resumption also keep another share of the photos in memory than
/// the uninterrupted one (all, none, one of three): the store never changes what is trained.
#[test]
fn interrupted_and_resumed_equals_uninterrupted_bit_for_bit() {
    check_resume_is_bit_exact(tiny_config(7));
}

/// The same with the hash-grid SDF opening levels and the occupancy grid refreshed between
/// the checkpoints (the grid in use is saved with each).
#[test]
fn hash_sdf_with_skipping_resumes_bit_for_bit() {
    let all = hash_sdf_overrides(
        7,
        &[
            "stage1.occupancy.enabled=true",
            "stage1.occupancy.start=2",
            "stage1.occupancy.resolution=16",
            "stage1.occupancy.refresh_every=2",
        ],
    );
    let cfg = RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &all).unwrap();
    assert!(cfg.stage1.occupancy.enabled);
    check_resume_is_bit_exact(cfg);
}

/// [`tiny_overrides`] with a hash SDF, then `extra`: levels of resolution 4, 8, 16, 32, two
/// open at iteration 0 and one more every 2 iterations.
fn hash_sdf_overrides(iterations: u64, extra: &[&str]) -> Vec<String> {
    let over = [
        "stage1.sdf.field=\"hash\"",
        "stage1.sdf.skips=[]",
        "stage1.sdf.hidden_layers=1",
        "stage1.sdf.hash.levels=4",
        "stage1.sdf.hash.log2_table=10",
        "stage1.sdf.hash.min_resolution=4",
        "stage1.sdf.hash.max_resolution=32",
        "stage1.sdf.hash.start_levels=2",
        "stage1.sdf.hash.level_every=2",
    ];
    let mut all = tiny_overrides(iterations);
    all.extend(over.iter().chain(extra).map(|s| s.to_string()));
    all
}

/// With `train.curvature_decay` the curvature weight is divided by N_a / N_0 (2, 4, 8 as the
/// levels open), and the loss is the sum of the weighted terms; without it the weight stays.
#[test]
fn curvature_weight_decays_as_levels_open() {
    let data = sphere_dataset(3, 16);
    for (decay, divisors) in [(true, [2.0, 2.0, 4.0, 4.0, 8.0, 8.0]), (false, [1.0; 6])] {
        let decay_key = format!("stage1.train.curvature_decay={decay}");
        let over = hash_sdf_overrides(6, &["stage1.train.curvature_weight=1e-3", &decay_key]);
        let cfg = RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &over).unwrap();
        let eikonal_weight = cfg.stage1.train.eikonal_weight;
        let mut t = Stage1Trainer::new(cfg, views(&data, u64::MAX)).unwrap();
        for d in divisors {
            let s = t.step().unwrap();
            assert_eq!(s.curvature_weight, 1e-3 / d, "iteration {}", s.iteration);
            assert!(s.curvature > 0.0, "iteration {}", s.iteration);
            let sum = s.color + eikonal_weight * s.eikonal + s.curvature_weight * s.curvature;
            assert!(
                (s.loss - sum).abs() <= 1e-6 * sum,
                "iteration {}: loss {} against the weighted terms' {sum}",
                s.iteration,
                s.loss
            );
        }
    }
    // A decaying weight needs one to decay.
    let over = hash_sdf_overrides(
        6,
        &[
            "stage1.train.curvature_decay=true",
            "stage1.train.curvature_weight=0",
        ],
    );
    let e = RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &over).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("train.curvature_decay"), "{e}");
}

fn check_resume_is_bit_exact(cfg: RunConfig) {
    let cfg_skips = cfg.stage1.occupancy.enabled;
    let data = sphere_dataset(3, 16);
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let never = AtomicBool::new(false);

    let (run_a, run_b) = (RunFolder::new(&a), RunFolder::new(&b));
    run_a.write_config(&cfg).unwrap();
    let mut ta = Stage1Trainer::new(cfg.clone(), views(&data, u64::MAX)).unwrap();
    let out = run_stage(&mut ta, &run_a, false, &never, &mut Silent).unwrap();
    assert_eq!((out.iterations, out.interrupted), (7, false));
    assert!(a.join("mesh.ply").is_file() && a.join("stage1/mesh.ply").is_file());
    assert!(a.join("stage1/val/000003_color.png").is_file());
    assert!(a.join("stage1/val/000006_normal.png").is_file());
    assert!(a.join("stage1/val/000003_depth.png").is_file());

    // Interrupted after 3 iterations (an odd one: not a checkpoint iteration), then resumed.
    run_b.write_config(&cfg).unwrap();
    let flag = Arc::new(AtomicBool::new(false));
    let mut stop = StopAt {
        at: 3,
        flag: flag.clone(),
    };
    let mut tb = Stage1Trainer::new(cfg.clone(), views(&data, 0)).unwrap();
    let out = run_stage(&mut tb, &run_b, false, &flag, &mut stop).unwrap();
    assert_eq!((out.iterations, out.interrupted), (3, true));
    assert!(b.join("stage1/ckpt_3.safetensors").is_file());
    drop(tb);
    run_b.prepare_stage(1, RunMode::Resume).unwrap();
    let partial = views(&data, 16 * 16 * 3 * 4);
    assert_eq!(partial.store.stats().resident_images, 1);
    let mut tb = Stage1Trainer::new(cfg, partial).unwrap();
    let out = run_stage(&mut tb, &run_b, true, &never, &mut Silent).unwrap();
    assert_eq!((out.iterations, out.interrupted), (7, false));

    let (ca, cb) = (model_and_optimizer(&a), model_and_optimizer(&b));
    assert_eq!(ca.iteration, 7);
    assert_eq!(cb.iteration, 7);
    assert_eq!(ca.model.len(), cb.model.len());
    for (name, t) in &ca.model {
        assert_eq!(bytes(t), bytes(&cb.model[name]), "parameter {name} differs");
    }
    assert_eq!(ca.optimizer.len(), cb.optimizer.len());
    for (name, t) in &ca.optimizer {
        assert_eq!(
            bytes(t),
            bytes(&cb.optimizer[name]),
            "optimizer {name} differs"
        );
    }
    assert_eq!(
        ca.meta("stage1.sampler").unwrap(),
        cb.meta("stage1.sampler").unwrap()
    );
    assert_eq!(ca.meta("stage1.occupancy"), cb.meta("stage1.occupancy"));
    assert_eq!(
        ca.meta("stage1.occupancy").is_some(),
        cfg_skips,
        "the occupancy grid is saved exactly when skipping is on"
    );
    // The metrics of the resumed run have one line per iteration, no duplicates.
    let recs = iron_neural::logging::read_metrics(b.join("metrics.jsonl")).unwrap();
    let its: Vec<u64> = recs.iter().map(|r| r.iteration).collect();
    assert_eq!(its, (1..=7).collect::<Vec<_>>());
}

#[test]
fn non_finite_loss_stops_with_a_clear_message() {
    let data = sphere_dataset(2, 8);
    let mut t = Stage1Trainer::new(tiny_config(5), views(&data, u64::MAX)).unwrap();
    t.step().unwrap();
    let v = &t.model().variance;
    for p in iron_neural::Parameters::named_vars(v) {
        let nan = (p.var.as_tensor().ones_like().unwrap() * f64::NAN).unwrap();
        p.var.set(&nan).unwrap();
    }
    let e = t.step().unwrap_err();
    let msg = format!("{e:#}");
    assert!(msg.contains("iteration 1") && msg.contains("term"), "{msg}");
    assert_eq!(t.iteration(), 1);
    let e = t.checkpoint().unwrap_err();
    assert!(format!("{e:#}").contains("variance.v"), "{e:#}");
}

/// A request to train stage 1 into `run` with `overrides` on the tiny config's keys.
fn request(run: &Path, iterations: u64, resume: bool, force: bool) -> TrainRequest {
    TrainRequest {
        data: run.with_extension("data"),
        out: run.to_path_buf(),
        preset: None,
        overrides: vec![format!("stage1.train.iterations={iterations}")],
        stages: Stages::One,
        iters: None,
        seed: None,
        no_edge_sampling: false,
        metal: false,
        resume,
        force,
        image_memory_mib: 64,
    }
}

#[test]
fn run_folder_is_not_overwritten_by_accident() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let folder = RunFolder::new(&run);
    let first = plan(&request(&run, 4, false, false)).unwrap();
    assert_eq!(first.stage1, Some(RunMode::Fresh));
    // What train() does first: the folder is made and marked as a run, then the config written.
    folder.claim().unwrap();
    folder.write_config(&first.config).unwrap();
    // The same config again, or another one: refused, saying what to do and what differs.
    let e = plan(&request(&run, 4, false, false)).unwrap_err();
    assert!(format!("{e}").contains("--resume"), "{e}");
    let msg = format!("{}", plan(&request(&run, 9, false, false)).unwrap_err());
    assert!(
        msg.contains("another config") && msg.contains("stage1.train.iterations"),
        "{msg}"
    );
    // A stage that has started is not started again; --force deletes it and the later one.
    std::fs::create_dir_all(run.join("stage1")).unwrap();
    std::fs::create_dir_all(run.join("stage2")).unwrap();
    std::fs::write(run.join("stage1/ckpt_2.safetensors"), b"x").unwrap();
    let e = folder.prepare_stage(1, RunMode::Fresh).unwrap_err();
    assert!(format!("{e}").contains("--force"), "{e}");
    let forced = plan(&request(&run, 9, false, true)).unwrap();
    assert_eq!(forced.stage1, Some(RunMode::Force));
    // ... but only in a run folder iron marked (one of an earlier version has no marker).
    let marker = run.join(iron_core::paths::MARKER_FILE);
    let kept = std::fs::read(&marker).unwrap();
    std::fs::remove_file(&marker).unwrap();
    let e = plan(&request(&run, 9, false, true)).unwrap_err();
    assert!(format!("{e}").contains("delete the folder by hand"), "{e}");
    std::fs::write(&marker, kept).unwrap();
    folder.prepare_stage(1, RunMode::Force).unwrap();
    assert!(!run.join("stage1").exists() && !run.join("stage2").exists());
    // Nothing to resume in a folder without a run.
    let e = plan(&request(&tmp.path().join("none"), 4, true, false)).unwrap_err();
    assert!(format!("{e}").contains("nothing to resume"), "{e}");
    // A folder that is not a run is not written into.
    let other = tmp.path().join("photos");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("0.png"), b"x").unwrap();
    let e = plan(&request(&other, 4, false, false)).unwrap_err();
    assert!(format!("{e}").contains("not an iron run"), "{e}");
}
