//! Built-in synthetic scenes: an analytic signed distance function (negative inside, world
//! units, object inside the unit sphere) and a procedural material for each point.
//!
//! Three levels of difficulty: `sphere` (constant material), `blob` (a smooth shape with
//! concavities and spatially-varying diffuse albedo), `frame` (thin bars and sharp edges with
//! spatially-varying diffuse albedo, specular albedo and roughness).

use crate::brdf::Material;
use glam::{DVec2, DVec3};

/// A built-in scene: geometry as an SDF plus a material field.
pub trait SyntheticScene: Sync + Send {
    /// Name used on the command line (`iron synth --scene NAME`).
    fn name(&self) -> &'static str;
    /// One-line description for `iron synth --help` and `gt_materials.json`.
    fn description(&self) -> &'static str;
    /// Signed distance (or a bound of it) in world units, negative inside.
    fn sdf(&self, p: DVec3) -> f64;
    /// Ground-truth material at a surface point.
    fn material(&self, p: DVec3) -> Material;
    /// Marching-cubes resolution (samples per axis over [-1, 1]^3) that resolves the shape.
    fn mesh_resolution(&self) -> usize {
        256
    }
}

/// All built-in scenes, easiest first.
pub fn builtin_scenes() -> Vec<Box<dyn SyntheticScene>> {
    vec![Box::new(Sphere), Box::new(Blob), Box::new(Frame)]
}

/// Looks a built-in scene up by name; the error lists the valid names.
pub fn scene_by_name(name: &str) -> anyhow::Result<Box<dyn SyntheticScene>> {
    let scenes = builtin_scenes();
    let names: Vec<&str> = scenes.iter().map(|s| s.name()).collect();
    let names = names.join(", ");
    scenes
        .into_iter()
        .find(|s| s.name() == name)
        .ok_or_else(|| anyhow::anyhow!("unknown scene '{name}' (built-in scenes: {names})"))
}

fn mix3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Polynomial smooth minimum (union with a blend of width `k`).
fn smooth_min(a: f64, b: f64, k: f64) -> f64 {
    let h = (0.5 + 0.5 * (b - a) / k).clamp(0.0, 1.0);
    b + (a - b) * h - k * h * (1.0 - h)
}

/// Smooth subtraction of `b` from `a`.
fn smooth_subtract(a: f64, b: f64, k: f64) -> f64 {
    -smooth_min(-a, b, k)
}

fn sd_box(p: DVec3, half: DVec3) -> f64 {
    let q = p.abs() - half;
    q.max(DVec3::ZERO).length() + q.max_element().min(0.0)
}

/// The easy scene: a sphere of radius 0.6 with one constant material.
pub struct Sphere;

impl Sphere {
    pub const RADIUS: f64 = 0.6;
    pub const MATERIAL: Material = Material {
        diffuse: [0.5, 0.3, 0.2],
        specular: [1.0; 3],
        roughness: 0.3,
    };
}

impl SyntheticScene for Sphere {
    fn name(&self) -> &'static str {
        "sphere"
    }
    fn description(&self) -> &'static str {
        "sphere of radius 0.6, constant material (diffuse 0.5,0.3,0.2; specular 1; roughness 0.3)"
    }
    fn sdf(&self, p: DVec3) -> f64 {
        p.length() - Self::RADIUS
    }
    fn material(&self, _p: DVec3) -> Material {
        Self::MATERIAL
    }
    fn mesh_resolution(&self) -> usize {
        192
    }
}

/// The medium scene: four smoothly merged lobes with a bowl-shaped dent (concave creases and a
/// concave cup), with colour bands and spots in the diffuse albedo, and grey specular albedo and
/// roughness varying smoothly over the surface.
pub struct Blob;

impl SyntheticScene for Blob {
    fn name(&self) -> &'static str {
        "blob"
    }
    fn description(&self) -> &'static str {
        "smooth four-lobed blob with a dent (concavities), banded and spotted diffuse albedo, \
         specular albedo 0.3-0.7 and roughness 0.18-0.45 varying smoothly"
    }
    fn sdf(&self, p: DVec3) -> f64 {
        let lobes = [
            (DVec3::new(0.0, 0.05, 0.0), 0.45),
            (DVec3::new(0.35, -0.2, 0.1), 0.3),
            (DVec3::new(-0.3, -0.15, 0.25), 0.28),
            (DVec3::new(-0.05, 0.35, -0.3), 0.25),
        ];
        let mut d = f64::INFINITY;
        for (c, r) in lobes {
            let s = (p - c).length() - r;
            d = if d.is_finite() {
                smooth_min(d, s, 0.12)
            } else {
                s
            };
        }
        // A bowl carved into the front (+z) face.
        let dent = (p - DVec3::new(0.1, 0.1, 0.62)).length() - 0.28;
        smooth_subtract(d, dent, 0.06)
    }
    fn material(&self, p: DVec3) -> Material {
        let band = 0.5 + 0.5 * (7.0 * (p.x + 0.6 * p.y) + 2.0 * (3.0 * p.z).sin()).sin();
        let base = mix3(
            [0.45, 0.18, 0.08],
            [0.09, 0.24, 0.42],
            smoothstep(0.2, 0.8, band),
        );
        let spot_pos = DVec3::new((9.0 * p.x).sin(), (9.0 * p.y).sin(), (9.0 * p.z).sin());
        let spots = smoothstep(0.75, 0.95, spot_pos.x * spot_pos.y * spot_pos.z + 0.5);
        // Specular albedo from 0.3 to 0.7 across x - z/2; roughness from 0.18 (top) to 0.45
        // (bottom), with a wave: both smooth and independent of the albedo pattern, and no
        // highlight saturates under the default flash (peak specular ~0.33 at alpha 0.18).
        let specular = 0.3 + 0.4 * smoothstep(-0.4, 0.4, p.x - 0.5 * p.z);
        let rough = 0.18 + 0.27 * smoothstep(-0.4, 0.5, -p.y + 0.15 * (4.0 * p.x).sin());
        Material {
            diffuse: mix3(base, [0.52, 0.49, 0.16], spots),
            specular: [specular; 3],
            roughness: rough,
        }
    }
}

/// The hard scene: a cube frame of thin square bars with sharp edges standing on a thin slab,
/// with a vertical fin; materials differ by part (shiny smooth bars, rough checkered slab,
/// fin with a roughness gradient).
pub struct Frame;

impl Frame {
    const BAR: f64 = 0.03;
    fn parts(p: DVec3) -> (f64, f64, f64) {
        // Box frame: the edges of a cube of half-size 0.4 centred at height 0.1.
        let q = p - DVec3::new(0.0, 0.1, 0.0);
        let b = DVec3::splat(0.4);
        let e = Self::BAR;
        let pa = q.abs() - b;
        let qq = (pa + DVec3::splat(e)).abs() - DVec3::splat(e);
        let f = |a: DVec3| a.max(DVec3::ZERO).length() + a.max_element().min(0.0);
        let frame = f(DVec3::new(pa.x, qq.y, qq.z))
            .min(f(DVec3::new(qq.x, pa.y, qq.z)))
            .min(f(DVec3::new(qq.x, qq.y, pa.z)));
        // Thin slab under it, overlapping the frame's bottom bars by 0.005.
        let slab = sd_box(
            p - DVec3::new(0.0, -0.33, 0.0),
            DVec3::new(0.62, 0.035, 0.5),
        );
        // Thin vertical fin inside the frame, rotated 30 degrees about y, standing on the slab.
        let (s, c) = 30f64.to_radians().sin_cos();
        let r = DVec3::new(c * p.x - s * p.z, p.y, s * p.x + c * p.z);
        let fin = sd_box(
            r - DVec3::new(0.0, -0.05, 0.0),
            DVec3::new(0.28, 0.25, 0.02),
        );
        (frame, slab, fin)
    }
}

impl SyntheticScene for Frame {
    fn name(&self) -> &'static str {
        "frame"
    }
    fn description(&self) -> &'static str {
        "cube frame of thin bars on a slab with a thin fin (thin parts, sharp edges); diffuse, \
         specular albedo and roughness vary by part and procedurally"
    }
    fn sdf(&self, p: DVec3) -> f64 {
        let (a, b, c) = Self::parts(p);
        a.min(b).min(c)
    }
    fn material(&self, p: DVec3) -> Material {
        let (frame, slab, fin) = Self::parts(p);
        if frame <= slab && frame <= fin {
            // Shiny bars whose colour shifts with height.
            let t = smoothstep(-0.3, 0.5, p.y);
            Material {
                diffuse: mix3([0.45, 0.08, 0.06], [0.55, 0.42, 0.1], t),
                specular: [0.9; 3],
                roughness: 0.08,
            }
        } else if slab <= fin {
            // Rough checkered slab.
            let cell = DVec2::new(p.x, p.z) * 5.0;
            let check = ((cell.x.floor() + cell.y.floor()) as i64).rem_euclid(2) as f64;
            Material {
                diffuse: mix3([0.12, 0.13, 0.15], [0.5, 0.5, 0.47], check),
                specular: [0.3 + 0.3 * check; 3],
                roughness: 0.45,
            }
        } else {
            // Fin with a roughness gradient from left to right.
            let t = smoothstep(-0.3, 0.3, p.x);
            Material {
                diffuse: [0.1, 0.5, 0.3],
                specular: [0.6; 3],
                roughness: 0.05 + 0.5 * t,
            }
        }
    }
    fn mesh_resolution(&self) -> usize {
        384
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every scene lies strictly inside the unit sphere, contains the origin's neighbourhood or
    /// at least some interior point, and its SDF is 1-Lipschitz-ish (a distance bound), so
    /// marching cubes and sphere tracing behave.
    #[test]
    fn scenes_fit_in_the_unit_sphere_and_are_distance_bounds() {
        let mut rng_state = 12345u64;
        let mut next = || {
            rng_state = rng_state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng_state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for scene in builtin_scenes() {
            let mut inside = 0;
            for _ in 0..20000 {
                let p = DVec3::new(next(), next(), next());
                let d = scene.sdf(p);
                if d < 0.0 {
                    inside += 1;
                    assert!(
                        p.length() < 0.95,
                        "{}: inside point {p:?} too close to the unit sphere",
                        scene.name()
                    );
                }
                let q = p + DVec3::new(next(), next(), next()) * 0.01;
                let lip = (scene.sdf(q) - d).abs() / (q - p).length();
                assert!(
                    lip <= 1.0 + 1e-6,
                    "{}: SDF not 1-Lipschitz ({lip})",
                    scene.name()
                );
                let m = scene.material(p);
                assert!(
                    m.roughness > 0.0
                        && m.diffuse
                            .iter()
                            .chain(m.specular.iter())
                            .all(|v| (0.0..=1.0).contains(v))
                );
            }
            assert!(
                inside > 100,
                "{}: only {inside} samples inside",
                scene.name()
            );
        }
    }

    #[test]
    fn unknown_scene_lists_the_valid_names() {
        let e = scene_by_name("teapot").err().unwrap().to_string();
        assert!(
            e.contains("sphere") && e.contains("blob") && e.contains("frame"),
            "{e}"
        );
    }
}
