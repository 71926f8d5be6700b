//! `iron train`: optimize the neural SDF and materials on a dataset: stage 1 (NeuS volume
//! rendering), stage 2 (edge-aware physically based surface rendering), or both.

use std::path::{Path, PathBuf};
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
use iron_neural::stage2::{
    Stage2Config, Stage2Observer, Stage2StepStats, Stage2Trainer, finished_stage1, prepare_stage2,
};

/// Prefix of the `--set` keys that address the stage-2 config.
pub const STAGE2_PREFIX: &str = "stage2.";

/// Arguments of `iron train`.
#[derive(clap::Args, Clone, Debug)]
pub struct TrainArgs {
    /// Dataset folder (IRON layout: train/, test/, cam_dict_norm.json).
    pub data: PathBuf,
    /// Run folder: config.toml, metrics.jsonl, stage1/ and stage2/ (config, checkpoints,
    /// validation), mesh.ply.
    #[arg(long)]
    pub out: PathBuf,
    /// Base config of both stages: `cpu` (sized for a 2-core machine), `paper` (every value of
    /// the paper), or a TOML file spelling out every stage-1 key (e.g. another run's
    /// config.toml) with the stage-2 keys in a `[stage2]` table. Default: cpu.
    #[arg(long)]
    pub preset: Option<String>,
    /// Override one config key, e.g. `--set train.lr=1e-3` (stage 1, keys of RUN/config.toml)
    /// or `--set stage2.train.patch_size=32` (stage 2, keys of RUN/stage2/config.toml).
    /// Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Stage to train: 1, 2 (needs a finished stage 1 in --out) or all (1 then 2).
    #[arg(long, default_value = "all")]
    pub stage: String,
    /// Total iterations of each stage trained (sets train.iterations; stage 1's learning-rate
    /// schedule end train.schedule.end is left as it is, so resuming with more iterations
    /// keeps the past).
    #[arg(long)]
    pub iters: Option<u64>,
    /// Seed of the run (sets `seed` of each stage trained).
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
    /// Continue the run in --out from its latest checkpoints, with its config files plus the
    /// --set/--iters/--seed given now. With --stage all a finished stage 1 is not retrained.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Start over in --out, deleting the previous checkpoints and metrics of the stages trained.
    #[arg(long)]
    pub force: bool,
}

/// Which stages `--stage` asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stages {
    /// `--stage 1`.
    One,
    /// `--stage 2`.
    Two,
    /// `--stage all`.
    All,
}

impl Stages {
    fn parse(s: &str) -> Result<Self> {
        match s {
            "1" => Ok(Self::One),
            "2" => Ok(Self::Two),
            "all" => Ok(Self::All),
            other => bail!("--stage {other}: expected 1, 2 or all"),
        }
    }
    fn has1(self) -> bool {
        self != Self::Two
    }
    fn has2(self) -> bool {
        self != Self::One
    }
}

fn mode_of(a: &TrainArgs) -> RunMode {
    if a.resume {
        RunMode::Resume
    } else if a.force {
        RunMode::Force
    } else {
        RunMode::Fresh
    }
}

/// The `--set` overrides split into stage-1 ones and stage-2 ones (prefix removed).
pub fn split_overrides(overrides: &[String]) -> (Vec<String>, Vec<String>) {
    let mut s1 = Vec::new();
    let mut s2 = Vec::new();
    for o in overrides {
        match o.trim_start().strip_prefix(STAGE2_PREFIX) {
            Some(rest) => s2.push(rest.to_string()),
            None => s1.push(o.clone()),
        }
    }
    (s1, s2)
}

/// The base preset of `--preset` for stage 1 (a `[stage2]` table of a file is removed) and for
/// stage 2 (a built-in name, or the file's `[stage2]` table).
fn presets(name: &str) -> Result<(Preset, Result<Preset>)> {
    if let Some(p1) = Stage1Config::builtin_preset(name) {
        let p2 = Stage2Config::builtin_preset(name)
            .with_context(|| format!("no built-in stage-2 preset `{name}`"));
        return Ok((p1, p2));
    }
    let mut p1 = Stage1Config::preset(name)?;
    let p2 = match p1.table.remove("stage2") {
        Some(v) => match v.as_table() {
            Some(t) => Ok(Preset {
                name: format!("{name} [stage2]"),
                table: t.clone(),
            }),
            None => Err(anyhow::anyhow!("{name}: `stage2` must be a table")),
        },
        None => Err(anyhow::anyhow!(
            "{name} has no [stage2] table: add one (every key of RUN/stage2/config.toml, or of \
             `iron-neural/presets/stage2_cpu.toml`) or train with --stage 1"
        )),
    };
    Ok((p1, p2))
}

/// The resolved stage-1 config and run mode of the arguments.
pub fn resolve_config(a: &TrainArgs) -> Result<(Stage1Config, RunMode)> {
    let mode = mode_of(a);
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
        presets(a.preset.as_deref().unwrap_or("cpu"))?.0
    };
    let (mut overrides, _) = split_overrides(&a.overrides);
    if let Some(n) = a.iters {
        overrides.push(format!("train.iterations={n}"));
    }
    if let Some(s) = a.seed {
        overrides.push(format!("seed={s}"));
    }
    Ok((Stage1Config::resolve(base, &overrides)?, mode))
}

/// The resolved stage-2 config and run mode of the arguments (`resume`: continue
/// `RUN/stage2/config.toml`).
pub fn resolve_config2(a: &TrainArgs, resume: bool) -> Result<(Stage2Config, RunMode)> {
    let path = a.out.join("stage2").join("config.toml");
    let base = if resume {
        if a.preset.is_some() {
            bail!(
                "--resume continues with {}: drop --preset (change keys with --set stage2.KEY=VALUE)",
                path.display()
            );
        }
        Preset::from_file(&path)?
    } else {
        presets(a.preset.as_deref().unwrap_or("cpu"))?.1?
    };
    let (_, mut overrides) = split_overrides(&a.overrides);
    if let Some(n) = a.iters {
        overrides.push(format!("train.iterations={n}"));
    }
    if let Some(s) = a.seed {
        overrides.push(format!("seed={s}"));
    }
    if a.no_edge_sampling {
        overrides.push("edges.enabled=false".into());
    }
    if a.metal {
        overrides.push("specular.metal=true".into());
    }
    let mode = if resume {
        RunMode::Resume
    } else if a.force {
        RunMode::Force
    } else {
        RunMode::Fresh
    };
    Ok((Stage2Config::resolve(base, &overrides)?, mode))
}

/// Progress bar and messages on stderr.
struct BarObserver {
    bar: ProgressBar,
}

impl BarObserver {
    fn new(stage: u32, len: u64) -> Self {
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "stage {stage} [{{bar:28}}] {{pos}}/{{len}} {{msg}} {{per_sec}} ETA {{eta}}"
            ))
            .expect("valid template")
            .progress_chars("=> "),
        );
        Self { bar }
    }

    fn started(&mut self, start: u64, total: u64) {
        self.bar.set_length(total);
        self.bar.set_position(start);
        self.bar.reset_eta();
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

impl Stage1Observer for BarObserver {
    fn started(&mut self, start: u64, total: u64) {
        BarObserver::started(self, start, total);
    }

    fn step(&mut self, s: &StepStats) {
        self.bar.set_position(s.iteration);
        self.bar.set_message(format!(
            "loss {:.4} psnr {:.2} inv_s {:.0}",
            s.loss, s.psnr, s.inv_s
        ));
    }

    fn note(&mut self, message: &str) {
        BarObserver::note(self, message);
    }
}

impl Stage2Observer for BarObserver {
    fn started(&mut self, start: u64, total: u64) {
        BarObserver::started(self, start, total);
    }

    fn step(&mut self, s: &Stage2StepStats) {
        self.bar.set_position(s.iteration);
        self.bar.set_message(format!(
            "loss {:.4} psnr {:.2} hit {:.0}% edges {} L {:.2}",
            s.loss,
            s.psnr,
            100.0 * s.hit_fraction,
            s.edge_pixels,
            s.light
        ));
    }

    fn note(&mut self, message: &str) {
        BarObserver::note(self, message);
    }
}

fn load_dataset(data: &Path) -> Result<IronDataset> {
    let dataset = IronDataset::load(data)
        .with_context(|| format!("loading the dataset {}", data.display()))?;
    for w in &dataset.warnings {
        eprintln!("warning: {w}");
    }
    Ok(dataset)
}

fn interrupted(a: &TrainArgs, iterations: u64, stage: u32, start: Instant) -> ! {
    eprintln!(
        "stage {stage} stopped at iteration {} after {:.1} s; continue with `iron train {} --out {} --stage {} --resume`",
        iterations,
        start.elapsed().as_secs_f64(),
        a.data.display(),
        a.out.display(),
        a.stage
    );
    std::process::exit(130);
}

/// Runs `iron train`.
pub fn run(a: &TrainArgs) -> Result<()> {
    let stages = Stages::parse(&a.stage)?;
    let (s1_over, s2_over) = split_overrides(&a.overrides);
    if stages == Stages::One && !s2_over.is_empty() {
        bail!(
            "--set {STAGE2_PREFIX}…: stage-2 keys need --stage 2 or --stage all (this run trains stage 1 only)"
        );
    }
    if stages == Stages::Two {
        if let Some(k) = s1_over.first() {
            bail!(
                "--set {k}: --stage 2 does not train stage 1, whose config is fixed; stage-2 keys are \
                 written {STAGE2_PREFIX}KEY=VALUE (see {}/stage2/config.toml)",
                a.out.display()
            );
        }
        // Fail before loading anything when stage 1 is missing.
        finished_stage1(&a.out)?;
    }
    // Resolve every config before the (possibly long) work, so that a typo fails at once.
    let skip1 = stages == Stages::All && a.resume && finished_stage1(&a.out).is_ok();
    let cfg1 = if stages.has1() && !skip1 {
        Some(resolve_config(a)?)
    } else {
        None
    };
    let cfg2 = if stages.has2() {
        let resume2 = match stages {
            Stages::Two => a.resume,
            // `all --resume`: stage 2 continues if it has started, else starts fresh.
            _ => a.resume && a.out.join("stage2").join("config.toml").is_file(),
        };
        Some(resolve_config2(a, resume2)?)
    } else {
        None
    };
    let dataset = load_dataset(&a.data)?;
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
    let start = Instant::now();
    if skip1 {
        eprintln!(
            "stage 1 in {} has finished: resuming with stage 2",
            a.out.display()
        );
    }
    if let Some((config, mode)) = cfg1 {
        train_stage1(a, config, mode, dataset.clone(), &stop, start)?;
    }
    if let Some((config, mode)) = cfg2 {
        train_stage2(a, config, mode, dataset, &stop, start)?;
    }
    Ok(())
}

fn train_stage1(
    a: &TrainArgs,
    config: Stage1Config,
    mode: RunMode,
    dataset: IronDataset,
    stop: &AtomicBool,
    start: Instant,
) -> Result<()> {
    let n_views = dataset.train.len();
    prepare_run(&a.out, &config, mode)?;
    let mut trainer = Stage1Trainer::new(config, dataset)?;
    let mut observer = BarObserver::new(1, trainer.config().train.iterations);
    eprintln!(
        "stage 1: {} training views, {} iterations of {} rays, run folder {}",
        n_views,
        trainer.config().train.iterations,
        trainer.config().train.rays_per_batch,
        a.out.display()
    );
    let outcome = trainer.train(&a.out, mode == RunMode::Resume, stop, &mut observer);
    observer.bar.finish_and_clear();
    let outcome = outcome?;
    if outcome.interrupted {
        interrupted(a, outcome.iterations, 1, start);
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

fn train_stage2(
    a: &TrainArgs,
    config: Stage2Config,
    mode: RunMode,
    dataset: IronDataset,
    stop: &AtomicBool,
    start: Instant,
) -> Result<()> {
    let (stage1, _) = finished_stage1(&a.out)?;
    let n_views = dataset.train.len();
    prepare_stage2(&a.out, &config, mode)?;
    let mut trainer = Stage2Trainer::new(config, stage1, dataset)?;
    let mut observer = BarObserver::new(2, trainer.config().train.iterations);
    let c = trainer.config();
    eprintln!(
        "stage 2: {} training views, {} iterations of {}x{} patches, edge sampling {}, {} specular albedo, run folder {}",
        n_views,
        c.train.iterations,
        c.train.patch_size,
        c.train.patch_size,
        if c.edges.enabled { "on" } else { "off" },
        if c.specular.metal { "coloured" } else { "grey" },
        a.out.display()
    );
    let outcome = trainer.train(&a.out, mode == RunMode::Resume, stop, &mut observer);
    observer.bar.finish_and_clear();
    let outcome = outcome?;
    if outcome.interrupted {
        interrupted(a, outcome.iterations, 2, start);
    }
    let last = outcome
        .last
        .map(|s| format!(", last loss {:.4}, patch PSNR {:.2} dB", s.loss, s.psnr))
        .unwrap_or_default();
    println!(
        "stage 2 finished: {} iterations in {:.1} s of training ({:.1} s now){last}; light {:.3}; mesh {}",
        outcome.iterations,
        outcome.seconds,
        start.elapsed().as_secs_f64(),
        trainer.model().light_intensity()?,
        a.out.join("mesh.ply").display()
    );
    Ok(())
}
