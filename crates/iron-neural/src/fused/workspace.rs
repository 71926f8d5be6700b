//! The per-block buffers of the fused kernels ([`Workspace`]: a block's layer inputs, φ', sweep
//! values and backward scratch) and the pool that reuses them across ops ([`clear_pool`],
//! [`pool_stats`]): a dropped workspace goes back to the pool, up to a cap on the bytes held.

use super::BLOCK;
use super::math::Real;
use super::plan::{FusedPlan, LayerPlan};

/// Which buffers a workspace has (pooled workspaces are reused only for the same key).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
struct WsKey {
    /// (input, output) width of every layer.
    dims: Vec<(usize, usize)>,
    d_in: usize,
    d_out: usize,
    /// With the sweep's buffers.
    sweep: bool,
    /// With the backward's buffers.
    backward: bool,
}

/// Workspaces of finished ops, reused instead of allocated (and zeroed) again: a stage-1
/// iteration of the paper preset keeps ~3 GiB of tape alive at once, every iteration.
/// The pool never holds more than this; [`clear_pool`] empties it (each trainer does on
/// creation, so one stage's buffers do not outlive it).
const POOL_MAX_BYTES: usize = 8 << 30;
/// Bytes held by the pooled workspaces of both types.
static POOL_BYTES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
/// Workspaces taken from the pool.
static POOL_HITS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
/// Workspaces allocated because the pool had none of their key.
static POOL_MISSES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Frees every pooled workspace (their memory goes back to the allocator).
pub fn clear_pool() {
    let drained_f32: Vec<Workspace<f32>> = POOL_F32
        .lock()
        .map(|mut p| std::mem::take(&mut *p))
        .unwrap_or_default();
    let drained_f64: Vec<Workspace<f64>> = POOL_F64
        .lock()
        .map(|mut p| std::mem::take(&mut *p))
        .unwrap_or_default();
    let freed: usize = drained_f32.iter().map(|w| w.bytes).sum::<usize>()
        + drained_f64.iter().map(|w| w.bytes).sum::<usize>();
    POOL_BYTES.fetch_sub(freed, std::sync::atomic::Ordering::Relaxed);
    // Dropping them must not put them back: mark them empty first.
    for mut w in drained_f32 {
        w.a.clear();
    }
    for mut w in drained_f64 {
        w.a.clear();
    }
}

/// (workspaces reused from the pool, workspaces allocated, bytes pooled now).
pub fn pool_stats() -> (usize, usize, usize) {
    use std::sync::atomic::Ordering::Relaxed;
    (
        POOL_HITS.load(Relaxed),
        POOL_MISSES.load(Relaxed),
        POOL_BYTES.load(Relaxed),
    )
}

/// The pooled f32 workspaces ([`Real::pool`]).
pub(super) static POOL_F32: std::sync::Mutex<Vec<Workspace<f32>>> =
    std::sync::Mutex::new(Vec::new());
/// The pooled f64 workspaces ([`Real::pool`]).
pub(super) static POOL_F64: std::sync::Mutex<Vec<Workspace<f64>>> =
    std::sync::Mutex::new(Vec::new());

/// Per-block buffers (row-major, `rows` × width packed), written and read by the block kernels
/// ([`super::kernels`]).
pub(super) struct Workspace<T: Real> {
    key: WsKey,
    /// Bytes held (for the pool's cap).
    pub(super) bytes: usize,
    /// Input of every layer.
    pub(super) a: Vec<Vec<T>>,
    /// φ'(z_l) of every hidden layer.
    pub(super) d: Vec<Vec<T>>,
    /// Sweep: q_l (input-side gradient of every layer) and u_l (pre-activation side).
    pub(super) q: Vec<Vec<T>>,
    pub(super) u: Vec<Vec<T>>,
    /// Output of the block and the sweep's result.
    pub(super) y: Vec<T>,
    pub(super) gx: Vec<T>,
    /// Scratch (pre-activations).
    pub(super) z: Vec<T>,
    // Backward: the z̄ injected by the adjoint sweep, q̄ and ū of the adjoint sweep, z̄ and ā of
    // the downward pass, and the block's x̄.
    pub(super) dinj: Vec<Vec<T>>,
    pub(super) qbar: Vec<T>,
    pub(super) qbar_next: Vec<T>,
    pub(super) ubar: Vec<T>,
    pub(super) zbar: Vec<T>,
    pub(super) zbar_next: Vec<T>,
    pub(super) abar: Vec<T>,
    pub(super) xbar: Vec<T>,
    /// A chunk's parameter gradient.
    pub(super) pg: Vec<T>,
    /// Two layer inputs used in turn by a forward that keeps no tape (allocated on first use).
    pub(super) lean: Vec<Vec<T>>,
}

impl<T: Real> Drop for Workspace<T> {
    /// Returns the buffers to the pool (up to its cap).
    fn drop(&mut self) {
        use std::sync::atomic::Ordering;
        if self.a.is_empty() {
            return;
        }
        let Ok(mut pool) = T::pool().lock() else {
            return;
        };
        if POOL_BYTES.load(Ordering::Relaxed) + self.bytes > POOL_MAX_BYTES {
            return;
        }
        POOL_BYTES.fetch_add(self.bytes, Ordering::Relaxed);
        let take = std::mem::take::<Vec<T>>;
        let take2 = std::mem::take::<Vec<Vec<T>>>;
        let ws = Self {
            key: std::mem::take(&mut self.key),
            bytes: self.bytes,
            a: take2(&mut self.a),
            d: take2(&mut self.d),
            q: take2(&mut self.q),
            u: take2(&mut self.u),
            y: take(&mut self.y),
            gx: take(&mut self.gx),
            z: take(&mut self.z),
            dinj: take2(&mut self.dinj),
            qbar: take(&mut self.qbar),
            qbar_next: take(&mut self.qbar_next),
            ubar: take(&mut self.ubar),
            zbar: take(&mut self.zbar),
            zbar_next: take(&mut self.zbar_next),
            abar: take(&mut self.abar),
            xbar: take(&mut self.xbar),
            pg: take(&mut self.pg),
            lean: take2(&mut self.lean),
        };
        pool.push(ws);
    }
}

impl<T: Real> Workspace<T> {
    /// A workspace from the pool, or a new one. Its buffers hold stale values: every kernel
    /// writes what it later reads.
    pub(super) fn take(plan: &FusedPlan, sweep: bool, backward: bool) -> Self {
        let key = WsKey {
            dims: plan.layers.iter().map(|l| (l.inp, l.out)).collect(),
            d_in: plan.d_in,
            d_out: plan.d_out,
            sweep,
            backward,
        };
        if let Ok(mut pool) = T::pool().lock()
            && let Some(i) = pool.iter().position(|w| w.key == key)
        {
            let ws = pool.swap_remove(i);
            POOL_BYTES.fetch_sub(ws.bytes, std::sync::atomic::Ordering::Relaxed);
            POOL_HITS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return ws;
        }
        POOL_MISSES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut ws = Self::new(plan, sweep, backward);
        ws.key = key;
        ws
    }

    /// A new workspace with zeroed buffers for `plan` (its key left to [`Self::take`]).
    fn new(plan: &FusedPlan, sweep: bool, backward: bool) -> Self {
        let b = BLOCK;
        let h = plan.hidden();
        let mw = plan.max_width();
        let per_layer = |f: &dyn Fn(&LayerPlan) -> usize, count: usize, on: bool| -> Vec<Vec<T>> {
            if on {
                plan.layers[..count]
                    .iter()
                    .map(|l| vec![T::ZERO; b * f(l)])
                    .collect()
            } else {
                Vec::new()
            }
        };
        let bw = |on: bool| {
            if on {
                vec![T::ZERO; b * mw]
            } else {
                Vec::new()
            }
        };
        let mut ws = Self {
            key: WsKey::default(),
            bytes: 0,
            a: per_layer(&|l| l.inp, h + 1, true),
            d: per_layer(&|l| l.out, h, true),
            q: per_layer(&|l| l.inp, h + 1, sweep),
            u: per_layer(&|l| l.out, h, sweep),
            y: vec![T::ZERO; b * plan.d_out],
            gx: vec![T::ZERO; b * plan.d_in],
            z: vec![T::ZERO; b * mw],
            dinj: per_layer(&|l| l.out, h, backward && sweep),
            qbar: bw(backward && sweep),
            qbar_next: bw(backward && sweep),
            ubar: bw(backward && sweep),
            zbar: bw(backward),
            zbar_next: bw(backward),
            abar: bw(backward),
            xbar: if backward {
                vec![T::ZERO; b * plan.d_in]
            } else {
                Vec::new()
            },
            pg: if backward {
                vec![T::ZERO; plan.param_len]
            } else {
                Vec::new()
            },
            lean: Vec::new(),
        };
        let len = |v: &Vec<Vec<T>>| v.iter().map(Vec::len).sum::<usize>();
        ws.bytes = std::mem::size_of::<T>()
            * (len(&ws.a)
                + len(&ws.d)
                + len(&ws.q)
                + len(&ws.u)
                + len(&ws.dinj)
                + ws.y.len()
                + ws.gx.len()
                + ws.z.len()
                + ws.qbar.len()
                + ws.qbar_next.len()
                + ws.ubar.len()
                + ws.zbar.len()
                + ws.zbar_next.len()
                + ws.abar.len()
                + ws.xbar.len()
                + ws.pg.len());
        ws
    }
}
