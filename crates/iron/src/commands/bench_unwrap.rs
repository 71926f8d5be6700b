//! `iron bench unwrap`: iron's UV unwrapper against xatlas on the same meshes, at the same
//! texture size and gutter, with the same metrics (issue 5: "xatlas, or a pure-Rust unwrapper
//! if you show it packs as well").

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use iron_core::DVec3;
use iron_core::export::uv::{AtlasMetrics, UnwrapOptions, atlas_metrics, unwrap, uv_charts};
use iron_core::export::{ExtractOptions, extract_mesh};
use iron_core::geometry::{TriMesh, read_mesh};
use iron_core::image::{Image, PngDepth, write_png};
use iron_core::synth::scenes::scene_by_name;
use serde::Serialize;

/// Arguments of `iron bench unwrap`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchUnwrapArgs {
    /// A mesh to unwrap (.ply or .obj; repeatable).
    #[arg(long = "mesh", value_name = "M.ply|M.obj")]
    pub meshes: Vec<PathBuf>,
    /// A built-in scene whose analytic SDF is meshed by the export's marching cubes at
    /// `--samples` (repeatable). Without `--mesh` and `--scene`: sphere, blob and frame.
    #[arg(long = "scene", value_name = "NAME")]
    pub scenes: Vec<String>,
    /// Marching-cubes samples along the shortest axis for `--scene` (export default: 512).
    #[arg(long, default_value_t = 512)]
    pub samples: usize,
    /// Texture width and height in texels.
    #[arg(long, default_value_t = 2048)]
    pub texture_size: usize,
    /// Gutter of iron's packer in texels (default: the export's).
    #[arg(long)]
    pub gutter: Option<usize>,
    /// xatlas `padding` in texels (default: half the gutter, rounded up: xatlas dilates every
    /// chart by it and keeps dilated charts apart, so two charts end up about twice as far
    /// apart; the `gap` column measures what each atlas really has).
    #[arg(long)]
    pub xatlas_padding: Option<u32>,
    /// xatlas `attempts` (random placements per chart; 0 = brute force, slow).
    #[arg(long, default_value_t = 4096)]
    pub xatlas_attempts: i32,
    /// Bisection steps of the search for xatlas's largest density that fits one atlas.
    #[arg(long, default_value_t = 8)]
    pub xatlas_search_steps: usize,
    /// Skip xatlas even when it is built in.
    #[arg(long)]
    pub no_xatlas: bool,
    /// Write a picture of every atlas (charts in colours, 1024²) into this folder.
    #[arg(long, value_name = "DIR")]
    pub atlas_png: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// One unwrapper on one mesh.
#[derive(Debug, Serialize)]
pub struct UnwrapRow {
    /// Mesh label (path or `scene@samples`).
    pub mesh: String,
    pub vertices: usize,
    pub triangles: usize,
    /// `iron` or `xatlas`.
    pub unwrapper: &'static str,
    /// The shared metrics (`iron_core::export::uv::atlas_metrics`).
    pub metrics: AtlasMetrics,
    /// Texels per world unit of the packing.
    pub texels_per_unit: f64,
    /// Wall-clock seconds of the whole unwrap (xatlas: charts + parameterization + the density
    /// search's packings).
    pub seconds: f64,
    /// xatlas only: its own utilization figure, packings tried, seconds of charting.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub xatlas: Option<serde_json::Value>,
}

/// The result of `iron bench unwrap --json`.
#[derive(Debug, Serialize)]
pub struct UnwrapBench {
    pub texture_size: usize,
    pub gutter_texels: usize,
    pub xatlas_padding: u32,
    /// Whether xatlas ran (built with `--features xatlas-compare` and not `--no-xatlas`).
    pub xatlas: bool,
    pub rows: Vec<UnwrapRow>,
}

fn load_meshes(a: &BenchUnwrapArgs) -> Result<Vec<(String, TriMesh)>> {
    let mut out = Vec::new();
    for p in &a.meshes {
        let m = read_mesh(p).with_context(|| format!("reading {}", p.display()))?;
        out.push((p.display().to_string(), m));
    }
    let scenes: Vec<String> = if a.scenes.is_empty() && a.meshes.is_empty() {
        vec!["sphere".into(), "blob".into(), "frame".into()]
    } else {
        a.scenes.clone()
    };
    for name in scenes {
        let scene = scene_by_name(&name)?;
        let sdf = |p: &[DVec3]| anyhow::Ok(p.iter().map(|&q| scene.sdf(q)).collect::<Vec<f64>>());
        let t = Instant::now();
        let ex = extract_mesh(
            &sdf,
            &ExtractOptions {
                samples_shortest: a.samples,
                ..ExtractOptions::default()
            },
        )
        .with_context(|| format!("marching cubes of the {name} scene"))?;
        if !a.json {
            eprintln!(
                "{name}: marching cubes at {} samples: {} vertices in {:.1} s",
                a.samples,
                ex.mesh.num_vertices(),
                t.elapsed().as_secs_f64()
            );
        }
        out.push((format!("{name}@{}", a.samples), ex.mesh));
    }
    Ok(out)
}

/// Runs `iron bench unwrap`.
pub fn run(a: &BenchUnwrapArgs) -> Result<()> {
    let defaults = UnwrapOptions::default();
    let gutter = a.gutter.unwrap_or(defaults.gutter_texels);
    let padding = a.xatlas_padding.unwrap_or(gutter.div_ceil(2) as u32);
    iron_core::limits::check_range(
        "--texture-size",
        a.texture_size,
        16,
        iron_core::limits::MAX_TEXTURE_SIZE,
    )?;
    iron_core::limits::check_size(
        "--samples",
        a.samples,
        iron_core::limits::MAX_GRID_RESOLUTION,
    )?;
    let use_xatlas = cfg!(feature = "xatlas-compare") && !a.no_xatlas;
    // The gap is searched up to a bit past both gutters.
    let gap_radius = 2 * gutter.max(2 * padding as usize) + 2;
    let meshes = load_meshes(a)?;
    let mut rows = Vec::new();
    for (label, mesh) in &meshes {
        let options = UnwrapOptions {
            texture_size: a.texture_size,
            gutter_texels: gutter,
            ..defaults.clone()
        };
        let t = Instant::now();
        let uv = unwrap(mesh, &options).with_context(|| format!("iron unwrap of {label}"))?;
        let seconds = t.elapsed().as_secs_f64();
        let row = UnwrapRow {
            mesh: label.clone(),
            vertices: mesh.num_vertices(),
            triangles: mesh.num_triangles(),
            unwrapper: "iron",
            metrics: atlas_metrics(&uv.mesh, a.texture_size, gap_radius),
            texels_per_unit: uv.stats.texels_per_unit,
            seconds,
            xatlas: None,
        };
        if !a.json {
            print_row(&row, rows.is_empty());
        }
        save_png(a, &row, &uv.mesh)?;
        rows.push(row);
        if use_xatlas {
            let (row, uv_mesh) = run_xatlas(a, label, mesh, padding, gap_radius)?;
            save_png(a, &row, &uv_mesh)?;
            if !a.json {
                print_row(&row, false);
            }
            rows.push(row);
        }
    }
    let report = UnwrapBench {
        texture_size: a.texture_size,
        gutter_texels: gutter,
        xatlas_padding: padding,
        xatlas: use_xatlas,
        rows,
    };
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "texture {0}x{0}, iron gutter {gutter} texels, xatlas padding {padding} texels; \
             packing = sum of |UV triangle areas| over the unit square; area stretch = \
             max(s, 1/s) of each triangle's UV-area share over its 3D-area share; L2 = Sander's \
             stretch at the mean density; gap = fewest empty texels between two charts",
            a.texture_size
        );
        if !cfg!(feature = "xatlas-compare") {
            println!(
                "xatlas is not built in: build with `cargo build --release -p iron --features \
                 xatlas-compare` to compare"
            );
        }
    }
    Ok(())
}

/// With `--atlas-png`: the atlas of `mesh` (UVs) as a picture, one colour per chart, white
/// where no chart is.
fn save_png(a: &BenchUnwrapArgs, row: &UnwrapRow, mesh: &TriMesh) -> Result<()> {
    let Some(dir) = &a.atlas_png else {
        return Ok(());
    };
    let Some(uvs) = &mesh.uvs else {
        return Ok(());
    };
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let n = 1024usize;
    let mut img = Image::filled(n, n, &[1.0, 1.0, 1.0]);
    let (_, chart_of) = uv_charts(mesh);
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let h = (chart_of[t] as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
        let colour = [0, 8, 16].map(|s| 0.15 + 0.7 * ((h >> s) & 0xff) as f32 / 255.0);
        let p = tri.map(|v| uvs[v as usize] * n as f64);
        let lo = p[0].min(p[1]).min(p[2]);
        let hi = p[0].max(p[1]).max(p[2]);
        let area = (p[1] - p[0]).perp_dot(p[2] - p[0]);
        if area == 0.0 {
            continue;
        }
        let clampi = |x: f64| (x.max(0.0) as usize).min(n - 1);
        for y in clampi(lo.y.floor())..=clampi(hi.y.ceil()) {
            for x in clampi(lo.x.floor())..=clampi(hi.x.ceil()) {
                let c = iron_core::DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                let inside = (0..3).all(|k| {
                    let (u, v) = (p[k], p[(k + 1) % 3]);
                    area.signum() * (v - u).perp_dot(c - u) >= 0.0
                });
                if inside {
                    // v up in the texture: row 0 of the picture is v = 1.
                    img.pixel_mut(x, n - 1 - y).copy_from_slice(&colour);
                }
            }
        }
    }
    let name: String = format!("{}_{}", row.mesh, row.unwrapper)
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    write_png(dir.join(format!("{name}.png")), &img, PngDepth::Eight)
}

fn print_row(r: &UnwrapRow, header: bool) {
    if header {
        println!(
            "{:<22} {:>9} {:>9} {:>7} {:>8} {:>9} {:>9} {:>7} {:>6} {:>4} {:>8}",
            "mesh",
            "vertices",
            "unwrap",
            "charts",
            "packing",
            "area max",
            "area mean",
            "L2",
            "flips",
            "gap",
            "seconds"
        );
    }
    let m = &r.metrics;
    println!(
        "{:<22} {:>9} {:>9} {:>7} {:>8.3} {:>9.2} {:>9.3} {:>7.3} {:>6} {:>4} {:>8.2}",
        r.mesh,
        r.vertices,
        r.unwrapper,
        m.charts,
        m.packing_efficiency,
        m.area_stretch_max,
        m.area_stretch_mean,
        m.stretch_l2,
        m.flipped,
        m.min_gap_texels
            .map_or_else(|| "-".to_owned(), |g| g.to_string()),
        r.seconds
    );
}

#[cfg(feature = "xatlas-compare")]
fn run_xatlas(
    a: &BenchUnwrapArgs,
    label: &str,
    mesh: &TriMesh,
    padding: u32,
    gap_radius: usize,
) -> Result<(UnwrapRow, TriMesh)> {
    use super::xatlas_ffi::{ChartOptions, XatlasSettings, unwrap as xatlas_unwrap};
    let t = Instant::now();
    let x = xatlas_unwrap(
        mesh,
        &XatlasSettings {
            texture_size: a.texture_size as u32,
            padding,
            attempts: a.xatlas_attempts,
            search_steps: a.xatlas_search_steps,
            charts: ChartOptions::default(),
            verbose: !a.json,
        },
    )
    .with_context(|| format!("xatlas unwrap of {label}"))?;
    let seconds = t.elapsed().as_secs_f64();
    let metrics = atlas_metrics(&x.mesh, a.texture_size, gap_radius);
    if x.unmapped_triangles > 0 && !a.json {
        eprintln!(
            "{label}: xatlas left {} of {} triangles in no chart (dropped from its metrics)",
            x.unmapped_triangles,
            mesh.num_triangles()
        );
    }
    if metrics.charts != x.charts && !a.json {
        // The shared definition (components by shared vertices) is the one in the table.
        eprintln!(
            "{label}: xatlas reports {} charts, {} by shared vertices",
            x.charts, metrics.charts
        );
    }
    let row = UnwrapRow {
        mesh: label.to_owned(),
        vertices: mesh.num_vertices(),
        triangles: mesh.num_triangles(),
        unwrapper: "xatlas",
        metrics,
        texels_per_unit: x.texels_per_unit,
        seconds,
        xatlas: Some(serde_json::json!({
            "charts_reported": x.charts,
            "unmapped_triangles": x.unmapped_triangles,
            "utilization": x.utilization,
            "packs": x.packs,
            "seconds_charts": x.seconds_charts,
            "seconds_pack": x.seconds_pack,
        })),
    };
    Ok((row, x.mesh))
}

#[cfg(not(feature = "xatlas-compare"))]
fn run_xatlas(
    _: &BenchUnwrapArgs,
    _: &str,
    _: &TriMesh,
    _: u32,
    _: usize,
) -> Result<(UnwrapRow, TriMesh)> {
    bail!("xatlas is not built in (build with --features xatlas-compare)")
}
