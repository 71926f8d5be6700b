//! `iron train`: optimize the neural SDF (stage 1: NeuS volume rendering) on a dataset.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use iron_core::dataset::IronDataset;
use iron_neural::config::Preset;
use iron_neural::stage1::{
    RunMode, Stage1Config, Stage1Observer, Stage1Trainer, StepStats, prepare_run,
};

/// Arguments of `iron train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Dataset folder (IRON layout: train/, test/, cam_dict_norm.json).
    pub data: PathBuf,
    /// Run folder: config.toml, metrics.jsonl, stage1/ (checkpoints, validation), mesh.ply.
    #[arg(long)]
    pub out: PathBuf,
    /// Base config: `cpu` (sized for a 2-core machine), `paper` (every value of the paper), or
    /// a TOML file spelling out every key (e.g. another run's config.toml). Default: cpu.
    #[arg(long)]
    pub preset: Option<String>,
    /// Override one config key, e.g. `--set train.lr=1e-3` (repeatable; see RUN/config.toml
    /// for the keys).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Stage to train: 1 (stage 2 and `all` are not implemented yet).
    #[arg(long, default_value = "1")]
    pub stage: String,
    /// Total iterations (sets train.iterations; the learning-rate schedule's
    /// train.schedule.end is left as it is, so resuming with more iterations keeps the past).
    #[arg(long)]
    pub iters: Option<u64>,
    /// Seed of the run (sets `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue the run in --out from its latest checkpoint, with its config.toml plus the
    /// --set/--iters/--seed given now.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Start over in --out, deleting its previous stage-1 checkpoints and metrics.
    #[arg(long)]
    pub force: bool,
}

/// The resolved config and the run mode of the arguments.
pub fn resolve_config(a: &TrainArgs) -> Result<(Stage1Config, RunMode)> {
    let mode = if a.resume {
        RunMode::Resume
    } else if a.force {
        RunMode::Force
    } else {
        RunMode::Fresh
    };
    let base = if a.resume {
        if a.preset.is_some() {
            bail!(
                "--resume continues with {}/config.toml: drop --preset (change keys with --set)",
                a.out.display()
            );
        }
        let path = a.out.join("config.toml");
        if !path.is_file() {
            bail!(
                "nothing to resume: {} does not exist (start a new run without --resume)",
                path.display()
            );
        }
        Preset::from_file(&path)?
    } else {
        Stage1Config::preset(a.preset.as_deref().unwrap_or("cpu"))?
    };
    let mut overrides = a.overrides.clone();
    if let Some(n) = a.iters {
        overrides.push(format!("train.iterations={n}"));
    }
    if let Some(s) = a.seed {
        overrides.push(format!("seed={s}"));
    }
    Ok((Stage1Config::resolve(base, &overrides)?, mode))
}

/// Progress bar and messages on stderr.
struct BarObserver {
    bar: ProgressBar,
}

impl Stage1Observer for BarObserver {
    fn started(&mut self, start: u64, total: u64) {
        self.bar.set_length(total);
        self.bar.set_position(start);
        self.bar.reset_eta();
    }

    fn step(&mut self, s: &StepStats) {
        self.bar.set_position(s.iteration);
        self.bar.set_message(format!(
            "loss {:.4} psnr {:.2} inv_s {:.0}",
            s.loss, s.psnr, s.inv_s
        ));
    }

    fn note(&mut self, message: &str) {
        if self.bar.is_hidden() {
            // Not a terminal (logs, CI): indicatif drops `println` of hidden bars.
            eprintln!("{message}");
        } else {
            self.bar.println(message);
        }
    }
}

/// Runs `iron train`.
pub fn run(a: &TrainArgs) -> Result<()> {
    match a.stage.as_str() {
        "1" => {}
        "2" | "all" => bail!(
            "--stage {}: not implemented yet: stage 2 is issue 4 (only --stage 1 trains today)",
            a.stage
        ),
        other => bail!("--stage {other}: expected 1, 2 or all"),
    }
    let (config, mode) = resolve_config(a)?;
    let dataset = IronDataset::load(&a.data)
        .with_context(|| format!("loading the dataset {}", a.data.display()))?;
    for w in &dataset.warnings {
        eprintln!("warning: {w}");
    }
    let n_views = dataset.train.len();
    prepare_run(&a.out, &config, mode)?;
    let mut trainer = Stage1Trainer::new(config, dataset)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                // A second Ctrl-C: the user does not want to wait for the checkpoint.
                std::process::exit(130);
            }
        })
        .context("installing the Ctrl-C handler")?;
    }
    let bar = ProgressBar::new(trainer.config().train.iterations);
    bar.set_style(
        ProgressStyle::with_template("stage 1 [{bar:28}] {pos}/{len} {msg} {per_sec} ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut observer = BarObserver { bar: bar.clone() };
    eprintln!(
        "stage 1: {} training views, {} iterations of {} rays, run folder {}",
        n_views,
        trainer.config().train.iterations,
        trainer.config().train.rays_per_batch,
        a.out.display()
    );
    let start = Instant::now();
    let outcome = trainer.train(&a.out, mode == RunMode::Resume, &stop, &mut observer);
    bar.finish_and_clear();
    let outcome = outcome?;
    if outcome.interrupted {
        eprintln!(
            "stopped at iteration {} after {:.1} s; continue with `iron train {} --out {} --resume`",
            outcome.iterations,
            start.elapsed().as_secs_f64(),
            a.data.display(),
            a.out.display()
        );
        std::process::exit(130);
    }
    let last = outcome
        .last
        .map(|s| format!(", last loss {:.4}, batch PSNR {:.2} dB", s.loss, s.psnr))
        .unwrap_or_default();
    println!(
        "stage 1 finished: {} iterations in {:.1} s of training ({:.1} s now){last}; mesh {}",
        outcome.iterations,
        outcome.seconds,
        start.elapsed().as_secs_f64(),
        a.out.join("mesh.ply").display()
    );
    Ok(())
}
