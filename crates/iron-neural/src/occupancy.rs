//! The occupancy grid of stage 1's empty-space skipping (instant-NGP §4; nerfacc): a bit per
//! cell of a `resolution³` grid over [−1, 1]³, set where the surface may be.
//!
//! A cell is **occupied** when the SDF at its centre is within the margin
//! `m = (√3/2)·c + ln(1000)/inv_s` of zero (c = 2/resolution the cell's side): the half diagonal
//! covers the cell when S is a distance (|∇S| ≈ 1, which the eikonal term keeps), and NeuS's
//! density s·e^{−s|S|}/(1 + e^{−s|S|})² falls below 1/1000 of its peak beyond ln(1000)/s. The
//! occupied set is then dilated by `dilation` cells in each direction (the 26-neighbourhood,
//! repeated), which covers the surface moving between refreshes. From iteration `start` on, the
//! stage-1 trainer rebuilds the grid from the current SDF every `refresh_every` iterations; a
//! cell judged empty gets no samples, hence no gradient of its own, and becomes occupied again
//! only when the SDF at its centre moves through the field's other updates (an MLP's global
//! weights do that; a hash table's untouched entries do not). Samples inside the unit
//! sphere whose midpoint falls in an empty cell are neither shaded nor given opacity
//! ([`crate::renderers::neus`]): no network evaluation there. The grid is saved in the
//! checkpoint, so a resumed run skips exactly what the uninterrupted one did.

use std::sync::Arc;

use anyhow::{Context, Result, ensure};
use iron_core::DVec3;

use crate::checkpoint::Checkpoint;
use serde::{Deserialize, Serialize};

/// Largest grid resolution.
pub const MAX_OCCUPANCY_RESOLUTION: usize = 512;

/// Empty-space skipping settings (`[stage1.occupancy]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OccupancyConfig {
    /// Skip empty cells (false: every sample is shaded, as NeuS does).
    pub enabled: bool,
    /// Skipping starts at this iteration; before it every sample is shaded. A cell judged empty
    /// is not sampled, so the surface cannot grow into it: the SDF must first have found the
    /// object's extent (from the initial sphere, parts of a thin object far from it were lost
    /// when skipping started at 0).
    pub start: u64,
    /// Cells per axis over [−1, 1] (128; at most [`MAX_OCCUPANCY_RESOLUTION`]).
    pub resolution: usize,
    /// The grid is rebuilt from the SDF every this many iterations (at least 1).
    pub refresh_every: u64,
    /// Cells of dilation around the occupied ones.
    pub dilation: usize,
}

impl OccupancyConfig {
    /// Stage 2's skipping of configs written before `[stage2.occupancy]` existed: off.
    pub fn stage2_default() -> Self {
        Self {
            enabled: false,
            start: 0,
            resolution: 128,
            refresh_every: 500,
            dilation: 1,
        }
    }

    /// Brings `grid` up to date for iteration `iteration`: `None` while not skipping (off, or
    /// before `start`); rebuilt when there is no grid yet or at a multiple of `refresh_every`,
    /// from `sdf_at` (S at the given cell centres) with the occupancy margin
    /// `margin(resolution)`; kept otherwise.
    pub fn refresh(
        &self,
        iteration: u64,
        grid: &mut Option<Arc<OccupancyGrid>>,
        sdf_at: impl FnOnce(&[[f32; 3]]) -> Result<Vec<f32>>,
        margin: impl FnOnce(usize) -> Result<f64>,
    ) -> Result<()> {
        if !self.enabled || iteration < self.start {
            *grid = None;
            return Ok(());
        }
        if grid.is_some() && !iteration.is_multiple_of(self.refresh_every) {
            return Ok(());
        }
        let res = self.resolution;
        let sdf = sdf_at(&OccupancyGrid::cell_centres(res))
            .context("evaluating the SDF for the occupancy grid")?;
        *grid = Some(Arc::new(OccupancyGrid::from_sdf(
            res,
            &sdf,
            margin(res)?,
            self.dilation,
        )?));
        Ok(())
    }

    /// The grid saved under `key` in checkpoint `ck` (the one the uninterrupted run was
    /// using), when skipping is on and the checkpoint holds one; errors when its resolution is
    /// not this config's.
    pub fn saved_grid(&self, ck: &Checkpoint, key: &str) -> Result<Option<OccupancyGrid>> {
        if !self.enabled || ck.meta(key).is_none() {
            return Ok(None);
        }
        let grid: OccupancyGrid = ck.meta_json(key)?;
        ensure!(
            grid.resolution() == self.resolution,
            "the checkpoint's occupancy grid has {} cells per axis, the config {}",
            grid.resolution(),
            self.resolution
        );
        Ok(Some(grid))
    }

    /// Checks the settings; errors name the key under `prefix`.
    pub fn validate(&self, prefix: &str) -> Result<()> {
        ensure!(
            (2..=MAX_OCCUPANCY_RESOLUTION).contains(&self.resolution),
            "{prefix}.resolution must be 2 to {MAX_OCCUPANCY_RESOLUTION}, got {}",
            self.resolution
        );
        ensure!(
            self.refresh_every >= 1,
            "{prefix}.refresh_every must be at least 1"
        );
        ensure!(
            self.dilation <= self.resolution,
            "{prefix}.dilation must be at most the resolution ({}), got {}",
            self.resolution,
            self.dilation
        );
        Ok(())
    }
}

/// A bit grid of occupied cells (module docs).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct OccupancyGrid {
    resolution: usize,
    /// One bit per cell, x fastest, then y, then z.
    bits: Vec<u64>,
}

impl OccupancyGrid {
    /// The centres of the cells of a `resolution³` grid, x fastest.
    pub fn cell_centres(resolution: usize) -> Vec<[f32; 3]> {
        let c = 2.0 / resolution as f64;
        let at = |i: usize| (-1.0 + (i as f64 + 0.5) * c) as f32;
        let mut out = Vec::with_capacity(resolution.pow(3));
        for k in 0..resolution {
            for j in 0..resolution {
                for i in 0..resolution {
                    out.push([at(i), at(j), at(k)]);
                }
            }
        }
        out
    }

    /// The margin of a cell of a `resolution³` grid for NeuS's `inv_s` (module docs).
    pub fn margin(resolution: usize, inv_s: f64) -> f64 {
        let cell = 2.0 / resolution as f64;
        0.5 * 3f64.sqrt() * cell + 1000f64.ln() / inv_s.max(1e-6)
    }

    /// The grid from the SDF `sdf` at the cell centres ([`OccupancyGrid::cell_centres`]):
    /// occupied where `|S| < margin` (or S is not finite), then dilated by `dilation` cells.
    pub fn from_sdf(resolution: usize, sdf: &[f32], margin: f64, dilation: usize) -> Result<Self> {
        let n = resolution.pow(3);
        ensure!(
            sdf.len() == n,
            "occupancy grid of {n} cells from {} SDF values",
            sdf.len()
        );
        let mut core = vec![false; n];
        for (c, s) in core.iter_mut().zip(sdf) {
            // NaN counts as occupied.
            let far = f64::from(s.abs()) >= margin;
            *c = !far;
        }
        for _ in 0..dilation {
            core = dilate(&core, resolution);
        }
        let mut bits = vec![0u64; n.div_ceil(64)];
        for (k, _) in core.iter().enumerate().filter(|(_, o)| **o) {
            bits[k / 64] |= 1 << (k % 64);
        }
        Ok(Self { resolution, bits })
    }

    /// Cells per axis.
    pub fn resolution(&self) -> usize {
        self.resolution
    }

    /// The share of occupied cells, in [0, 1].
    pub fn occupied_fraction(&self) -> f64 {
        let set: u64 = self.bits.iter().map(|b| u64::from(b.count_ones())).sum();
        set as f64 / self.resolution.pow(3) as f64
    }

    /// Whether the cell holding `p` is occupied; points outside [−1, 1]³ count as occupied
    /// (the grid knows nothing of them).
    pub fn is_occupied(&self, p: DVec3) -> bool {
        let r = self.resolution;
        let cell = |v: f64| -> Option<usize> {
            let u = (v + 1.0) * 0.5 * r as f64;
            (0.0..r as f64).contains(&u).then_some(u as usize)
        };
        match (cell(p.x), cell(p.y), cell(p.z)) {
            (Some(i), Some(j), Some(k)) => self.bit(i + r * (j + r * k)),
            _ => true,
        }
    }

    /// Whether the cell of flat index `idx` (x fastest) is occupied.
    fn bit(&self, idx: usize) -> bool {
        self.bits[idx / 64] >> (idx % 64) & 1 == 1
    }
}

/// A stretch `[start, end]` of depths along a ray (unit direction), in scene units.
pub type Span = (f64, f64);

impl OccupancyGrid {
    /// The stretches of `[t0, t1]` along the ray `origin + t dir` that lie in occupied cells,
    /// in order, adjacent ones merged; the parts outside [−1, 1]³ count as occupied. The cells
    /// are walked one by one in the ray's order (Amanatides and Woo's traversal, from the
    /// ray's entry into the cube), so a cell the ray only grazes is visited too.
    pub fn occupied_spans(&self, origin: DVec3, dir: DVec3, t0: f64, t1: f64) -> Vec<Span> {
        let mut spans: Vec<Span> = Vec::new();
        let mut push = |a: f64, b: f64| match spans.last_mut() {
            Some(last) if last.1 >= a => last.1 = last.1.max(b),
            _ => spans.push((a, b)),
        };
        if t1.partial_cmp(&t0) != Some(std::cmp::Ordering::Greater) {
            return spans;
        }
        let (pa, da) = (origin.to_array(), dir.to_array());
        // The part of [t0, t1] inside the cube (slabs); the rest is occupied.
        let (mut c0, mut c1) = (t0, t1);
        for a in 0..3 {
            if da[a] == 0.0 {
                if pa[a].abs() > 1.0 {
                    (c0, c1) = (t1, t1);
                }
                continue;
            }
            let (u, v) = ((-1.0 - pa[a]) / da[a], (1.0 - pa[a]) / da[a]);
            c0 = c0.max(u.min(v));
            c1 = c1.min(u.max(v));
        }
        if c0 >= c1 {
            push(t0, t1);
            return spans;
        }
        if c0 > t0 {
            push(t0, c0);
        }
        let r = self.resolution as i64;
        let cell = 2.0 / self.resolution as f64;
        let mut idx = [0i64; 3];
        let mut step = [0i64; 3];
        let mut t_max = [f64::INFINITY; 3];
        let mut t_delta = [f64::INFINITY; 3];
        for a in 0..3 {
            let p = pa[a] + da[a] * c0;
            idx[a] = (((p + 1.0) / cell).floor() as i64).clamp(0, r - 1);
            if da[a] > 0.0 {
                step[a] = 1;
                t_max[a] = ((idx[a] + 1) as f64 * cell - 1.0 - pa[a]) / da[a];
                t_delta[a] = cell / da[a];
            } else if da[a] < 0.0 {
                step[a] = -1;
                t_max[a] = (idx[a] as f64 * cell - 1.0 - pa[a]) / da[a];
                t_delta[a] = -cell / da[a];
            }
        }
        let mut t = c0;
        loop {
            let a = (0..3)
                .min_by(|&i, &j| t_max[i].total_cmp(&t_max[j]))
                .unwrap_or(0);
            let t_next = t_max[a].clamp(t, c1);
            if self.bit((idx[0] + r * (idx[1] + r * idx[2])) as usize) {
                push(t, t_next);
            }
            idx[a] += step[a];
            t = t_next;
            if t >= c1 || !(0..r).contains(&idx[a]) {
                break;
            }
            t_max[a] += t_delta[a];
        }
        if t1 > c1 {
            push(c1, t1);
        }
        spans
    }
}

/// One step of dilation over the 26-neighbourhood.
fn dilate(cells: &[bool], r: usize) -> Vec<bool> {
    let mut out = vec![false; cells.len()];
    let idx = |i: usize, j: usize, k: usize| i + r * (j + r * k);
    for k in 0..r {
        for j in 0..r {
            for i in 0..r {
                if !cells[idx(i, j, k)] {
                    continue;
                }
                for kk in k.saturating_sub(1)..=(k + 1).min(r - 1) {
                    for jj in j.saturating_sub(1)..=(j + 1).min(r - 1) {
                        for ii in i.saturating_sub(1)..=(i + 1).min(r - 1) {
                            out[idx(ii, jj, kk)] = true;
                        }
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere_grid(res: usize, radius: f64, inv_s: f64, dilation: usize) -> OccupancyGrid {
        let s: Vec<f32> = OccupancyGrid::cell_centres(res)
            .iter()
            .map(|c| (DVec3::new(c[0].into(), c[1].into(), c[2].into()).length() - radius) as f32)
            .collect();
        OccupancyGrid::from_sdf(res, &s, OccupancyGrid::margin(res, inv_s), dilation).unwrap()
    }

    /// No point of the surface of an analytic SDF lies in an empty cell, without dilation and
    /// at a sharp inv_s; and the grid skips most of the cube.
    #[test]
    fn never_drops_a_cell_that_holds_the_surface() {
        for (res, radius) in [(32, 0.5), (64, 0.33), (128, 0.71)] {
            let g = sphere_grid(res, radius, 1e6, 0);
            let mut rng = crate::params::HostRng::for_param(1, "dirs");
            for _ in 0..20_000 {
                let d = DVec3::new(
                    rng.normal(0.0, 1.0),
                    rng.normal(0.0, 1.0),
                    rng.normal(0.0, 1.0),
                )
                .normalize();
                assert!(g.is_occupied(d * radius), "{res} {radius} {d}");
            }
            let f = g.occupied_fraction();
            assert!(f < 0.2, "{res}: {f} of the cells occupied");
            // Deep inside and far outside are empty.
            assert!(!g.is_occupied(DVec3::ZERO + DVec3::splat(0.01)));
            assert!(!g.is_occupied(DVec3::splat(0.95)));
        }
    }

    #[test]
    fn soft_surfaces_and_dilation_occupy_more() {
        let sharp = sphere_grid(32, 0.5, 1e6, 0).occupied_fraction();
        let soft = sphere_grid(32, 0.5, 20.0, 0).occupied_fraction();
        let dilated = sphere_grid(32, 0.5, 1e6, 1).occupied_fraction();
        assert!(soft > sharp && dilated > sharp, "{sharp} {soft} {dilated}");
        // inv_s = 10: ln(1000)/10 ≈ 0.69 around r = 0.5 reaches the centre cells.
        assert!(sphere_grid(32, 0.5, 10.0, 0).is_occupied(DVec3::splat(0.01)));
        // Outside the cube is never skipped.
        assert!(sphere_grid(32, 0.5, 1e6, 0).is_occupied(DVec3::new(1.5, 0.0, 0.0)));
    }

    /// The stretches of a ray in occupied cells are exactly the depths whose points
    /// `is_occupied` says are, checked on a fine sampling of random rays through a sphere's
    /// grid (samples within 1e-9 of a stretch's end are left out: the cell walk and the point
    /// lookup may round a boundary differently); outside the cube counts as occupied.
    #[test]
    fn occupied_spans_are_the_occupied_depths() {
        let g = sphere_grid(32, 0.5, 1e6, 0);
        let mut rng = crate::params::HostRng::for_param(2, "rays");
        let mut u = || rng.normal(0.0, 1.0);
        for _ in 0..300 {
            let origin = DVec3::new(u(), u(), u()) * 0.6;
            let dir = DVec3::new(u(), u(), u()).normalize();
            let (t0, t1) = (0.1, 2.4);
            let spans = g.occupied_spans(origin, dir, t0, t1);
            for w in spans.windows(2) {
                assert!(w[0].1 < w[1].0, "unsorted or unmerged {spans:?}");
            }
            for k in 0..=4000 {
                let t = t0 + (t1 - t0) * k as f64 / 4000.0;
                if spans
                    .iter()
                    .any(|&(a, b)| (t - a).abs() < 1e-9 || (t - b).abs() < 1e-9)
                {
                    continue;
                }
                let inside = spans.iter().any(|&(a, b)| a <= t && t <= b);
                assert_eq!(
                    inside,
                    g.is_occupied(origin + dir * t),
                    "t {t} on {origin} + t {dir}: {spans:?}"
                );
            }
        }
        // A start outside the cube: the whole segment.
        let far = DVec3::new(0.0, 0.0, -3.0);
        assert_eq!(g.occupied_spans(far, DVec3::Z, 0.0, 1.0), vec![(0.0, 1.0)]);
        assert!(g.occupied_spans(DVec3::ZERO, DVec3::Z, 0.5, 0.5).is_empty());
    }

    #[test]
    fn bad_settings_and_sizes_are_refused() {
        let cfg = OccupancyConfig {
            enabled: true,
            start: 0,
            resolution: 1,
            refresh_every: 10,
            dilation: 1,
        };
        let e = cfg.validate("stage1.occupancy").unwrap_err().to_string();
        assert!(e.contains("stage1.occupancy.resolution"), "{e}");
        assert!(OccupancyGrid::from_sdf(4, &[0.0; 10], 0.1, 0).is_err());
    }
}
