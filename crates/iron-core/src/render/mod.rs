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
    /// A point light whose beam falls off away from its unit `axis` (a flash's LED, in the
    /// synthetic captures of [`crate::synth::capture`]): the intensity towards a point is
    /// `intensity · max(cos θ, 0)^exponent`, θ the angle between `axis` and the direction from
    /// the light to the point. Occlusion as for `Point`.
    Spot {
        position: DVec3,
        axis: DVec3,
        intensity: [f64; 3],
        exponent: f64,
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
    /// Radiance of a constant environment lighting the object besides the light (a dim room;
    /// 0: a dark room). Rays that miss the object stay black: the environment is seen only
    /// through what it lights.
    pub ambient: f64,
    /// Directions sampled per pixel for the environment (cosine-weighted, with shadow rays),
    /// split evenly over the `samples_per_axis`² sub-pixel rays (at least one each): the
    /// environment's light is smooth across a pixel, so supersampling need not multiply its
    /// cost. The pixel-centre ray of the AOVs uses all of them.
    pub ambient_samples: u32,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self {
            samples_per_axis: 1,
            ambient: 0.0,
            ambient_samples: 64,
        }
    }
}

/// The draws of the environment's directions at a shading point.
const STREAM_AMBIENT: u64 = 0x616d_6269_656e_7431;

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

    /// What a constant environment of radiance `radiance` reflects from `x` towards `v`:
    /// `radiance · ∫ f(v, w) cos θ_w V(w) dw` over the hemisphere of `n`, estimated with
    /// `samples` cosine-weighted directions (seeded by the point, so a render is reproducible)
    /// and shadow rays for the visibility `V`.
    #[allow(clippy::too_many_arguments)]
    fn ambient_sample(
        &self,
        x: DVec3,
        ng: DVec3,
        n: DVec3,
        v: DVec3,
        material: &Material,
        radiance: f64,
        samples: u32,
    ) -> Sample {
        use rand::Rng;
        let seed = x.x.to_bits() ^ x.y.to_bits().rotate_left(21) ^ x.z.to_bits().rotate_left(42);
        let mut rng = crate::rng::stream_rng(seed, STREAM_AMBIENT, 0);
        // An orthonormal frame around n.
        let t = if n.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
        let b1 = n.cross(t).normalize();
        let b2 = n.cross(b1);
        let mut sum = Sample::default();
        for _ in 0..samples.max(1) {
            let (u1, u2): (f64, f64) = (rng.random(), rng.random());
            let r = u1.sqrt();
            let phi = std::f64::consts::TAU * u2;
            let cos = (1.0 - u1).max(0.0).sqrt();
            let w = (b1 * (r * phi.cos()) + b2 * (r * phi.sin()) + n * cos).normalize();
            if cos <= 1e-8 || ng.dot(w) <= 0.0 {
                continue;
            }
            let shadow = Ray {
                origin: x + ng * SHADOW_EPSILON,
                dir: w,
            };
            if self.bvh.occluded(&shadow, f64::INFINITY) {
                continue;
            }
            let f = self.brdf.eval(
                n,
                v,
                w,
                material.diffuse,
                material.specular,
                material.roughness,
            );
            // eval is f·cos; the pdf of a cosine-weighted direction is cos/π.
            let scale = std::f64::consts::PI / cos;
            sum.diffuse += DVec3::from(f.diffuse) * scale;
            sum.specular += DVec3::from(f.specular) * scale;
        }
        let k = radiance / f64::from(samples.max(1));
        Sample {
            diffuse: sum.diffuse * k,
            specular: sum.specular * k,
        }
    }

    fn shade(
        &self,
        ray: &Ray,
        hit: &Hit,
        light: &Light,
        settings: &RenderSettings,
    ) -> (Sample, DVec3, Material) {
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
            } => self.point_sample(x, ng, n, v, &material, position, DVec3::from(intensity)),
            Light::Spot {
                position,
                axis,
                intensity,
                exponent,
            } => {
                let beam = axis.dot((x - position).normalize_or_zero()).max(0.0);
                let towards = DVec3::from(intensity) * beam.powf(exponent);
                self.point_sample(x, ng, n, v, &material, position, towards)
            }
        };
        let sample = if settings.ambient > 0.0 {
            let a = self.ambient_sample(
                x,
                ng,
                n,
                v,
                &material,
                settings.ambient,
                settings.ambient_samples,
            );
            Sample {
                diffuse: sample.diffuse + a.diffuse,
                specular: sample.specular + a.specular,
            }
        } else {
            sample
        };
        (sample, n, material)
    }

    /// The light a point light at `position` sends towards `x` with radiant intensity
    /// `intensity` (per channel), reflected towards `v`; black when `x` faces away or is in
    /// shadow.
    #[allow(clippy::too_many_arguments)]
    fn point_sample(
        &self,
        x: DVec3,
        ng: DVec3,
        n: DVec3,
        v: DVec3,
        material: &Material,
        position: DVec3,
        intensity: DVec3,
    ) -> Sample {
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
            return Sample::default();
        }
        let e = intensity / (d2 + 1e-10);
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

    /// Renders one view: linear colour (black background) and the AOVs.
    pub fn render(&self, camera: &Camera, light: &Light, settings: &RenderSettings) -> Rendering {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let n = settings.samples_per_axis.max(1);
        let sub_pixel = RenderSettings {
            ambient_samples: settings.ambient_samples.div_ceil(n * n).max(1),
            ..*settings
        };
        let rows: Vec<Vec<PixelOut>> = (0..h)
            .into_par_iter()
            .map(|j| {
                (0..w)
                    .map(|i| {
                        let centre_ray = camera.pixel_ray(i as u32, j as u32);
                        let mut out = PixelOut::default();
                        let mut centre_sample = None;
                        if let Some(hit) = self.intersect(&centre_ray) {
                            let (s, normal, m) = self.shade(&centre_ray, &hit, light, settings);
                            out.hit = true;
                            out.depth = camera.depth(centre_ray.at(hit.t));
                            out.normal = normal;
                            out.material = m;
                            out.parts = s;
                            centre_sample = Some(s);
                        }
                        out.color = if n == 1 {
                            centre_sample.map_or(DVec3::ZERO, |s| s.diffuse + s.specular)
                        } else {
                            let mut sum = DVec3::ZERO;
                            for sy in 0..n {
                                for sx in 0..n {
                                    let u = i as f64 + (sx as f64 + 0.5) / n as f64;
                                    let v = j as f64 + (sy as f64 + 0.5) / n as f64;
                                    let ray = camera.ray(u, v);
                                    if let Some(hit) = self.intersect(&ray) {
                                        let (s, _, _) = self.shade(&ray, &hit, light, &sub_pixel);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::icosphere;
    use glam::DVec2;

    /// A square floor z = 0 of half-size 2 (normal +z) and a small square blocker above it.
    fn floor_with_blocker() -> TriMesh {
        let q = |c: DVec3, h: f64, base: u32| {
            let p = vec![
                c + DVec3::new(-h, -h, 0.0),
                c + DVec3::new(h, -h, 0.0),
                c + DVec3::new(h, h, 0.0),
                c + DVec3::new(-h, h, 0.0),
            ];
            (
                p,
                vec![[base, base + 1, base + 2], [base, base + 2, base + 3]],
            )
        };
        let (mut p, mut t) = q(DVec3::ZERO, 2.0, 0);
        let (p2, t2) = q(DVec3::new(0.5, 0.0, 0.5), 0.1, 4);
        p.extend(p2);
        t.extend(t2);
        TriMesh::new(p, t)
    }

    fn material() -> Material {
        Material {
            diffuse: [0.6, 0.4, 0.2],
            specular: [0.8; 3],
            roughness: 0.2,
        }
    }

    #[test]
    fn point_light_matches_the_closed_form_and_casts_shadows() {
        let scene = Scene::new(floor_with_blocker(), MaterialSource::Constant(material())).unwrap();
        let camera = Camera::look_at(
            DVec3::new(0.0, -0.2, 3.0),
            DVec3::ZERO,
            DVec3::Y,
            60.0,
            64,
            64,
        );
        let light_pos = DVec3::new(1.0, 0.0, 1.0);
        let light = Light::Point {
            position: light_pos,
            intensity: [5.0, 4.0, 3.0],
        };
        let r = scene.render(&camera, &light, &RenderSettings::default());
        let brdf = RoughPlastic::iron();
        let (mut lit, mut shadowed) = (0, 0);
        for j in 0..64 {
            for i in 0..64 {
                let ray = camera.pixel_ray(i, j);
                let Some(hit) = scene.intersect(&ray) else {
                    continue;
                };
                let x = ray.at(hit.t);
                let px = DVec3::from_slice(
                    &r.color
                        .pixel(i as usize, j as usize)
                        .iter()
                        .map(|&v| v as f64)
                        .collect::<Vec<_>>(),
                );
                if x.z.abs() > 1e-9 {
                    continue; // the blocker itself
                }
                // The blocker's shadow: the segment from x to the light crosses z = 0.5 inside it.
                let s = x + (light_pos - x) * (0.5 / light_pos.z);
                let in_shadow = (s.x - 0.5).abs() < 0.1 && s.y.abs() < 0.1;
                if in_shadow {
                    shadowed += 1;
                    assert_eq!(px, DVec3::ZERO, "pixel {i},{j} should be in shadow");
                } else {
                    lit += 1;
                    let d = light_pos - x;
                    let wi = d.normalize();
                    let m = material();
                    let f = brdf
                        .eval(DVec3::Z, -ray.dir, wi, m.diffuse, m.specular, m.roughness)
                        .total();
                    let expected = DVec3::new(5.0, 4.0, 3.0) / d.length_squared() * DVec3::from(f);
                    assert!(
                        (px - expected).length() <= 1e-5 * expected.length() + 1e-6,
                        "pixel {i},{j}: {px} vs {expected}"
                    );
                }
            }
        }
        assert!(
            lit > 1000 && shadowed > 10,
            "lit {lit}, shadowed {shadowed}"
        );
    }

    #[test]
    fn collocated_flash_equals_a_point_light_at_the_camera() {
        let scene = Scene::new(icosphere(0.7, 4), MaterialSource::Constant(material())).unwrap();
        let camera = Camera::look_at(
            DVec3::new(0.3, 0.4, 2.5),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            48,
            48,
        );
        let flash = scene.render(&camera, &Light::flash(7.0), &RenderSettings::default());
        let point = scene.render(
            &camera,
            &Light::Point {
                position: camera.center(),
                intensity: [7.0; 3],
            },
            &RenderSettings::default(),
        );
        let mut max_rel: f64 = 0.0;
        for (a, b) in flash.color.data.iter().zip(&point.color.data) {
            // Grazing pixels may differ by the cosine clamp of the collocated path.
            if *a > 1e-3 {
                max_rel = max_rel.max(((a - b) / a).abs() as f64);
            }
        }
        assert!(max_rel < 1e-4, "max relative difference {max_rel}");
        assert_eq!(flash.aovs.mask, point.aovs.mask);
        let covered = flash.aovs.mask.data.iter().filter(|&&m| m > 0.5).count();
        assert!(covered > 500);

        // A spot at the camera centre along its axis: the point light times cos(θ)^k, θ the
        // angle of each pixel's ray from the axis.
        let exponent = 3.5;
        let spot = scene.render(
            &camera,
            &Light::Spot {
                position: camera.center(),
                axis: camera.forward(),
                intensity: [7.0; 3],
                exponent,
            },
            &RenderSettings::default(),
        );
        let mut checked = 0;
        for j in 0..48 {
            for i in 0..48 {
                let (p, s) = (point.color.pixel(i, j)[1], spot.color.pixel(i, j)[1]);
                if p > 1e-3 {
                    let cos = camera
                        .forward()
                        .dot(camera.pixel_ray(i as u32, j as u32).dir);
                    let want = f64::from(p) * cos.powf(exponent);
                    assert!(
                        (f64::from(s) / want - 1.0).abs() < 1e-5,
                        "({i}, {j}): {s} vs {want}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 500);
    }

    /// The environment's light on a convex sphere (nothing occludes it) against an independent
    /// quadrature of the BRDF over the hemisphere, with one ray per pixel and with 3 x 3
    /// sub-pixel rays sharing the pixel's directions; linear in the radiance; black background.
    #[test]
    fn ambient_light_matches_a_quadrature_of_the_brdf() {
        let scene = Scene::new(icosphere(0.7, 5), MaterialSource::Constant(material())).unwrap();
        let camera = Camera::look_at(
            DVec3::new(0.0, 0.0, 3.0),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            24,
            24,
        );
        let settings = |ambient| RenderSettings {
            ambient,
            ambient_samples: 1024,
            ..RenderSettings::default()
        };
        let dark = Light::flash(0.0);
        let one = scene.render(&camera, &dark, &settings(0.5));
        let two = scene.render(&camera, &dark, &settings(1.0));
        // 3 x 3 sub-pixel rays share the pixel's directions (114 each).
        let supersampled = RenderSettings {
            samples_per_axis: 3,
            ..settings(1.0)
        };
        let three = scene.render(&camera, &dark, &supersampled);
        let brdf = RoughPlastic::iron();
        let m = material();
        let mut checked = 0;
        for (i, j) in [(12, 12), (8, 14), (15, 9)] {
            let ray = camera.pixel_ray(i, j);
            let hit = scene.intersect(&ray).unwrap();
            let (n, _) = scene.surface(&hit);
            let v = -ray.dir;
            // Midpoint rule over (θ, φ) of the hemisphere of n: ∫ f·cos dω.
            let t = if n.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
            let (b1, b2) = (n.cross(t).normalize(), n.cross(n.cross(t).normalize()));
            let (nt, np) = (400, 400);
            let mut reference = 0.0;
            for a in 0..nt {
                let theta = (a as f64 + 0.5) / nt as f64 * std::f64::consts::FRAC_PI_2;
                for b in 0..np {
                    let phi = (b as f64 + 0.5) / np as f64 * std::f64::consts::TAU;
                    let w = b1 * (theta.sin() * phi.cos())
                        + b2 * (theta.sin() * phi.sin())
                        + n * theta.cos();
                    let f = brdf.eval(n, v, w, m.diffuse, m.specular, m.roughness);
                    let d_omega = theta.sin()
                        * (std::f64::consts::FRAC_PI_2 / nt as f64)
                        * (std::f64::consts::TAU / np as f64);
                    reference += (f.diffuse[1] + f.specular[1]) * d_omega;
                }
            }
            let got = f64::from(two.color.pixel(i as usize, j as usize)[1]);
            assert!(
                (got / reference - 1.0).abs() < 0.05,
                "({i}, {j}): {got} vs {reference}"
            );
            let sub = f64::from(three.color.pixel(i as usize, j as usize)[1]);
            assert!(
                (sub / reference - 1.0).abs() < 0.05,
                "({i}, {j}) supersampled: {sub} vs {reference}"
            );
            let half = f64::from(one.color.pixel(i as usize, j as usize)[1]);
            assert!((2.0 * half / got - 1.0).abs() < 1e-6);
            checked += 1;
        }
        assert_eq!(checked, 3);
        assert_eq!(two.color.pixel(0, 0), &[0.0; 3]);
    }

    #[test]
    fn supersampling_blends_silhouette_pixels_and_keeps_the_interior() {
        let scene = Scene::new(icosphere(0.7, 5), MaterialSource::Constant(material())).unwrap();
        let camera = Camera::look_at(
            DVec3::new(0.0, 0.0, 3.0),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            40,
            40,
        );
        let one = scene.render(
            &camera,
            &Light::flash(10.0),
            &RenderSettings {
                samples_per_axis: 1,
                ..RenderSettings::default()
            },
        );
        let four = scene.render(
            &camera,
            &Light::flash(10.0),
            &RenderSettings {
                samples_per_axis: 4,
                ..RenderSettings::default()
            },
        );
        let centre = |img: &Image| img.pixel(20, 20)[0];
        assert!((centre(&one.color) - centre(&four.color)).abs() < 1e-2 * centre(&one.color));
        // Some silhouette pixel is partially covered: strictly between black and its neighbours.
        let partial = (0..40).any(|i| {
            let v = four.color.pixel(i, 20)[0];
            v > 0.0 && one.aovs.mask.pixel(i, 20)[0] == 0.0
        });
        assert!(
            partial,
            "no partially covered pixel outside the centre-ray mask"
        );
        assert_eq!(one.aovs.mask, four.aovs.mask);
    }

    #[test]
    fn per_vertex_and_textured_materials_interpolate() {
        let mut mesh = TriMesh::new(
            vec![
                DVec3::new(-1.0, -1.0, 0.0),
                DVec3::new(1.0, -1.0, 0.0),
                DVec3::new(0.0, 1.0, 0.0),
            ],
            vec![[0, 1, 2]],
        );
        let mats = [0.0, 0.5, 1.0].map(|v| Material {
            diffuse: [v; 3],
            specular: [v; 3],
            roughness: 0.1 + v,
        });
        mesh.materials = Some(mats.to_vec());
        mesh.uvs = Some(vec![
            DVec2::new(0.0, 0.0),
            DVec2::new(1.0, 0.0),
            DVec2::new(0.5, 1.0),
        ]);
        let scene = Scene::new(mesh.clone(), MaterialSource::PerVertex).unwrap();
        let ray = Ray {
            origin: DVec3::new(0.0, 0.0, 1.0),
            dir: -DVec3::Z,
        };
        let hit = scene.intersect(&ray).unwrap();
        let (_, m) = scene.surface(&hit);
        let b = hit.barycentric;
        let expected = 0.5 * b[1] + 1.0 * b[2];
        assert!(
            (m.diffuse[0] - expected).abs() < 1e-12 && (m.roughness - 0.1 - expected).abs() < 1e-12
        );
        // A texture whose diffuse equals u: the hit at x = 0 has u = 0.5.
        let tex = MaterialTextures {
            diffuse: Image::from_fn(64, 64, 3, |x, _, _| (x as f32 + 0.5) / 64.0),
            specular: Image::new(1, 1, 1),
            roughness: Image::filled(1, 1, &[0.25]),
        };
        let scene = Scene::new(mesh, MaterialSource::Textured(tex)).unwrap();
        let (_, m) = scene.surface(&scene.intersect(&ray).unwrap());
        assert!(
            (m.diffuse[0] - 0.5).abs() < 1e-6 && (m.roughness - 0.25).abs() < 1e-6,
            "{m:?}"
        );
        assert!(
            Scene::new(
                TriMesh::new(vec![DVec3::ZERO; 3], vec![[0, 1, 2]]),
                MaterialSource::PerVertex
            )
            .is_err()
        );
    }
}
