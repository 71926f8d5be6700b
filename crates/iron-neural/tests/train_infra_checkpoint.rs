//! Checkpoints: bit-exact round trips, atomic writes, latest/retention, validation errors.

use std::fs;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use iron_neural::checkpoint::{
    Checkpoint, checkpoint_path, latest_checkpoint, list_checkpoints, parse_checkpoint_name,
    prune_checkpoints, write_atomic,
};
use iron_neural::optim::{Adam, AdamConfig, ParamGroup};
use iron_neural::pixel_sampler::{PixelSampler, PixelSamplerState};

fn bits64(t: &Tensor) -> Vec<u64> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

fn bits32(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

/// Awkward values: subnormals, signed zeros, extremes, NaN payload-free NaN, infinities.
fn model() -> Vec<(String, Var)> {
    let dev = Device::Cpu;
    let f32s = [
        0.1f32,
        -0.0,
        f32::MIN_POSITIVE / 8.0,
        f32::MAX,
        f32::NAN,
        f32::NEG_INFINITY,
        1e-30,
        3.0,
    ];
    let f64s: Vec<f64> = (0..30)
        .map(|i| (i as f64 * 0.731).sin() * 10f64.powi(i % 7 - 3))
        .collect();
    vec![
        (
            "sdf.lin0.v".into(),
            Var::from_slice(&f32s, (2, 4), &dev).unwrap(),
        ),
        (
            "sdf.lin0.g".into(),
            Var::from_slice(&f64s, (2, 3, 5), &dev).unwrap(),
        ),
        ("light".into(), Var::from_slice(&[8.0f64], 1, &dev).unwrap()),
    ]
}

#[test]
fn round_trip_is_bit_exact_with_optimizer_and_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let vars = model();
    let mut adam = Adam::new(
        vec![
            ParamGroup::new("sdf", 1e-5, vars[..2].to_vec()),
            ParamGroup::new("light", 1e-2, vars[2..].to_vec()),
        ],
        AdamConfig::default(),
    )
    .unwrap();
    // Two steps on the f64 parameters only (the f32 one holds NaN/inf on purpose).
    for k in 0..2 {
        let mut g = GradStore::default();
        for (_, v) in &vars[1..] {
            g.insert(
                v.as_tensor(),
                v.as_tensor().affine(0.5 + k as f64, 0.1).unwrap(),
            );
        }
        adam.step(&g, 1.0).unwrap();
    }
    let mut sampler = PixelSampler::new(vec![(8, 8); 5], 16, 42).unwrap();
    for _ in 0..7 {
        sampler.next_pixels();
    }
    let mut ck = Checkpoint::from_model(1234, &vars)
        .unwrap()
        .with_optimizer(&adam)
        .unwrap();
    ck.set_meta_json("sampler", &sampler.state()).unwrap();
    ck.set_meta("config", "[train]\nlr = 5e-4\n").unwrap();
    assert!(ck.set_meta("iron.iteration", "5").is_err());
    let path = ck.save_in_dir(dir.path(), None).unwrap();
    assert_eq!(path, checkpoint_path(dir.path(), 1234));
    assert_eq!(path.file_name().unwrap(), "ckpt_1234.safetensors");

    // Only the checkpoint itself is in the folder (no temporary file left).
    let names: Vec<_> = fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["ckpt_1234.safetensors"]);

    let back = Checkpoint::load(&path, &Device::Cpu).unwrap();
    assert_eq!(back.iteration, 1234);
    assert_eq!(back.meta("config"), Some("[train]\nlr = 5e-4\n"));
    let st: PixelSamplerState = back.meta_json("sampler").unwrap();
    assert_eq!(st, sampler.state());
    assert!(format!("{:#}", back.meta_json::<u32>("nope").unwrap_err()).contains("`nope`"));
    assert_eq!(back.model.len(), 3);
    assert_eq!(back.optimizer.len(), 6);
    assert_eq!(
        bits32(&back.model["sdf.lin0.v"]),
        bits32(vars[0].1.as_tensor())
    );
    assert_eq!(
        bits64(&back.model["sdf.lin0.g"]),
        bits64(vars[1].1.as_tensor())
    );
    assert_eq!(back.model["sdf.lin0.g"].dims(), &[2, 3, 5]);
    for (name, t) in adam.export_state().unwrap() {
        let b = &back.optimizer[&name];
        assert_eq!(b.dtype(), t.dtype(), "{name}");
        assert_eq!(b.dims(), t.dims(), "{name}");
        if t.dtype() == DType::F64 {
            assert_eq!(bits64(b), bits64(&t), "{name}");
        }
    }

    // Restore into fresh variables and a fresh optimizer: then both continue identically.
    let fresh = model();
    for (_, v) in &fresh[1..] {
        v.set(&v.as_tensor().zeros_like().unwrap()).unwrap();
    }
    back.restore_model(&fresh).unwrap();
    for ((_, a), (_, b)) in vars.iter().zip(&fresh) {
        assert_eq!(a.dtype(), b.dtype());
    }
    assert_eq!(
        bits64(fresh[1].1.as_tensor()),
        bits64(vars[1].1.as_tensor())
    );
    let mut adam2 = Adam::new(
        vec![
            ParamGroup::new("sdf", 1e-5, fresh[..2].to_vec()),
            ParamGroup::new("light", 1e-2, fresh[2..].to_vec()),
        ],
        AdamConfig::default(),
    )
    .unwrap();
    back.restore_optimizer(&mut adam2).unwrap();
    for (set, opt) in [(&vars, &mut adam), (&fresh, &mut adam2)] {
        let mut g = GradStore::default();
        for (_, v) in &set[1..] {
            g.insert(v.as_tensor(), v.as_tensor().affine(-0.3, 0.2).unwrap());
        }
        opt.step(&g, 1.0).unwrap();
    }
    assert_eq!(
        bits64(fresh[1].1.as_tensor()),
        bits64(vars[1].1.as_tensor())
    );
    assert_eq!(
        bits64(fresh[2].1.as_tensor()),
        bits64(vars[2].1.as_tensor())
    );
}

#[test]
fn checkpoint_copies_values_at_creation() {
    let vars = model();
    let ck = Checkpoint::from_model(1, &vars).unwrap();
    let before = bits64(&ck.model["light"]);
    vars[2]
        .1
        .set(&Tensor::new(&[99.0f64], &Device::Cpu).unwrap())
        .unwrap();
    assert_eq!(bits64(&ck.model["light"]), before);
}

#[test]
fn truncated_and_foreign_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = Checkpoint::from_model(10, &model())
        .unwrap()
        .save_in_dir(dir.path(), None)
        .unwrap();
    let bytes = fs::read(&path).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 20, 4, 0] {
        fs::write(&path, &bytes[..cut]).unwrap();
        let e = format!("{:#}", Checkpoint::load(&path, &Device::Cpu).unwrap_err());
        assert!(e.contains("ckpt_10.safetensors"), "{e}");
        assert!(e.contains("truncated"), "{e}");
    }
    // A plain safetensors file (no iron metadata).
    let plain = dir.path().join("plain.safetensors");
    candle_core::safetensors::save(
        &[(
            "w".to_owned(),
            Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
        )]
        .into_iter()
        .collect(),
        &plain,
    )
    .unwrap();
    let e = format!("{:#}", Checkpoint::load(&plain, &Device::Cpu).unwrap_err());
    assert!(
        e.contains("plain.safetensors") && e.contains("not an iron checkpoint"),
        "{e}"
    );
    let e = format!(
        "{:#}",
        Checkpoint::load(dir.path().join("none.safetensors"), &Device::Cpu).unwrap_err()
    );
    assert!(e.contains("none.safetensors"), "{e}");
}

#[test]
fn restore_validates_names_shapes_and_dtypes() {
    let dir = tempfile::tempdir().unwrap();
    let path = Checkpoint::from_model(3, &model())
        .unwrap()
        .save_in_dir(dir.path(), None)
        .unwrap();
    let ck = Checkpoint::load(&path, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let err = |r: anyhow::Result<()>| format!("{:#}", r.unwrap_err());

    // Wrong shape: named file, tensor and both shapes; nothing written.
    let mut wrong = model();
    wrong[1].1 = Var::zeros((3, 2, 5), DType::F64, &dev).unwrap();
    let e = err(ck.restore_model(&wrong));
    assert!(
        e.contains("ckpt_3.safetensors") && e.contains("model/sdf.lin0.g"),
        "{e}"
    );
    assert!(e.contains("[2, 3, 5]") && e.contains("[3, 2, 5]"), "{e}");
    assert!(wrong[0].1.as_tensor().to_vec2::<f32>().unwrap()[0][0] == 0.1);

    // Wrong dtype.
    let mut wrong = model();
    wrong[2].1 = Var::zeros(1, DType::F32, &dev).unwrap();
    let e = err(ck.restore_model(&wrong));
    assert!(
        e.contains("model/light") && e.contains("F64") && e.contains("F32"),
        "{e}"
    );

    // Missing and extra names.
    let mut more = model();
    more.push(("bg.lin0.v".into(), Var::zeros(2, DType::F32, &dev).unwrap()));
    let e = err(ck.restore_model(&more));
    assert!(e.contains("model/bg.lin0.v"), "{e}");
    let fewer = model()[..2].to_vec();
    let e = err(ck.restore_model(&fewer));
    assert!(e.contains("not in the model") && e.contains("light"), "{e}");
    assert_eq!(ck.restore_model_partial(&fewer).unwrap(), ["light"]);
}

#[test]
fn latest_and_retention() {
    let dir = tempfile::tempdir().unwrap();
    assert!(latest_checkpoint(dir.path()).unwrap().is_none());
    assert!(
        latest_checkpoint(dir.path().join("missing"))
            .unwrap()
            .is_none()
    );
    let vars = model();
    for it in [5u64, 1000, 20, 999] {
        Checkpoint::from_model(it, &vars)
            .unwrap()
            .save_in_dir(dir.path(), None)
            .unwrap();
    }
    fs::write(dir.path().join("ckpt_x.safetensors"), b"").unwrap();
    fs::write(dir.path().join("ckpt_7.safetensors.tmp"), b"").unwrap();
    fs::write(dir.path().join("notes.txt"), b"").unwrap();
    let (it, path) = latest_checkpoint(dir.path()).unwrap().unwrap();
    assert_eq!(it, 1000);
    assert_eq!(path, checkpoint_path(dir.path(), 1000));
    let its: Vec<u64> = list_checkpoints(dir.path())
        .unwrap()
        .into_iter()
        .map(|(i, _)| i)
        .collect();
    assert_eq!(its, [5, 20, 999, 1000]);

    // Keep the last 2 when saving a new one.
    Checkpoint::from_model(1500, &vars)
        .unwrap()
        .save_in_dir(dir.path(), Some(2))
        .unwrap();
    let its: Vec<u64> = list_checkpoints(dir.path())
        .unwrap()
        .into_iter()
        .map(|(i, _)| i)
        .collect();
    assert_eq!(its, [1000, 1500]);
    assert_eq!(
        prune_checkpoints(dir.path(), 1).unwrap(),
        [checkpoint_path(dir.path(), 1000)]
    );
    assert!(dir.path().join("notes.txt").exists());

    assert_eq!(parse_checkpoint_name("ckpt_0.safetensors"), Some(0));
    assert_eq!(parse_checkpoint_name("ckpt_.safetensors"), None);
    assert_eq!(parse_checkpoint_name("ckpt_+3.safetensors"), None);
    assert_eq!(parse_checkpoint_name("ckpt_3.safetensors.tmp"), None);
}

#[test]
fn atomic_write_replaces_and_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.bin");
    write_atomic(&p, b"one").unwrap();
    write_atomic(&p, b"two").unwrap();
    assert_eq!(fs::read(&p).unwrap(), b"two");
    let names: Vec<_> = fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["f.bin"]);
    // Failure (destination is a non-empty directory): error, no temporary file left.
    let d = dir.path().join("sub");
    fs::create_dir(&d).unwrap();
    fs::write(d.join("x"), b"").unwrap();
    let e = format!("{:#}", write_atomic(&d, b"x").unwrap_err());
    assert!(e.contains("sub"), "{e}");
    let mut names: Vec<_> = fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert_eq!(names, ["f.bin", "sub"]);
}
