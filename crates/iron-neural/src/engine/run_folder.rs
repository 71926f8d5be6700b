//! The run folder: its layout, its config, and what each run mode may do to it.
//!
//! ```text
//! RUN/config.toml                      the run's whole config (seed, stage1, stage2)
//! RUN/metrics.jsonl                    one line per logged step ("stage": 1 or 2)
//! RUN/stage<N>/ckpt_<iter>.safetensors weights, optimizer and sampler state, config
//! RUN/stage<N>/val/                    validation images (and stage 1's validation meshes)
//! RUN/stage<N>/mesh.ply                the stage's final mesh
//! RUN/stage<N>/cam_dict_corrected.json the training cameras the stage corrected (pose refinement)
//! RUN/mesh.ply                         the newest stage's final mesh
//! RUN/.iron-made                       the marker: iron made this folder as a run
//! ```
//!
//! # Whose folder it is
//! `iron train` creates a new run folder with the marker [`iron_core::paths::MARKER_FILE`]
//! ([`Made::Run`], [`RunFolder::claim`]) and never writes into a non-empty folder that is not a
//! run (a dataset, photos): [`RunFolder::state`] tells them apart. `--force` starts stages over
//! (deleting their folders, [`RunFolder::prepare_stage`]) only in a folder with the marker; run
//! folders of earlier versions have none: they resume as before, and `--force` on them asks the
//! user to delete the folder by hand or choose another `--out`.
//!
//! # Damaged checkpoints
//! The newest checkpoint of a stage is the newest one that loads
//! ([`crate::checkpoint::latest_valid_checkpoint`]); damaged newer files are reported and skipped
//! by resume, by stage 2's start ([`RunFolder::finished_stage1`]) and by everything that loads a
//! trained run.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use iron_core::paths::{MARKER_FILE, Made, made_by_iron, mark_folder};

use crate::checkpoint::{
    Checkpoint, CheckpointSearch, ValidCheckpoint, latest_valid_checkpoint, write_atomic,
};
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

/// What the folder of a [`RunFolder`] holds ([`RunFolder::state`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FolderState {
    /// The folder exists and holds something besides a run marker.
    pub occupied: bool,
    /// What its marker says iron made there (`None`: no marker).
    pub marker: Option<Made>,
    /// It holds a run (its `config.toml`).
    pub has_config: bool,
}

impl FolderState {
    /// A folder iron may start a new run in: missing, empty, or holding only a run marker.
    pub fn is_new(&self) -> bool {
        !self.occupied && matches!(self.marker, None | Some(Made::Run))
    }

    /// A run folder that iron marked as its own ([`Made::Run`]): `--force` may replace its
    /// stages.
    pub fn is_marked_run(&self) -> bool {
        self.marker == Some(Made::Run)
    }
}

/// Stage 1's final checkpoint, which stage 2 starts from ([`RunFolder::finished_stage1_checkpoint`]).
#[derive(Clone, Debug)]
pub struct FinishedStage1 {
    /// The checkpoint, loaded.
    pub checkpoint: ValidCheckpoint,
    /// The run config it was written with.
    pub config: RunConfig,
    /// Damaged newer checkpoints that were skipped, as warnings.
    pub warnings: Vec<String>,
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

    /// What the folder holds (module docs): whether it is occupied, its marker, its config.
    /// Fails when the path is a file or cannot be read.
    pub fn state(&self) -> Result<FolderState> {
        let root = &self.root;
        if !root.exists() {
            return Ok(FolderState {
                occupied: false,
                marker: None,
                has_config: false,
            });
        }
        if !root.is_dir() {
            bail!(
                "{} exists and is not a folder: choose a folder path for the run (--out)",
                root.display()
            );
        }
        let marker = made_by_iron(root);
        let mut occupied = false;
        for entry in fs::read_dir(root).with_context(|| format!("reading {}", root.display()))? {
            let entry = entry.with_context(|| format!("reading {}", root.display()))?;
            if entry.file_name() != MARKER_FILE || marker != Some(Made::Run) {
                occupied = true;
                break;
            }
        }
        Ok(FolderState {
            occupied,
            marker,
            has_config: self.exists(),
        })
    }

    /// Creates the folder of a new run with its marker ([`Made::Run`]); a folder that holds
    /// anything already (a run, marked or of an earlier version) is left as it is. Called when
    /// training starts, after [`crate::engine::train::plan`] has checked the folder.
    pub fn claim(&self) -> Result<()> {
        let state = self.state()?;
        if state.is_new() {
            fs::create_dir_all(&self.root)
                .with_context(|| format!("creating {}", self.root.display()))?;
            if state.marker.is_none() {
                mark_folder(&self.root, Made::Run)?;
            }
        }
        Ok(())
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

    /// The newest checkpoint of stage `stage` that loads, and the damaged newer ones
    /// ([`latest_valid_checkpoint`]).
    pub fn latest_checkpoint(&self, stage: u32) -> Result<CheckpointSearch> {
        latest_valid_checkpoint(self.stage_dir(stage), &candle_core::Device::Cpu)
    }

    /// Prepares stage `stage` for a run in `mode`: [`RunMode::Fresh`] fails when the stage has
    /// started (saying how to continue or start over); [`RunMode::Resume`] fails when it has no
    /// checkpoint that loads; [`RunMode::Force`] deletes the folders of this stage and the later
    /// ones.
    pub fn prepare_stage(&self, stage: u32, mode: RunMode) -> Result<()> {
        match mode {
            RunMode::Fresh if self.stage_started(stage) => bail!(
                "{} already holds a stage-{stage} run: pass --resume to continue it, or --force \
                 to start stage {stage} over",
                self.root.display()
            ),
            RunMode::Resume => {
                let search = self.latest_checkpoint(stage)?;
                if search.valid.is_none() {
                    bail!("{}", self.no_checkpoint_message(stage, &search));
                }
            }
            RunMode::Force => {
                for s in stage..=2 {
                    let dir = self.stage_dir(s);
                    if dir.is_dir() {
                        fs::remove_dir_all(&dir)
                            .with_context(|| format!("removing {}", dir.display()))?;
                    }
                }
            }
            RunMode::Fresh => {}
        }
        Ok(())
    }

    /// Why stage `stage` cannot be resumed from `search`, which found no checkpoint that
    /// loads: none was written, or every one is damaged (named, with what to do).
    pub fn no_checkpoint_message(&self, stage: u32, search: &CheckpointSearch) -> String {
        let dir = self.stage_dir(stage);
        if search.skipped.is_empty() {
            format!(
                "nothing to resume: no stage-{stage} checkpoint in {} (start it without --resume)",
                dir.display()
            )
        } else {
            format!(
                "cannot resume stage {stage}: no checkpoint in {} loads ({}); move the damaged \
                 files away, or start stage {stage} over with --force",
                dir.display(),
                search.skipped_summary()
            )
        }
    }

    /// The checkpoint stage 2 starts from: the final checkpoint of the finished stage 1 (the
    /// newest that loads), with its config. Fails with a message saying what to run when stage 1
    /// has not finished (no checkpoint that loads, fewer iterations than configured, or no
    /// `RUN/stage1/mesh.ply`).
    pub fn finished_stage1_checkpoint(&self) -> Result<FinishedStage1> {
        let s1 = self.stage_dir(1);
        let hint = format!(
            "stage 2 starts from a finished stage 1 in {}: run `iron train DATA --out {} --stage 1` \
             (or `--stage all`) first",
            s1.display(),
            self.root.display()
        );
        let search = self.latest_checkpoint(1).unwrap_or_default();
        let damaged = if search.skipped.is_empty() {
            String::new()
        } else {
            format!(" (skipped as damaged: {})", search.skipped_summary())
        };
        let warnings = search.warnings();
        let Some(checkpoint) = search.valid else {
            bail!(
                "no stage-1 checkpoint that loads in {}{damaged}; {hint}",
                s1.display()
            );
        };
        let it = checkpoint.iteration;
        let config = checkpoint_config(&checkpoint.checkpoint)
            .with_context(|| format!("{}; {hint}", checkpoint.path.display()))?;
        let mesh = s1.join("mesh.ply").is_file();
        if it < config.stage1.train.iterations || !mesh {
            bail!(
                "stage 1 has not finished ({it} of {} iterations, mesh {}){damaged}: continue it \
                 with `--stage 1 --resume`; {hint}",
                config.stage1.train.iterations,
                if mesh { "written" } else { "not written yet" }
            );
        }
        Ok(FinishedStage1 {
            checkpoint,
            config,
            warnings,
        })
    }

    /// The path of [`Self::finished_stage1_checkpoint`].
    pub fn finished_stage1(&self) -> Result<PathBuf> {
        Ok(self.finished_stage1_checkpoint()?.checkpoint.path)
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
