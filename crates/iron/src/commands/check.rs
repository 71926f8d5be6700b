//! `iron check DATA`: a report on a dataset before training; fails when it cannot work.

use anyhow::{Result, bail};
use iron_core::dataset::check::{
    CheckReport, ViewCheck, Visibility, check_dataset, draw_frusta, is_camera_picture,
};
use iron_core::dataset::store::StoreOptions;
use iron_core::paths::ensure_writable_file;
use iron_neural::config::RunConfig;
use iron_pipeline::memory::{time_store, training_memory_estimate};
use std::path::PathBuf;

/// Arguments of `iron check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// The dataset (scene root with train/ and test/, or one split folder).
    pub data: PathBuf,
    /// Where to write the picture of the camera frusta (default: DATA/check_cameras.png). An
    /// existing file there is replaced only when it is an earlier camera picture.
    #[arg(long)]
    pub picture: Option<PathBuf>,
    /// Print every view, not only the summary.
    #[arg(long)]
    pub verbose: bool,
    /// The training config whose memory is estimated: `cpu`, `paper` or a TOML file, as for
    /// `iron train`.
    #[arg(long, default_value = iron_neural::engine::train::DEFAULT_PRESET)]
    pub preset: String,
    /// Override one config key (repeatable), as for `iron train`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// MiB of training photos kept in memory, as `iron train --image-memory`.
    #[arg(long, value_name = "MIB", default_value_t = super::train::DEFAULT_IMAGE_MEMORY_MIB)]
    pub image_memory: usize,
}

/// Prints what training on the checked views takes: memory at the peak and the image store's
/// time per iteration.
fn print_training_cost(
    args: &CheckArgs,
    config: &RunConfig,
    budget: u64,
    rep: &CheckReport,
) -> Result<()> {
    let train: Vec<&ViewCheck> = rep.views.iter().filter(|v| v.split == "train").collect();
    let Some(first) = train.iter().find(|v| v.sample_kind.is_some()) else {
        return Ok(());
    };
    let test: Vec<&ViewCheck> = rep.views.iter().filter(|v| v.split == "test").collect();
    let val_split = if test.is_empty() { &train } else { &test };
    // The validation views of both stages, refused as `iron train` refuses them.
    let mut val = (0, 0);
    for (key, index) in [
        ("stage1.output.val_view", config.stage1.output.val_view),
        ("stage2.output.val_view", config.stage2.output.val_view),
    ] {
        let Some(v) = val_split.get(index) else {
            bail!(
                "{key} = {index}, but the validation split has {} views",
                val_split.len()
            );
        };
        if u64::from(v.camera.width) * u64::from(v.camera.height)
            > u64::from(val.0) * u64::from(val.1)
        {
            val = (v.camera.width, v.camera.height);
        }
    }
    let m = training_memory_estimate(&train, val, config, budget);
    let mib = |b: u64| b as f64 / 1048576.0;
    println!(
        "  training memory ({} preset, --image-memory {}): photos {:.0} MiB compact, {} of {} \
         ({:.0} MiB) kept in memory, {:.0} MiB read from a spill file in the run folder; \
         validation view {:.0} MiB; activations of an iteration: stage 1 {:.0} MiB, stage 2 {:.0} \
         MiB, of a validation render chunk: stage 1 {:.0} MiB, stage 2 {:.0} MiB \
         (output.chunk_rays); hash tables with their gradients and Adam moments: stage 1 {:.0} \
         MiB, stage 2 {:.0} MiB; about {:.0} MiB at the peak",
        args.preset,
        args.image_memory,
        mib(m.photos_bytes),
        m.resident_images,
        train.len(),
        mib(m.resident_bytes),
        mib(m.spilled_bytes),
        mib(m.validation_bytes),
        mib(m.stage_bytes[0]),
        mib(m.stage_bytes[1]),
        mib(m.render_bytes[0]),
        mib(m.render_bytes[1]),
        mib(m.table_bytes[0]),
        mib(m.table_bytes[1]),
        mib(m.peak_bytes)
    );
    // The timing is a measurement on top of the report: when it cannot be made (no writable
    // temporary folder for its spill file), say so and go on.
    let timing = match time_store(&first.source, config) {
        Ok(t) => t,
        Err(e) => {
            println!("  (image store time per iteration not measured: {e:#})");
            return Ok(());
        }
    };
    let [s1, s2] = timing.per_iteration(m.resident_images, train.len());
    println!(
        "  image store time per iteration: stage 1 {:.3} ms ({} pixels; {:.3} ms from memory, \
         {:.3} ms from the spill file), stage 2 {:.3} ms ({p}x{p} patch; {:.3} / {:.3} ms)",
        1e3 * s1,
        config.stage1.train.rays_per_batch,
        1e3 * timing.pixels_resident,
        1e3 * timing.pixels_spilled,
        1e3 * s2,
        1e3 * timing.patch_resident,
        1e3 * timing.patch_spilled,
        p = config.stage2.train.patch_size
    );
    Ok(())
}

fn stats(v: &mut [f64]) -> String {
    if v.is_empty() {
        return "-".into();
    }
    v.sort_by(f64::total_cmp);
    format!(
        "min {:.4}, median {:.4}, max {:.4}",
        v[0],
        v[v.len() / 2],
        v[v.len() - 1]
    )
}

/// Prints the report, writes the picture, exits non-zero (an error) when the dataset cannot work.
pub fn run(args: &CheckArgs) -> Result<()> {
    // An explicit --picture that would replace a file iron did not write is refused before any
    // work; the default path is skipped with a note instead (the dataset is still checked).
    if let Some(pic) = &args.picture {
        ensure_writable_file("--picture", pic, "a camera picture", is_camera_picture)?;
    }
    // The training settings are checked before the (possibly long) look at every photo.
    let config = RunConfig::resolve(RunConfig::preset(&args.preset)?, &args.overrides)?;
    let budget = StoreOptions::with_budget_mib(args.image_memory, None)?.memory_budget;
    let rep = check_dataset(&args.data)?;
    let count = |s: &str| rep.views.iter().filter(|v| v.split == s).count();
    println!(
        "{}: {} train, {} test views",
        args.data.display(),
        count("train"),
        count("test")
    );
    let sizes: std::collections::BTreeSet<(u32, u32)> = rep
        .views
        .iter()
        .map(|v| (v.camera.width, v.camera.height))
        .collect();
    println!(
        "  image sizes: {}",
        sizes
            .iter()
            .map(|(w, h)| format!("{w}x{h}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let col = |f: &dyn Fn(&iron_core::dataset::check::ViewCheck) -> Option<f64>| -> String {
        stats(&mut rep.views.iter().filter_map(f).collect::<Vec<_>>())
    };
    println!("  fx: {}", col(&|v| Some(v.camera.k.x_axis.x)));
    println!("  fy: {}", col(&|v| Some(v.camera.k.y_axis.y)));
    println!(
        "  cx/width: {}",
        col(&|v| Some(v.camera.k.z_axis.x / v.camera.width as f64))
    );
    println!(
        "  cy/height: {}",
        col(&|v| Some(v.camera.k.z_axis.y / v.camera.height as f64))
    );
    println!("  camera distance: {}", col(&|v| Some(v.distance)));
    println!(
        "  sphere coverage of the image: {}",
        col(&|v| Some(v.coverage))
    );
    println!(
        "  median brightness in the sphere (linear): {}",
        col(&|v| v.median)
    );
    println!(
        "  ... times distance² (flash falloff removed): {}",
        col(&|v| v.exposure)
    );
    if let Some(spread) = rep.exposure_spread {
        println!(
            "  exposure spread between neighbouring training views: {spread:.3} stops \
             (warned above {:.2}; the object's own look adds some)",
            iron_core::dataset::check::EXPOSURE_SPREAD_WARNING
        );
    }
    if let Some(r) = rep.reprojection {
        println!(
            "  reprojection error of the import's {} sparse points: median {:.2} px, 90% {:.2} px",
            r.points, r.median, r.p90
        );
    }
    println!("  saturated fraction: {}", col(&|v| Some(v.saturated)));
    if rep.views.iter().any(|v| v.ambient_share.is_some()) {
        println!(
            "  share of the light on the object from the room (no-flash photos, subtracted in \
             training): {}",
            col(&|v| v.ambient_share)
        );
    }
    println!(
        "  background brightness outside the sphere (linear): {}",
        col(&|v| v.background)
    );
    println!(
        "  noise on the object (gamma-encoded, 8-bit steps): {}",
        col(&|v| v.noise.map(|n| 255.0 * n))
    );
    let vis = |x: Visibility| rep.views.iter().filter(|v| v.visibility == x).count();
    println!(
        "  sees the unit sphere: whole {}, partly {}, not at all {}",
        vis(Visibility::Full),
        vis(Visibility::Partial),
        vis(Visibility::None)
    );
    if args.verbose {
        for v in &rep.views {
            println!(
                "  {}/{}: {}x{} f {:.1} d {:.3} {:?} cover {:.3} median {} sat {:.4}",
                v.split,
                v.name,
                v.camera.width,
                v.camera.height,
                v.camera.k.x_axis.x,
                v.distance,
                v.visibility,
                v.coverage,
                v.median.map_or("-".into(), |m| format!("{m:.4}")),
                v.saturated
            );
        }
    }
    let pic = args
        .picture
        .clone()
        .unwrap_or_else(|| args.data.join("check_cameras.png"));
    let picture = ensure_writable_file("--picture", &pic, "a camera picture", is_camera_picture)
        .and_then(|()| draw_frusta(&rep, &pic));
    match picture {
        Ok(()) => println!(
            "  camera picture: {} (left: from above, right: from the side; blue train, orange test, red broken)",
            pic.display()
        ),
        Err(e) => println!("  (no camera picture: {e:#})"),
    }
    for w in &rep.warnings {
        println!("warning: {w}");
    }
    for e in &rep.errors {
        println!("ERROR: {e}");
    }
    if !rep.ok() {
        bail!(
            "{}: {} problem(s) make this dataset unusable (see ERROR lines above)",
            args.data.display(),
            rep.errors.len()
        );
    }
    // What training takes, once the dataset is known to be usable.
    print_training_cost(args, &config, budget, &rep)?;
    println!("ok: the dataset looks usable");
    Ok(())
}
