//! `iron check DATA`: a report on a dataset before training; fails when it cannot work.

use anyhow::{Result, bail};
use iron_core::dataset::check::{Visibility, check_dataset, draw_frusta, is_camera_picture};
use iron_core::paths::ensure_writable_file;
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
    println!("  saturated fraction: {}", col(&|v| Some(v.saturated)));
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
    println!("ok: the dataset looks usable");
    Ok(())
}
