//! Runs that must not get stuck, and run folders that must not be lost (issue 22): `iron train`
//! killed (`kill -9`) or failing at every stage resumes with `--resume` and no flag repeated;
//! damaged checkpoints are reported and skipped; orphaned temporary files are removed; and
//! `--out` never overlaps the dataset, never writes into a folder iron did not make, and
//! `--force` replaces only marked run folders. Tiny configurations: seconds each.

use iron_neural::checkpoint::Checkpoint;
use iron_neural::engine::run_folder::checkpoint_config;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

mod common;
use common::{TINY_STAGE1, fails, iron, ok, synth_sphere};

/// On top of [`TINY_STAGE1`]: a stage 1 of 30 iterations (checkpoints every 10), a tiny stage 2
/// of 4 iterations on 16x16 patches, no validation, coarse meshes.
const TINY: &[&str] = &[
    "stage1.train.iterations=30",
    "stage1.train.schedule.end=200",
    "stage1.output.log_every=10",
    "stage1.output.checkpoint_every=10",
    "stage1.output.checkpoints_kept=3",
    "stage1.output.validate_every=0",
    "stage1.output.mesh_resolution=24",
    "stage2.train.iterations=4",
    "stage2.train.patch_size=16",
    "stage2.train.eikonal_points=64",
    "stage2.specular.head.hidden_layers=1",
    "stage2.specular.head.width=16",
    "stage2.roughness.hidden_layers=1",
    "stage2.roughness.width=16",
    "stage2.intersect.dense_samples=16",
    "stage2.output.log_every=2",
    "stage2.output.checkpoint_every=2",
    "stage2.output.checkpoints_kept=3",
    "stage2.output.validate_every=0",
    "stage2.output.mesh_resolution=24",
];

/// A 32x32 sphere dataset shared by the tests of this file (made once).
fn dataset() -> &'static Path {
    static DATA: OnceLock<PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        let data = dir.join("sphere");
        synth_sphere(&data, 6, 32);
        data
    })
}

/// `iron train DATA --out RUN --stage STAGE` with the tiny config and `extra`.
fn train_args(run: &Path, stage: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "train",
        dataset().to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--stage",
        stage,
    ]
    .map(String::from)
    .into();
    // `--stage 2` takes no stage-1 keys (stage 1's config is fixed by then).
    let keys = TINY_STAGE1.iter().chain(TINY);
    for s in keys.filter(|s| stage != "2" || s.starts_with("stage2.")) {
        args.extend(["--set".into(), (*s).into()]);
    }
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    args
}

fn train(run: &Path, stage: &str, extra: &[&str]) -> Output {
    let args = train_args(run, stage, extra);
    iron(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// `iron train DATA --out RUN --resume` plus `extra` only: nothing of the first start repeated.
fn resume(run: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        dataset().to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--resume",
    ];
    args.extend(extra);
    iron(&args)
}

/// Starts `iron train` in the background and kills it (`kill -9`) once `file` exists (within
/// a minute).
fn kill_when(args: &[String], file: &Path) {
    let mut child: Child = Command::new(env!("CARGO_BIN_EXE_iron"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !file.exists() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "{} never appeared",
            file.display()
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("iron ended ({status}) before {} appeared", file.display());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The run config stored in a checkpoint.
fn config_of(ckpt: &Path) -> iron_neural::config::RunConfig {
    checkpoint_config(&Checkpoint::load(ckpt, &candle_core::Device::Cpu).unwrap()).unwrap()
}

/// Model and optimizer tensors of a checkpoint as bit patterns (bit-exact comparisons).
fn tensors(path: &Path) -> Vec<(String, Vec<u32>)> {
    let ck = Checkpoint::load(path, &candle_core::Device::Cpu).unwrap();
    ck.model
        .iter()
        .chain(ck.optimizer.iter())
        .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
        .map(|(n, t)| {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (n.clone(), v.into_iter().map(f32::to_bits).collect())
        })
        .collect()
}

/// Cuts `path` to `len` bytes (a write that a full disk or a copy cut short).
fn truncate(path: &Path, len: u64) {
    std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .unwrap()
        .set_len(len)
        .unwrap();
}

/// A process id that no process has now: that of a child that has ended.
fn dead_pid() -> u32 {
    let mut child = Command::new(env!("CARGO_BIN_EXE_iron"))
        .arg("--version")
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

/// Case 1: the run remembers its whole config, both stages, from the first start. A
/// `--stage all --set stage2.…` run killed during stage 1 resumes with `--resume` alone (here
/// also shortening stage 1, which was started too long to finish before the kill) and trains
/// stage 2 with the stage-2 settings of the first start.
#[test]
fn resume_after_kill_in_stage1_keeps_the_stage2_settings_of_the_first_start() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let args = train_args(
        &run,
        "all",
        &[
            "--set",
            "stage1.train.iterations=100000",
            "--set",
            "stage2.train.patch_size=24",
            "--set",
            "stage2.train.eikonal_points=96",
            "--set",
            "stage2.train.iterations=3",
        ],
    );
    kill_when(&args, &run.join("stage1/ckpt_10.safetensors"));
    assert!(!run.join("stage2").exists());
    let out = resume(&run, &["--set", "stage1.train.iterations=40"]);
    let err = stderr(&out);
    let stdout = ok(&out);
    assert!(
        stdout.contains("stage 1 finished: 40 iterations")
            && stdout.contains("stage 2 finished: 3 iterations"),
        "{stdout}\n{err}"
    );
    assert!(err.contains("3 iterations of 24x24 patches"), "{err}");
    let cfg = config_of(&run.join("stage2/ckpt_3.safetensors"));
    assert_eq!(cfg.stage2.train.patch_size, 24);
    assert_eq!(cfg.stage2.train.eikonal_points, 96);
    assert_eq!(cfg.stage1.train.iterations, 40);
}

/// Case 2: a damaged newest checkpoint is reported (a warning naming the file and why) and the
/// newest valid one is used: by `--resume` (which then continues bit for bit and sets the
/// damaged file aside), by stage 2's start from stage 1, and by render (`stage2::load_run`). A
/// stage whose checkpoints are all damaged is refused with the files named, nothing deleted.
#[test]
fn a_damaged_newest_checkpoint_is_reported_and_the_newest_valid_one_used() {
    let tmp = tempfile::tempdir().unwrap();
    let (run, straight) = (tmp.path().join("run"), tmp.path().join("straight"));
    ok(&train(&straight, "1", &[]));
    ok(&train(&run, "1", &[]));
    let s1 = run.join("stage1");
    truncate(&s1.join("ckpt_30.safetensors"), 1000);

    // Stage 2 does not start from a stage 1 whose final checkpoint is damaged.
    let err = fails(&train(&run, "2", &[]));
    assert!(
        err.contains("has not finished (20 of 30 iterations")
            && err.contains("ckpt_30.safetensors")
            && err.contains("truncated"),
        "{err}"
    );
    // Resume: warned, continued from ckpt_20, equal to the run that was never damaged.
    let out = resume(&run, &["--stage", "1"]);
    let err = stderr(&out);
    ok(&out);
    assert!(
        err.contains("warning: skipping a damaged checkpoint")
            && err.contains("ckpt_30.safetensors is not a complete safetensors file")
            && err.contains("resuming stage 1 from")
            && err.contains("ckpt_20.safetensors (iteration 20)"),
        "{err}"
    );
    assert!(s1.join("ckpt_30.safetensors.damaged").is_file());
    assert_eq!(
        tensors(&s1.join("ckpt_30.safetensors")),
        tensors(&straight.join("stage1/ckpt_30.safetensors"))
    );

    // Stage 2, then its newest checkpoint damaged: render uses the one before.
    ok(&train(&run, "2", &[]));
    let s2 = run.join("stage2");
    std::fs::write(s2.join("ckpt_4.safetensors"), b"not a checkpoint").unwrap();
    let loaded = iron_neural::stage2::load_run(&run).unwrap();
    assert_eq!(loaded.iteration, 2);
    assert!(
        loaded.warnings.len() == 1 && loaded.warnings[0].contains("ckpt_4.safetensors"),
        "{:?}",
        loaded.warnings
    );
    let renders = tmp.path().join("renders");
    ok(&iron(&[
        "render",
        run.to_str().unwrap(),
        "--cameras",
        dataset().join("test").to_str().unwrap(),
        "--out",
        renders.to_str().unwrap(),
    ]));
    assert!(renders.join("image/0.png").is_file());

    // Every stage-2 checkpoint damaged: resume refuses, naming them, and deletes nothing.
    for it in [2, 4] {
        truncate(&s2.join(format!("ckpt_{it}.safetensors")), 10);
    }
    let err = fails(&resume(&run, &["--stage", "2"]));
    assert!(
        err.contains("cannot resume stage 2")
            && err.contains("ckpt_2.safetensors")
            && err.contains("ckpt_4.safetensors")
            && err.contains("--force"),
        "{err}"
    );
    assert!(s2.join("ckpt_2.safetensors").is_file() && s2.join("ckpt_4.safetensors").is_file());
    let err = fails(&iron(&[
        "render",
        run.to_str().unwrap(),
        "--cameras",
        dataset().join("test").to_str().unwrap(),
        "--out",
        tmp.path().join("renders2").to_str().unwrap(),
    ]));
    assert!(err.contains("no stage-2 checkpoint that loads"), "{err}");
}

/// Case 3: the temporary files that writes killed midway leave behind are removed when a stage
/// starts in that folder, when their process is gone; a live process's file and other files
/// are left alone.
#[test]
fn orphaned_temporary_files_are_removed_when_a_stage_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    ok(&train(&run, "1", &["--set", "stage1.train.iterations=10"]));
    let dead = dead_pid();
    let live = std::process::id();
    let orphans = [
        run.join(format!("stage1/.ckpt_20.safetensors.tmp-{dead}-0")),
        run.join(format!(".config.toml.tmp-{dead}-3")),
    ];
    let kept = [
        run.join(format!("stage1/.ckpt_20.safetensors.tmp-{live}-0")),
        run.join("stage1/.notes.tmp"),
        run.join(format!("stage1/ckpt_20.safetensors.tmp-{dead}-0")),
    ];
    for f in orphans.iter().chain(&kept) {
        std::fs::write(f, vec![0u8; 4096]).unwrap();
    }
    let out = resume(
        &run,
        &["--stage", "1", "--set", "stage1.train.iterations=20"],
    );
    let err = stderr(&out);
    ok(&out);
    for f in &orphans {
        assert!(!f.exists(), "{} left", f.display());
        assert!(err.contains(&f.display().to_string()), "{err}");
    }
    for f in &kept {
        assert!(f.exists(), "{} removed", f.display());
    }
}

/// Case 4: a stage 2 that fails or is killed before its first checkpoint leaves a run that
/// `--resume` continues (starting stage 2 over): a stage 2 that cannot start (a patch larger
/// than the images) resumes once the key is fixed with `--set`; a stage 2 killed right after
/// it started, and one with a half-made folder of the older layout (`stage2/config.toml`),
/// resume with `--resume` alone.
#[test]
fn a_stage2_that_stops_before_its_first_checkpoint_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    ok(&train(&run, "1", &[]));
    let err = fails(&train(&run, "2", &["--set", "stage2.train.patch_size=64"]));
    assert!(
        err.contains("smaller than the 64x64 patch") && err.contains("--resume"),
        "{err}"
    );
    let out = ok(&resume(&run, &["--set", "stage2.train.patch_size=16"]));
    assert!(out.contains("stage 2 finished: 4 iterations"), "{out}");

    // Killed right after stage 2 started (no checkpoint: it would come at iteration 100000).
    let killed = tmp.path().join("killed");
    ok(&train(&killed, "1", &[]));
    let args = train_args(
        &killed,
        "2",
        &[
            "--set",
            "stage2.train.iterations=100000",
            "--set",
            "stage2.output.checkpoint_every=0",
            "--set",
            "stage2.output.log_every=1",
        ],
    );
    // The first metrics line of stage 2 is written after its first iteration.
    let metrics = killed.join("metrics.jsonl");
    let stage1_lines = std::fs::read_to_string(&metrics).unwrap().lines().count();
    let marker = tmp.path().join("first-step");
    let watcher = {
        let marker = marker.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(60) {
                let n = std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count());
                if n > stage1_lines {
                    std::fs::write(&marker, b"").unwrap();
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    kill_when(&args, &marker);
    watcher.join().unwrap();
    let s2 = killed.join("stage2");
    assert!(s2.is_dir() && !s2.join("mesh.ply").exists());
    let out = resume(&killed, &["--set", "stage2.train.iterations=2"]);
    let err = stderr(&out);
    let stdout = ok(&out);
    assert!(
        stdout.contains("stage 2 finished: 2 iterations")
            && err.contains("has finished: resuming with stage 2"),
        "{stdout}\n{err}"
    );

    // The half-made stage-2 folder of an older version: its own config.toml, no checkpoint.
    std::fs::remove_dir_all(&s2).unwrap();
    std::fs::create_dir_all(s2.join("val")).unwrap();
    std::fs::write(s2.join("config.toml"), "seed = 0\n").unwrap();
    let out = ok(&resume(&killed, &[]));
    assert!(out.contains("stage 2 finished: 2 iterations"), "{out}");
}

/// Item 1 for `iron train`: `--out` never overlaps the dataset; a non-empty folder that is not
/// a run is never written into, with or without `--force`; a new run folder is marked; `--force`
/// starts stages over only in a marked run folder (one of an earlier version, without the
/// marker, still resumes). Item 4: a training size above its bound is refused before anything
/// is written.
#[test]
fn train_writes_only_into_run_folders_it_made() {
    let tmp = tempfile::tempdir().unwrap();
    let data = dataset();
    let listing = |dir: &Path| {
        let mut names: Vec<_> = walk(dir);
        names.sort();
        names
    };
    let before = listing(data);
    for out in [data.to_path_buf(), data.join("runs/new"), data.join("test")] {
        let err = fails(&train(&out, "1", &["--force"]));
        assert!(err.contains("overwrite or delete"), "{err}");
    }
    let err = fails(&iron(&[
        "train",
        data.join("test").to_str().unwrap(),
        "--out",
        data.to_str().unwrap(),
    ]));
    assert!(err.contains("contains the input"), "{err}");
    assert_eq!(listing(data), before);

    let photos = tmp.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    std::fs::write(photos.join("a.jpg"), b"precious").unwrap();
    for extra in [&[][..], &["--force"][..]] {
        let err = fails(&train(&photos, "1", extra));
        assert!(
            err.contains("not an iron run") && err.contains("--out"),
            "{err}"
        );
    }
    assert_eq!(listing(&photos), ["a.jpg"]);

    let err = fails(&train(
        &tmp.path().join("big"),
        "1",
        &["--set", "stage1.train.rays_per_batch=100000000"],
    ));
    assert!(
        err.contains("train.rays_per_batch = 100000000 is above its upper bound"),
        "{err}"
    );
    assert!(!tmp.path().join("big").exists());

    let run = tmp.path().join("run");
    ok(&train(&run, "1", &["--set", "stage1.train.iterations=10"]));
    assert!(
        std::fs::read_to_string(run.join(".iron-made"))
            .unwrap()
            .starts_with("iron run")
    );
    ok(&train(
        &run,
        "1",
        &["--force", "--set", "stage1.train.iterations=10"],
    ));
    // A run folder of an earlier version (no marker): --force refused, --resume continues it.
    std::fs::remove_file(run.join(".iron-made")).unwrap();
    let err = fails(&train(
        &run,
        "1",
        &["--force", "--set", "stage1.train.iterations=10"],
    ));
    assert!(
        err.contains("earlier version") && err.contains("delete the folder by hand"),
        "{err}"
    );
    assert!(run.join("stage1/ckpt_10.safetensors").is_file());
    ok(&resume(&run, &["--stage", "1", "--iters", "20"]));
    assert!(run.join("stage1/ckpt_20.safetensors").is_file());
    // A folder iron made as something else is not a run either.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join(".iron-made"), "iron dataset\n").unwrap();
    let err = fails(&train(&other, "1", &["--force"]));
    assert!(err.contains("holds an iron dataset, not a run"), "{err}");
    assert_eq!(listing(&other), [".iron-made"]);
}

/// Every file below `dir`, relative to it.
fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().unwrap().is_dir() {
            out.extend(walk(&e.path()).into_iter().map(|n| format!("{name}/{n}")));
        } else {
            out.push(name);
        }
    }
    out
}
