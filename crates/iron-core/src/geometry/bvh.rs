//! Ray casts, shadow rays and closest-point queries on a triangle mesh, accelerated by the
//! bounding volume hierarchy of parry3d-f64 ([`parry3d_f64::partitioning::Bvh`], the successor
//! of its `Qbvh`). parry only supplies the tree and its best-first traversal; the primitive tests
//! are ours: a watertight ray-triangle test (Woop, Benthin and Wald 2013, in f64) that hits both
//! faces and returns barycentrics, and an exact point-triangle distance (Voronoi regions of the
//! triangle, Ericson 2005) that also handles degenerate triangles.

use super::TriMesh;
use crate::camera::Ray;
use anyhow::{Context, Result, bail};
use glam::DVec3;
use parry3d_f64::bounding_volume::Aabb;
use parry3d_f64::partitioning::{Bvh, BvhBuildStrategy, TraversalAction};
use parry3d_f64::query::PointQuery;

/// A ray hit (see [`MeshBvh::intersect`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit: the point is `ray.origin + t * ray.dir`.
    pub t: f64,
    /// Index of the triangle hit.
    pub triangle: u32,
    /// Barycentric weights of the triangle's three vertices (in index order), summing to 1.
    pub barycentric: [f64; 3],
    /// Unit right-hand normal of the triangle as stored (`(b - a) × (c - a)`), whichever side the
    /// ray came from: `dot(dir, n) > 0` means the ray hit the back face.
    pub geometric_normal: DVec3,
}

/// The closest surface point to a query (see [`MeshBvh::closest_point`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Closest {
    /// Closest point on the mesh surface.
    pub point: DVec3,
    /// Euclidean distance from the query to `point` (world units, unsigned).
    pub distance: f64,
    /// Triangle `point` lies on (one of them when several are equally close).
    pub triangle: u32,
}

/// A triangle mesh with a BVH over its triangles, for ray and distance queries. Immutable,
/// `Send + Sync`: share one between threads.
#[derive(Clone)]
pub struct MeshBvh {
    positions: Vec<DVec3>,
    triangles: Vec<[u32; 3]>,
    bvh: Bvh,
    /// Bounding sphere of the vertices (centre of the box, half its diagonal).
    centre: DVec3,
    radius: f64,
}

impl std::fmt::Debug for MeshBvh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshBvh")
            .field("vertices", &self.positions.len())
            .field("triangles", &self.triangles.len())
            .finish()
    }
}

impl MeshBvh {
    /// Builds the hierarchy. Fails on a mesh without triangles, with an index out of range or a
    /// non-finite position. Degenerate (zero-area) triangles are accepted: rays never hit them,
    /// closest-point queries treat them as segments or points.
    pub fn new(mesh: &TriMesh) -> Result<Self> {
        if mesh.triangles.is_empty() {
            bail!(
                "cannot build a BVH: the mesh has no triangles ({} vertices)",
                mesh.positions.len()
            );
        }
        mesh.validate()
            .context("cannot build a BVH on an invalid mesh")?;
        // Flat boxes (axis-aligned triangles) are fine for the traversal, but widen every box by
        // a hair so rounding in the slab test cannot reject a grazing hit.
        let scale = mesh.bounding_box().map_or(1.0, |(lo, hi)| {
            (hi - lo)
                .max_element()
                .max(lo.abs().max(hi.abs()).max_element())
        });
        let pad = DVec3::splat(1e-12 * scale.max(f64::MIN_POSITIVE));
        let leaves: Vec<Aabb> = (0..mesh.triangles.len())
            .map(|t| {
                let [a, b, c] = mesh.triangle_positions(t);
                Aabb::new(a.min(b).min(c) - pad, a.max(b).max(c) + pad)
            })
            .collect();
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &leaves);
        let (lo, hi) = mesh.bounding_box().unwrap_or_default();
        Ok(Self {
            positions: mesh.positions.clone(),
            triangles: mesh.triangles.clone(),
            bvh,
            centre: 0.5 * (lo + hi),
            radius: 0.5 * lo.distance(hi) * (1.0 + 1e-9) + pad.x,
        })
    }

    /// Number of triangles.
    pub fn num_triangles(&self) -> usize {
        self.triangles.len()
    }

    /// Corner positions of triangle `t` (panics if out of range).
    #[inline]
    pub fn triangle(&self, t: u32) -> [DVec3; 3] {
        self.triangles[t as usize].map(|v| self.positions[v as usize])
    }

    /// Nearest hit with `t_min <= t < t_max`, on either face of any triangle. `ray.dir` need not
    /// be normalized (`t` is in units of its length).
    pub fn intersect(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        if t_min.is_nan()
            || t_max.is_nan()
            || t_min >= t_max
            || !ray.origin.is_finite()
            || !ray.dir.is_finite()
        {
            return None;
        }
        // parry's box test only looks forward from the origin, so start the box ray at the
        // first parameter that matters (t_min, or where the ray can first meet the root box
        // when t_min is very negative) and shift its times back. Box costs are lower bounds used
        // only for pruning; `slack` keeps them conservative under the shift's rounding.
        let reach = (ray.origin.distance(self.centre) + self.radius) / ray.dir.length();
        let t_lo = t_min.max(-reach);
        if !t_lo.is_finite() {
            return None;
        }
        let pray = parry3d_f64::query::Ray::new(ray.origin + ray.dir * t_lo, ray.dir);
        let slack = 1e-9 * (reach.abs() + t_lo.abs());
        let found = self.bvh.find_best(
            t_max,
            |node, best| {
                let toi = node.cast_ray(&pray, best - t_lo);
                if toi == f64::MAX {
                    f64::MAX
                } else {
                    t_lo + toi - slack
                }
            },
            |leaf, _| {
                let (t, bary) = intersect_triangle(ray, self.triangle(leaf))?;
                (t >= t_min && t < t_max).then_some((t, bary))
            },
        );
        found.map(|(triangle, (t, barycentric))| {
            let [a, b, c] = self.triangle(triangle);
            Hit {
                t,
                triangle,
                barycentric,
                geometric_normal: (b - a).cross(c - a).normalize_or_zero(),
            }
        })
    }

    /// Whether anything is hit with `0 < t < t_max` (shadow rays; stops at the first hit found).
    /// Offset the origin off the surface it starts on to avoid self-shadowing.
    pub fn occluded(&self, ray: &Ray, t_max: f64) -> bool {
        if t_max.is_nan() || t_max <= 0.0 || !ray.origin.is_finite() || !ray.dir.is_finite() {
            return false;
        }
        // An unbounded ray: parry reports a missed box as f64::MAX, which must prune.
        let t_max = t_max.min(f64::MAX);
        let pray = parry3d_f64::query::Ray::new(ray.origin, ray.dir);
        let mut hit = false;
        self.bvh.traverse(|node| {
            if node.cast_ray(&pray, t_max) >= t_max {
                return TraversalAction::Prune;
            }
            if let Some(leaf) = node.leaf_data()
                && let Some((t, _)) = intersect_triangle(ray, self.triangle(leaf))
                && t > 0.0
                && t < t_max
            {
                hit = true;
                return TraversalAction::EarlyExit;
            }
            TraversalAction::Continue
        });
        hit
    }

    /// The closest point of the surface to `p`, by exact point-triangle distance.
    pub fn closest_point(&self, p: DVec3) -> Closest {
        let found = self.bvh.find_best(
            f64::INFINITY,
            |node, _| node.aabb().distance_to_local_point(p, true),
            |leaf, _| {
                let q = closest_point_on_triangle(p, self.triangle(leaf));
                Some((p.distance(q), q))
            },
        );
        match found {
            Some((triangle, (distance, point))) => Closest {
                point,
                distance,
                triangle,
            },
            // Only reachable for a non-finite query: fall back to a linear scan.
            None => self.closest_point_brute_force(p),
        }
    }

    /// [`MeshBvh::closest_point`] by testing every triangle (for tests and as a fallback).
    pub fn closest_point_brute_force(&self, p: DVec3) -> Closest {
        let mut best = Closest {
            point: self.triangle(0)[0],
            distance: f64::INFINITY,
            triangle: 0,
        };
        for t in 0..self.triangles.len() as u32 {
            let q = closest_point_on_triangle(p, self.triangle(t));
            let d = p.distance(q);
            if d < best.distance {
                best = Closest {
                    point: q,
                    distance: d,
                    triangle: t,
                };
            }
        }
        best
    }

    /// [`MeshBvh::intersect`] by testing every triangle (for tests).
    pub fn intersect_brute_force(&self, ray: &Ray, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for tri in 0..self.triangles.len() as u32 {
            let v = self.triangle(tri);
            if let Some((t, barycentric)) = intersect_triangle(ray, v)
                && t >= t_min
                && t < t_max
                && best.is_none_or(|b| t < b.t)
            {
                let geometric_normal = (v[1] - v[0]).cross(v[2] - v[0]).normalize_or_zero();
                best = Some(Hit {
                    t,
                    triangle: tri,
                    barycentric,
                    geometric_normal,
                });
            }
        }
        best
    }
}

/// Watertight ray-triangle intersection (Woop, Benthin and Wald, JCGT 2013) without culling:
/// `(t, barycentric)` for a hit anywhere on the line `origin + t dir` (any sign of `t`), `None` if
/// the line misses or the triangle is degenerate as seen along the ray. Edges shared by two
/// triangles are hit by at least one of them (no cracks between neighbours).
pub fn intersect_triangle(ray: &Ray, [a, b, c]: [DVec3; 3]) -> Option<(f64, [f64; 3])> {
    let d = ray.dir;
    let ad = d.abs();
    // kz: dominant axis of the direction; kx, ky the others, swapped to keep the winding.
    let kz = if ad.x >= ad.y && ad.x >= ad.z {
        0
    } else if ad.y >= ad.z {
        1
    } else {
        2
    };
    let (mut kx, mut ky) = ((kz + 1) % 3, (kz + 2) % 3);
    if d[kz] < 0.0 {
        std::mem::swap(&mut kx, &mut ky);
    }
    if d[kz] == 0.0 {
        return None;
    }
    let (sx, sy, sz) = (d[kx] / d[kz], d[ky] / d[kz], 1.0 / d[kz]);
    let (pa, pb, pc) = (a - ray.origin, b - ray.origin, c - ray.origin);
    let (ax, ay) = (pa[kx] - sx * pa[kz], pa[ky] - sy * pa[kz]);
    let (bx, by) = (pb[kx] - sx * pb[kz], pb[ky] - sy * pb[kz]);
    let (cx, cy) = (pc[kx] - sx * pc[kz], pc[ky] - sy * pc[kz]);
    let u = cx * by - cy * bx;
    let v = ax * cy - ay * cx;
    let w = bx * ay - by * ax;
    if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
        return None;
    }
    let det = u + v + w;
    if det == 0.0 || !det.is_finite() {
        return None;
    }
    let t = (u * sz * pa[kz] + v * sz * pb[kz] + w * sz * pc[kz]) / det;
    Some((t, [u / det, v / det, w / det]))
}

/// The point of triangle `[a, b, c]` closest to `p`, exact up to rounding: the Voronoi region of
/// `p` (a vertex, an edge or the interior) is found from dot products and the projection done in
/// closed form (Ericson, *Real-Time Collision Detection*, 5.1.5). A degenerate triangle (zero
/// area: collinear or coincident corners) is treated as the union of its edges.
pub fn closest_point_on_triangle(p: DVec3, [a, b, c]: [DVec3; 3]) -> DVec3 {
    let ab = b - a;
    let ac = c - a;
    let n2 = ab.cross(ac).length_squared();
    let scale2 = ab
        .length_squared()
        .max(ac.length_squared())
        .max((c - b).length_squared());
    if n2.is_nan() || n2 <= 1e-24 * scale2 * scale2 {
        return closest_on_degenerate(p, [a, b, c]);
    }
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = 1.0 / (va + vb + vc);
    let q = a + ab * (vb * denom) + ac * (vc * denom);
    if q.is_finite() {
        q
    } else {
        closest_on_degenerate(p, [a, b, c])
    }
}

fn closest_on_segment(p: DVec3, a: DVec3, b: DVec3) -> DVec3 {
    let ab = b - a;
    let l2 = ab.length_squared();
    if l2.is_nan() || l2 <= 0.0 {
        return a;
    }
    a + ab * ((p - a).dot(ab) / l2).clamp(0.0, 1.0)
}

fn closest_on_degenerate(p: DVec3, [a, b, c]: [DVec3; 3]) -> DVec3 {
    [
        closest_on_segment(p, a, b),
        closest_on_segment(p, b, c),
        closest_on_segment(p, c, a),
    ]
    .into_iter()
    .min_by(|x, y| p.distance_squared(*x).total_cmp(&p.distance_squared(*y)))
    .unwrap_or(a)
}

#[allow(dead_code)]
fn assert_send_sync() {
    fn is<T: Send + Sync>() {}
    is::<MeshBvh>();
}

/// Builds a [`MeshBvh`] naming what the mesh is for in the error.
pub(crate) fn bvh_for(mesh: &TriMesh, what: &str) -> Result<MeshBvh> {
    MeshBvh::new(mesh).with_context(|| format!("{what}: cannot build a BVH"))
}
