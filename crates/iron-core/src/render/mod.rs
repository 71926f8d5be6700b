//! The CPU reference renderer: direct lighting of a triangle mesh with IRON's rough-plastic
//! BRDF under a point light (the collocated flash, or anywhere with shadow rays).
//!
//! It renders the synthetic datasets' ground truth, the exported assets, and serves as the
//! oracle for the neural surface renderer. Output colours are **linear** radiance; rows are
//! rendered in parallel (rayon).

mod textures;

pub use textures::MaterialTextures;

use crate::brdf::{Material, RoughPlastic};
use crate::camera::{Camera, Ray};
use crate::geometry::TriMesh;
use crate::geometry::bvh::{Hit, MeshBvh};
use crate::image::Image;
use anyhow::{Result, bail};
use glam::DVec3;
use rayon::prelude::*;

/// Where the surface materials come from.
#[derive(Clone, Debug)]
pub enum MaterialSource {
    /// One material everywhere.
    Constant(Material),
    /// `TriMesh::materials`, interpolated barycentrically.
    PerVertex,
    /// Texture maps looked up through `TriMesh::uvs`.
    Textured(MaterialTextures),
}

/// A point light. Intensities are radiant intensities per RGB channel, so that a surface at
/// distance d receives irradiance `intensity / d²` (IRON's `light.txt` value, e.g. 20).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Light {
    /// The flash: a point light at the camera centre. No shadows are possible.
    Collocated { intensity: [f64; 3] },
    /// A point light anywhere; occlusion is tested with shadow rays.
    Point {
        position: DVec3,
        intensity: [f64; 3],
    },
}

impl Light {
    /// A grey collocated flash of the given intensity.
    pub fn flash(intensity: f64) -> Self {
        Self::Collocated {
            intensity: [intensity; 3],
        }
    }
}

/// Render settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderSettings {
    /// Supersampling: `n` x `n` stratified sub-pixel rays averaged (box filter). 1 means one ray
    /// through the pixel centre. AOVs always come from the pixel-centre ray.
    pub samples_per_axis: u32,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            samples_per_axis: 1,
        }
    }
}

/// Per-pixel ground truth from the pixel-centre ray; zero where it misses.
#[derive(Clone, Debug)]
pub struct Aovs {
    /// 1 where the pixel-centre ray hits the mesh (1 channel).
    pub mask: Image,
    /// Camera-space z-depth of the hit, world units (1 channel).
    pub depth: Image,
    /// Unit world-space shading normal, facing the camera (3 channels).
    pub normal: Image,
    /// Linear diffuse albedo (3 channels).
    pub diffuse_albedo: Image,
    /// Linear specular albedo (3 channels).
    pub specular_albedo: Image,
    /// GGX alpha (1 channel).
    pub roughness: Image,
    /// Diffuse part of the radiance (3 channels).
    pub diffuse: Image,
    /// Specular part of the radiance (3 channels).
    pub specular: Image,
}

/// A rendered view: linear colour plus AOVs.
#[derive(Clone, Debug)]
pub struct Rendering {
    pub color: Image,
    pub aovs: Aovs,
}

/// A mesh ready to render: BVH, smooth vertex normals and materials.
pub struct Scene {
    mesh: TriMesh,
    bvh: MeshBvh,
    normals: Vec<DVec3>,
    materials: MaterialSource,
    brdf: RoughPlastic,
}

/// Result of shading one ray.
#[derive(Clone, Copy, Debug, Default)]
struct Sample {
    diffuse: DVec3,
    specular: DVec3,
}

/// Offset of shadow-ray origins along the geometric normal, world units.
const SHADOW_EPSILON: f64 = 1e-6;

impl Scene {
    /// Builds the BVH; uses the mesh's normals or computes area-weighted vertex normals.
    /// Fails when the material source needs attributes the mesh lacks.
    pub fn new(mesh: TriMesh, materials: MaterialSource) -> Result<Self> {
        match &materials {
            MaterialSource::PerVertex => match &mesh.materials {
                Some(m) if m.len() == mesh.positions.len() => {}
                _ => {
                    bail!("the mesh has no per-vertex materials (give constant materials instead)")
                }
            },
            MaterialSource::Textured(_) => match &mesh.uvs {
                Some(uv) if uv.len() == mesh.positions.len() => {}
                _ => bail!("textured materials need per-vertex UVs, and the mesh has none"),
            },
            MaterialSource::Constant(_) => {}
        }
        let bvh = MeshBvh::new(&mesh)?;
        let normals = match &mesh.normals {
            Some(n) if n.len() == mesh.positions.len() => n.clone(),
            _ => mesh.vertex_normals(),
        };
        Ok(Self {
            mesh,
            bvh,
            normals,
            materials,
            brdf: RoughPlastic::iron(),
        })
    }

    /// The mesh being rendered.
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The first hit of a ray, if any.
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        self.bvh.intersect(ray, 0.0, f64::INFINITY)
    }

    /// Shading normal (unit, interpolated) and material at a hit.
    pub fn surface(&self, hit: &Hit) -> (DVec3, Material) {
        let tri = self.mesh.triangles[hit.triangle as usize];
        let b = hit.barycentric;
        let idx = tri.map(|v| v as usize);
        let n = (self.normals[idx[0]] * b[0]
            + self.normals[idx[1]] * b[1]
            + self.normals[idx[2]] * b[2])
            .normalize_or(hit.geometric_normal);
        let material = match &self.materials {
            MaterialSource::Constant(m) => *m,
            MaterialSource::PerVertex => {
                let m = self.mesh.materials.as_ref().expect("checked in Scene::new");
                interpolate_material(&[m[idx[0]], m[idx[1]], m[idx[2]]], b)
            }
            MaterialSource::Textured(t) => {
                let uv = self.mesh.uvs.as_ref().expect("checked in Scene::new");
                t.sample(uv[idx[0]] * b[0] + uv[idx[1]] * b[1] + uv[idx[2]] * b[2])
            }
        };
        (n, material)
    }

    fn shade(&self, ray: &Ray, hit: &Hit, light: &Light) -> (Sample, DVec3, Material) {
        let (mut n, material) = self.surface(hit);
        let x = ray.at(hit.t);
        let v = -ray.dir;
        // Two-sided: open meshes seen from behind shade like their front.
        let mut ng = hit.geometric_normal;
        if ng.dot(v) < 0.0 {
            ng = -ng;
            n = -n;
        }
        let sample = match *light {
            Light::Collocated { intensity } => {
                let e = DVec3::from(intensity) / (hit.t * hit.t + 1e-10);
                let f = self.brdf.eval_collocated(
                    n.dot(v),
                    material.diffuse,
                    material.specular,
                    material.roughness,
                );
                Sample {
                    diffuse: e * DVec3::from(f.diffuse),
                    specular: e * DVec3::from(f.specular),
                }
            }
            Light::Point {
                position,
                intensity,
            } => {
                let to_light = position - x;
                let d2 = to_light.length_squared();
                let wi = to_light / d2.sqrt();
                let origin = x + ng * SHADOW_EPSILON * if ng.dot(wi) >= 0.0 { 1.0 } else { -1.0 };
                let shadow = Ray { origin, dir: wi };
                if ng.dot(wi) <= 0.0
                    || self
                        .bvh
                        .occluded(&shadow, (position - origin).length() * (1.0 - 1e-9))
                {
                    Sample::default()
                } else {
                    let e = DVec3::from(intensity) / (d2 + 1e-10);
                    let f = self.brdf.eval(
                        n,
                        v,
                        wi,
                        material.diffuse,
                        material.specular,
                        material.roughness,
                    );
                    Sample {
                        diffuse: e * DVec3::from(f.diffuse),
                        specular: e * DVec3::from(f.specular),
                    }
                }
            }
        };
        (sample, n, material)
    }

    /// Renders one view: linear colour (black background) and the AOVs.
    pub fn render(&self, camera: &Camera, light: &Light, settings: &RenderSettings) -> Rendering {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let n = settings.samples_per_axis.max(1);
        let rows: Vec<Vec<PixelOut>> = (0..h)
            .into_par_iter()
            .map(|j| {
                (0..w)
                    .map(|i| {
                        let centre_ray = camera.pixel_ray(i as u32, j as u32);
                        let mut out = PixelOut::default();
                        let mut centre_sample = None;
                        if let Some(hit) = self.intersect(&centre_ray) {
                            let (s, normal, m) = self.shade(&centre_ray, &hit, light);
                            out.hit = true;
                            out.depth = camera.depth(centre_ray.at(hit.t));
                            out.normal = normal;
                            out.material = m;
                            out.parts = s;
                            centre_sample = Some(s);
                        }
                        out.color = if n == 1 {
                            centre_sample
                                .map(|s| s.diffuse + s.specular)
                                .unwrap_or(DVec3::ZERO)
                        } else {
                            let mut sum = DVec3::ZERO;
                            for sy in 0..n {
                                for sx in 0..n {
                                    let u = i as f64 + (sx as f64 + 0.5) / n as f64;
                                    let v = j as f64 + (sy as f64 + 0.5) / n as f64;
                                    let ray = camera.ray(u, v);
                                    if let Some(hit) = self.intersect(&ray) {
                                        let (s, _, _) = self.shade(&ray, &hit, light);
                                        sum += s.diffuse + s.specular;
                                    }
                                }
                            }
                            sum / (n * n) as f64
                        };
                        out
                    })
                    .collect()
            })
            .collect();
        assemble(rows, w, h)
    }
}

#[derive(Clone, Copy, Default)]
struct PixelOut {
    hit: bool,
    color: DVec3,
    depth: f64,
    normal: DVec3,
    material: Material,
    parts: Sample,
}

fn assemble(rows: Vec<Vec<PixelOut>>, w: usize, h: usize) -> Rendering {
    let mut color = Image::new(w, h, 3);
    let mut aovs = Aovs {
        mask: Image::new(w, h, 1),
        depth: Image::new(w, h, 1),
        normal: Image::new(w, h, 3),
        diffuse_albedo: Image::new(w, h, 3),
        specular_albedo: Image::new(w, h, 3),
        roughness: Image::new(w, h, 1),
        diffuse: Image::new(w, h, 3),
        specular: Image::new(w, h, 3),
    };
    let put3 = |img: &mut Image, x: usize, y: usize, v: DVec3| {
        img.pixel_mut(x, y).copy_from_slice(&v.as_vec3().to_array());
    };
    for (y, row) in rows.into_iter().enumerate() {
        for (x, p) in row.into_iter().enumerate() {
            put3(&mut color, x, y, p.color);
            if !p.hit {
                continue;
            }
            aovs.mask.pixel_mut(x, y)[0] = 1.0;
            aovs.depth.pixel_mut(x, y)[0] = p.depth as f32;
            put3(&mut aovs.normal, x, y, p.normal);
            put3(
                &mut aovs.diffuse_albedo,
                x,
                y,
                DVec3::from(p.material.diffuse),
            );
            put3(
                &mut aovs.specular_albedo,
                x,
                y,
                DVec3::from(p.material.specular),
            );
            aovs.roughness.pixel_mut(x, y)[0] = p.material.roughness as f32;
            put3(&mut aovs.diffuse, x, y, p.parts.diffuse);
            put3(&mut aovs.specular, x, y, p.parts.specular);
        }
    }
    Rendering { color, aovs }
}

/// Barycentric blend of three materials.
pub fn interpolate_material(m: &[Material; 3], b: [f64; 3]) -> Material {
    let mix = |f: &dyn Fn(&Material) -> f64| f(&m[0]) * b[0] + f(&m[1]) * b[1] + f(&m[2]) * b[2];
    Material {
        diffuse: std::array::from_fn(|c| mix(&|m| m.diffuse[c])),
        specular: std::array::from_fn(|c| mix(&|m| m.specular[c])),
        roughness: mix(&|m| m.roughness),
    }
}
