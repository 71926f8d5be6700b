//! What `iron report RUN` does, as [`write_report`]: one self-contained HTML page about a run
//! (every image and chart inlined, no network access needed): the metrics table, test views
//! next to the truth (images, normals, diffuse and specular albedo, roughness), loss and PSNR
//! curves, a turntable of the result relit by a moving point light, and the config used.
//!
//! The page is built from what the other steps wrote: `RUN/eval/` ([`crate::eval`]),
//! `RUN/metrics.jsonl` and `RUN/config.toml` (`iron train`); the turntable renders an exported
//! asset or, without one, the run's networks. `html` builds the page, [`plots`] the charts,
//! [`turntable`] the relit frames.

mod html;
pub mod plots;
pub mod turntable;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use iron_core::dataset::read_cam_dict;
use iron_core::image::{png_software, write_tagged_png};
use iron_core::limits::{MAX_FRAME_SIZE, check_memory, check_range};
use iron_core::paths::ensure_writable_file;
use iron_neural::logging::read_metrics;

use crate::eval::{EvalOptions, EvalReport, evaluate};
use crate::progress::Progress;
use crate::render::Source;
use html::Page;
use plots::{Series, line_chart};
use turntable::{Orbit, render_turntable};

/// Most frames of the turntable.
pub const MAX_FRAMES: usize = 360;
/// The `Software` text of the turntable PNG: what marks it as one iron wrote (and may
/// overwrite).
pub const TURNTABLE_SOFTWARE: &str = "iron report: turntable";

/// What [`write_report`] shows and where it writes it.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// Run folder (trained with `iron train`, evaluated with `iron eval`).
    pub run: PathBuf,
    /// Dataset to evaluate on when `RUN/eval/metrics.json` does not exist yet (evaluated
    /// first); its test cameras also place the turntable.
    pub data: Option<PathBuf>,
    /// Exported asset shown in the turntable (`None`: the run's networks).
    pub asset: Option<PathBuf>,
    /// The page to write (`None`: `RUN/report.html`). `turntable.png` is written beside it.
    pub out: Option<PathBuf>,
    /// Turntable frames (at least 1).
    pub frames: usize,
    /// Turntable frame size in pixels, square (at least 16).
    pub frame_size: u32,
}

/// The files [`write_report`] wrote.
#[derive(Clone, Debug)]
pub struct ReportFiles {
    /// The HTML page.
    pub page: PathBuf,
    /// The turntable strip beside it.
    pub turntable: PathBuf,
}

/// The parts of `RUN/eval/metrics.json` the page shows.
struct Eval {
    json: serde_json::Value,
    /// The dataset it was evaluated on.
    data: PathBuf,
    split: String,
}

fn read_eval(run: &Path) -> Result<Option<Eval>> {
    let path = run.join("eval").join("metrics.json");
    if !path.is_file() {
        return Ok(None);
    }
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?,
    )
    .with_context(|| format!("parsing {}", path.display()))?;
    let data = PathBuf::from(json["data"].as_str().unwrap_or_default());
    let split = json["split"].as_str().unwrap_or("test").to_owned();
    Ok(Some(Eval { json, data, split }))
}

/// Writes the report of `options.run` (module docs). A run without an evaluation is evaluated
/// first on `options.data` (its test split), and `on_evaluated` gets that evaluation's report
/// before the page is built (`iron report` prints its table then); status lines and the
/// evaluation's progress go to `progress`.
pub fn write_report(
    options: &ReportOptions,
    progress: &dyn Progress,
    on_evaluated: &mut dyn FnMut(&EvalReport),
) -> Result<ReportFiles> {
    let a = options;
    ensure!(
        a.run.is_dir(),
        "{} is not a run folder (train one with `iron train DATA --out {}`)",
        a.run.display(),
        a.run.display()
    );
    check_range("--frames", a.frames, 1, MAX_FRAMES)?;
    check_range("--frame-size", a.frame_size, 16, MAX_FRAME_SIZE)?;
    let out = a.out.clone().unwrap_or_else(|| a.run.join("report.html"));
    let strip_path = out.with_file_name("turntable.png");
    ensure_writable_file("--out", &out, "a report page", html::is_report_page)?;
    ensure_writable_file("the turntable", &strip_path, "a turntable", |p| {
        png_software(p).as_deref() == Some(TURNTABLE_SOFTWARE)
    })?;
    let strip_pixels = u64::from(a.frame_size).pow(2) * a.frames as u64;
    check_memory(
        strip_pixels * 64,
        "the turntable",
        "--frames or --frame-size",
    )?;
    let eval = match (read_eval(&a.run)?, &a.data) {
        (Some(e), _) => e,
        (None, Some(data)) => {
            progress.note(&format!(
                "{} is not evaluated yet: running `iron eval {} --data {}`",
                a.run.display(),
                a.run.display(),
                data.display()
            ));
            let report = evaluate(
                &EvalOptions {
                    run: a.run.clone(),
                    data: data.clone(),
                    gt_mesh: None,
                    split: "test".into(),
                },
                progress,
            )?;
            on_evaluated(&report);
            read_eval(&a.run)?.context("`iron eval` wrote no metrics.json")?
        }
        (None, None) => bail!(
            "{} has no evaluation ({} is missing): run `iron eval {} --data DATA` first, or pass \
             --data DATA",
            a.run.display(),
            a.run.join("eval").join("metrics.json").display(),
            a.run.display()
        ),
    };
    let out_dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create the folder {}", out_dir.display()))?;

    let mut page = Page::new(&format!("iron report: {}", a.run.display()));
    page.intro(&a.run, &eval.json);
    page.metrics(&eval.json);
    page.views(&a.run.join("eval"), &eval.json)?;

    // Curves.
    let metrics_path = a.run.join("metrics.jsonl");
    if metrics_path.is_file() {
        let recs = read_metrics(&metrics_path)
            .with_context(|| format!("reading {}", metrics_path.display()))?;
        let total = |r: &iron_neural::logging::MetricsRecord| r.loss.get("total").copied();
        let val = |r: &iron_neural::logging::MetricsRecord| r.extra.get("val_psnr")?.as_f64();
        page.timing(&recs);
        let mut charts = Vec::new();
        for (stage, what) in [(1, "stage 1 (NeuS)"), (2, "stage 2 (PBR)")] {
            let mut loss = vec![Series::of_stage("total loss", &recs, stage, total)];
            let terms: Vec<String> = recs
                .iter()
                .find(|r| r.stage == stage)
                .map(|r| r.loss.keys().filter(|k| *k != "total").cloned().collect())
                .unwrap_or_default();
            for t in &terms {
                loss.push(Series::of_stage(t, &recs, stage, |r| {
                    r.loss.get(t.as_str()).copied()
                }));
            }
            if let Some(svg) =
                line_chart(&format!("{what}: loss"), "iteration", "loss", &loss, true)?
            {
                charts.push(svg);
            }
            let psnr = [
                Series::of_stage("batch PSNR", &recs, stage, |r| r.psnr),
                Series::of_stage("validation view PSNR", &recs, stage, val),
            ];
            if let Some(svg) =
                line_chart(&format!("{what}: PSNR"), "iteration", "dB", &psnr, false)?
            {
                charts.push(svg);
            }
        }
        page.curves(&charts);
    } else {
        page.note(&format!(
            "no training curves: {} is missing",
            metrics_path.display()
        ));
    }

    // Turntable.
    let source_path = a.asset.clone().unwrap_or_else(|| a.run.clone());
    if let Some(asset) = &a.asset {
        ensure!(
            asset.join(iron_core::export::FILE_MANIFEST).is_file(),
            "--asset {} is not an asset folder written by `iron export` ({} is missing)",
            asset.display(),
            iron_core::export::FILE_MANIFEST
        );
    }
    let cams_file = a
        .data
        .clone()
        .unwrap_or_else(|| eval.data.clone())
        .join(&eval.split)
        .join("cam_dict_norm.json");
    let cams: Vec<_> = read_cam_dict(&cams_file)
        .with_context(|| {
            format!(
                "reading the cameras that place the turntable ({})",
                cams_file.display()
            )
        })?
        .into_iter()
        .map(|(_, c)| c)
        .collect();
    let orbit = Orbit::from_cameras(&cams)?;
    let source = Source::open(&source_path)?;
    source.note_warnings(progress);
    progress.note(&format!(
        "rendering a {}-frame turntable of {}",
        a.frames,
        source.describe()
    ));
    let strip = render_turntable(&source, &orbit, a.frames, a.frame_size)?;
    write_tagged_png(&strip_path, &strip, TURNTABLE_SOFTWARE)?;
    page.turntable(&strip_path, &source.describe(), a.frames)?;

    page.config(&a.run.join("config.toml"));
    page.write(&out)?;
    Ok(ReportFiles {
        page: out,
        turntable: strip_path,
    })
}
