//! Asset export: from a signed distance field and a material field (the trained networks, or a
//! synthetic scene's analytic ones) to an ASSET folder that Blender, glTF viewers and Mitsuba
//! open without scripts.
//!
//! Pipeline of [`export_asset`]:
//! 1. [`mesh::extract_mesh`]: marching cubes on a grid aligned with the object's principal
//!    axes (512 samples along the shortest axis by default), slab by slab, largest component.
//! 2. [`uv::unwrap`]: charts, orthographic projection, raster packing with a gutter.
//! 3. [`bake::bake_textures`]: diffuse albedo, specular albedo and GGX alpha at every covered
//!    texel, dilated past the chart borders.
//! 4. Writers: `mesh.obj` + `mesh.mtl` with PNG maps and linear EXR copies ([`writers`]),
//!    `model.glb` ([`gltf`]), `scene.xml` for Mitsuba 3, `mesh.ply` with per-vertex
//!    materials, and the `asset.json` manifest that marks the folder as ours
//!    ([`read_asset`] reads it back for rendering).
//!
//! Conventions: world units are the normalized scene; UVs follow OBJ (v up, origin at the
//! bottom-left; the GLB flips v as glTF requires); maps in memory and in EXR are linear.

pub mod bake;
pub mod gltf;
pub mod mesh;
pub mod uv;
pub mod writers;

pub use bake::{BakeOptions, BakedTextures, MaterialBatch, bake_textures};
pub use mesh::{ExtractOptions, ExtractedMesh, OrientedGrid, SdfBatch, extract_mesh};
pub use uv::{
    AtlasMetrics, UnwrapOptions, UnwrapStats, UvMesh, atlas_metrics, packing_efficiency, unwrap,
    uv_charts,
};

use crate::brdf::Material;
use crate::camera::Camera;
use crate::geometry::{ObjVertices, TriMesh, read_obj_with, write_ply};
use crate::image::{ChannelMode, read_exr};
use crate::render::{Light, MaterialTextures};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The three linear maps of an asset (diffuse RGB, specular RGB, GGX alpha grey).
pub type AssetMaps = MaterialTextures;

/// File names inside an ASSET folder.
pub const FILE_MANIFEST: &str = "asset.json";
pub const FILE_OBJ: &str = "mesh.obj";
pub const FILE_MTL: &str = "mesh.mtl";
pub const FILE_PLY: &str = "mesh.ply";
pub const FILE_GLB: &str = "model.glb";
pub const FILE_XML: &str = "scene.xml";
pub const FILE_DIFFUSE_PNG: &str = "diffuse_albedo.png";
pub const FILE_SPECULAR_PNG: &str = "specular_albedo.png";
pub const FILE_ROUGHNESS_PNG: &str = "roughness.png";
pub const FILE_DIFFUSE_EXR: &str = "diffuse_albedo.exr";
pub const FILE_SPECULAR_EXR: &str = "specular_albedo.exr";
pub const FILE_ROUGHNESS_EXR: &str = "roughness_alpha.exr";
/// Name of the one material in the MTL, GLB and XML.
pub const MATERIAL_NAME: &str = "iron_material";
/// `format` value of `asset.json`.
pub const ASSET_FORMAT: &str = "iron-asset";
/// `version` of `asset.json` this code writes and reads.
pub const ASSET_VERSION: u32 = 1;

/// Options of [`export_asset`] (defaults: IRON's 512 samples and 2048² textures).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExportOptions {
    pub extract: ExtractOptions,
    /// Texture size and dilation; the unwrapper packs for `bake.size`.
    pub bake: BakeOptions,
    /// Gutter and chart cone of the unwrapper (its `texture_size` is overridden by
    /// `bake.size`).
    pub unwrap: UnwrapOptions,
    /// Replace an existing ASSET folder (only one with our `asset.json`, never another folder).
    pub force: bool,
}

/// The manifest `asset.json`: marks a folder as an iron ASSET and says what is in it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssetManifest {
    /// Always [`ASSET_FORMAT`].
    pub format: String,
    /// [`ASSET_VERSION`].
    pub version: u32,
    /// The textured mesh (OBJ, per-corner UVs).
    pub mesh: String,
    /// Linear EXR maps the renderer uses: diffuse, specular, GGX alpha.
    pub diffuse: String,
    pub specular: String,
    pub roughness_alpha: String,
    /// Other files, for people: GLB, Mitsuba scene, PLY with per-vertex materials.
    pub glb: String,
    pub mitsuba_scene: Option<String>,
    pub ply: String,
    /// The learned light (radiant intensity per channel) and whether it is the collocated flash.
    pub light_intensity: [f64; 3],
    pub light_collocated: bool,
    /// Texture size in texels.
    pub texture_size: usize,
    /// Mesh and atlas figures.
    pub vertices: usize,
    pub triangles: usize,
    pub watertight: bool,
    pub unwrap: UnwrapStats,
}

/// What [`export_asset`] did.
#[derive(Clone, Debug, Serialize)]
pub struct ExportReport {
    pub folder: PathBuf,
    pub manifest: AssetManifest,
    /// Grid samples per axis of the fine grid (x is the shortest axis).
    pub grid_dims: [usize; 3],
    /// Components of the fine marching-cubes mesh before the largest was kept.
    pub components: usize,
    /// Texels covered by charts (before dilation).
    pub covered_texels: usize,
    /// Mean GGX alpha over the covered texels (the scalar written to `scene.xml`).
    pub mean_alpha: f64,
    /// Seconds spent in each stage: extraction, unwrap, bake, writing.
    pub seconds: [f64; 4],
}

/// Prepares `dir` for writing an asset: creates it if missing; an existing folder is refused
/// unless `force`, and even then only if it is empty or one of our assets.
fn prepare_folder(dir: &Path, force: bool) -> Result<()> {
    if dir.exists() {
        if !dir.is_dir() {
            bail!("{} exists and is not a folder", dir.display());
        }
        let empty = std::fs::read_dir(dir)
            .with_context(|| format!("cannot read {}", dir.display()))?
            .next()
            .is_none();
        if !empty {
            if !force {
                bail!(
                    "{} already exists; pass --force to overwrite it",
                    dir.display()
                );
            }
            read_manifest(dir).with_context(|| {
                format!(
                    "refusing to overwrite {}: it is not an iron asset",
                    dir.display()
                )
            })?;
            std::fs::remove_dir_all(dir)
                .with_context(|| format!("cannot remove {}", dir.display()))?;
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))
}

/// Exports the surface of `sdf` with the materials of `materials` into the folder `out` (see the
/// module docs for the files). `light` is the learned light; `camera` (a training or test
/// view) places the Mitsuba sensor and, for the collocated flash, the light; without a
/// camera no `scene.xml` is written.
///
/// The field callbacks may fail (a network error): the first error stops the export and is
/// returned with the phase it happened in. On any failure after `out` was prepared, `out` is
/// removed again (it was missing, empty, or an asset that `force` replaces), so that a failed
/// export leaves no half-written folder without a manifest, which no later `force` could
/// replace.
pub fn export_asset(
    sdf: SdfBatch<'_>,
    materials: MaterialBatch<'_>,
    light: &Light,
    camera: Option<&Camera>,
    out: &Path,
    options: &ExportOptions,
) -> Result<ExportReport> {
    check_export_light(light)?;
    prepare_folder(out, options.force)?;
    let result = write_asset(sdf, materials, light, camera, out, options);
    if result.is_err() {
        let _ = std::fs::remove_dir_all(out);
    }
    result
}

/// An asset's light is the collocated flash or a point light (what its manifest and Mitsuba
/// scene can say); a spot's beam has no place there.
fn check_export_light(light: &Light) -> Result<()> {
    if matches!(light, Light::Spot { .. }) {
        anyhow::bail!(
            "an asset is exported under the collocated flash or a point light, not a spot light"
        );
    }
    Ok(())
}

/// The work of [`export_asset`] once `out` is prepared.
fn write_asset(
    sdf: SdfBatch<'_>,
    materials: MaterialBatch<'_>,
    light: &Light,
    camera: Option<&Camera>,
    out: &Path,
    options: &ExportOptions,
) -> Result<ExportReport> {
    let t0 = Instant::now();
    let extracted = extract_mesh(sdf, &options.extract).context("mesh extraction")?;
    let t1 = Instant::now();
    let unwrap_options = UnwrapOptions {
        texture_size: options.bake.size,
        ..options.unwrap.clone()
    };
    let uv = unwrap(&extracted.mesh, &unwrap_options).context("UV unwrapping")?;
    let t2 = Instant::now();
    let baked = bake_textures(&uv.mesh, materials, &options.bake).context("texture baking")?;
    let t3 = Instant::now();
    let alpha = &baked.textures.roughness.data;
    let mean_alpha = baked
        .coverage
        .iter()
        .zip(alpha)
        .filter(|(c, _)| **c == 1)
        .map(|(_, a)| *a as f64)
        .sum::<f64>()
        / baked.covered.max(1) as f64;

    writers::write_maps(out, &baked.textures)?;
    writers::write_obj_mtl(out, &uv.mesh, mean_alpha)?;
    gltf::write_glb(out, &uv.mesh, &baked.textures)?;
    if let Some(camera) = camera {
        writers::write_mitsuba_xml(out, camera, light, mean_alpha)?;
    }
    // PLY: the welded mesh with the field's materials at its vertices.
    let mut ply_mesh = extracted.mesh.clone();
    let normals = ply_mesh
        .normals
        .clone()
        .unwrap_or_else(|| ply_mesh.vertex_normals());
    ply_mesh.materials = Some(eval_materials(
        materials,
        &ply_mesh.positions,
        &normals,
        options.bake.chunk_points,
    )?);
    write_ply(&out.join(FILE_PLY), &ply_mesh)?;
    drop(ply_mesh);

    let (intensity, collocated) = match *light {
        Light::Collocated { intensity } => (intensity, true),
        Light::Point { intensity, .. } | Light::Spot { intensity, .. } => (intensity, false),
    };
    let manifest = AssetManifest {
        format: ASSET_FORMAT.into(),
        version: ASSET_VERSION,
        mesh: FILE_OBJ.into(),
        diffuse: FILE_DIFFUSE_EXR.into(),
        specular: FILE_SPECULAR_EXR.into(),
        roughness_alpha: FILE_ROUGHNESS_EXR.into(),
        glb: FILE_GLB.into(),
        mitsuba_scene: camera.map(|_| FILE_XML.into()),
        ply: FILE_PLY.into(),
        light_intensity: intensity,
        light_collocated: collocated,
        texture_size: options.bake.size,
        vertices: uv.mesh.num_vertices(),
        triangles: uv.mesh.num_triangles(),
        watertight: extracted.watertight,
        unwrap: uv.stats,
    };
    let path = out.join(FILE_MANIFEST);
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let t4 = Instant::now();
    Ok(ExportReport {
        folder: out.to_path_buf(),
        manifest,
        grid_dims: extracted.grid.dims,
        components: extracted.components,
        covered_texels: baked.covered,
        mean_alpha,
        seconds: [t1 - t0, t2 - t1, t3 - t2, t4 - t3].map(|d| d.as_secs_f64()),
    })
}

/// Evaluates the material field at points in parallel chunks, checking the batch sizes; the
/// field's first error stops the loop and is returned.
pub fn eval_materials(
    materials: MaterialBatch<'_>,
    points: &[glam::DVec3],
    normals: &[glam::DVec3],
    chunk: usize,
) -> Result<Vec<Material>> {
    use rayon::prelude::*;
    let chunk = chunk.max(1);
    // Collecting into a `Result` stops the parallel loop at the first error.
    let parts: Vec<Vec<Material>> = points
        .par_chunks(chunk)
        .zip(normals.par_chunks(chunk))
        .map(|(p, n)| materials(p, n))
        .collect::<Result<_>>()
        .context("evaluating the materials at the mesh vertices")?;
    let mut out = Vec::with_capacity(points.len());
    for (part, p) in parts.into_iter().zip(points.chunks(chunk)) {
        if part.len() != p.len() {
            bail!(
                "the material field returned {} materials for {} points",
                part.len(),
                p.len()
            );
        }
        out.extend(part);
    }
    Ok(out)
}

/// Reads and checks `dir/asset.json`. The error says clearly when the folder is not an asset.
pub fn read_manifest(dir: &Path) -> Result<AssetManifest> {
    if !dir.is_dir() {
        bail!("{} is not a folder", dir.display());
    }
    let path = dir.join(FILE_MANIFEST);
    if !path.is_file() {
        bail!(
            "{} is not an iron asset (no {FILE_MANIFEST}; create one with `iron export`)",
            dir.display()
        );
    }
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not valid JSON", path.display()))?;
    if value.get("format").and_then(|f| f.as_str()) != Some(ASSET_FORMAT) {
        bail!(
            "{} is not an iron asset manifest (its \"format\" is not \"{ASSET_FORMAT}\")",
            path.display()
        );
    }
    let manifest: AssetManifest = serde_json::from_value(value)
        .with_context(|| format!("{}: malformed iron asset manifest", path.display()))?;
    if manifest.version != ASSET_VERSION {
        bail!(
            "{}: asset version {} (this iron reads version {ASSET_VERSION})",
            path.display(),
            manifest.version
        );
    }
    Ok(manifest)
}

/// An ASSET folder loaded for rendering.
#[derive(Clone, Debug)]
pub struct Asset {
    pub manifest: AssetManifest,
    /// The textured mesh (vertices split at seams, per-vertex UVs and normals).
    pub mesh: TriMesh,
    /// The linear maps.
    pub textures: MaterialTextures,
}

impl Asset {
    /// The learned light as a collocated flash or, when it was not collocated, `None`.
    pub fn flash(&self) -> Option<Light> {
        self.manifest.light_collocated.then_some(Light::Collocated {
            intensity: self.manifest.light_intensity,
        })
    }
}

/// Reads an ASSET folder written by [`export_asset`]: its manifest, the OBJ with per-corner
/// attributes and the linear EXR maps (ready for `MaterialSource::Textured`).
pub fn read_asset(dir: &Path) -> Result<Asset> {
    let manifest = read_manifest(dir)?;
    let mesh = read_obj_with(&dir.join(&manifest.mesh), ObjVertices::Corners)?;
    if mesh.uvs.is_none() {
        bail!("{}: the asset mesh has no UVs", dir.display());
    }
    let textures = MaterialTextures {
        diffuse: read_exr(dir.join(&manifest.diffuse), ChannelMode::Rgb)?,
        specular: read_exr(dir.join(&manifest.specular), ChannelMode::AsStored)?,
        roughness: read_exr(dir.join(&manifest.roughness_alpha), ChannelMode::AsStored)?,
    };
    Ok(Asset {
        manifest,
        mesh,
        textures,
    })
}
