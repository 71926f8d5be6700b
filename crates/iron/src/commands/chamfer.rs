//! `iron chamfer A B`: Chamfer L1 between two meshes, IRON's protocol.

use anyhow::{Context, Result};
use iron_core::geometry::{ChamferReport, chamfer_l1, read_mesh};
use std::path::PathBuf;

/// Arguments of `iron chamfer`.
#[derive(clap::Args)]
pub struct ChamferArgs {
    /// First mesh (.obj or .ply).
    pub a: PathBuf,
    /// Second mesh (.obj or .ply).
    pub b: PathBuf,
    /// Print one JSON object on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
}

/// What `--json` prints: the report plus the two paths.
#[derive(serde::Serialize)]
struct Output<'a> {
    a: &'a str,
    b: &'a str,
    #[serde(flatten)]
    report: ChamferReport,
}

/// Reads both meshes, computes ½ (mean distance of A's vertices to B's surface + of B's vertices
/// to A's surface) and prints it.
pub fn run(args: &ChamferArgs) -> Result<()> {
    let a = read_mesh(&args.a).context("reading mesh A")?;
    let b = read_mesh(&args.b).context("reading mesh B")?;
    let report = chamfer_l1(&a, &b).with_context(|| {
        format!(
            "Chamfer distance between {} and {}",
            args.a.display(),
            args.b.display()
        )
    })?;
    if args.json {
        let out = Output {
            a: &args.a.to_string_lossy(),
            b: &args.b.to_string_lossy(),
            report,
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("Chamfer L1 (IRON protocol): {:.6e}", report.chamfer_l1);
        println!(
            "  A -> B: mean {:.6e}, max {:.6e} over {} vertices of {}",
            report.a_to_b_mean,
            report.a_to_b_max,
            report.a_vertices,
            args.a.display()
        );
        println!(
            "  B -> A: mean {:.6e}, max {:.6e} over {} vertices of {}",
            report.b_to_a_mean,
            report.b_to_a_max,
            report.b_vertices,
            args.b.display()
        );
    }
    Ok(())
}
