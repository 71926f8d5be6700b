//! Texture baking: the material field evaluated at the 3D point of every texel covered by a
//! triangle in UV space, then dilated past the chart borders.
//!
//! - A texel is covered when its centre `((x + 0.5) / W, 1 − (y + 0.5) / H)` (OBJ UVs; image
//!   row 0 is the top, v = 1) lies in a triangle's UV footprint (inclusive edges). Its 3D point
//!   and normal are the barycentric interpolation of that triangle's positions and vertex
//!   normals (renormalized).
//! - The field is called on at most `chunk_points` points at a time, in parallel, and the
//!   covered texels are processed in bounded groups, so memory is the maps plus a `u32`
//!   triangle index per texel.
//! - **Dilation**: `dilation_texels` passes, each filling the empty texels next to filled ones
//!   (8-neighbourhood) with their average, so bilinear lookups and mip-maps near a chart border
//!   only see values from that chart. Texels still empty afterwards get the mean of the covered
//!   texels, so coarse mip levels average to plausible values instead of black.
//!
//! All maps are **linear**: diffuse and specular albedo (RGB) and the GGX alpha (grey).

use crate::brdf::Material;
use crate::geometry::TriMesh;
use crate::image::Image;
use crate::render::MaterialTextures;
use anyhow::{Context, Result, bail, ensure};
use glam::{DVec2, DVec3};
use rayon::prelude::*;

/// A material field evaluated on a batch of surface points and their unit outward normals
/// (world units); it must return one [`Material`] per point (linear albedos, GGX alpha), or an
/// error (a network that failed): the first error stops the bake and reaches the caller. The
/// material networks are wrapped this way.
pub type MaterialBatch<'a> = &'a (dyn Fn(&[DVec3], &[DVec3]) -> Result<Vec<Material>> + Sync);

/// Options of [`bake_textures`].
#[derive(Clone, Debug, PartialEq)]
pub struct BakeOptions {
    /// Texture width and height in texels (IRON: 2048).
    pub size: usize,
    /// Dilation passes (texels grown past chart borders).
    pub dilation_texels: usize,
    /// Most points per call of the material field.
    pub chunk_points: usize,
}

impl Default for BakeOptions {
    fn default() -> Self {
        Self {
            size: 2048,
            dilation_texels: 8,
            chunk_points: 1 << 14,
        }
    }
}

/// Baked maps and which texels the charts cover.
#[derive(Clone, Debug)]
pub struct BakedTextures {
    /// The linear maps, addressed by the mesh's OBJ-convention UVs.
    pub textures: MaterialTextures,
    /// Per texel (row-major, row 0 at the top): 0 empty, 1 covered by a triangle, 2 filled by
    /// dilation, 3 filled with the mean.
    pub coverage: Vec<u8>,
    /// Number of covered texels.
    pub covered: usize,
}

/// Barycentric coordinates of `p` in the 2D triangle `(a, b, c)` (any orientation); `None` if
/// degenerate.
fn barycentric(p: DVec2, a: DVec2, b: DVec2, c: DVec2) -> Option<[f64; 3]> {
    let d = (b - a).perp_dot(c - a);
    if d.abs() < 1e-300 {
        return None;
    }
    let w1 = (p - a).perp_dot(c - a) / d;
    let w2 = (b - a).perp_dot(p - a) / d;
    Some([1.0 - w1 - w2, w1, w2])
}

/// For every texel, the triangle whose UV footprint contains its centre (`u32::MAX` if none).
pub fn rasterize_triangle_ids(mesh: &TriMesh, size: usize) -> Result<Vec<u32>> {
    let Some(uvs) = &mesh.uvs else {
        bail!("the mesh has no UVs to bake into");
    };
    let s = size as f64;
    let mut ids = vec![u32::MAX; size * size];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        // Texel-space coordinates: x = u·W, y = (1 − v)·H; texel centres at integers + 0.5.
        let [a, b, c] = tri.map(|v| {
            let uv = uvs[v as usize];
            DVec2::new(uv.x * s, (1.0 - uv.y) * s)
        });
        let lo = a.min(b).min(c);
        let hi = a.max(b).max(c);
        let x0 = (lo.x - 0.5).ceil().max(0.0) as usize;
        let y0 = (lo.y - 0.5).ceil().max(0.0) as usize;
        let x1 = ((hi.x - 0.5).floor().min(s - 1.0)).max(-1.0);
        let y1 = ((hi.y - 0.5).floor().min(s - 1.0)).max(-1.0);
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
                if let Some(w) = barycentric(p, a, b, c)
                    && w.iter().all(|&w| w >= -1e-9)
                {
                    ids[y * size + x] = t as u32;
                }
            }
        }
    }
    Ok(ids)
}

/// The 3D point and unit normal of the texel centre `(x, y)` in triangle `t`.
fn texel_point(
    mesh: &TriMesh,
    normals: &[DVec3],
    t: usize,
    x: usize,
    y: usize,
    size: usize,
) -> (DVec3, DVec3) {
    let uvs = mesh.uvs.as_ref().expect("checked by the caller");
    let tri = mesh.triangles[t];
    let s = size as f64;
    let [a, b, c] = tri.map(|v| {
        let uv = uvs[v as usize];
        DVec2::new(uv.x * s, (1.0 - uv.y) * s)
    });
    let p = DVec2::new(x as f64 + 0.5, y as f64 + 0.5);
    let w = barycentric(p, a, b, c).unwrap_or([1.0 / 3.0; 3]);
    let w = w.map(|v| v.max(0.0));
    let sum: f64 = w.iter().sum();
    let w = w.map(|v| v / sum);
    let [pa, pb, pc] = mesh.triangle_positions(t);
    let pos = pa * w[0] + pb * w[1] + pc * w[2];
    let n = normals[tri[0] as usize] * w[0]
        + normals[tri[1] as usize] * w[1]
        + normals[tri[2] as usize] * w[2];
    let n = n.try_normalize().unwrap_or_else(|| mesh.face_normal(t));
    (pos, n)
}

/// Bakes the material field into `size`² maps for `mesh`'s UVs (see the module docs). Fails
/// with the field's first error, or when it returns wrong batch sizes or non-finite values.
pub fn bake_textures(
    mesh: &TriMesh,
    materials: MaterialBatch<'_>,
    options: &BakeOptions,
) -> Result<BakedTextures> {
    mesh.validate()?;
    ensure!(options.size >= 2, "texture size must be at least 2");
    let size = options.size;
    let ids = rasterize_triangle_ids(mesh, size)?;
    let normals = match &mesh.normals {
        Some(n) => n.clone(),
        None => mesh.vertex_normals(),
    };
    let covered_idx: Vec<u32> = (0..ids.len() as u32)
        .filter(|&i| ids[i as usize] != u32::MAX)
        .collect();
    ensure!(
        !covered_idx.is_empty(),
        "no texel is covered by the mesh's UV triangles"
    );
    // 7 linear channels: diffuse RGB, specular RGB, alpha.
    let mut values = vec![0f32; ids.len() * 7];
    let chunk = options.chunk_points.max(1);
    let group = chunk * rayon::current_num_threads().max(1) * 2;
    for part in covered_idx.chunks(group) {
        // Collecting into a `Result` stops the parallel loop at the first error.
        let results: Vec<Vec<Material>> = part
            .par_chunks(chunk)
            .map(|c| {
                let (pts, nrm): (Vec<DVec3>, Vec<DVec3>) = c
                    .iter()
                    .map(|&i| {
                        let i = i as usize;
                        texel_point(mesh, &normals, ids[i] as usize, i % size, i / size, size)
                    })
                    .unzip();
                let m = materials(&pts, &nrm).context("baking the materials")?;
                ensure!(
                    m.len() == pts.len(),
                    "the material field returned {} materials for {} points",
                    m.len(),
                    pts.len()
                );
                Ok(m)
            })
            .collect::<Result<_>>()?;
        for (c, r) in part.chunks(chunk).zip(results) {
            for (&i, m) in c.iter().zip(r) {
                let v = &mut values[i as usize * 7..i as usize * 7 + 7];
                for k in 0..3 {
                    v[k] = m.diffuse[k] as f32;
                    v[3 + k] = m.specular[k] as f32;
                }
                v[6] = m.roughness as f32;
                if v.iter().any(|x| !x.is_finite()) {
                    bail!("the material field returned a non-finite value {m:?}");
                }
            }
        }
    }
    let mut coverage: Vec<u8> = ids.iter().map(|&i| u8::from(i != u32::MAX)).collect();
    drop(ids);
    dilate(&mut values, &mut coverage, size, 7, options.dilation_texels);
    // The mean of covered texels for whatever dilation did not reach.
    let mut mean = [0f64; 7];
    for i in &covered_idx {
        for k in 0..7 {
            mean[k] += values[*i as usize * 7 + k] as f64;
        }
    }
    let mean = mean.map(|m| (m / covered_idx.len() as f64) as f32);
    for (i, c) in coverage.iter_mut().enumerate() {
        if *c == 0 {
            *c = 3;
            values[i * 7..i * 7 + 7].copy_from_slice(&mean);
        }
    }
    let split = |from: usize, n: usize| {
        let data = values
            .chunks_exact(7)
            .flat_map(|v| v[from..from + n].iter().copied())
            .collect();
        Image::from_data(size, size, n, data)
    };
    Ok(BakedTextures {
        textures: MaterialTextures {
            diffuse: split(0, 3)?,
            specular: split(3, 3)?,
            roughness: split(6, 1)?,
        },
        coverage,
        covered: covered_idx.len(),
    })
}

/// `passes` rounds of growing the filled region (`coverage != 0`) by one texel, each new texel
/// the average of its filled 8-neighbours; new texels are marked 2.
pub fn dilate(
    values: &mut [f32],
    coverage: &mut [u8],
    size: usize,
    channels: usize,
    passes: usize,
) {
    for _ in 0..passes {
        let updates: Vec<(usize, Vec<f32>)> = (0..size)
            .into_par_iter()
            .flat_map_iter(|y| {
                let values = &*values;
                let coverage = &*coverage;
                (0..size).filter_map(move |x| {
                    let i = y * size + x;
                    if coverage[i] != 0 {
                        return None;
                    }
                    let mut acc = vec![0f32; channels];
                    let mut n = 0;
                    for dy in -1i64..=1 {
                        for dx in -1i64..=1 {
                            let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                            if (dx, dy) == (0, 0)
                                || xx < 0
                                || yy < 0
                                || xx >= size as i64
                                || yy >= size as i64
                            {
                                continue;
                            }
                            let j = yy as usize * size + xx as usize;
                            if coverage[j] != 0 {
                                n += 1;
                                for k in 0..channels {
                                    acc[k] += values[j * channels + k];
                                }
                            }
                        }
                    }
                    (n > 0).then(|| (i, acc.into_iter().map(|a| a / n as f32).collect()))
                })
            })
            .collect();
        if updates.is_empty() {
            break;
        }
        for (i, v) in updates {
            values[i * channels..(i + 1) * channels].copy_from_slice(&v);
            coverage[i] = 2;
        }
    }
}
