//! `iron train`: optimize the neural SDF and materials on a dataset: stage 1 (NeuS volume
//! rendering), stage 2 (edge-aware physically based surface rendering), or both
//! ([`iron_neural::engine::train`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use iron_neural::engine::train::{
    Stages, TrainOutcome, TrainRequest, open_training_views, plan, train,
};
use iron_neural::engine::{Observer, StepReport};

/// Arguments of `iron train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Dataset folder (IRON layout: train/, test/, cam_dict_norm.json).
    pub data: PathBuf,
    /// Run folder: config.toml, metrics.jsonl, stage1/ and stage2/ (checkpoints, validation),
    /// mesh.ply, and the marker .iron-made. A new or empty folder, or a run folder; never inside
    /// or around DATA.
    #[arg(long)]
    pub out: PathBuf,
    /// Config of a new run: `cpu` (sized for a 2-core machine), `paper` (every value of the
    /// paper), or a TOML file of keys laid over `paper` (e.g. another run's config.toml).
    /// Default: cpu. With --stage 2 on a run whose stage 1 finished: stage 2's config only.
    #[arg(long)]
    pub preset: Option<String>,
    /// Override one config key, e.g. `--set stage1.train.lr=1e-3` or
    /// `--set stage2.train.patch_size=32` (the keys of RUN/config.toml). Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Stage to train: 1, 2 (needs a finished stage 1 in --out) or all (1 then 2).
    #[arg(long, default_value = "all")]
    pub stage: String,
    /// Total iterations of each stage trained (sets stageN.train.iterations; stage 1's
    /// learning-rate schedule end stage1.train.schedule.end is left as it is, so resuming with
    /// more iterations keeps the past).
    #[arg(long)]
    pub iters: Option<u64>,
    /// Seed of the run (sets `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stage 2 without edge-aware sampling (sets stage2.edges.enabled=false): every pixel is
    /// shaded by its centre ray only, so silhouettes get no gradient.
    #[arg(long)]
    pub no_edge_sampling: bool,
    /// Coloured (metal) specular albedo in stage 2 (sets stage2.specular.metal=true); grey
    /// otherwise.
    #[arg(long)]
    pub metal: bool,
    /// Continue the run in --out from its newest checkpoints (the newest that load: damaged
    /// ones are reported and set aside), with its config.toml, which holds both stages' config
    /// from the first start, plus the --set/--iters/--seed given now. With --stage all a
    /// finished stage 1 is not retrained; a stage that wrote no checkpoint starts over.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Start over in --out, deleting the checkpoints and metrics of the stages trained (and of
    /// the later stage, which starts from them). Only in a run folder iron marked as its own
    /// (.iron-made); never in a folder that is not a run.
    #[arg(long)]
    pub force: bool,
    /// MiB of training photos kept in memory, compact (3 bytes a pixel for 8-bit photos); the
    /// others are read from a temporary spill file in --out, which the system removes when iron
    /// ends. Changes where the photos are, never the results.
    #[arg(long, value_name = "MIB", default_value_t = DEFAULT_IMAGE_MEMORY_MIB)]
    pub image_memory: usize,
}

/// The default of `--image-memory`, [`iron_core::dataset::store::DEFAULT_MEMORY_BUDGET`].
pub const DEFAULT_IMAGE_MEMORY_MIB: usize =
    (iron_core::dataset::store::DEFAULT_MEMORY_BUDGET >> 20) as usize;

impl TrainArgs {
    /// The library's request.
    fn request(&self) -> Result<TrainRequest> {
        Ok(TrainRequest {
            data: self.data.clone(),
            out: self.out.clone(),
            preset: self.preset.clone(),
            overrides: self.overrides.clone(),
            stages: Stages::parse(&self.stage)?,
            iters: self.iters,
            seed: self.seed,
            no_edge_sampling: self.no_edge_sampling,
            metal: self.metal,
            resume: self.resume,
            force: self.force,
            image_memory_mib: self.image_memory,
        })
    }
}

/// Progress bar and messages on stderr.
#[derive(Default)]
pub struct BarObserver {
    bar: Option<ProgressBar>,
}

impl BarObserver {
    /// Clears the bar of the last stage (when training returned).
    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
    }
}

impl Observer for BarObserver {
    fn started(&mut self, stage: u32, start: u64, total: u64) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "stage {stage} [{{bar:28}}] {{pos}}/{{len}} {{msg}} {{per_sec}} ETA {{eta}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_position(start);
        bar.reset_eta();
        self.bar = Some(bar);
    }

    fn step(&mut self, _stage: u32, report: &dyn StepReport) {
        if let Some(bar) = &self.bar {
            bar.set_position(report.iteration());
            bar.set_message(report.summary());
        }
    }

    fn note(&mut self, message: &str) {
        match &self.bar {
            // indicatif drops `println` of hidden bars (not a terminal: logs, CI).
            Some(bar) if !bar.is_hidden() && !bar.is_finished() => bar.println(message),
            _ => eprintln!("{message}"),
        }
    }
}

/// Runs `iron train`.
pub fn run(a: &TrainArgs) -> Result<()> {
    // Resolve everything before the (possibly long) work, so that a typo fails at once.
    let plan = plan(&a.request()?)?;
    let data = open_training_views(&plan, &a.data)?;
    for w in &data.warnings {
        eprintln!("warning: {w}");
    }
    if data.noflash_subtracted {
        eprintln!(
            "training on each photo minus its no-flash photo (image_noflash/; --set \
             noflash=ignore trains on the photos as they are)"
        );
    }
    let stop = stop_on_ctrl_c()?;
    let start = Instant::now();
    let mut observer = BarObserver::default();
    let outcome = train(&plan, &data, &stop, &mut observer);
    observer.finish();
    let outcome = outcome?;
    print_outcome(
        &a.data,
        &a.out,
        &a.stage,
        &outcome,
        start.elapsed().as_secs_f64(),
    );
    if outcome.interrupted() {
        std::process::exit(130);
    }
    Ok(())
}

/// A flag set by Ctrl-C (training stops at its next checkpoint); a second Ctrl-C exits at
/// once with status 130.
pub fn stop_on_ctrl_c() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            // A second Ctrl-C: the user does not want to wait for the checkpoint.
            std::process::exit(130);
        }
    })
    .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

/// The summary lines of what was trained into `out` from `data` with `--stage stages`
/// (stdout), or how to continue an interrupted run; `now`: seconds since training started.
pub fn print_outcome(data: &Path, out: &Path, stages: &str, outcome: &TrainOutcome, now: f64) {
    let mesh = out.join("mesh.ply");
    for (stage, iterations, seconds, interrupted, last) in [
        outcome.stage1.as_ref().map(|o| {
            let last = o.last.as_ref().map(|s| (s.loss, s.psnr, "batch"));
            (1, o.iterations, o.seconds, o.interrupted, last)
        }),
        outcome.stage2.as_ref().map(|o| {
            let last = o.last.as_ref().map(|s| (s.loss, s.psnr, "patch"));
            (2, o.iterations, o.seconds, o.interrupted, last)
        }),
    ]
    .into_iter()
    .flatten()
    {
        if interrupted {
            eprintln!(
                "stage {stage} stopped at iteration {iterations} after {now:.1} s; continue with \
                 `iron train {} --out {} --stage {} --resume`",
                data.display(),
                out.display(),
                stages
            );
            continue;
        }
        let last = last
            .map(|(loss, psnr, what)| format!(", last loss {loss:.4}, {what} PSNR {psnr:.2} dB"))
            .unwrap_or_default();
        let light = match (stage, outcome.light) {
            (2, Some(l)) => format!("; light {l:.3}"),
            _ => String::new(),
        };
        println!(
            "stage {stage} finished: {iterations} iterations in {seconds:.1} s of training \
             ({now:.1} s now){last}{light}; mesh {}",
            mesh.display()
        );
    }
}
