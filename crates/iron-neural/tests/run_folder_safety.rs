//! What keeps a run folder usable and a user's folders safe (issue 22): damaged checkpoints are
//! skipped for the newest valid one, retention never deletes the checkpoint just written,
//! orphaned temporary files of killed writes are recognized and removed, a run folder is marked
//! as iron's and told apart from other folders, and every training size has an upper bound.

use std::fs;
use std::path::Path;
use std::process::{Command, Stdio};

use candle_core::{Device, Var};
use iron_core::paths::{Made, made_by_iron};
use iron_neural::checkpoint::{
    Checkpoint, checkpoint_path, latest_valid_checkpoint, list_checkpoints,
    remove_orphaned_temp_files, temp_file_pid,
};
use iron_neural::config::RunConfig;
use iron_neural::config::bounds;
use iron_neural::engine::RunFolder;

fn save(dir: &Path, iteration: u64) {
    let vars = vec![(
        "w".to_owned(),
        Var::from_slice(&[iteration as f32, 2.0], 2, &Device::Cpu).unwrap(),
    )];
    Checkpoint::from_model(iteration, &vars)
        .unwrap()
        .save_in_dir(dir, None)
        .unwrap();
}

fn iterations(dir: &Path) -> Vec<u64> {
    list_checkpoints(dir)
        .unwrap()
        .into_iter()
        .map(|(i, _)| i)
        .collect()
}

#[test]
fn latest_valid_checkpoint_skips_damaged_files_newest_first() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let empty = latest_valid_checkpoint(dir.join("missing"), &Device::Cpu).unwrap();
    assert!(empty.valid.is_none() && empty.skipped.is_empty());
    for it in [10, 20, 30, 40] {
        save(dir, it);
    }
    // 40: garbage; 30: cut short (a full disk).
    fs::write(checkpoint_path(dir, 40), b"not a checkpoint").unwrap();
    let bytes = fs::read(checkpoint_path(dir, 30)).unwrap();
    fs::write(checkpoint_path(dir, 30), &bytes[..bytes.len() / 2]).unwrap();
    let found = latest_valid_checkpoint(dir, &Device::Cpu).unwrap();
    let valid = found.valid.as_ref().unwrap();
    assert_eq!((valid.iteration, valid.checkpoint.iteration), (20, 20));
    assert_eq!(valid.path, checkpoint_path(dir, 20));
    let skipped: Vec<u64> = found.skipped.iter().map(|s| s.iteration).collect();
    assert_eq!(skipped, [40, 30]);
    let warnings = found.warnings();
    assert_eq!(warnings.len(), 2);
    for (w, it) in warnings.iter().zip([40, 30]) {
        assert!(
            w.contains(&format!("ckpt_{it}.safetensors"))
                && w.contains("not a complete safetensors file")
                && w.contains("ckpt_20.safetensors (iteration 20)"),
            "{w}"
        );
    }
    // Nothing loads: no valid checkpoint, every file named.
    for it in [10, 20] {
        fs::write(checkpoint_path(dir, it), b"").unwrap();
    }
    let none = latest_valid_checkpoint(dir, &Device::Cpu).unwrap();
    assert!(none.valid.is_none());
    assert_eq!(none.skipped.len(), 4);
    let summary = none.skipped_summary();
    assert!(
        summary.contains("ckpt_10.safetensors") && summary.contains("ckpt_40.safetensors"),
        "{summary}"
    );
}

/// A run resumed from ckpt_20 past a damaged ckpt_30 keeps what it writes: retention does not
/// count the damaged file above it (which would delete the only loadable checkpoints).
#[test]
fn retention_never_deletes_the_checkpoint_just_written() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    save(dir, 20);
    fs::write(checkpoint_path(dir, 30), b"damaged").unwrap();
    let vars = vec![(
        "w".to_owned(),
        Var::from_slice(&[1f32], 1, &Device::Cpu).unwrap(),
    )];
    Checkpoint::from_model(25, &vars)
        .unwrap()
        .save_in_dir(dir, Some(1))
        .unwrap();
    assert_eq!(iterations(dir), [25, 30]);
    let found = latest_valid_checkpoint(dir, &Device::Cpu).unwrap();
    assert_eq!(found.found().map(|(it, _)| it), Some(25));
}

#[test]
fn temp_file_names_of_atomic_writes_are_recognized() {
    assert_eq!(temp_file_pid(".ckpt_50.safetensors.tmp-1234-0"), Some(1234));
    assert_eq!(temp_file_pid(".config.toml.tmp-7-12"), Some(7));
    for other in [
        "ckpt_50.safetensors.tmp-1234-0",
        ".tmp-1234-0",
        ".x.tmp-12a-0",
        ".x.tmp-12-",
        ".x.tmp--0",
        ".notes.tmp",
        ".x.tmp-99999999999-0",
        "ckpt_50.safetensors",
    ] {
        assert_eq!(temp_file_pid(other), None, "{other}");
    }
}

#[cfg(target_os = "linux")]
#[test]
fn only_temp_files_of_processes_that_are_gone_are_removed() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut child = Command::new("true").stdout(Stdio::null()).spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let own = std::process::id();
    let orphan = dir.join(format!(".ckpt_5.safetensors.tmp-{dead}-0"));
    let kept = [
        dir.join(format!(".ckpt_5.safetensors.tmp-{own}-0")),
        dir.join(".ckpt_5.safetensors.tmp-1-0"), // pid 1 is always running
        dir.join(format!("notes.tmp-{dead}-0")),
        dir.join("ckpt_5.safetensors"),
    ];
    for f in kept.iter().chain([&orphan]) {
        fs::write(f, b"x").unwrap();
    }
    fs::create_dir(dir.join(format!(".sub.tmp-{dead}-1"))).unwrap();
    assert_eq!(
        remove_orphaned_temp_files(dir).unwrap(),
        std::slice::from_ref(&orphan)
    );
    assert!(!orphan.exists());
    for f in &kept {
        assert!(f.exists(), "{}", f.display());
    }
    assert!(dir.join(format!(".sub.tmp-{dead}-1")).is_dir());
    assert!(
        remove_orphaned_temp_files(dir.join("missing"))
            .unwrap()
            .is_empty()
    );
}

#[test]
fn a_run_folder_is_marked_and_told_apart_from_other_folders() {
    let tmp = tempfile::tempdir().unwrap();
    let run = RunFolder::new(tmp.path().join("run"));
    assert!(run.state().unwrap().is_new());
    run.claim().unwrap();
    assert_eq!(made_by_iron(run.root()), Some(Made::Run));
    let state = run.state().unwrap();
    assert!(state.is_new() && state.is_marked_run() && !state.has_config);
    run.write_config(&RunConfig::named("cpu").unwrap()).unwrap();
    let state = run.state().unwrap();
    assert!(!state.is_new() && state.is_marked_run() && state.has_config);

    // A user's folder: occupied, not marked; claim leaves it alone.
    let photos = RunFolder::new(tmp.path().join("photos"));
    fs::create_dir_all(photos.root()).unwrap();
    fs::write(photos.root().join("a.jpg"), b"x").unwrap();
    let state = photos.state().unwrap();
    assert!(state.occupied && state.marker.is_none() && !state.is_new());
    photos.claim().unwrap();
    assert!(made_by_iron(photos.root()).is_none());
    // An empty folder of the user's becomes a run; a file is refused.
    let empty = RunFolder::new(tmp.path().join("empty"));
    fs::create_dir_all(empty.root()).unwrap();
    empty.claim().unwrap();
    assert_eq!(made_by_iron(empty.root()), Some(Made::Run));
    fs::write(tmp.path().join("file"), b"x").unwrap();
    assert!(RunFolder::new(tmp.path().join("file")).state().is_err());
}

/// Each bounded key: its bound is accepted (where nothing else limits it), one more is refused
/// with an error naming the key and the bound, when the config is resolved.
#[test]
fn every_training_size_has_an_upper_bound_named_in_its_error() {
    let keys: &[(&str, u64)] = &[
        ("stage1.train.iterations", bounds::MAX_ITERATIONS),
        ("stage1.train.rays_per_batch", bounds::MAX_RAYS_PER_BATCH),
        ("stage1.renderer.n_samples", bounds::MAX_SAMPLES),
        ("stage1.renderer.n_importance", bounds::MAX_SAMPLES),
        ("stage1.renderer.n_outside", bounds::MAX_SAMPLES),
        ("stage1.sdf.width", bounds::MAX_WIDTH),
        ("stage1.sdf.feature_size", bounds::MAX_WIDTH),
        ("stage1.sdf.hidden_layers", bounds::MAX_HIDDEN_LAYERS),
        ("stage1.sdf.n_freqs", bounds::MAX_FREQS),
        ("stage1.radiance.width", bounds::MAX_WIDTH),
        ("stage1.radiance.pos_freqs", bounds::MAX_FREQS),
        ("stage1.radiance.dir_freqs", bounds::MAX_FREQS),
        ("stage1.background.width", bounds::MAX_WIDTH),
        ("stage1.background.view_width", bounds::MAX_WIDTH),
        ("stage1.background.hidden_layers", bounds::MAX_HIDDEN_LAYERS),
        ("stage1.output.mesh_resolution", bounds::MAX_MESH_RESOLUTION),
        (
            "stage1.output.val_mesh_resolution",
            bounds::MAX_MESH_RESOLUTION,
        ),
        ("stage1.output.chunk_rays", bounds::MAX_CHUNK_RAYS),
        ("stage1.output.chunk_points", bounds::MAX_CHUNK_POINTS),
        ("stage1.output.val_downscale", bounds::MAX_VAL_DOWNSCALE),
        ("stage2.train.iterations", bounds::MAX_ITERATIONS),
        ("stage2.train.patch_size", bounds::MAX_PATCH_SIZE),
        ("stage2.train.eikonal_points", bounds::MAX_EIKONAL_POINTS),
        ("stage2.intersect.max_steps", bounds::MAX_STEPS),
        ("stage2.intersect.dense_samples", bounds::MAX_SAMPLES),
        (
            "stage2.intersect.max_points_per_eval",
            bounds::MAX_POINTS_PER_EVAL,
        ),
        ("stage2.edges.max_steps", bounds::MAX_STEPS),
        (
            "stage2.edges.max_points_per_eval",
            bounds::MAX_POINTS_PER_EVAL,
        ),
        ("stage2.specular.head.width", bounds::MAX_WIDTH),
        (
            "stage2.specular.head.hidden_layers",
            bounds::MAX_HIDDEN_LAYERS,
        ),
        ("stage2.specular.head.pos_freqs", bounds::MAX_FREQS),
        ("stage2.roughness.width", bounds::MAX_WIDTH),
        ("stage2.output.mesh_resolution", bounds::MAX_MESH_RESOLUTION),
        ("stage2.output.chunk_rays", bounds::MAX_CHUNK_RAYS),
        ("stage2.output.chunk_points", bounds::MAX_CHUNK_POINTS),
        ("stage2.output.val_downscale", bounds::MAX_VAL_DOWNSCALE),
    ];
    let resolve = |set: &str| RunConfig::resolve(RunConfig::builtin("cpu").unwrap(), &[set]);
    for &(key, max) in keys {
        let local = key.split_once('.').unwrap().1;
        let err = format!("{:#}", resolve(&format!("{key}={}", max + 1)).unwrap_err());
        assert!(
            err.contains(&format!(
                "{local} = {} is above its upper bound {max}",
                max + 1
            )),
            "{key}: {err}"
        );
        // (32 SDF frequencies need a width above the encoding for the IDR skip: another rule.)
        if key != "stage1.sdf.n_freqs" {
            resolve(&format!("{key}={max}")).unwrap_or_else(|e| panic!("{key}={max}: {e:#}"));
        }
    }
    // The probe's case: a batch of 1e8 rays is an error, not an allocation failure.
    let err = format!(
        "{:#}",
        resolve("stage1.train.rays_per_batch=100000000").unwrap_err()
    );
    assert!(err.contains("stage1: train.rays_per_batch"), "{err}");
}
