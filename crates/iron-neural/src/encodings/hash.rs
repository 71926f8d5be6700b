//! Multiresolution hash encoding (Müller et al., "Instant Neural Graphics Primitives with a
//! Multiresolution Hash Encoding", SIGGRAPH 2022, §3): a trainable table of feature vectors per
//! level, read by trilinear interpolation of the 8 vertices of the cell holding a point.
//!
//! # Definition
//! Points x ∈ [−1, 1]³ (the normalized scene; coordinates outside are clamped) map to
//! u = (x + 1)/2 ∈ [0, 1]³. Level l ∈ [0, L) has the resolution
//! `N_l = ⌊N_min · b^l⌋`, b = exp((ln N_max − ln N_min)/(L − 1)), so N_0 = N_min and
//! N_{L−1} = N_max. At level l, p = u·N_l lies in the cell c = min(⌊p⌋, N_l − 1) with the
//! fractional part t = p − c ∈ [0, 1]³; the vertex c + δ (δ ∈ {0, 1}³) has the trilinear weight
//! Π_d (δ_d ? t_d : 1 − t_d). The level has `min((N_l + 1)³, 2^T)` table entries:
//! - **dense** when (N_l + 1)³ ≤ 2^T: vertex (i, j, k) is entry i + j(N_l + 1) + k(N_l + 1)²;
//! - **hashed** otherwise: entry (i·1 ⊕ j·2654435761 ⊕ k·805459861) mod 2^T (instant-NGP's
//!   spatial hash, u32 wrapping products).
//!
//! The encoding of x is the `[L·F]` row of the levels' interpolated F-vectors, level by level;
//! levels at or past `active` (coarse-to-fine training, [`HashGridConfig::active_levels`]) are
//! zeros and receive no gradient.
//!
//! # Kernels
//! [`HashEncodeOp`] is a candle custom op of the points `[N, 3]` and the table `[E, F]` (every
//! level's entries one after the other). Its forward splits the points into blocks in parallel.
//! Its backward, the gradient of the table (the points get none: the encoding is used on sample
//! points that need no gradient), is a scatter-add that runs the levels in parallel, each level
//! adding its points' contributions in point order into its own part of the table's gradient:
//! no two threads write one entry and the sums do not depend on the thread count.
//!
//! # Position gradient
//! For the hash SDF's analytic ∇ₓS ([`crate::fields::hash_sdf`]), [`HashPositionVjpOp`] (points,
//! table, cotangent g `[N, L·F]`) gives Σ_j g_j ∂h_j/∂x `[N, 3]`: per level and vertex v,
//! ∂w_v/∂x_d = ±(N_l/2) Π_{e≠d} w_e (the sign that of the vertex's side along d; 0 along an
//! axis where x is clamped) times T_v·g_l. Its backward gives the table's gradient, a
//! scatter-add run as the encoding's, and g's, points in parallel; it is not differentiable
//! again, which the eikonal term and the normals do not need.

use std::sync::Arc;

use anyhow::ensure;
use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::fused::Real;
use crate::host::{HostForward, cpu_forward, with_host_slice};
use crate::params::HostRng;

/// Most levels L.
pub const MAX_LEVELS: usize = 32;
/// Most features F per level.
pub const MAX_FEATURES: usize = 8;
/// Smallest and largest log₂ table size T.
pub const LOG2_TABLE_RANGE: (u32, u32) = (4, 24);
/// Largest resolution N_max (vertex coordinates stay well inside u32).
pub const MAX_RESOLUTION: usize = 1 << 16;

/// Shape of a hash encoding; every field is a config key (`[stage1.sdf.hash]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HashGridConfig {
    /// Levels L (instant-NGP: 16; at most [`MAX_LEVELS`]).
    pub levels: usize,
    /// Features F per level (2; at most [`MAX_FEATURES`]).
    pub features: usize,
    /// log₂ of the entries per hashed level T (19; within [`LOG2_TABLE_RANGE`]).
    pub log2_table: u32,
    /// Resolution N_min of the coarsest level (16), in cells across [−1, 1].
    pub min_resolution: usize,
    /// Resolution N_max of the finest level (2048; at most [`MAX_RESOLUTION`]).
    pub max_resolution: usize,
    /// Initial table entries are uniform in ±`init_scale` (instant-NGP: 1e-4).
    pub init_scale: f64,
    /// Levels active at iteration 0 (coarse to fine; at least 1; more than `levels` opens them
    /// all).
    pub start_levels: usize,
    /// One more level opens every this many iterations (0: every level from the start).
    pub level_every: u64,
}

impl HashGridConfig {
    /// Checks the shape; errors name the key under `prefix` (e.g. `stage1.sdf.hash`).
    pub fn validate(&self, prefix: &str) -> anyhow::Result<()> {
        ensure!(
            (1..=MAX_LEVELS).contains(&self.levels),
            "{prefix}.levels must be 1 to {MAX_LEVELS}, got {}",
            self.levels
        );
        ensure!(
            (1..=MAX_FEATURES).contains(&self.features),
            "{prefix}.features must be 1 to {MAX_FEATURES}, got {}",
            self.features
        );
        let (lo, hi) = LOG2_TABLE_RANGE;
        ensure!(
            (lo..=hi).contains(&self.log2_table),
            "{prefix}.log2_table must be {lo} to {hi}, got {}",
            self.log2_table
        );
        ensure!(
            self.min_resolution >= 1
                && self.min_resolution <= self.max_resolution
                && self.max_resolution <= MAX_RESOLUTION,
            "{prefix}: need 1 ≤ min_resolution ≤ max_resolution ≤ {MAX_RESOLUTION}, got {} and {}",
            self.min_resolution,
            self.max_resolution
        );
        ensure!(
            self.init_scale.is_finite() && self.init_scale >= 0.0,
            "{prefix}.init_scale must be non-negative, got {}",
            self.init_scale
        );
        ensure!(
            self.start_levels >= 1,
            "{prefix}.start_levels must be at least 1, got {}",
            self.start_levels
        );
        Ok(())
    }

    /// The levels active at training iteration `iteration` (coarse to fine):
    /// `min(L, start_levels + ⌊iteration / level_every⌋)`, all L when `level_every` is 0.
    pub fn active_levels(&self, iteration: u64) -> usize {
        if self.level_every == 0 {
            return self.levels;
        }
        let opened = usize::try_from(iteration / self.level_every).unwrap_or(usize::MAX);
        self.start_levels.saturating_add(opened).min(self.levels)
    }
}

/// One level's place in the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Level {
    /// N_l, cells per axis.
    resolution: u32,
    /// First entry of the level in the table.
    offset: usize,
    /// Entries of the level.
    entries: usize,
    /// Dense indexing (the level's vertices fit its entries).
    dense: bool,
}

impl Level {
    /// The cell holding `u` ∈ [0, 1]³ (module docs), per axis the weights of its lower and
    /// upper vertex, and per axis dt/dx (N_l/2 inside the unit cube, 0 where the coordinate
    /// is clamped).
    #[inline]
    fn locate(&self, u: [f64; 3]) -> ([u32; 3], [[f64; 2]; 3], [f64; 3]) {
        let n = self.resolution;
        let mut cell = [0u32; 3];
        let mut w = [[0f64; 2]; 3];
        let mut slope = [0f64; 3];
        for d in 0..3 {
            let p = u[d].clamp(0.0, 1.0) * f64::from(n);
            // p ≥ 0, so truncation is the floor; the cell of p = n is the last one.
            let c = (p as u32).min(n - 1);
            let t = p - f64::from(c);
            cell[d] = c;
            w[d] = [1.0 - t, t];
            if (0.0..=1.0).contains(&u[d]) {
                slope[d] = 0.5 * f64::from(n);
            }
        }
        (cell, w, slope)
    }

    /// Table entries (within the level) of the 8 vertices of `cell`, vertex δ = (bit 0, bit 1,
    /// bit 2) of its index.
    #[inline]
    fn indices(&self, cell: [u32; 3]) -> [usize; 8] {
        let mut index = [0usize; 8];
        if self.dense {
            let side = self.resolution as usize + 1;
            let base = cell[0] as usize + side * (cell[1] as usize + side * cell[2] as usize);
            for (v, i) in index.iter_mut().enumerate() {
                let (dx, dy, dz) = (v & 1, (v >> 1) & 1, (v >> 2) & 1);
                *i = base + dx + side * (dy + side * dz);
            }
        } else {
            let hx = [cell[0], cell[0] + 1];
            let hy = [cell[1], cell[1] + 1].map(|c| c.wrapping_mul(2_654_435_761));
            let hz = [cell[2], cell[2] + 1].map(|c| c.wrapping_mul(805_459_861));
            // `entries` is the power of two 2^T for a hashed level.
            let mask = self.entries - 1;
            for (v, i) in index.iter_mut().enumerate() {
                let (dx, dy, dz) = (v & 1, (v >> 1) & 1, (v >> 2) & 1);
                *i = (hx[dx] ^ hy[dy] ^ hz[dz]) as usize & mask;
            }
        }
        index
    }

    /// Table entries (within the level) and trilinear weights of the 8 vertices of the cell
    /// holding `u` ∈ [0, 1]³ (module docs).
    #[inline]
    fn vertices(&self, u: [f64; 3]) -> ([usize; 8], [f64; 8]) {
        let (cell, w, _) = self.locate(u);
        let weight = std::array::from_fn(|v| w[0][v & 1] * w[1][(v >> 1) & 1] * w[2][(v >> 2) & 1]);
        (self.indices(cell), weight)
    }

    /// Table entries (within the level) of the 8 vertices of the cell holding `u`, and the
    /// gradients of their trilinear weights with respect to the point x = 2u − 1 (zero along an
    /// axis where x is outside [−1, 1] and clamped).
    #[inline]
    fn vertex_gradients(&self, u: [f64; 3]) -> ([usize; 8], [[f64; 3]; 8]) {
        let (cell, w, slope) = self.locate(u);
        let grad = std::array::from_fn(|v| {
            let b = [v & 1, (v >> 1) & 1, (v >> 2) & 1];
            std::array::from_fn(|d| {
                // d w_d[b]/dt is −1 for the lower vertex, +1 for the upper one.
                let sign = if b[d] == 1 { 1.0 } else { -1.0 };
                let others: f64 = (0..3).filter(|&e| e != d).map(|e| w[e][b[e]]).product();
                sign * slope[d] * others
            })
        });
        (self.indices(cell), grad)
    }
}

/// The geometry of a hash encoding: its levels and their places in the table (module docs).
/// The table itself is a parameter of the field that owns it, passed to [`HashGrid::encode`].
#[derive(Clone, Debug, PartialEq)]
pub struct HashGrid {
    cfg: HashGridConfig,
    levels: Arc<Vec<Level>>,
    entries: usize,
}

impl HashGrid {
    /// The levels of `cfg` (validated first).
    pub fn new(cfg: &HashGridConfig) -> anyhow::Result<Self> {
        cfg.validate("hash grid")?;
        let l = cfg.levels;
        let (n_min, n_max) = (cfg.min_resolution as f64, cfg.max_resolution as f64);
        let growth = if l > 1 {
            ((n_max.ln() - n_min.ln()) / (l - 1) as f64).exp()
        } else {
            1.0
        };
        let hashed = 1usize << cfg.log2_table;
        let mut levels = Vec::with_capacity(l);
        let mut offset = 0usize;
        for i in 0..l {
            // The small tolerance keeps the last level at N_max despite rounding of b^l.
            let res = (n_min * growth.powi(i as i32) + 1e-6)
                .floor()
                .clamp(1.0, n_max) as u32;
            let side = res as usize + 1;
            let vertices = side * side * side;
            let (entries, dense) = if vertices <= hashed {
                (vertices, true)
            } else {
                (hashed, false)
            };
            levels.push(Level {
                resolution: res,
                offset,
                entries,
                dense,
            });
            offset += entries;
        }
        Ok(Self {
            cfg: cfg.clone(),
            levels: Arc::new(levels),
            entries: offset,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &HashGridConfig {
        &self.cfg
    }

    /// Width of the encoding, L·F.
    pub fn out_dim(&self) -> usize {
        self.cfg.levels * self.cfg.features
    }

    /// Shape `[E, F]` of the table (E the entries of all levels).
    pub fn table_shape(&self) -> (usize, usize) {
        (self.entries, self.cfg.features)
    }

    /// N_l of every level.
    pub fn resolutions(&self) -> Vec<u32> {
        self.levels.iter().map(|l| l.resolution).collect()
    }

    /// Whether each level is densely indexed.
    pub fn dense_levels(&self) -> Vec<bool> {
        self.levels.iter().map(|l| l.dense).collect()
    }

    /// The initial table: uniform in ±`init_scale`, from the seeded stream of parameter `name`.
    pub fn init_table(
        &self,
        name: &str,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let s = self.cfg.init_scale;
        let (e, f) = self.table_shape();
        HostRng::for_param(seed, name).uniform_tensor(&[e, f], -s, s, dtype, device)
    }

    /// The number N of points `x` `[N, 3]`, after checking them and the table's shape.
    fn check_inputs(&self, x: &Tensor, table: &Tensor) -> Result<usize> {
        let (e, f) = self.table_shape();
        if table.dims() != [e, f] {
            candle_core::bail!("hash table: expected [{e}, {f}], got {:?}", table.dims());
        }
        match x.dims() {
            [n, 3] => Ok(*n),
            d => candle_core::bail!("hash encoding: points must be [N, 3], got {d:?}"),
        }
    }

    /// The encoding `[N, L·F]` of points `x` `[N, 3]` with the table `table` `[E, F]` and the
    /// first `active` levels (the others zero), differentiable with respect to the table.
    pub fn encode(&self, x: &Tensor, table: &Tensor, active: usize) -> Result<Tensor> {
        self.check_inputs(x, table)?;
        let op = HashEncodeOp {
            grid: self.clone(),
            active: active.min(self.cfg.levels),
        };
        x.detach().contiguous()?.apply_op2(&table.contiguous()?, op)
    }

    /// The forward on host slices: rows of L·F values.
    fn forward_host<T: Real>(&self, x: &[T], table: &[T], active: usize) -> Vec<T> {
        let (f, width) = (self.cfg.features, self.out_dim());
        let n = x.len() / 3;
        let mut out = vec![T::ZERO; n * width];
        out.par_chunks_mut(width * ROWS)
            .zip(x.par_chunks(3 * ROWS))
            .for_each(|(rows, pts)| {
                for (row, p) in rows.chunks_mut(width).zip(pts.chunks(3)) {
                    let u = unit(p);
                    for (level, out_l) in self.levels[..active].iter().zip(row.chunks_mut(f)) {
                        let (idx, w) = level.vertices(u);
                        for (i, wv) in idx.iter().zip(w) {
                            let wv = <T as Real>::from_f64(wv);
                            let entry = &table[(level.offset + i) * f..][..f];
                            for (o, v) in out_l.iter_mut().zip(entry) {
                                *o += wv * *v;
                            }
                        }
                    }
                }
            });
        out
    }

    /// The first `active` levels with each its own part of `table_grad` (`[E, F]` row-major),
    /// for a scatter-add with the levels in parallel.
    fn level_parts<'a, T>(
        &self,
        table_grad: &'a mut [T],
        active: usize,
    ) -> Vec<(&Level, &'a mut [T])> {
        let f = self.cfg.features;
        let mut parts = Vec::with_capacity(active);
        let mut rest = table_grad;
        for level in &self.levels[..active] {
            let (part, tail) = rest.split_at_mut(level.entries * f);
            parts.push((level, part));
            rest = tail;
        }
        parts
    }

    /// The table's gradient for the cotangent `grad` `[N, L·F]` of the encoding of `x`: a
    /// scatter-add with the levels in parallel (module docs).
    fn backward_host<T: Real>(&self, x: &[T], grad: &[T], active: usize) -> Vec<T> {
        let (f, width) = (self.cfg.features, self.out_dim());
        let mut out = vec![T::ZERO; self.entries * f];
        self.level_parts(&mut out, active)
            .into_par_iter()
            .enumerate()
            .for_each(|(l, (level, part))| {
                for (p, g) in x.chunks(3).zip(grad.chunks(width)) {
                    let g = &g[l * f..][..f];
                    let (idx, w) = level.vertices(unit(p));
                    for (i, wv) in idx.iter().zip(w) {
                        let wv = <T as Real>::from_f64(wv);
                        for (o, gv) in part[i * f..][..f].iter_mut().zip(g) {
                            *o += wv * *gv;
                        }
                    }
                }
            });
        out
    }

    /// The encoding's vector-Jacobian product with respect to the points, Σ_j g_j ∂h_j/∂x
    /// `[N, 3]`, for the cotangent `g` `[N, L·F]` of the encoding of points `x` `[N, 3]` (the
    /// first `active` levels): the term of ∇ₓS that passes through the encoding, for the
    /// analytic gradient of the hash SDF ([`crate::fields::hash_sdf`]). Differentiable with
    /// respect to the table and to `g`, not to `x` (module docs, "Position gradient").
    pub fn position_vjp(
        &self,
        x: &Tensor,
        table: &Tensor,
        g: &Tensor,
        active: usize,
    ) -> Result<Tensor> {
        let n = self.check_inputs(x, table)?;
        if g.dims() != [n, self.out_dim()] {
            candle_core::bail!(
                "hash encoding: the cotangent must be [{n}, {}], got {:?}",
                self.out_dim(),
                g.dims()
            );
        }
        let op = HashPositionVjpOp {
            grid: self.clone(),
            active: active.min(self.cfg.levels),
        };
        x.detach()
            .contiguous()?
            .apply_op3(&table.contiguous()?, &g.contiguous()?, op)
    }

    /// [`Self::position_vjp`] on host slices: rows of 3 values.
    fn position_vjp_host<T: Real>(&self, x: &[T], table: &[T], g: &[T], active: usize) -> Vec<T> {
        let (f, width) = (self.cfg.features, self.out_dim());
        let n = x.len() / 3;
        let mut out = vec![T::ZERO; n * 3];
        out.par_chunks_mut(3 * ROWS)
            .zip(x.par_chunks(3 * ROWS).zip(g.par_chunks(width * ROWS)))
            .for_each(|(rows, (pts, gs))| {
                for (row, (p, gp)) in rows.chunks_mut(3).zip(pts.chunks(3).zip(gs.chunks(width))) {
                    let mut acc = [0f64; 3];
                    for (level, g_l) in self.levels[..active].iter().zip(gp.chunks(f)) {
                        let (idx, dw) = level.vertex_gradients(unit(p));
                        for (i, dwv) in idx.iter().zip(dw) {
                            let entry = &table[(level.offset + i) * f..][..f];
                            let dot: f64 = entry
                                .iter()
                                .zip(g_l)
                                .map(|(t, gv)| t.to_f64() * gv.to_f64())
                                .sum();
                            for d in 0..3 {
                                acc[d] += dwv[d] * dot;
                            }
                        }
                    }
                    for (o, a) in row.iter_mut().zip(acc) {
                        *o = <T as Real>::from_f64(a);
                    }
                }
            });
        out
    }

    /// The gradients of [`Self::position_vjp`] for its cotangent `r` `[N, 3]`: with a_v =
    /// Σ_d r_d ∂w_v/∂x_d at each vertex v of a point's cell, ḡ = Σ_v a_v T_v (points in
    /// parallel) and T̄_v += a_v g (a scatter-add with the levels in parallel, each adding its
    /// points in order: deterministic, as [`Self::backward_host`]).
    fn position_vjp_backward_host<T: Real>(
        &self,
        x: &[T],
        table: &[T],
        g: &[T],
        r: &[T],
        active: usize,
    ) -> PositionVjpGrads<T> {
        let (f, width) = (self.cfg.features, self.out_dim());
        let n = x.len() / 3;
        let weights = |level: &Level, p: &[T], rp: &[T]| {
            let (idx, dw) = level.vertex_gradients(unit(p));
            let a: [f64; 8] =
                std::array::from_fn(|v| (0..3).map(|d| rp[d].to_f64() * dw[v][d]).sum::<f64>());
            (idx, a)
        };
        let mut g_grad = vec![T::ZERO; n * width];
        g_grad
            .par_chunks_mut(width * ROWS)
            .zip(x.par_chunks(3 * ROWS).zip(r.par_chunks(3 * ROWS)))
            .for_each(|(rows, (pts, rs))| {
                for (row, (p, rp)) in rows.chunks_mut(width).zip(pts.chunks(3).zip(rs.chunks(3))) {
                    for (level, out_l) in self.levels[..active].iter().zip(row.chunks_mut(f)) {
                        let (idx, a) = weights(level, p, rp);
                        for (i, av) in idx.iter().zip(a) {
                            let entry = &table[(level.offset + i) * f..][..f];
                            for (o, t) in out_l.iter_mut().zip(entry) {
                                *o += <T as Real>::from_f64(av * t.to_f64());
                            }
                        }
                    }
                }
            });
        let mut table_grad = vec![T::ZERO; self.entries * f];
        self.level_parts(&mut table_grad, active)
            .into_par_iter()
            .enumerate()
            .for_each(|(l, (level, part))| {
                for ((p, rp), gp) in x.chunks(3).zip(r.chunks(3)).zip(g.chunks(width)) {
                    let g_l = &gp[l * f..][..f];
                    let (idx, a) = weights(level, p, rp);
                    for (i, av) in idx.iter().zip(a) {
                        for (o, gv) in part[i * f..][..f].iter_mut().zip(g_l) {
                            *o += <T as Real>::from_f64(av * gv.to_f64());
                        }
                    }
                }
            });
        PositionVjpGrads { table_grad, g_grad }
    }
}

/// The gradients of [`HashGrid::position_vjp`] with respect to the table and the cotangent.
struct PositionVjpGrads<T> {
    table_grad: Vec<T>,
    g_grad: Vec<T>,
}

/// Points per parallel task of the forward.
const ROWS: usize = 256;

/// u = (x + 1)/2 of one point.
#[inline]
fn unit<T: Real>(p: &[T]) -> [f64; 3] {
    [0, 1, 2].map(|d| (p[d].to_f64() + 1.0) * 0.5)
}

/// The candle op of [`HashGrid::encode`] (module docs).
#[derive(Clone, Debug)]
pub struct HashEncodeOp {
    grid: HashGrid,
    active: usize,
}

impl HashEncodeOp {
    fn bwd_typed<T: Real>(&self, x: &Tensor, table: &Tensor, grad: &Tensor) -> Result<Tensor> {
        let g = with_host_slice::<T, _>(x, |xs| {
            with_host_slice::<T, _>(&grad.contiguous()?, |gs| {
                Ok(self.grid.backward_host(xs, gs, self.active))
            })
        })?;
        Tensor::from_vec(g, table.shape(), table.device())
    }
}

impl HostForward for HashEncodeOp {
    fn forward_f32(&self, inputs: &[&[f32]]) -> Result<Vec<f32>> {
        Ok(self.grid.forward_host(inputs[0], inputs[1], self.active))
    }
    fn forward_f64(&self, inputs: &[&[f64]]) -> Result<Vec<f64>> {
        Ok(self.grid.forward_host(inputs[0], inputs[1], self.active))
    }
}

impl CustomOp2 for HashEncodeOp {
    fn name(&self) -> &'static str {
        "hash-encoding"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        cpu_forward(
            self,
            &[(s1, l1), (s2, l2)],
            self.grid.out_dim(),
            "hash encoding",
        )
    }

    fn bwd(
        &self,
        x: &Tensor,
        table: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = match table.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, table, grad)?,
            DType::F64 => self.bwd_typed::<f64>(x, table, grad)?,
            dt => candle_core::bail!("hash encoding: unsupported dtype {dt:?}"),
        };
        Ok((None, Some(g)))
    }
}

/// The candle op of [`HashGrid::position_vjp`] (module docs).
#[derive(Clone, Debug)]
pub struct HashPositionVjpOp {
    grid: HashGrid,
    active: usize,
}

impl HashPositionVjpOp {
    fn bwd_typed<T: Real>(
        &self,
        x: &Tensor,
        table: &Tensor,
        g: &Tensor,
        r: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let grads = with_host_slice::<T, _>(x, |xs| {
            with_host_slice::<T, _>(table, |ts| {
                with_host_slice::<T, _>(g, |gs| {
                    with_host_slice::<T, _>(&r.contiguous()?, |rs| {
                        Ok(self
                            .grid
                            .position_vjp_backward_host(xs, ts, gs, rs, self.active))
                    })
                })
            })
        })?;
        Ok((
            Tensor::from_vec(grads.table_grad, table.shape(), table.device())?,
            Tensor::from_vec(grads.g_grad, g.shape(), g.device())?,
        ))
    }
}

impl HostForward for HashPositionVjpOp {
    fn forward_f32(&self, inputs: &[&[f32]]) -> Result<Vec<f32>> {
        let [x, table, g] = [inputs[0], inputs[1], inputs[2]];
        Ok(self.grid.position_vjp_host(x, table, g, self.active))
    }
    fn forward_f64(&self, inputs: &[&[f64]]) -> Result<Vec<f64>> {
        let [x, table, g] = [inputs[0], inputs[1], inputs[2]];
        Ok(self.grid.position_vjp_host(x, table, g, self.active))
    }
}

impl candle_core::CustomOp3 for HashPositionVjpOp {
    fn name(&self) -> &'static str {
        "hash-encoding-position-vjp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        cpu_forward(
            self,
            &[(s1, l1), (s2, l2), (s3, l3)],
            3,
            "hash encoding's position VJP",
        )
    }

    fn bwd(
        &self,
        x: &Tensor,
        table: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        r: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (t, gg) = match table.dtype() {
            DType::F32 => self.bwd_typed::<f32>(x, table, g, r)?,
            DType::F64 => self.bwd_typed::<f64>(x, table, g, r)?,
            dt => candle_core::bail!("hash encoding: unsupported dtype {dt:?}"),
        };
        Ok((None, Some(t), Some(gg)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn small() -> HashGridConfig {
        HashGridConfig {
            levels: 4,
            features: 2,
            log2_table: 8,
            min_resolution: 2,
            max_resolution: 24,
            init_scale: 0.5,
            start_levels: 4,
            level_every: 0,
        }
    }

    /// The encoding written directly from the definition (module docs), in f64: no shared
    /// code with the kernels but the config.
    fn reference(cfg: &HashGridConfig, table: &[f64], x: [f64; 3], active: usize) -> Vec<f64> {
        let b = ((cfg.max_resolution as f64).ln() - (cfg.min_resolution as f64).ln())
            / (cfg.levels - 1) as f64;
        let mut out = vec![0.0; cfg.levels * cfg.features];
        let mut offset = 0;
        for l in 0..cfg.levels {
            let n = (cfg.min_resolution as f64 * (b * l as f64).exp() + 1e-6).floor();
            let side = n as u64 + 1;
            let size = (side.pow(3)).min(1 << cfg.log2_table);
            let dense = side.pow(3) <= 1 << cfg.log2_table;
            let p: Vec<f64> = x
                .iter()
                .map(|v| ((v + 1.0) / 2.0).clamp(0.0, 1.0) * n)
                .collect();
            let c: Vec<f64> = p.iter().map(|v| v.floor().min(n - 1.0)).collect();
            for dz in 0..2u64 {
                for dy in 0..2u64 {
                    for dx in 0..2u64 {
                        let v = [c[0] as u64 + dx, c[1] as u64 + dy, c[2] as u64 + dz];
                        let w: f64 = (0..3)
                            .map(|d| {
                                let t = p[d] - c[d];
                                if [dx, dy, dz][d] == 1 { t } else { 1.0 - t }
                            })
                            .product();
                        let e = if dense {
                            v[0] + side * v[1] + side * side * v[2]
                        } else {
                            let h = (v[0] ^ (v[1] * 2_654_435_761) ^ (v[2] * 805_459_861))
                                % (1u64 << 32);
                            h % size
                        };
                        if l < active {
                            for f in 0..cfg.features {
                                out[l * cfg.features + f] +=
                                    w * table[(offset + e as usize) * cfg.features + f];
                            }
                        }
                    }
                }
            }
            offset += size as usize;
        }
        out
    }

    fn points(n: usize) -> Vec<[f64; 3]> {
        let mut rng = HostRng::for_param(7, "points");
        (0..n)
            .map(|_| [0, 1, 2].map(|_| rng.uniform(-1.1, 1.1)))
            .collect()
    }

    #[test]
    fn levels_grow_geometrically_and_dense_where_they_fit() {
        let g = HashGrid::new(&small()).unwrap();
        assert_eq!(g.resolutions(), vec![2, 4, 10, 24]);
        // 3³ and 5³ vertices fit 2^8 entries; 11³ and 25³ do not.
        assert_eq!(g.dense_levels(), vec![true, true, false, false]);
        assert_eq!(g.table_shape(), (27 + 125 + 256 + 256, 2));
        let paper = HashGridConfig {
            levels: 16,
            log2_table: 19,
            min_resolution: 16,
            max_resolution: 2048,
            ..small()
        };
        let r = HashGrid::new(&paper).unwrap().resolutions();
        assert_eq!((r[0], r[15]), (16, 2048));
    }

    #[test]
    fn forward_matches_the_definition_in_f32_and_f64() {
        let cfg = small();
        let g = HashGrid::new(&cfg).unwrap();
        let table = g.init_table("t", 3, DType::F64, &Device::Cpu).unwrap();
        let host: Vec<f64> = table.flatten_all().unwrap().to_vec1().unwrap();
        let pts = points(300);
        let x = Tensor::from_vec(pts.concat(), (pts.len(), 3), &Device::Cpu).unwrap();
        for active in [4, 2] {
            let y64: Vec<Vec<f64>> = g.encode(&x, &table, active).unwrap().to_vec2().unwrap();
            let y32: Vec<Vec<f32>> = g
                .encode(
                    &x.to_dtype(DType::F32).unwrap(),
                    &table.to_dtype(DType::F32).unwrap(),
                    active,
                )
                .unwrap()
                .to_vec2()
                .unwrap();
            for (i, p) in pts.iter().enumerate() {
                let r = reference(&cfg, &host, *p, active);
                for k in 0..r.len() {
                    assert!((y64[i][k] - r[k]).abs() < 1e-12, "{i} {k}");
                    assert!((f64::from(y32[i][k]) - r[k]).abs() < 1e-5, "{i} {k}");
                }
            }
        }
    }

    #[test]
    fn table_gradient_matches_finite_differences() {
        let cfg = small();
        let g = HashGrid::new(&cfg).unwrap();
        let table =
            Var::from_tensor(&g.init_table("t", 5, DType::F64, &Device::Cpu).unwrap()).unwrap();
        let pts = points(40);
        let x = Tensor::from_vec(pts.concat(), (pts.len(), 3), &Device::Cpu).unwrap();
        let wts = HostRng::for_param(1, "w")
            .uniform_tensor(
                &[pts.len(), g.out_dim()],
                -1.0,
                1.0,
                DType::F64,
                &Device::Cpu,
            )
            .unwrap();
        let loss = |t: &Tensor| -> f64 {
            let y = g.encode(&x, t, 3).unwrap();
            (y.sqr().unwrap() * &wts)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let y = g.encode(&x, table.as_tensor(), 3).unwrap();
        let l = (y.sqr().unwrap() * &wts).unwrap().sum_all().unwrap();
        let grads = l.backward().unwrap();
        let gt: Vec<f64> = grads
            .get(&table)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let base: Vec<f64> = table.flatten_all().unwrap().to_vec1().unwrap();
        let shape = table.shape().clone();
        let (e, _) = g.table_shape();
        let mut checked = 0;
        for k in (0..e * 2).step_by(7) {
            let h = 1e-6;
            let mut plus = base.clone();
            plus[k] += h;
            let mut minus = base.clone();
            minus[k] -= h;
            let tp = Tensor::from_vec(plus, &shape, &Device::Cpu).unwrap();
            let tm = Tensor::from_vec(minus, &shape, &Device::Cpu).unwrap();
            let fd = (loss(&tp) - loss(&tm)) / (2.0 * h);
            assert!(
                (fd - gt[k]).abs() < 1e-6 * (1.0 + fd.abs()),
                "entry {k}: {fd} vs {}",
                gt[k]
            );
            checked += usize::from(gt[k] != 0.0);
        }
        assert!(
            checked > 20,
            "too few entries received a gradient ({checked})"
        );
        // The inactive level's entries get none.
        let last = (e - 256) * 2;
        assert!(gt[last..].iter().all(|v| *v == 0.0));
    }

    #[test]
    fn backward_does_not_depend_on_the_thread_count() {
        let cfg = HashGridConfig {
            levels: 8,
            max_resolution: 64,
            ..small()
        };
        let g = HashGrid::new(&cfg).unwrap();
        let table =
            Var::from_tensor(&g.init_table("t", 5, DType::F32, &Device::Cpu).unwrap()).unwrap();
        let pts = points(5000);
        let x = Tensor::from_vec(pts.concat(), (pts.len(), 3), &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap();
        let grad = |threads: usize| -> Vec<f32> {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let y = g.encode(&x, table.as_tensor(), 8).unwrap();
                let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                grads
                    .get(&table)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
        };
        let one = grad(1);
        assert_eq!(one, grad(2));
        assert_eq!(one, grad(5));
    }

    /// The position VJP is Σ_j g_j ∂h_j/∂x of the encoding's own values (central differences;
    /// 0 along a clamped axis), its gradients with respect to the table and to g match finite
    /// differences, and its backward does not depend on the thread count.
    #[test]
    fn position_vjp_is_the_encoding_jacobian_with_exact_gradients() {
        use crate::params::testing::check_gradients;
        use crate::params::{NamedVar, ParamKind};
        let g = HashGrid::new(&small()).unwrap();
        let dev = Device::Cpu;
        let table = Var::from_tensor(&g.init_table("t", 3, DType::F64, &dev).unwrap()).unwrap();
        let pts = points(60);
        let n = pts.len();
        let x = Tensor::from_vec(pts.concat(), (n, 3), &dev).unwrap();
        let cot = Var::from_tensor(
            &HostRng::for_param(2, "g")
                .uniform_tensor(&[n, g.out_dim()], -1.0, 1.0, DType::F64, &dev)
                .unwrap(),
        )
        .unwrap();
        let active = 3;
        let vjp: Vec<Vec<f64>> = g
            .position_vjp(&x, table.as_tensor(), cot.as_tensor(), active)
            .unwrap()
            .to_vec2()
            .unwrap();
        let cots: Vec<Vec<f64>> = cot.to_vec2().unwrap();
        let eps = 1e-7;
        let mut clamped = 0;
        for d in 0..3 {
            let moved = |sign: f64| {
                let mut p = pts.clone();
                for q in &mut p {
                    q[d] += sign * eps;
                }
                let xp = Tensor::from_vec(p.concat(), (n, 3), &dev).unwrap();
                g.encode(&xp, table.as_tensor(), active)
                    .unwrap()
                    .to_vec2::<f64>()
                    .unwrap()
            };
            let (plus, minus) = (moved(1.0), moved(-1.0));
            for i in 0..n {
                let fd: f64 = (0..g.out_dim())
                    .map(|j| cots[i][j] * (plus[i][j] - minus[i][j]) / (2.0 * eps))
                    .sum();
                assert!(
                    (vjp[i][d] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                    "point {i} axis {d}: {} vs {fd}",
                    vjp[i][d]
                );
                if pts[i][d].abs() > 1.0 {
                    assert_eq!(vjp[i][d], 0.0, "a clamped axis has no gradient");
                    clamped += 1;
                }
            }
        }
        assert!(clamped > 0, "no point outside the cube was checked");
        let weights = HostRng::for_param(3, "r")
            .uniform_tensor(&[n, 3], -1.0, 1.0, DType::F64, &dev)
            .unwrap();
        let vars = [("table", &table), ("cotangent", &cot)].map(|(name, var)| NamedVar {
            name: name.into(),
            var: var.clone(),
            kind: ParamKind::Table,
        });
        let loss = || {
            let v = g
                .position_vjp(&x, table.as_tensor(), cot.as_tensor(), active)
                .unwrap();
            (v.sqr().unwrap() * &weights).unwrap().sum_all().unwrap()
        };
        let checked = check_gradients(&vars, loss, 40, 1e-6, 1e-6);
        assert!(checked > 40, "{checked} non-zero gradients checked");
        // f32 backward with 1, 2 and 5 threads.
        let [x32, t32, c32] =
            [&x, table.as_tensor(), cot.as_tensor()].map(|t| t.to_dtype(DType::F32).unwrap());
        let (t32, c32) = (
            Var::from_tensor(&t32).unwrap(),
            Var::from_tensor(&c32).unwrap(),
        );
        let grads = |threads: usize| -> (Vec<f32>, Vec<f32>) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let v = g
                    .position_vjp(&x32, t32.as_tensor(), c32.as_tensor(), active)
                    .unwrap();
                let grads = v.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                let flat = |var: &Var| grads.get(var).unwrap().flatten_all().unwrap().to_vec1();
                (flat(&t32).unwrap(), flat(&c32).unwrap())
            })
        };
        let one = grads(1);
        assert_eq!(one, grads(2));
        assert_eq!(one, grads(5));
    }

    #[test]
    fn bad_shapes_are_refused_with_the_key() {
        let bad = HashGridConfig {
            start_levels: 0,
            ..small()
        };
        let e = bad.validate("stage1.sdf.hash").unwrap_err().to_string();
        assert!(e.contains("stage1.sdf.hash.start_levels"), "{e}");
        let bad = HashGridConfig {
            log2_table: 30,
            ..small()
        };
        assert!(HashGrid::new(&bad).is_err());
        let cfg = small();
        assert_eq!(cfg.active_levels(0), 4);
        let c2f = HashGridConfig {
            start_levels: 1,
            level_every: 10,
            ..small()
        };
        assert_eq!(
            [0, 9, 10, 25, 1000].map(|i| c2f.active_levels(i)),
            [1, 1, 2, 3, 4]
        );
    }
}
