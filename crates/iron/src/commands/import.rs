//! `iron import colmap|idr|nerf`: cameras from other tools into an IRON dataset.

use anyhow::Result;
use iron_core::dataset::import::{ImportOptions, SourceScene, SphereChoice, write_import};
use iron_core::dataset::normalize::{Sphere, SphereOptions};
use iron_core::dataset::{colmap, idr, nerf};
use std::path::PathBuf;

/// Arguments of `iron import`.
#[derive(clap::Args, Debug)]
pub struct ImportArgs {
    #[command(subcommand)]
    pub source: Source,
}

/// The formats `iron import` reads.
#[derive(clap::Subcommand, Debug)]
pub enum Source {
    /// A COLMAP sparse model (text or binary; e.g. sparse/0) and its images.
    Colmap {
        /// The sparse model folder (cameras, images, points3D as .txt or .bin).
        sparse_dir: PathBuf,
        /// Folder the model's image names are relative to.
        #[arg(long)]
        images: PathBuf,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// NeuS/IDR cameras_sphere.npz (world_mat_i, scale_mat_i).
    Idr {
        /// cameras_sphere.npz, or the folder holding it.
        input: PathBuf,
        /// Image folder (default: image/ beside the npz), sorted names ↔ world_mat_0, 1, ...
        #[arg(long)]
        images: Option<PathBuf>,
        #[command(flatten)]
        out: OutputArgs,
    },
    /// NeRF / instant-ngp transforms.json (or a folder with transforms[_train|_val|_test].json).
    Nerf {
        /// transforms.json, or the folder holding it.
        input: PathBuf,
        /// Folder that file_path is relative to (default: the JSON's folder).
        #[arg(long)]
        images: Option<PathBuf>,
        #[command(flatten)]
        out: OutputArgs,
    },
}

/// Output options shared by every format.
#[derive(clap::Args, Debug)]
pub struct OutputArgs {
    /// Output dataset folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Masks folder: <stem>.png or <name>.png per image (255 = object).
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// Every N-th image (in natural order of names) goes to test/; 0 = none.
    #[arg(long, default_value_t = 8)]
    pub test_every: usize,
    /// Downscale so that the longer side is at most this many pixels (K adjusted).
    #[arg(long)]
    pub max_size: Option<u32>,
    /// Bounding sphere `cx,cy,cz,r` in the input's frame (default: from the sparse points, IDR's
    /// scale_mat, or the cameras).
    #[arg(long, value_parser = parse_sphere)]
    pub sphere: Option<Sphere>,
    /// Margin on the automatic sphere's radius.
    #[arg(long, default_value_t = 1.1)]
    pub radius_scale: f64,
    /// Sparse points: keep those seen by at least this many images.
    #[arg(long, default_value_t = 3)]
    pub min_track: usize,
    /// Sparse points: keep those with a reprojection error of at most this many pixels.
    #[arg(long, default_value_t = 2.0)]
    pub max_error: f64,
    /// Replace --out when it holds a dataset iron made (a folder iron did not make is never
    /// touched).
    #[arg(long)]
    pub force: bool,
}

fn parse_sphere(s: &str) -> Result<Sphere, String> {
    Sphere::parse(s).map_err(|e| e.to_string())
}

/// Reads the input, normalizes, writes the dataset and prints what it did.
pub fn run(args: &ImportArgs) -> Result<()> {
    let mut inputs: Vec<(String, PathBuf)> = Vec::new();
    let (scene, o): (SourceScene, &OutputArgs) = match &args.source {
        Source::Colmap {
            sparse_dir,
            images,
            out,
        } => {
            inputs.push(("SPARSE_DIR".into(), sparse_dir.clone()));
            inputs.push(("--images".into(), images.clone()));
            (colmap::source_scene(sparse_dir, images)?, out)
        }
        Source::Idr { input, images, out } | Source::Nerf { input, images, out } => {
            inputs.push(("INPUT".into(), input.clone()));
            if let Some(i) = images {
                inputs.push(("--images".into(), i.clone()));
            }
            let scene = if matches!(args.source, Source::Idr { .. }) {
                idr::source_scene(input, images.as_deref())?
            } else {
                nerf::source_scene(input, images.as_deref())?
            };
            (scene, out)
        }
    };
    if o.max_size == Some(0) {
        anyhow::bail!("--max-size must be at least 1 pixel");
    }
    if !(o.radius_scale.is_finite() && o.radius_scale > 0.0) {
        anyhow::bail!("--radius-scale must be positive, got {}", o.radius_scale);
    }
    let sphere = match o.sphere {
        Some(s) => SphereChoice::Given(s),
        None => SphereChoice::Auto(SphereOptions {
            min_track: o.min_track,
            max_error: o.max_error,
            radius_scale: o.radius_scale,
            ..SphereOptions::default()
        }),
    };
    let opts = ImportOptions {
        out: o.out.clone(),
        masks: o.masks.clone(),
        test_every: o.test_every,
        max_size: o.max_size,
        sphere,
        force: o.force,
        inputs,
    };
    println!("read {}: {} images", scene.description, scene.views.len());
    let rep = write_import(&scene, &opts)?;
    let n = &rep.normalization;
    println!(
        "sphere: centre ({:.4}, {:.4}, {:.4}), radius {:.4} ({})",
        n.center.x,
        n.center.y,
        n.center.z,
        1.0 / n.scale,
        rep.sphere_source
    );
    for note in &rep.notes {
        println!("note: {note}");
    }
    println!(
        "wrote {}: {} train, {} test views, normalization.json (x_normalized = (x_original - center) * scale)",
        o.out.display(),
        rep.train,
        rep.test
    );
    println!("next: iron check {}", o.out.display());
    Ok(())
}
