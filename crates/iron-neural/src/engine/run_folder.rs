//! The run folder: its layout, its config, and what each run mode may do to it.
//!
//! ```text
//! RUN/config.toml                      the run's whole config (seed, stage1, stage2)
//! RUN/metrics.jsonl                    one line per logged step ("stage": 1 or 2)
//! RUN/stage<N>/ckpt_<iter>.safetensors weights, optimizer and sampler state, config
//! RUN/stage<N>/val/                    validation images (and stage 1's validation meshes)
//! RUN/stage<N>/mesh.ply                the stage's final mesh
//! RUN/mesh.ply                         the newest stage's final mesh
//! ```

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::checkpoint::{Checkpoint, latest_checkpoint, write_atomic};
use crate::config::run::legacy_document;
use crate::config::{Preset, RunConfig};

/// Checkpoint metadata key of the run's config (TOML text of [`RunConfig`]).
pub const META_RUN_CONFIG: &str = "run.config";
/// Checkpoint metadata keys of the configs of the older layout (stage 1's, stage 2's, and the
/// stage-1 config stage 2 was trained on), read only to load old checkpoints.
const LEGACY_META: [&str; 3] = ["stage1.config", "stage2.config", "stage2.stage1_config"];

/// How a stage treats what its folder already holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunMode {
    /// A new start: the stage must not have started in this folder.
    Fresh,
    /// Continue from the stage's newest checkpoint.
    Resume,
    /// Start the stage over: its folder, and those of the later stages (which start from it),
    /// are deleted, and their lines of `metrics.jsonl` dropped.
    Force,
}

/// A run folder (module docs).
#[derive(Clone, Debug)]
pub struct RunFolder {
    root: PathBuf,
}

impl RunFolder {
    /// The run folder at `root` (nothing is read or created).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `RUN/config.toml`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// `RUN/metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// `RUN/stage<N>`.
    pub fn stage_dir(&self, stage: u32) -> PathBuf {
        self.root.join(format!("stage{stage}"))
    }

    /// Whether the folder holds a run (its `config.toml`).
    pub fn exists(&self) -> bool {
        self.config_path().is_file()
    }

    /// The run's config document, `None` when the folder holds no run. A config of the older
    /// layout ([`crate::config::run`]) is migrated, with `RUN/stage2/config.toml` as its stage 2
    /// when there is one; the result then lacks `stage2` when stage 2 never started.
    pub fn read_document(&self) -> Result<Option<Preset>> {
        let path = self.config_path();
        if !path.is_file() {
            return Ok(None);
        }
        let doc = Preset::from_file(&path)?;
        let legacy_stage2 = self.stage_dir(2).join("config.toml");
        let stage2 = if legacy_stage2.is_file() {
            Some(Preset::from_file(&legacy_stage2)?)
        } else {
            None
        };
        Ok(Some(match legacy_document(&doc, stage2.as_ref())? {
            Some(migrated) => migrated,
            None => doc,
        }))
    }

    /// The run's config (complete), `None` when the folder holds no run.
    pub fn read_config(&self) -> Result<Option<RunConfig>> {
        let Some(doc) = self.read_document()? else {
            return Ok(None);
        };
        let mut full = RunConfig::paper_document();
        full.overlay(&doc)?;
        full.name = self.config_path().display().to_string();
        Ok(Some(RunConfig::resolve(full, &[] as &[&str])?))
    }

    /// Writes `config` to `RUN/config.toml` (atomically), creating the folder; removes the
    /// separate stage-2 config of the older layout, which it replaces.
    pub fn write_config(&self, config: &RunConfig) -> Result<()> {
        fs::create_dir_all(&self.root)
            .with_context(|| format!("creating {}", self.root.display()))?;
        write_atomic(self.config_path(), config.to_toml()?.as_bytes())?;
        let legacy = self.stage_dir(2).join("config.toml");
        if legacy.is_file() {
            fs::remove_file(&legacy).with_context(|| format!("removing {}", legacy.display()))?;
        }
        Ok(())
    }

    /// Whether stage `stage` has started in this folder (its folder exists).
    pub fn stage_started(&self, stage: u32) -> bool {
        self.stage_dir(stage).is_dir()
    }

    /// The newest checkpoint of stage `stage`, if any.
    pub fn latest_checkpoint(&self, stage: u32) -> Result<Option<(u64, PathBuf)>> {
        latest_checkpoint(self.stage_dir(stage))
    }

    /// Prepares stage `stage` for a run in `mode`: [`RunMode::Fresh`] fails when the stage has
    /// started (saying how to continue or start over); [`RunMode::Resume`] fails when it has no
    /// checkpoint; [`RunMode::Force`] deletes the folders of this stage and the later ones.
    pub fn prepare_stage(&self, stage: u32, mode: RunMode) -> Result<()> {
        match mode {
            RunMode::Fresh if self.stage_started(stage) => bail!(
                "{} already holds a stage-{stage} run: pass --resume to continue it, or --force \
                 to start stage {stage} over",
                self.root.display()
            ),
            RunMode::Resume if self.latest_checkpoint(stage)?.is_none() => bail!(
                "nothing to resume: no stage-{stage} checkpoint in {} (start it without \
                 --resume)",
                self.stage_dir(stage).display()
            ),
            RunMode::Force => {
                for s in stage..=2 {
                    let dir = self.stage_dir(s);
                    if dir.is_dir() {
                        fs::remove_dir_all(&dir)
                            .with_context(|| format!("removing {}", dir.display()))?;
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }

    /// The checkpoint stage 2 starts from: the final checkpoint of the finished stage 1. Fails
    /// with a message saying what to run when stage 1 has not finished (no checkpoint, fewer
    /// iterations than configured, or no `RUN/stage1/mesh.ply`).
    pub fn finished_stage1(&self) -> Result<PathBuf> {
        let s1 = self.stage_dir(1);
        let hint = format!(
            "stage 2 starts from a finished stage 1 in {}: run `iron train DATA --out {} --stage 1` \
             (or `--stage all`) first",
            s1.display(),
            self.root.display()
        );
        let Some((it, path)) = latest_checkpoint(&s1).unwrap_or(None) else {
            bail!("no stage-1 checkpoint in {}; {hint}", s1.display());
        };
        let cfg = checkpoint_config(&Checkpoint::load(&path, &candle_core::Device::Cpu)?)
            .with_context(|| format!("{}; {hint}", path.display()))?;
        let mesh = s1.join("mesh.ply").is_file();
        if it < cfg.stage1.train.iterations || !mesh {
            bail!(
                "stage 1 has not finished ({it} of {} iterations, mesh {}): continue it with \
                 `--stage 1 --resume`; {hint}",
                cfg.stage1.train.iterations,
                if mesh { "written" } else { "not written yet" }
            );
        }
        Ok(path)
    }
}

/// The run config a checkpoint was written with (its metadata; checkpoints of the older layout
/// carry the stage configs separately, see [`crate::config::run`]).
pub fn checkpoint_config(ck: &Checkpoint) -> Result<RunConfig> {
    let source = ck
        .source
        .as_ref()
        .map_or("checkpoint".to_owned(), |p| p.display().to_string());
    if let Some(text) = ck.meta(META_RUN_CONFIG) {
        return RunConfig::from_toml(&format!("{source} ({META_RUN_CONFIG})"), text);
    }
    let [s1, s2, s2_s1] = LEGACY_META.map(|k| ck.meta(k));
    let (stage1, stage2) = match (s1, s2, s2_s1) {
        (_, Some(s2), Some(s1)) => (s1, Some(s2)),
        (Some(s1), None, None) => (s1, None),
        _ => bail!("{source} holds no run config (`{META_RUN_CONFIG}` metadata)"),
    };
    let stage1 = Preset::parse(&format!("{source} (stage 1 config)"), stage1)?;
    let stage2 = match stage2 {
        Some(t) => Some(Preset::parse(&format!("{source} (stage 2 config)"), t)?),
        None => None,
    };
    let doc = legacy_document(&stage1, stage2.as_ref())?
        .with_context(|| format!("{source}: unrecognized stage-1 config"))?;
    let mut full = RunConfig::paper_document();
    full.overlay(&doc)?;
    full.name = source;
    RunConfig::resolve(full, &[] as &[&str])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run folder of the older layout (stage-1 keys at the top of `RUN/config.toml`, stage 2's
    /// in `RUN/stage2/config.toml`) and its checkpoints' separate configs load as the same run
    /// config; writing the config replaces the separate stage-2 file.
    #[test]
    fn run_folders_and_checkpoints_of_the_older_layout_load() {
        let cfg = RunConfig::named("cpu").unwrap();
        let mut s1 = toml::Table::try_from(&cfg.stage1).unwrap();
        s1.insert("seed".into(), toml::Value::Integer(0));
        let mut s2 = toml::Table::try_from(&cfg.stage2).unwrap();
        s2.insert("seed".into(), toml::Value::Integer(0));
        let (t1, t2) = (toml::to_string(&s1).unwrap(), toml::to_string(&s2).unwrap());
        let tmp = tempfile::tempdir().unwrap();
        let run = RunFolder::new(tmp.path());
        std::fs::write(run.config_path(), &t1).unwrap();
        // Stage 2 never started: the stage-1 part is there, stage 2 is not.
        let doc = run.read_document().unwrap().unwrap();
        assert!(doc.table.get("stage2").is_none());
        std::fs::create_dir_all(run.stage_dir(2)).unwrap();
        std::fs::write(run.stage_dir(2).join("config.toml"), &t2).unwrap();
        assert_eq!(run.read_config().unwrap().unwrap(), cfg);
        run.write_config(&cfg).unwrap();
        assert!(!run.stage_dir(2).join("config.toml").exists());
        assert_eq!(run.read_config().unwrap().unwrap(), cfg);
        // Checkpoints: this layout's one config, or the two of the older one.
        let mut ck = Checkpoint::new(3);
        ck.set_meta(META_RUN_CONFIG, cfg.to_toml().unwrap())
            .unwrap();
        assert_eq!(checkpoint_config(&ck).unwrap(), cfg);
        let mut old = Checkpoint::new(3);
        old.set_meta("stage2.config", t2).unwrap();
        old.set_meta("stage2.stage1_config", t1).unwrap();
        assert_eq!(checkpoint_config(&old).unwrap(), cfg);
        let err = format!("{:#}", checkpoint_config(&Checkpoint::new(1)).unwrap_err());
        assert!(err.contains(META_RUN_CONFIG), "{err}");
    }
}
