//! The one configuration of a run, `RUN/config.toml`: `{ seed, stage1, stage2 }`, every key of
//! both stages, written once when the run starts and read back by every later command.
//!
//! The paper's numbers live in one place, the embedded `paper` preset
//! (`crates/iron-neural/presets/paper.toml`, which spells out every key). Every other preset is an
//! overlay on it that names only the keys it changes (`cpu.toml`), and so is a `--preset FILE.toml`
//! (a run's own `config.toml` is a complete overlay). `--set KEY=VALUE` then overrides single
//! keys, written `seed`, `stage1.…` or `stage2.…`.
//!
//! # Configs of earlier versions
//! iron used to write the stage-1 keys at the top level of `RUN/config.toml` and the stage-2 keys
//! in `RUN/stage2/config.toml`, each with its own `seed`, and to store the width of the SDF
//! feature in the colour and material heads' tables too. [`legacy_document`] turns such a pair
//! (or a preset file of that shape, with the stage-2 keys in a `[stage2]` table) into a document
//! of this layout, so that old run folders, presets and checkpoints still load.

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};
use toml::{Table, Value};

use super::Preset;
use crate::schedule::LrSchedule;
use crate::stage1::Stage1Config;
use crate::stage2::Stage2Config;
use iron_core::dataset::NoFlash;

/// The `paper` preset: every key, with IRON's values (docs/method.md).
pub const PAPER_PRESET: &str = include_str!("../../presets/paper.toml");
/// The `cpu` preset: an overlay on `paper` sized for a 2-core machine (the file says what is
/// reduced and why).
pub const CPU_PRESET: &str = include_str!("../../presets/cpu.toml");
/// The `fast` preset: an overlay on `cpu` (hash-grid SDF, docs/architecture.md).
pub const FAST_PRESET: &str = include_str!("../../presets/fast.toml");
/// Names of the built-in presets, for help texts and errors.
pub const PRESET_NAMES: [&str; 3] = ["paper", "cpu", "fast"];

/// Stage-1 tables that mark a document of the older layout (stage-1 keys at the top level).
const LEGACY_STAGE1_TABLES: [&str; 4] = ["sdf", "radiance", "renderer", "background"];

/// The whole configuration of a run (`RUN/config.toml`). Every field is a key of the `paper`
/// preset; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Seed of everything random in both stages: initial weights, pixel batches and patches,
    /// sample jitter, eikonal points (each from its own named stream, [`crate::rng`]).
    pub seed: u64,
    /// What becomes of the dataset's no-flash photos (`image_noflash/`, docs/method.md §1):
    /// `"subtract"` them from the photos, in both stages and in `iron eval` (the default), or
    /// `"ignore"` them. A dataset without them is read as it is either way.
    #[serde(default)]
    pub noflash: NoFlash,
    /// Stage 1: NeuS volume rendering (docs/method.md §3).
    pub stage1: Stage1Config,
    /// Stage 2: edge-aware physically based surface rendering (docs/method.md §4).
    pub stage2: Stage2Config,
}

impl RunConfig {
    /// The `paper` preset as a document (every key).
    pub fn paper_document() -> Preset {
        Preset::parse("paper", PAPER_PRESET).expect("the embedded paper preset is valid TOML")
    }

    /// The `paper` preset, deserialized: IRON's configuration. (The embedded preset is checked
    /// by the tests, so this cannot fail.)
    pub fn paper() -> Self {
        Self::resolve(Self::paper_document(), &[] as &[&str])
            .expect("the embedded paper preset is a valid config")
    }

    /// The built-in preset `name` (`paper`, `cpu`, `fast`) as a complete document: `paper`
    /// with the preset's overlays laid on it in order (`fast` is an overlay on `cpu`).
    pub fn builtin(name: &str) -> Option<Preset> {
        let overlays: &[(&str, &str)] = match name {
            "paper" => return Some(Self::paper_document()),
            "cpu" => &[("cpu", CPU_PRESET)],
            "fast" => &[("cpu", CPU_PRESET), ("fast", FAST_PRESET)],
            _ => return None,
        };
        let mut doc = Self::paper_document();
        for (layer, text) in overlays {
            let top = Preset::parse(layer, text).expect("the embedded presets are valid TOML");
            doc.overlay(&top)
                .expect("the embedded presets name keys of paper");
        }
        doc.name = name.to_owned();
        Some(doc)
    }

    /// A built-in preset deserialized and validated, e.g. `RunConfig::named("cpu")`.
    pub fn named(name: &str) -> Result<Self> {
        let doc = Self::builtin(name).with_context(|| {
            format!(
                "no built-in preset `{name}` (built-in: {})",
                PRESET_NAMES.join(", ")
            )
        })?;
        Self::resolve(doc, &[] as &[&str])
    }

    /// `--preset` resolution: a built-in name, or a TOML file laid over `paper` (keys of this
    /// layout, or of the older one, see the module docs).
    pub fn preset(name_or_file: &str) -> Result<Preset> {
        if let Some(doc) = Self::builtin(name_or_file) {
            return Ok(doc);
        }
        let path = Path::new(name_or_file);
        ensure!(
            path.is_file(),
            "--preset `{name_or_file}` is neither a built-in preset ({}) nor an existing TOML file",
            PRESET_NAMES.join(", ")
        );
        let file = Preset::from_file(path)?;
        let top = match legacy_document(&file, None)? {
            Some(migrated) => migrated,
            None => file,
        };
        let mut doc = Self::paper_document();
        doc.overlay(&top)?;
        Ok(doc)
    }

    /// A complete document + `--set` overrides → a validated config. Errors name the document
    /// and the key.
    pub fn resolve<S: AsRef<str>>(mut doc: Preset, overrides: &[S]) -> Result<Self> {
        doc.apply_overrides(overrides)?;
        let cfg: Self = doc.deserialize()?;
        cfg.validate()
            .with_context(|| format!("config `{}`", doc.name))?;
        Ok(cfg)
    }

    /// Checks the settings of both stages; errors name the key to fix.
    pub fn validate(&self) -> Result<()> {
        self.stage1.validate().context("stage1")?;
        self.stage2.validate().context("stage2")?;
        self.stage1.sdf.check_curvature_weight(
            "stage2.train.curvature_weight",
            self.stage2.train.curvature_weight,
        )
    }

    /// A sentence for stage `stage` (1 or 2) when its settings are valid but likely not meant:
    /// a decaying learning-rate schedule whose `end` is not the stage's iteration count, so
    /// that the rates reach `alpha` early and train on there, or never reach it (`--set
    /// stage2.train.iterations=N` alone leaves `cpu`'s decay at iteration 3000).
    pub fn schedule_warning(&self, stage: u32) -> Option<String> {
        let (iterations, schedule) = match stage {
            1 => (self.stage1.train.iterations, &self.stage1.train.schedule),
            _ => (self.stage2.train.iterations, &self.stage2.train.schedule),
        };
        match *schedule {
            LrSchedule::WarmupCosine { end, alpha, .. } if alpha < 1.0 && end != iterations => {
                Some(format!(
                    "stage {stage} trains {iterations} iterations, but its learning rates \
                     decay to {alpha}x at iteration {end} (stage{stage}.train.schedule.end); \
                     set --set stage{stage}.train.schedule.end={iterations} (and its hold) \
                     for a decay over the whole run"
                ))
            }
            _ => None,
        }
    }

    /// The config as TOML text (what `RUN/config.toml` holds).
    pub fn to_toml(&self) -> Result<String> {
        super::config_to_string(self)
    }

    /// Parses a complete config written by [`Self::to_toml`] (a checkpoint's metadata, a run's
    /// `config.toml`), of this layout or of the older one (module docs); `name` names it in
    /// errors.
    pub fn from_toml(name: &str, text: &str) -> Result<Self> {
        let doc = Preset::parse(name, text)?;
        let doc = match legacy_document(&doc, None)? {
            Some(migrated) => {
                let mut full = Self::paper_document();
                full.overlay(&migrated)?;
                full.name = name.to_owned();
                full
            }
            None => doc,
        };
        Self::resolve(doc, &[] as &[&str])
    }
}

/// Whether `doc` has the older layout: stage-1 tables at the top level, no `stage1` table.
pub fn is_legacy(doc: &Preset) -> bool {
    doc.table.get("stage1").is_none()
        && LEGACY_STAGE1_TABLES
            .iter()
            .any(|k| doc.table.get(*k).is_some())
}

/// A document of the older layout (module docs) as a document of this one: `stage1` from the
/// top-level keys, `stage2` from `stage2` (the separate `RUN/stage2/config.toml` of an old run,
/// or else the document's own `[stage2]` table, when either is there), the seed from the top,
/// and the heads' copies of the SDF feature width dropped (they had to equal it). `None` when
/// `stage1_doc` has this layout already. Fails when the two seeds differ: the stages of such a
/// run drew from different streams, which one seed cannot reproduce.
pub fn legacy_document(stage1_doc: &Preset, stage2: Option<&Preset>) -> Result<Option<Preset>> {
    if !is_legacy(stage1_doc) {
        return Ok(None);
    }
    let mut s1 = stage1_doc.table.clone();
    let seed = s1.remove("seed");
    let own_stage2 = s1.remove("stage2");
    let mut s2 = match (stage2, own_stage2) {
        (Some(p), _) => Some(p.table.clone()),
        (None, Some(Value::Table(t))) => Some(t),
        (None, Some(_)) => bail!("{}: `stage2` must be a table", stage1_doc.name),
        (None, None) => None,
    };
    drop_key(&mut s1, &["radiance", "feature_size"]);
    let mut out = Table::new();
    if let Some(seed) = seed.clone() {
        out.insert("seed".into(), seed);
    }
    if let Some(t) = s2.as_mut() {
        if let (Some(a), Some(b)) = (&seed, t.get("seed"))
            && a != b
        {
            bail!(
                "{}: the stages of this run have different seeds ({a} and {b}); this version of \
                 iron keeps one seed for both stages: start the run over with --force",
                stage1_doc.name
            );
        }
        t.remove("seed");
        drop_key(t, &["specular", "head", "feature_size"]);
        drop_key(t, &["roughness", "feature_size"]);
        out.insert("stage2".into(), Value::Table(t.clone()));
    }
    out.insert("stage1".into(), Value::Table(s1));
    Ok(Some(Preset {
        name: format!("{} (older layout)", stage1_doc.name),
        table: out,
    }))
}

/// Removes the leaf at `path` below `t`, if present.
fn drop_key(t: &mut Table, path: &[&str]) {
    match path {
        [] => {}
        [leaf] => {
            t.remove(*leaf);
        }
        [head, rest @ ..] => {
            if let Some(Value::Table(sub)) = t.get_mut(*head) {
                drop_key(sub, rest);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A decaying schedule that does not end with its stage is pointed out, naming the key;
    /// the presets' own are not.
    #[test]
    fn a_schedule_that_ends_elsewhere_is_a_warning() {
        let none = |c: &RunConfig| [1, 2].iter().all(|&s| c.schedule_warning(s).is_none());
        for name in PRESET_NAMES {
            assert!(none(&RunConfig::named(name).unwrap()), "{name}");
        }
        let cpu = || RunConfig::builtin("cpu").unwrap();
        let longer = RunConfig::resolve(cpu(), &["stage2.train.iterations=6000"]).unwrap();
        assert_eq!(longer.schedule_warning(1), None);
        let w = longer.schedule_warning(2).unwrap();
        assert!(w.contains("stage2.train.schedule.end=6000"), "{w}");
        let fixed = RunConfig::resolve(
            cpu(),
            &[
                "stage2.train.iterations=6000",
                "stage2.train.schedule.end=6000",
            ],
        )
        .unwrap();
        assert!(none(&fixed));
        // A constant schedule (alpha = 1) ends nowhere.
        let paper =
            RunConfig::resolve(RunConfig::paper_document(), &["stage2.train.iterations=10"])
                .unwrap();
        assert!(none(&paper));
        let short = RunConfig::resolve(cpu(), &["stage1.train.iterations=100"]).unwrap();
        assert!(
            short
                .schedule_warning(1)
                .unwrap()
                .contains("stage1.train.schedule.end")
        );
    }

    #[test]
    fn every_preset_is_valid_and_round_trips() {
        for name in PRESET_NAMES {
            let c = RunConfig::named(name).unwrap();
            let back = RunConfig::from_toml("rt", &c.to_toml().unwrap()).unwrap();
            assert_eq!(back, c, "{name}");
        }
        assert_eq!(RunConfig::paper(), RunConfig::named("paper").unwrap());
    }

    /// Each overlay names only keys of paper, and changes each of them from the document it is
    /// laid on (an overlay that restated a value would hide where the numbers live).
    #[test]
    fn the_presets_are_overlays_of_changed_keys() {
        let cpu = RunConfig::builtin("cpu").unwrap();
        for (name, text, base, min_keys) in [
            ("cpu", CPU_PRESET, RunConfig::paper_document(), 20),
            ("fast", FAST_PRESET, cpu, 5),
        ] {
            let overlay = Preset::parse(name, text).unwrap();
            let keys = overlay.leaf_keys();
            assert!(keys.len() > min_keys, "{name}: {keys:?}");
            for k in keys {
                let was = base.get(&k).unwrap_or_else(|| panic!("paper has no `{k}`"));
                assert_ne!(Some(was), overlay.get(&k), "{name}: `{k}` restates a value");
            }
        }
    }

    #[test]
    fn an_overlay_with_an_unknown_key_names_it() {
        let mut doc = RunConfig::paper_document();
        let bad = Preset::parse("mine", "[stage1.train]\nlearning_rate = 1.0\n").unwrap();
        let err = format!("{:#}", doc.overlay(&bad).unwrap_err());
        assert!(err.contains("stage1.train.learning_rate"), "{err}");
    }

    #[test]
    fn a_stage_key_without_its_prefix_gets_a_hint() {
        let mut doc = RunConfig::paper_document();
        let err = format!("{:#}", doc.apply_override("train.lr=1e-3").unwrap_err());
        assert!(err.contains("did you mean `stage1.train.lr`"), "{err}");
    }

    /// A document of the older layout (stage-1 keys at the top, the stage-2 keys in their own
    /// file, a seed in each, the feature width repeated) loads as the same config.
    #[test]
    fn configs_of_the_older_layout_still_load() {
        let cfg = RunConfig::named("cpu").unwrap();
        let mut s1 = toml::Table::try_from(&cfg.stage1).unwrap();
        s1.insert("seed".into(), Value::Integer(0));
        let fw = Value::Integer(cfg.stage1.sdf.feature_size as i64);
        s1["radiance"]
            .as_table_mut()
            .unwrap()
            .insert("feature_size".into(), fw.clone());
        let mut s2 = toml::Table::try_from(&cfg.stage2).unwrap();
        s2.insert("seed".into(), Value::Integer(0));
        s2["roughness"]
            .as_table_mut()
            .unwrap()
            .insert("feature_size".into(), fw);
        let (d1, d2) = (
            Preset {
                name: "old".into(),
                table: s1.clone(),
            },
            Preset {
                name: "old2".into(),
                table: s2.clone(),
            },
        );
        let migrated = legacy_document(&d1, Some(&d2)).unwrap().unwrap();
        let mut full = RunConfig::paper_document();
        full.overlay(&migrated).unwrap();
        assert_eq!(RunConfig::resolve(full, &[] as &[&str]).unwrap(), cfg);
        // Seeds that differ cannot be kept.
        s2.insert("seed".into(), Value::Integer(3));
        let d2 = Preset {
            name: "old2".into(),
            table: s2,
        };
        let err = format!("{:#}", legacy_document(&d1, Some(&d2)).unwrap_err());
        assert!(err.contains("different seeds"), "{err}");
        // A document of this layout is left alone.
        assert!(
            legacy_document(&RunConfig::paper_document(), None)
                .unwrap()
                .is_none()
        );
    }

    /// `noflash`: subtract by default, `ignore` by `--set`, anything else refused naming the
    /// key; a run's config of a version without the key reads as subtracting.
    #[test]
    fn the_noflash_key_defaults_to_subtract_and_takes_ignore() {
        assert_eq!(RunConfig::paper().noflash, NoFlash::Subtract);
        let ignore = RunConfig::resolve(RunConfig::paper_document(), &["noflash=ignore"]).unwrap();
        assert_eq!(ignore.noflash, NoFlash::Ignore);
        let e = format!(
            "{:#}",
            RunConfig::resolve(RunConfig::paper_document(), &["noflash=always"]).unwrap_err()
        );
        assert!(e.contains("noflash") && e.contains("subtract"), "{e}");
        let text = ignore.to_toml().unwrap();
        assert_eq!(RunConfig::from_toml("run", &text).unwrap(), ignore);
        let old: String = text
            .lines()
            .filter(|l| !l.starts_with("noflash"))
            .map(|l| format!("{l}\n"))
            .collect();
        assert_eq!(
            RunConfig::from_toml("old run", &old).unwrap().noflash,
            NoFlash::Subtract
        );
    }
}
