//! The training engine: one loop ([`run_stage`]) that drives every stage through the [`Stage`]
//! trait, as nerfstudio's one trainer drives every method. A stage only says how to take one
//! step, what its state is (checkpoint and restore), how to validate and how to extract its mesh;
//! the loop owns everything around that, the same way for every stage:
//!
//! - resume from the newest checkpoint of `RUN/stage<N>/` that loads, or start fresh
//!   ([`Stage::start`]); damaged newer checkpoints are reported and renamed
//!   `ckpt_<iter>.safetensors.damaged` (kept for inspection, out of the way of the checkpoints
//!   the resumed run writes);
//! - the temporary files that writes killed midway left in `RUN/` and `RUN/stage<N>/` are
//!   removed when the stage starts ([`crate::checkpoint::remove_orphaned_temp_files`]);
//! - the stop flag (Ctrl-C): a checkpoint, then an interrupted [`StageOutcome`];
//! - a step that fails (a non-finite loss) stops the stage with an error naming the last good
//!   checkpoint, which the parameters' state still matches;
//! - `RUN/metrics.jsonl`: one line per logged step from the step's [`StepReport`] (named losses,
//!   PSNR, learning rate, the stage's own metrics);
//! - validation every `validate_every` iterations and at the end, checkpoints every
//!   `checkpoint_every` and at the end, keeping the newest `checkpoints_kept`;
//! - the final mesh `RUN/stage<N>/mesh.ply`, copied to `RUN/mesh.ply`;
//! - progress and messages through one [`Observer`].
//!
//! [`run_folder`] holds the run folder's layout and its preparation; [`train`] resolves a run's
//! config and runs the stages `iron train` asks for.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, anyhow, ensure};
use candle_core::{DType, Var};
use iron_core::geometry::{TriMesh, write_ply};

use crate::checkpoint::{Checkpoint, latest_valid_checkpoint, remove_orphaned_temp_files};
use crate::logging::{MetricsLog, MetricsRecord};
use crate::optim::Adam;

pub mod run_folder;
pub mod train;

pub use run_folder::{RunFolder, RunMode};

/// What one training step reports: the stage's statistics as named losses and metrics.
pub trait StepReport {
    /// Completed iterations after the step.
    fn iteration(&self) -> u64;
    /// Wall-clock seconds of the step.
    fn seconds(&self) -> f64;
    /// The learning rate of the step (the main parameter group's).
    fn lr(&self) -> f64;
    /// The loss terms by name, `total` first.
    fn losses(&self) -> Vec<(&'static str, f64)>;
    /// PSNR of the step's batch in dB (gamma space).
    fn psnr(&self) -> f64;
    /// The stage's other metrics by name (written beside the losses in `metrics.jsonl`).
    fn metrics(&self) -> Vec<(&'static str, serde_json::Value)>;
    /// One line for a progress bar.
    fn summary(&self) -> String;
}

/// When a stage logs, checkpoints, validates and stops, and its final mesh's resolution: what
/// the engine reads of a stage's config.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StageSchedule {
    /// Total iterations.
    pub iterations: u64,
    /// A line of `metrics.jsonl` every this many iterations (and the last one).
    pub log_every: u64,
    /// A checkpoint every this many iterations (0: only at the end and on Ctrl-C).
    pub checkpoint_every: u64,
    /// Checkpoints kept in the stage's folder.
    pub checkpoints_kept: usize,
    /// Validation every this many iterations and at the end (0: never).
    pub validate_every: u64,
    /// Marching-cubes resolution of the final mesh.
    pub mesh_resolution: usize,
}

/// What a validation wrote and measured.
#[derive(Clone, Debug)]
pub struct Validation {
    /// PSNR of the validation view in dB (gamma space).
    pub psnr: f64,
    /// Things worth telling the user (e.g. a validation mesh that was skipped).
    pub notes: Vec<String>,
}

/// One stage of training, as the engine drives it.
pub trait Stage {
    /// What a step reports.
    type Stats: StepReport + Clone;

    /// The stage's number: 1 or 2 (its folder is `RUN/stage<N>`, its metrics lines carry it).
    fn number(&self) -> u32;

    /// Completed iterations.
    fn iteration(&self) -> u64;

    /// Accumulated training seconds (carried across resumes).
    fn seconds(&self) -> f64;

    /// The stage's iterations and intervals.
    fn schedule(&self) -> StageSchedule;

    /// Prepares a fresh start in `run` (e.g. stage 2 copies stage 1's networks); returns a
    /// message for the user, if any.
    fn start(&mut self, run: &RunFolder) -> Result<Option<String>>;

    /// One training iteration. An error (e.g. a non-finite loss) leaves the parameters as they
    /// were before the step.
    fn step(&mut self) -> Result<Self::Stats>;

    /// The whole state: weights, optimizer, sampler, seconds, config. Fails when a parameter is
    /// not finite (a checkpoint is never written from a diverged model).
    fn checkpoint(&self) -> Result<Checkpoint>;

    /// Continues from a checkpoint written by [`Stage::checkpoint`].
    fn restore(&mut self, ck: &Checkpoint) -> Result<()>;

    /// Writes the validation images (and what else the stage validates) into `dir`.
    fn validate(&self, dir: &Path) -> Result<Validation>;

    /// Marching cubes of the SDF at `resolution`³ over [-1, 1]³, largest component.
    fn extract_mesh(&self, resolution: usize) -> Result<TriMesh>;
}

/// What the engine reports to its caller as it goes (progress bars, messages).
pub trait Observer {
    /// Stage `stage` starts (or resumes) at `start` completed iterations out of `total`.
    fn started(&mut self, _stage: u32, _start: u64, _total: u64) {}
    /// An iteration of stage `stage` finished.
    fn step(&mut self, _stage: u32, _report: &dyn StepReport) {}
    /// Something worth telling the user (checkpoint written, validation, mesh).
    fn note(&mut self, _message: &str) {}
    /// Something wrong that training works around (a damaged checkpoint skipped); by default
    /// a note starting `warning: `.
    fn warning(&mut self, message: &str) {
        self.note(&format!("warning: {message}"));
    }
}

/// An observer that ignores everything.
pub struct Silent;
impl Observer for Silent {}

/// How a call of [`run_stage`] ended.
#[derive(Clone, Debug)]
pub struct StageOutcome<R> {
    /// Completed iterations.
    pub iterations: u64,
    /// Stopped by the stop flag (Ctrl-C) before the end; a checkpoint was written.
    pub interrupted: bool,
    /// The final mesh (`RUN/stage<N>/mesh.ply`), when training finished.
    pub mesh: Option<PathBuf>,
    /// Accumulated training seconds (across resumes).
    pub seconds: f64,
    /// The last step's statistics, if any step ran.
    pub last: Option<R>,
}

/// Writes a checkpoint of `stage` into its folder, keeping `checkpoints_kept` of them.
pub fn save_checkpoint<S: Stage>(stage: &S, run: &RunFolder) -> Result<PathBuf> {
    stage.checkpoint()?.save_in_dir(
        run.stage_dir(stage.number()),
        Some(stage.schedule().checkpoints_kept),
    )
}

/// Trains `stage` in `run` until its schedule's iterations (module docs): from the newest
/// checkpoint of its folder with `resume`, else from [`Stage::start`]. Checks `stop` before
/// every iteration: when set, writes a checkpoint and returns with `interrupted`.
pub fn run_stage<S: Stage>(
    stage: &mut S,
    run: &RunFolder,
    resume: bool,
    stop: &AtomicBool,
    observer: &mut dyn Observer,
) -> Result<StageOutcome<S::Stats>> {
    let n = stage.number();
    let dir = run.stage_dir(n);
    fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for folder in [run.root(), dir.as_path()] {
        for removed in remove_orphaned_temp_files(folder)? {
            observer.note(&format!(
                "removed {}, the temporary file of a write that was cut short",
                removed.display()
            ));
        }
    }
    // The newest checkpoint written or resumed from, with its iteration: what a stop or a
    // failed step points the user to.
    let mut last_saved: Option<(u64, PathBuf)> = None;
    if resume {
        let search = latest_valid_checkpoint(&dir, &candle_core::Device::Cpu)?;
        for w in search.warnings() {
            observer.warning(&w);
        }
        let Some(found) = search.valid.as_ref() else {
            return Err(anyhow!("{}", run.no_checkpoint_message(n, &search)));
        };
        for damaged in &search.skipped {
            let aside = set_aside(&damaged.path)?;
            observer.note(&format!(
                "renamed the damaged {} to {} (delete it when you no longer need it)",
                damaged.path.display(),
                aside.display()
            ));
        }
        stage
            .restore(&found.checkpoint)
            .with_context(|| format!("resuming from {}", found.path.display()))?;
        observer.note(&format!(
            "resuming stage {n} from {} (iteration {})",
            found.path.display(),
            found.iteration
        ));
        last_saved = Some((stage.iteration(), found.path.clone()));
    } else if let Some(message) = stage.start(run)? {
        observer.note(&message);
    }
    let mut metrics = MetricsLog::resume(run.metrics_path(), n, stage.iteration())?;
    let sched = stage.schedule();
    let total = sched.iterations;
    let mut last = None;
    let due = |it: u64, every: u64| every > 0 && it.is_multiple_of(every);
    let saved_now =
        |saved: &Option<(u64, PathBuf)>, it: u64| saved.as_ref().is_some_and(|(at, _)| *at == it);
    observer.started(n, stage.iteration(), total);
    while stage.iteration() < total {
        if stop.load(Ordering::SeqCst) {
            let it = stage.iteration();
            if !saved_now(&last_saved, it) {
                last_saved = Some((it, save_checkpoint(stage, run)?));
            }
            if let Some((_, p)) = &last_saved {
                observer.note(&format!(
                    "stage {n} interrupted at iteration {it}: checkpoint {} (continue with \
                     --resume)",
                    p.display()
                ));
            }
            return Ok(StageOutcome {
                iterations: stage.iteration(),
                interrupted: true,
                mesh: None,
                seconds: stage.seconds(),
                last,
            });
        }
        let stats = match stage.step() {
            Ok(s) => s,
            Err(e) => {
                let keep = match &last_saved {
                    Some((it, p)) => format!(
                        "the last good checkpoint is {} (iteration {it})",
                        p.display()
                    ),
                    None => format!(
                        "no stage-{n} checkpoint was written yet (`--resume` starts stage {n} \
                         over; change the config with --set)"
                    ),
                };
                return Err(e.context(format!("stage {n} stopped; {keep}")));
            }
        };
        observer.step(n, &stats);
        let it = stage.iteration();
        let mut val_psnr = None;
        if sched.validate_every > 0 && (due(it, sched.validate_every) || it == total) {
            let val = dir.join("val");
            let v = stage.validate(&val)?;
            for note in &v.notes {
                observer.note(note);
            }
            observer.note(&format!(
                "stage {n} validation at iteration {it}: PSNR {:.2} dB, files in {}",
                v.psnr,
                val.display()
            ));
            val_psnr = Some(v.psnr);
        }
        if due(it, sched.log_every) || it == total || val_psnr.is_some() {
            metrics.log(&record(n, &stats, stage.seconds(), val_psnr))?;
        }
        if due(it, sched.checkpoint_every) || it == total {
            last_saved = Some((it, save_checkpoint(stage, run)?));
        }
        last = Some(stats);
    }
    if !saved_now(&last_saved, stage.iteration()) {
        save_checkpoint(stage, run)?;
    }
    let mesh = write_final_mesh(stage, run, sched.mesh_resolution, observer)?;
    Ok(StageOutcome {
        iterations: stage.iteration(),
        interrupted: false,
        mesh: Some(mesh),
        seconds: stage.seconds(),
        last,
    })
}

/// Renames the damaged checkpoint `path` to `<path>.damaged` (no longer a checkpoint name:
/// listing, retention and resume ignore it); returns the new path.
fn set_aside(path: &Path) -> Result<PathBuf> {
    let mut name = path.as_os_str().to_owned();
    name.push(".damaged");
    let aside = PathBuf::from(name);
    fs::rename(path, &aside).with_context(|| {
        format!(
            "renaming the damaged checkpoint {} to {}",
            path.display(),
            aside.display()
        )
    })?;
    Ok(aside)
}

/// The `metrics.jsonl` line of a step of stage `n`, with the accumulated `seconds`.
fn record(n: u32, stats: &dyn StepReport, seconds: f64, val_psnr: Option<f64>) -> MetricsRecord {
    let mut rec = MetricsRecord::new(n, stats.iteration(), stats.lr(), seconds);
    for (name, value) in stats.losses() {
        rec = rec.with_loss(name, value);
    }
    rec = rec.with_psnr(stats.psnr());
    for (name, value) in stats.metrics() {
        rec.extra.insert(name.into(), value);
    }
    rec.extra
        .insert("seconds_per_iter".into(), stats.seconds().into());
    if let Some(p) = val_psnr {
        rec.extra.insert("val_psnr".into(), p.into());
    }
    rec
}

/// Extracts the final mesh of `stage`, writes `RUN/stage<N>/mesh.ply` and copies it to
/// `RUN/mesh.ply`.
fn write_final_mesh<S: Stage>(
    stage: &S,
    run: &RunFolder,
    resolution: usize,
    observer: &mut dyn Observer,
) -> Result<PathBuf> {
    observer.note(&format!(
        "extracting the mesh (marching cubes at {resolution}³)"
    ));
    let mesh = stage.extract_mesh(resolution)?;
    let path = run.stage_dir(stage.number()).join("mesh.ply");
    write_ply(&path, &mesh)?;
    let top = run.root().join("mesh.ply");
    fs::copy(&path, &top)
        .with_context(|| format!("copying {} to {}", path.display(), top.display()))?;
    observer.note(&format!(
        "mesh: {} ({} vertices, {} triangles), copied to {}",
        path.display(),
        mesh.num_vertices(),
        mesh.num_triangles(),
        top.display()
    ));
    Ok(path)
}

/// A checkpoint at `iteration` of the parameters `pairs` and `adam`'s state. Fails, naming the
/// parameter, when one is not finite: a checkpoint is never written from a diverged model.
pub fn model_checkpoint(
    iteration: u64,
    pairs: &[(String, Var)],
    adam: &Adam,
) -> Result<Checkpoint> {
    for (name, var) in pairs {
        let s = var
            .as_tensor()
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        ensure!(
            s.is_finite(),
            "parameter `{name}` is not finite at iteration {iteration}; not writing a checkpoint"
        );
    }
    Checkpoint::from_model(iteration, pairs)?.with_optimizer(adam)
}
