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

use anyhow::{Result, ensure};
use iron_core::DVec3;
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
            (Some(i), Some(j), Some(k)) => {
                let idx = i + r * (j + r * k);
                self.bits[idx / 64] >> (idx % 64) & 1 == 1
            }
            _ => true,
        }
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
