//! Presets, `--set` overrides, strict deserialization and the resolved-config round trip.

use iron_neural::config::{Preset, read_config, resolve, write_config};
use iron_neural::schedule::LrSchedule;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    name: String,
    seed: u64,
    train: Train,
    sdf: Net,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Train {
    iters: u64,
    lr: f64,
    batch: usize,
    checkpoint_every: u64,
    schedule: LrSchedule,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Net {
    width: usize,
    depth: usize,
    skips: Vec<usize>,
    weight_norm: bool,
    multires: u32,
}

const PRESET: &str = r#"
name = "tiny"
seed = 0

[train]
iters = 100000
lr = 5e-4
batch = 512
checkpoint_every = 5000

[train.schedule]
kind = "warmup_cosine"
warm_up = 5000
end = 100000
alpha = 0.05

[sdf]
width = 256
depth = 8
skips = [4]
weight_norm = true
multires = 6
"#;

fn preset() -> Preset {
    Preset::parse("tiny", PRESET).unwrap()
}

fn err<T: std::fmt::Debug>(r: anyhow::Result<T>) -> String {
    format!("{:#}", r.unwrap_err())
}

#[test]
fn base_preset_deserializes() {
    let c: Config = resolve(preset(), &[] as &[&str]).unwrap();
    assert_eq!(c.train.lr, 5e-4);
    assert_eq!(c.train.schedule, LrSchedule::neus(100_000));
    assert_eq!(c.sdf.skips, [4]);
    assert!(
        preset()
            .leaf_keys()
            .contains(&"train.schedule.warm_up".to_owned())
    );
}

#[test]
fn nested_overrides() {
    let c: Config = resolve(
        preset(),
        &[
            "train.lr=1e-3",
            "train.schedule.warm_up=100",
            "train.schedule.end = 2000",
            "sdf.skips=[2, 5]",
            "sdf.weight_norm=false",
            "name=cpu",
            "seed=42",
            "train.iters=2000",
            "train.iters=3000", // later wins
        ],
    )
    .unwrap();
    assert_eq!(c.train.lr, 1e-3);
    assert_eq!(c.train.iters, 3000);
    assert_eq!(
        c.train.schedule,
        LrSchedule::WarmupCosine {
            warm_up: 100,
            hold: 0,
            end: 2000,
            alpha: 0.05
        }
    );
    assert_eq!(c.sdf.skips, [2, 5]);
    assert!(!c.sdf.weight_norm);
    assert_eq!(c.name, "cpu");
    assert_eq!(c.seed, 42);
    // Integers are accepted for floats; strings stay literal where the preset has a string.
    let c: Config = resolve(preset(), &["train.lr=1", "name=123", "name=\"quoted\""]).unwrap();
    assert_eq!(c.train.lr, 1.0);
    assert_eq!(c.name, "quoted");
    let c: Config = resolve(preset(), &["name=123"]).unwrap();
    assert_eq!(c.name, "123");
    // Replace a whole table to switch the schedule variant.
    let c: Config = resolve(preset(), &["train.schedule={ kind = \"constant\" }"]).unwrap();
    assert_eq!(c.train.schedule, LrSchedule::Constant);
}

#[test]
fn unknown_keys_fail_helpfully() {
    let e = err(resolve::<Config, _>(preset(), &["train.lrr=1e-3"]));
    assert!(e.contains("`train.lrr`"), "{e}");
    assert!(e.contains("`train` has no `lrr`"), "{e}");
    assert!(
        e.contains("valid keys there: batch, checkpoint_every, iters, lr, schedule"),
        "{e}"
    );
    let e = err(resolve::<Config, _>(preset(), &["trian.lr=1"]));
    assert!(
        e.contains("top level") && e.contains("name, sdf, seed, train"),
        "{e}"
    );
    let e = err(resolve::<Config, _>(preset(), &["train.lr.x=1"]));
    assert!(e.contains("`train.lr` is a float, not a table"), "{e}");
    let e = err(resolve::<Config, _>(preset(), &["train.lr"]));
    assert!(e.contains("key.path=value"), "{e}");
    // A typo inside a preset file is caught by deny_unknown_fields, with the full key.
    let typo = Preset::parse(
        "typo.toml",
        &PRESET.replace("batch = 512", "batch = 512\nbtach = 3"),
    )
    .unwrap();
    let e = err(typo.deserialize::<Config>());
    assert!(e.contains("typo.toml") && e.contains("train.btach"), "{e}");
}

#[test]
fn type_errors_name_the_key() {
    let e = err(resolve::<Config, _>(preset(), &["train.iters=fast"]));
    assert!(
        e.contains("`train.iters`") && e.contains("integer") && e.contains("string"),
        "{e}"
    );
    let e = err(resolve::<Config, _>(preset(), &["train.iters=1.5"]));
    assert!(e.contains("`train.iters`") && e.contains("float"), "{e}");
    let e = err(resolve::<Config, _>(preset(), &["sdf.weight_norm=1"]));
    assert!(
        e.contains("`sdf.weight_norm`") && e.contains("boolean"),
        "{e}"
    );
    let e = err(resolve::<Config, _>(preset(), &["sdf.skips=[1, 2"]));
    assert!(
        e.contains("`sdf.skips`") && e.contains("not a TOML value"),
        "{e}"
    );
    // Right TOML type but not valid for the field (negative for an unsigned): the
    // deserializer's error quotes the dotted key.
    let e = err(resolve::<Config, _>(preset(), &["train.batch=-3"]));
    assert!(e.contains("train.batch"), "{e}");
    // A table replaced by a wrong variant.
    let e = err(resolve::<Config, _>(
        preset(),
        &["train.schedule={ kind = \"step\" }"],
    ));
    assert!(e.contains("train.schedule"), "{e}");
}

#[test]
fn resolved_config_round_trips_through_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("config.toml");
    let c: Config = resolve(
        preset(),
        &[
            "train.lr=0.000123456789012345",
            "sdf.skips=[]",
            "seed=18446744073709",
        ],
    )
    .unwrap();
    write_config(&c, &path).unwrap();
    let back: Config = read_config(&path).unwrap();
    assert_eq!(back, c);
    // And it can serve as a base preset for further overrides (resume with changes).
    let again: Config = resolve(Preset::from_file(&path).unwrap(), &["train.iters=7"]).unwrap();
    assert_eq!(again.train.iters, 7);
    assert_eq!(again.sdf, c.sdf);
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["config.toml"]);
}
