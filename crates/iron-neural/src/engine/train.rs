//! `iron train` as a library call: resolve the run's config from a preset (or the run's own
//! `config.toml`), the overrides and the flags; decide what each stage does with what the run
//! folder holds ([`plan`], before anything is loaded, so that a typo fails at once); then train
//! the stages through the engine ([`train`]).
//!
//! # What the run folder may be
//! [`plan`] refuses, before anything is written: a run folder that overlaps the dataset (is it,
//! lies inside it, or contains it); a non-empty folder that is not a run (no `config.toml`, no
//! run marker: a dataset, photos), with or without `--force`; and `--force` on a run folder
//! without iron's marker (made by an earlier version). See [`super::run_folder`].
//!
//! # Resuming
//! `RUN/config.toml` holds the whole resolved config of both stages from the first start, so
//! `--resume` needs no flag repeated: `--stage all --set stage2.…` killed during stage 1
//! resumes with the same stage-2 settings. A stage resumes from its newest checkpoint that
//! loads; a stage that wrote none (killed or failed before its first checkpoint) starts over.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use std::sync::Arc;

use iron_core::dataset::store::StoreOptions;
use iron_core::dataset::training::TrainingViews;
use iron_core::paths::{MARKER_FILE, NamedPath, ensure_disjoint};

use super::{Observer, RunFolder, RunMode, StageOutcome, run_stage};
use crate::calibration::PoseCorrections;
use crate::calibration::pose::write_corrected_cameras;
use crate::config::{Preset, RunConfig};
use crate::stage1::{Stage1Trainer, StepStats};
use crate::stage2::{Stage2StepStats, Stage2Trainer};

/// The preset of a new run when none is named.
pub const DEFAULT_PRESET: &str = "cpu";

/// Which stages to train.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stages {
    /// Stage 1 only.
    One,
    /// Stage 2 only (needs a finished stage 1 in the run folder).
    Two,
    /// Stage 1, then stage 2.
    All,
}

impl Stages {
    /// `1`, `2` or `all`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "1" => Ok(Self::One),
            "2" => Ok(Self::Two),
            "all" => Ok(Self::All),
            other => bail!("--stage {other}: expected 1, 2 or all"),
        }
    }

    /// Whether stage `n` is trained.
    pub fn has(self, n: u32) -> bool {
        match self {
            Self::One => n == 1,
            Self::Two => n == 2,
            Self::All => true,
        }
    }
}

/// What `iron train` was asked to do.
#[derive(Clone, Debug)]
pub struct TrainRequest {
    /// The dataset folder.
    pub data: PathBuf,
    /// The run folder.
    pub out: PathBuf,
    /// A built-in preset or a TOML file (default [`DEFAULT_PRESET`] for a new run).
    pub preset: Option<String>,
    /// `--set KEY=VALUE` overrides (`seed`, `stage1.…`, `stage2.…`), in order.
    pub overrides: Vec<String>,
    /// The stages to train.
    pub stages: Stages,
    /// Total iterations of each stage trained.
    pub iters: Option<u64>,
    /// The run's seed.
    pub seed: Option<u64>,
    /// Stage 2 without edge-aware sampling.
    pub no_edge_sampling: bool,
    /// Coloured (metal) specular albedo in stage 2.
    pub metal: bool,
    /// Continue from the newest checkpoints.
    pub resume: bool,
    /// Start the stages over.
    pub force: bool,
    /// MiB of training photos the image store keeps in memory (`--image-memory`; the rest is
    /// read from a spill file in the run folder).
    pub image_memory_mib: usize,
}

/// What [`train`] will do: the resolved config and, per stage, its mode (`None`: not trained).
#[derive(Clone, Debug)]
pub struct TrainPlan {
    /// The run folder.
    pub run: RunFolder,
    /// The resolved config, written to `RUN/config.toml` when training starts.
    pub config: RunConfig,
    /// Stage 1's mode.
    pub stage1: Option<RunMode>,
    /// Stage 2's mode.
    pub stage2: Option<RunMode>,
    /// Things worth telling the user before training starts.
    pub notes: Vec<String>,
    /// How the training photos are kept (spill file in the run folder).
    pub store: StoreOptions,
}

/// How [`train`] ended.
#[derive(Clone, Debug, Default)]
pub struct TrainOutcome {
    /// Stage 1's outcome, when it was trained.
    pub stage1: Option<StageOutcome<StepStats>>,
    /// Stage 2's outcome, when it was trained.
    pub stage2: Option<StageOutcome<Stage2StepStats>>,
    /// The learned light intensity at the end of stage 2.
    pub light: Option<f64>,
}

impl TrainOutcome {
    /// Whether a stage stopped on the stop flag.
    pub fn interrupted(&self) -> bool {
        self.stage1.as_ref().is_some_and(|o| o.interrupted)
            || self.stage2.as_ref().is_some_and(|o| o.interrupted)
    }
}

/// Resolves the request (module docs). Reads nothing but the run folder's config and
/// checkpoints metadata.
pub fn plan(req: &TrainRequest) -> Result<TrainPlan> {
    let run = RunFolder::new(&req.out);
    let stages = req.stages;
    ensure_disjoint(
        NamedPath::new("--out", &req.out),
        &[NamedPath::new("DATA", &req.data)],
    )?;
    let folder = run.state()?;
    if let Some(kind) = folder.marker.filter(|_| !folder.is_marked_run()) {
        bail!(
            "{} holds an iron {}, not a run (its {MARKER_FILE} file says so): choose another \
             --out for the run",
            run.root().display(),
            kind.name()
        );
    }
    if req.force && folder.has_config && !folder.is_marked_run() {
        bail!(
            "{} holds a run made by an earlier version of iron (it has no {MARKER_FILE} file), \
             and --force replaces only folders that iron marked as its own: --resume still \
             continues it; to start over, delete the folder by hand or choose another --out",
            run.root().display()
        );
    }
    if stages == Stages::Two
        && let Some(k) = req
            .overrides
            .iter()
            .find(|o| o.trim().starts_with("stage1."))
    {
        bail!(
            "--set {k}: --stage 2 does not train stage 1, whose config is fixed; stage-2 keys are \
             written stage2.KEY=VALUE (see {})",
            run.config_path().display()
        );
    }
    if stages == Stages::Two {
        // Fail before anything is loaded when stage 1 is missing.
        run.finished_stage1()?;
    }
    let mut notes = Vec::new();
    let existing = run.read_document()?;
    let base = match (&existing, req.resume || stages == Stages::Two) {
        (None, true) if req.resume => bail!(
            "nothing to resume: {} does not exist (start a new run without --resume)",
            run.config_path().display()
        ),
        (Some(doc), true) => {
            if req.resume && req.preset.is_some() {
                bail!(
                    "--resume continues with {}: drop --preset (change keys with --set)",
                    run.config_path().display()
                );
            }
            let mut full = RunConfig::paper_document();
            full.overlay(doc)?;
            full.name = run.config_path().display().to_string();
            // Stage 2 from the preset: asked for by --stage 2 --preset, or a run of the older
            // layout whose stage 2 never started.
            let stage2_preset = match (&req.preset, doc.table.get("stage2")) {
                (Some(p), _) => Some(p.as_str()),
                (None, None) => Some(DEFAULT_PRESET),
                (None, Some(_)) => None,
            };
            if let Some(name) = stage2_preset {
                let preset = RunConfig::preset(name)?;
                if let Some(s2) = preset.table.get("stage2") {
                    full.table.insert("stage2".into(), s2.clone());
                }
                notes.push(format!("stage 2 takes its config from the preset `{name}`"));
            }
            full
        }
        (_, _) => {
            if let Some(doc) = &existing
                && !req.force
            {
                let preset = RunConfig::preset(req.preset.as_deref().unwrap_or(DEFAULT_PRESET))?;
                let diff = document_diff(doc, &preset);
                bail!(
                    "{} already holds a run{}: pass --resume to continue it (with --set for \
                     changes), --force to start over, or choose another --out",
                    run.root().display(),
                    if diff.is_empty() {
                        String::new()
                    } else {
                        format!(" with another config ({})", diff.join("; "))
                    }
                );
            }
            if existing.is_none() && folder.occupied {
                if !folder.is_marked_run() {
                    bail!(
                        "{} is not empty and is not an iron run (no config.toml, no {MARKER_FILE} \
                         file): iron train never writes into a folder it did not make, even \
                         with --force; choose a new or empty folder for --out",
                        run.root().display()
                    );
                }
                if !req.force {
                    bail!(
                        "{} is an iron run folder without config.toml (a run that stopped before \
                         it began): pass --force to start it over, or choose another --out",
                        run.root().display()
                    );
                }
            }
            RunConfig::preset(req.preset.as_deref().unwrap_or(DEFAULT_PRESET))?
        }
    };
    let config = RunConfig::resolve(base, &flag_overrides(req))?;
    for (stage, keys) in [
        (
            1,
            "stage1.train.rays_per_batch or the stage-1 sample counts",
        ),
        (2, "stage2.train.patch_size or stage2.train.eikonal_points"),
    ] {
        if stages.has(stage) {
            iron_core::limits::check_memory(
                crate::config::bounds::training_memory(&config, stage),
                &format!("a stage-{stage} training iteration"),
                keys,
            )?;
            iron_core::limits::check_memory(
                crate::config::bounds::render_memory(&config, stage),
                &format!("a stage-{stage} validation render"),
                &format!("stage{stage}.output.chunk_rays"),
            )?;
        }
    }
    let stage1 = if !stages.has(1) {
        None
    } else if req.resume && stages == Stages::All && run.finished_stage1().is_ok() {
        notes.push(format!(
            "stage 1 in {} has finished: resuming with stage 2",
            run.root().display()
        ));
        None
    } else {
        Some(mode_of(req, &run, 1, &mut notes)?)
    };
    let stage2 = if stages.has(2) {
        Some(mode_of(req, &run, 2, &mut notes)?)
    } else {
        None
    };
    // Only the stages this run trains.
    for (stage, mode) in [(1, &stage1), (2, &stage2)] {
        if let Some(w) = mode.and_then(|_| config.schedule_warning(stage)) {
            notes.push(format!("warning: {w}"));
        }
    }
    let store =
        StoreOptions::with_budget_mib(req.image_memory_mib, Some(run.root().to_path_buf()))?;
    Ok(TrainPlan {
        run,
        config,
        stage1,
        stage2,
        notes,
        store,
    })
}

/// The mode of stage `stage`: `--resume` continues a stage that has a checkpoint and starts
/// over one that has none (it never wrote one, or never started: with `--stage all`, stage 2
/// of a resumed run), `--force` starts over, and otherwise the stage starts fresh.
fn mode_of(
    req: &TrainRequest,
    run: &RunFolder,
    stage: u32,
    notes: &mut Vec<String>,
) -> Result<RunMode> {
    Ok(if req.resume {
        // Damaged checkpoints are reported when the stage resumes (run_stage).
        let search = run.latest_checkpoint(stage)?;
        if search.valid.is_some() {
            RunMode::Resume
        } else if !search.skipped.is_empty() {
            bail!("{}", run.no_checkpoint_message(stage, &search));
        } else {
            if run.stage_started(stage) {
                notes.push(format!(
                    "stage {stage} wrote no checkpoint before it stopped: starting it over"
                ));
            }
            RunMode::Force
        }
    } else if req.force {
        RunMode::Force
    } else {
        RunMode::Fresh
    })
}

/// Opens the training views of the dataset `data` for `plan`, the photos in an image store
/// made with `plan.store`, whose spill file lives in the run folder, on the disk chosen for the
/// run: the folder is claimed first ([`RunFolder::claim`]). When the dataset is refused, a run
/// folder this call created is removed again (its marker, then the folder if it is empty).
pub fn open_training_views(plan: &TrainPlan, data: &Path) -> Result<Arc<TrainingViews>> {
    let root = plan.run.root();
    let existed = root.exists();
    plan.run.claim()?;
    match TrainingViews::open(data, &plan.store, plan.config.noflash) {
        Ok(mut views) => {
            if views.noflash_subtracted && plan.config.stage2.ambient.enabled {
                views.warnings.push(
                    "stage2.ambient is enabled, but the photos have their no-flash photos \
                     subtracted: no ambient light is left for it to learn (set \
                     stage2.ambient.enabled=false, or noflash=\"ignore\" to model the room \
                     instead)"
                        .into(),
                );
            }
            Ok(Arc::new(views))
        }
        Err(e) => {
            if !existed {
                remove_unused_run_folder(root);
            }
            Err(e.context(format!("loading the dataset {}", data.display())))
        }
    }
}

/// Removes a run folder [`open_training_views`] created and nothing used: its marker, then the
/// folder, which fails (leaving it) unless it is empty. Best effort: the error being reported is
/// the dataset's.
fn remove_unused_run_folder(root: &Path) {
    let marker = root.join(MARKER_FILE);
    if marker.is_file() {
        let _ = std::fs::remove_file(&marker);
    }
    let _ = std::fs::remove_dir(root);
}

/// The `--set` overrides followed by those of the flags.
fn flag_overrides(req: &TrainRequest) -> Vec<String> {
    let mut out = req.overrides.clone();
    if let Some(n) = req.iters {
        for stage in [1, 2].into_iter().filter(|&s| req.stages.has(s)) {
            out.push(format!("stage{stage}.train.iterations={n}"));
        }
    }
    if let Some(s) = req.seed {
        out.push(format!("seed={s}"));
    }
    if req.no_edge_sampling {
        out.push("stage2.edges.enabled=false".into());
    }
    if req.metal {
        out.push("stage2.specular.metal=true".into());
    }
    out
}

/// After stage `stage` finished: its corrected training cameras, when it learned them
/// (`RUN/stage<N>/cam_dict_corrected.json`).
fn write_cameras_of(
    stage: u32,
    poses: Option<&PoseCorrections>,
    run: &RunFolder,
    data: &TrainingViews,
    observer: &mut dyn Observer,
) -> Result<()> {
    if let Some(poses) = poses {
        let path =
            write_corrected_cameras(&run.stage_dir(stage), &data.keys, &data.cameras, poses)?;
        observer.note(&format!(
            "stage {stage}'s corrected training cameras: {}",
            path.display()
        ));
    }
    Ok(())
}

/// Trains the stages of `plan` on the training views `data` (module docs). Writes
/// `RUN/config.toml` first.
/// Returns early, with the stage's outcome marked interrupted, when `stop` is set.
pub fn train(
    plan: &TrainPlan,
    data: &Arc<TrainingViews>,
    stop: &AtomicBool,
    observer: &mut dyn Observer,
) -> Result<TrainOutcome> {
    let run = &plan.run;
    for n in &plan.notes {
        observer.note(n);
    }
    run.claim()?;
    for (stage, mode) in [(1, plan.stage1), (2, plan.stage2)] {
        if let Some(mode) = mode {
            run.prepare_stage(stage, mode)?;
        }
    }
    run.write_config(&plan.config)?;
    let mut outcome = TrainOutcome::default();
    if let Some(mode) = plan.stage1 {
        let mut trainer = Stage1Trainer::new(plan.config.clone(), data.clone())?;
        let c = &plan.config.stage1;
        observer.note(&format!(
            "stage 1: {} training views, {} iterations of {} rays, run folder {}",
            data.len(),
            c.train.iterations,
            c.train.rays_per_batch,
            run.root().display()
        ));
        let o = run_stage(&mut trainer, run, mode == RunMode::Resume, stop, observer)?;
        if !o.interrupted {
            write_cameras_of(1, trainer.poses(), run, data, observer)?;
        }
        let interrupted = o.interrupted;
        outcome.stage1 = Some(o);
        if interrupted {
            return Ok(outcome);
        }
    }
    if let Some(mode) = plan.stage2 {
        let finished = run.finished_stage1_checkpoint()?;
        for w in &finished.warnings {
            observer.warning(w);
        }
        let trained = finished.config;
        if trained.stage1 != plan.config.stage1 || trained.seed != plan.config.seed {
            bail!(
                "{}: the stage-1 config or the seed differs from those stage 1 was trained with; \
                 stage 2 continues that stage 1 (train stage 1 again with --stage all --force)",
                run.config_path().display()
            );
        }
        let mut trainer =
            Stage2Trainer::new(plan.config.clone(), data.clone()).with_context(|| {
                format!(
                    "stage 2 cannot start with the config in {} (continue with --resume, \
                     changing keys with --set stage2.KEY=VALUE)",
                    run.config_path().display()
                )
            })?;
        let c = &plan.config.stage2;
        observer.note(&format!(
            "stage 2: {} training views, {} iterations of {}x{} patches, edge sampling {}, {} \
             specular albedo, run folder {}",
            data.len(),
            c.train.iterations,
            c.train.patch_size,
            c.train.patch_size,
            if c.edges.enabled { "on" } else { "off" },
            if c.specular.metal { "coloured" } else { "grey" },
            run.root().display()
        ));
        let o = run_stage(&mut trainer, run, mode == RunMode::Resume, stop, observer)?;
        if !o.interrupted {
            write_cameras_of(2, trainer.poses(), run, data, observer)?;
        }
        outcome.light = Some(trainer.model().light_intensity()?);
        outcome.stage2 = Some(o);
    }
    Ok(outcome)
}

/// The leaf keys whose values differ between two config documents, as `key: old → new` (at
/// most 6).
fn document_diff(old: &Preset, new: &Preset) -> Vec<String> {
    let flat = |p: &Preset| -> BTreeMap<String, String> {
        p.leaf_keys()
            .into_iter()
            .filter_map(|k| p.get(&k).map(|v| (k, v.to_string())))
            .collect()
    };
    let (a, b) = (flat(old), flat(new));
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let none = "(none)".to_owned();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .take(6)
        .map(|k| {
            format!(
                "{k}: {} → {}",
                a.get(k).unwrap_or(&none),
                b.get(k).unwrap_or(&none)
            )
        })
        .collect()
}
