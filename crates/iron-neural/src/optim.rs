//! Adam with parameter groups and a serializable state.
//!
//! Why our own: candle-nn's optimizers keep their moments private, so a checkpoint could not
//! hold them and `--resume` would not continue bit for bit. This one exports its whole state
//! as named tensors ([`Adam::export_state`]) that go into the checkpoint file next to the
//! weights, and imports them back ([`Adam::import_state`]).
//!
//! The update is PyTorch's `torch.optim.Adam` with its defaults (β1 = 0.9, β2 = 0.999,
//! ε = 1e-8, no weight decay, no AMSGrad), bias-corrected, per element, in the parameter's
//! dtype:
//!
//! ```text
//! t ← t + 1                                   (per parameter)
//! m ← β1·m + (1 − β1)·g
//! v ← β2·v + (1 − β2)·g²
//! θ ← θ − (lr / (1 − β1^t)) · m / (√v / √(1 − β2^t) + ε)
//! ```
//!
//! (PyTorch ≥ 1.13 writes the first line as `m.lerp_(g, 1 − β1)`, which can differ from this in
//! the last bit; the bias-correction factors are computed in f64 as PyTorch does in Python.)
//!
//! Parameters are organized in [`ParamGroup`]s with their own learning rate (stage 2: SDF 1e-5,
//! materials 1e-4, light 1e-2). [`Adam::step`] multiplies every group's rate by a common
//! `lr_scale`, the value of a [`crate::schedule::LrSchedule`] at the current iteration.
//!
//! **A parameter without a gradient in a step is left untouched: its value, its moments and its
//! step count do not change.** This matches PyTorch, which skips parameters whose `.grad` is
//! `None` (the default since `zero_grad(set_to_none=True)`); in candle a parameter that did not
//! take part in the loss simply has no entry in the [`GradStore`]. Each parameter therefore has
//! its own step count `t`, as in PyTorch's per-parameter `state["step"]`.
//!
//! **Hash tables may be updated sparsely** ([`AdamConfig::sparse_tables`]): in a table's
//! parameter ([`ParamKind::Table`], named in [`ParamGroup::tables`]) an entry whose gradient is
//! exactly 0 (no sample read it this step) keeps its value and its moments, as tiny-cuda-nn's
//! Adam does for encoding parameters and PyTorch's `SparseAdam` for sparse gradients. The bias
//! correction uses the parameter's step count, as `SparseAdam` does (tiny-cuda-nn counts per
//! entry). Entries with a gradient get exactly the dense update.
//!
//! f32 parameters on the CPU (the trainers' case) keep their moments in host memory and are
//! updated in place in one parallel pass, so that a sparse update writes only the entries it
//! changes: on `fast`'s stage 2 (a texture table of 4.2M values) the update took 20 ms densely
//! and 6.5 ms sparsely (`iron bench stage2 --preset fast`).

use std::cell::RefCell;
use std::collections::btree_map::Entry;
use std::collections::{BTreeMap, BTreeSet, HashSet};

use anyhow::{Context, Result, anyhow, bail, ensure};
use candle_core::{CpuStorage, DType, InplaceOp1, Layout, Tensor, Var, backprop::GradStore};
use serde::{Deserialize, Serialize};

use crate::host::with_host_slice;
use crate::params::{NamedVar, ParamKind};

/// Adam's hyper-parameters other than the learning rate (PyTorch's defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Decay of the first-moment (mean) estimate; default 0.9.
    pub beta1: f64,
    /// Decay of the second-moment (uncentred variance) estimate; default 0.999.
    pub beta2: f64,
    /// Added to `√v̂` in the denominator; default 1e-8.
    pub eps: f64,
    /// Update a hash table's entries only where their gradient is not 0 (module docs);
    /// default false, every entry of every parameter (PyTorch's `Adam`). Only parameters of
    /// kind [`ParamKind::Table`] are affected.
    #[serde(default)]
    pub sparse_tables: bool,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            sparse_tables: false,
        }
    }
}

impl AdamConfig {
    /// Checks `0 ≤ β < 1` and `ε > 0` (finite).
    pub fn validate(&self) -> Result<()> {
        for (name, b) in [("beta1", self.beta1), ("beta2", self.beta2)] {
            ensure!(
                (0.0..1.0).contains(&b),
                "Adam {name} must be in [0, 1), got {b}"
            );
        }
        ensure!(
            self.eps.is_finite() && self.eps > 0.0,
            "Adam eps must be positive and finite, got {}",
            self.eps
        );
        Ok(())
    }
}

/// A set of parameters sharing one learning rate.
#[derive(Clone, Debug)]
pub struct ParamGroup {
    /// The group's name (e.g. `"sdf"`, `"materials"`, `"light"`), used by
    /// [`Adam::set_group_lr`] and in error messages.
    pub name: String,
    /// Base learning rate of the group (before the schedule's `lr_scale`).
    pub lr: f64,
    /// The parameters, by unique name (the same names as in the checkpoint's model tensors).
    pub params: Vec<(String, Var)>,
    /// The names of the parameters that are hash tables ([`ParamKind::Table`]), which
    /// [`AdamConfig::sparse_tables`] updates sparsely.
    pub tables: BTreeSet<String>,
}

impl ParamGroup {
    /// A group from its name, learning rate and named parameters.
    pub fn new(name: impl Into<String>, lr: f64, params: Vec<(String, Var)>) -> Self {
        Self {
            name: name.into(),
            lr,
            params,
            tables: BTreeSet::new(),
        }
    }

    /// A group of named variables, the hash tables among them recorded in [`Self::tables`].
    pub fn of_vars(name: impl Into<String>, lr: f64, vars: Vec<NamedVar>) -> Self {
        let tables = vars
            .iter()
            .filter(|v| v.kind == ParamKind::Table)
            .map(|v| v.name.clone())
            .collect();
        let params = vars.into_iter().map(|v| (v.name, v.var)).collect();
        Self {
            tables,
            ..Self::new(name, lr, params)
        }
    }
}

/// Adam's moments of one parameter, same shape and dtype as the parameter.
#[derive(Clone, Debug)]
enum Moments {
    /// An f32 parameter on the CPU: row-major host values, updated in place.
    Host { m: Vec<f32>, v: Vec<f32> },
    /// Any other parameter: tensors, replaced at every update.
    Tensors { m: Tensor, v: Tensor },
}

impl Moments {
    /// Zero moments for `theta`.
    fn zeros(theta: &Tensor) -> candle_core::Result<Self> {
        if is_host_f32(theta) {
            let n = theta.elem_count();
            return Ok(Self::Host {
                m: vec![0.0; n],
                v: vec![0.0; n],
            });
        }
        Ok(Self::Tensors {
            m: theta.zeros_like()?,
            v: theta.zeros_like()?,
        })
    }

    /// The moments `m`, `v` given as tensors, kept in the form [`Self::zeros`] picks for
    /// `theta`.
    fn of_tensors(theta: &Tensor, m: Tensor, v: Tensor) -> candle_core::Result<Self> {
        if is_host_f32(theta) {
            let host = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
            return Ok(Self::Host {
                m: host(&m)?,
                v: host(&v)?,
            });
        }
        Ok(Self::Tensors { m, v })
    }

    /// `(m, v)` as tensors shaped like `theta`.
    fn to_tensors(&self, theta: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        match self {
            Self::Host { m, v } => Ok((
                Tensor::from_slice(m, theta.shape(), theta.device())?,
                Tensor::from_slice(v, theta.shape(), theta.device())?,
            )),
            Self::Tensors { m, v } => Ok((m.clone(), v.clone())),
        }
    }
}

/// Whether `t` is an f32 tensor on the CPU (the host update's case).
fn is_host_f32(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu()
}

/// Adam's state for one parameter.
#[derive(Clone, Debug)]
struct ParamState {
    moments: Moments,
    /// Number of updates this parameter received (PyTorch's `state["step"]`).
    step: u64,
}

/// Prefix of the first-moment tensors in [`Adam::export_state`].
pub const STATE_M: &str = "m/";
/// Prefix of the second-moment tensors in [`Adam::export_state`].
pub const STATE_V: &str = "v/";
/// Prefix of the step-count tensors (I64 scalars) in [`Adam::export_state`].
pub const STATE_STEP: &str = "step/";

/// Adam over named parameters in groups with their own learning rates (see the module
/// documentation for the exact update).
#[derive(Debug)]
pub struct Adam {
    config: AdamConfig,
    groups: Vec<ParamGroup>,
    /// State of the parameters that received at least one update, by parameter name.
    state: BTreeMap<String, ParamState>,
}

impl Adam {
    /// An optimizer over `groups`. Fails when a parameter name appears twice (in any groups),
    /// a group name appears twice, a learning rate is negative or not finite, or `config` is
    /// invalid. All moments start at zero (created lazily at a parameter's first update).
    pub fn new(groups: Vec<ParamGroup>, config: AdamConfig) -> Result<Self> {
        config.validate()?;
        let mut group_names = HashSet::new();
        let mut param_names = HashSet::new();
        for g in &groups {
            ensure!(
                group_names.insert(g.name.as_str()),
                "Adam: parameter group `{}` appears twice",
                g.name
            );
            check_lr(g.lr).with_context(|| format!("Adam: parameter group `{}`", g.name))?;
            for (name, _) in &g.params {
                ensure!(
                    param_names.insert(name.as_str()),
                    "Adam: parameter `{name}` appears twice (group `{}`)",
                    g.name
                );
            }
        }
        Ok(Self {
            config,
            groups,
            state: BTreeMap::new(),
        })
    }

    /// An optimizer with one group called `"all"`.
    pub fn single(params: Vec<(String, Var)>, lr: f64, config: AdamConfig) -> Result<Self> {
        Self::new(vec![ParamGroup::new("all", lr, params)], config)
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// The parameter groups.
    pub fn groups(&self) -> &[ParamGroup] {
        &self.groups
    }

    /// Sets the base learning rate of the group called `group`.
    pub fn set_group_lr(&mut self, group: &str, lr: f64) -> Result<()> {
        check_lr(lr).with_context(|| format!("Adam: parameter group `{group}`"))?;
        let names: Vec<&str> = self.groups.iter().map(|g| g.name.as_str()).collect();
        let joined = names.join(", ");
        let g = self
            .groups
            .iter_mut()
            .find(|g| g.name == group)
            .ok_or_else(|| anyhow!("Adam: no parameter group `{group}` (groups: {joined})"))?;
        g.lr = lr;
        Ok(())
    }

    /// The base learning rate of the group called `group`.
    pub fn group_lr(&self, group: &str) -> Option<f64> {
        self.groups.iter().find(|g| g.name == group).map(|g| g.lr)
    }

    /// How many updates the parameter `name` has received (0 before its first gradient);
    /// `None` for an unknown name.
    pub fn step_count(&self, name: &str) -> Option<u64> {
        if !self.params().any(|(n, _)| n == name) {
            return None;
        }
        Some(self.state.get(name).map_or(0, |s| s.step))
    }

    /// All parameters with their names, group by group.
    pub fn params(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.groups
            .iter()
            .flat_map(|g| g.params.iter().map(|(n, v)| (n.as_str(), v)))
    }

    /// One Adam update of every parameter that has a gradient in `grads`, with learning rate
    /// `group.lr * lr_scale` (`lr_scale` ≥ 0, typically [`crate::schedule::LrSchedule::factor`]).
    /// Parameters without a gradient are skipped entirely, and with
    /// [`AdamConfig::sparse_tables`] so are a table's entries whose gradient is 0 (module
    /// documentation). Fails when a gradient's shape or dtype differs from its parameter's.
    pub fn step(&mut self, grads: &GradStore, lr_scale: f64) -> Result<()> {
        ensure!(
            lr_scale.is_finite() && lr_scale >= 0.0,
            "Adam: lr_scale must be finite and non-negative, got {lr_scale}"
        );
        let AdamConfig {
            beta1,
            beta2,
            eps,
            sparse_tables,
        } = self.config;
        for group in &self.groups {
            let lr = group.lr * lr_scale;
            for (name, var) in &group.params {
                let Some(grad) = grads.get(var.as_tensor()) else {
                    continue;
                };
                let theta = var.as_tensor();
                ensure!(
                    grad.dims() == theta.dims() && grad.dtype() == theta.dtype(),
                    "Adam: gradient of `{name}` is {:?} {:?}, the parameter is {:?} {:?}",
                    grad.dtype(),
                    grad.dims(),
                    theta.dtype(),
                    theta.dims()
                );
                let constants = |t: u64| StepConstants {
                    beta1,
                    beta2,
                    eps,
                    step_size: lr / (1.0 - beta1.powf(t as f64)),
                    inv_sqrt_bias2: 1.0 / (1.0 - beta2.powf(t as f64)).sqrt(),
                    sparse: sparse_tables && group.tables.contains(name),
                };
                let grad = grad.detach();
                let updating = || format!("Adam: updating `{name}`");
                match self.state.entry(name.clone()) {
                    Entry::Occupied(mut e) => {
                        let s = e.get_mut();
                        let t = s.step + 1;
                        update(var, &grad, &mut s.moments, &constants(t)).with_context(updating)?;
                        s.step = t;
                    }
                    Entry::Vacant(e) => {
                        // The state is stored only once the first update succeeded.
                        let mut moments = Moments::zeros(theta)
                            .with_context(|| format!("Adam: moments of `{name}`"))?;
                        update(var, &grad, &mut moments, &constants(1)).with_context(updating)?;
                        e.insert(ParamState { moments, step: 1 });
                    }
                }
            }
        }
        Ok(())
    }

    /// The optimizer's state as named tensors: for every parameter that has received at least
    /// one update, `m/<name>` and `v/<name>` (same shape and dtype as the parameter) and
    /// `step/<name>` (an I64 scalar). Learning rates and betas are configuration, not state,
    /// and are not included. The tensors are snapshots: later steps do not change them.
    pub fn export_state(&self) -> Result<Vec<(String, Tensor)>> {
        let vars: BTreeMap<&str, &Var> = self.params().collect();
        let mut out = Vec::with_capacity(3 * self.state.len());
        for (name, s) in &self.state {
            let step = i64::try_from(s.step)
                .map_err(|_| anyhow!("Adam: step count of `{name}` overflows i64"))?;
            let theta = vars[name.as_str()].as_tensor();
            let (m, v) = s.moments.to_tensors(theta)?;
            out.push((format!("{STATE_M}{name}"), m));
            out.push((format!("{STATE_V}{name}"), v));
            out.push((
                format!("{STATE_STEP}{name}"),
                Tensor::new(step, theta.device())?,
            ));
        }
        Ok(out)
    }

    /// Replaces the whole state by one exported with [`Adam::export_state`] (parameters absent
    /// from `tensors` start fresh). Validates everything before changing anything: every name
    /// must be `m/`, `v/` or `step/` followed by a parameter of this optimizer; each listed
    /// parameter needs all three; moments must have the parameter's shape and dtype, step
    /// counts must be I64 scalars ≥ 1. Tensors are moved to the parameter's device.
    pub fn import_state(
        &mut self,
        tensors: impl IntoIterator<Item = (String, Tensor)>,
    ) -> Result<()> {
        let vars: BTreeMap<&str, &Var> = self.params().collect();
        let mut parts: BTreeMap<String, [Option<Tensor>; 3]> = BTreeMap::new();
        for (key, tensor) in tensors {
            let (slot, name) = if let Some(n) = key.strip_prefix(STATE_M) {
                (0, n)
            } else if let Some(n) = key.strip_prefix(STATE_V) {
                (1, n)
            } else if let Some(n) = key.strip_prefix(STATE_STEP) {
                (2, n)
            } else {
                bail!(
                    "Adam state: tensor `{key}` is not `{STATE_M}…`, `{STATE_V}…` or `{STATE_STEP}…`"
                );
            };
            ensure!(
                vars.contains_key(name),
                "Adam state: tensor `{key}` is for parameter `{name}`, which this optimizer does not have"
            );
            let entry = parts.entry(name.to_owned()).or_default();
            ensure!(
                entry[slot].is_none(),
                "Adam state: tensor `{key}` appears twice"
            );
            entry[slot] = Some(tensor);
        }
        let mut state = BTreeMap::new();
        for (name, [m, v, step]) in parts {
            let var = vars[name.as_str()];
            let p = var.as_tensor();
            let moment = |t: Option<Tensor>, prefix: &str| -> Result<Tensor> {
                let t = t.ok_or_else(|| {
                    anyhow!("Adam state: `{prefix}{name}` is missing (the state of `{name}` is incomplete)")
                })?;
                ensure!(
                    t.dims() == p.dims() && t.dtype() == p.dtype(),
                    "Adam state: `{prefix}{name}` is {:?} {:?}, the parameter is {:?} {:?}",
                    t.dtype(),
                    t.dims(),
                    p.dtype(),
                    p.dims()
                );
                Ok(t.to_device(p.device())?.detach())
            };
            let m = moment(m, STATE_M)?;
            let v = moment(v, STATE_V)?;
            let step = step.ok_or_else(|| {
                anyhow!("Adam state: `{STATE_STEP}{name}` is missing (the state of `{name}` is incomplete)")
            })?;
            ensure!(
                step.dtype() == DType::I64 && step.elem_count() == 1,
                "Adam state: `{STATE_STEP}{name}` must be one I64 value, got {:?} {:?}",
                step.dtype(),
                step.dims()
            );
            let count = step.flatten_all()?.to_vec1::<i64>()?[0];
            ensure!(
                count >= 1,
                "Adam state: `{STATE_STEP}{name}` is {count}, expected ≥ 1"
            );
            let moments = Moments::of_tensors(p, m, v)?;
            state.insert(
                name,
                ParamState {
                    moments,
                    step: count as u64,
                },
            );
        }
        self.state = state;
        Ok(())
    }
}

fn check_lr(lr: f64) -> Result<()> {
    ensure!(
        lr.is_finite() && lr >= 0.0,
        "learning rate must be finite and non-negative, got {lr}"
    );
    Ok(())
}

/// The per-step constants of one parameter's update (module docs).
struct StepConstants {
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// lr / (1 − β1^t).
    step_size: f64,
    /// 1 / √(1 − β2^t).
    inv_sqrt_bias2: f64,
    /// Entries with a zero gradient are left as they are ([`AdamConfig::sparse_tables`]).
    sparse: bool,
}

/// One update of `var` and its `moments` from `grad`: in place on the host for
/// [`Moments::Host`], by tensor ops otherwise. On an error nothing has changed.
fn update(
    var: &Var,
    grad: &Tensor,
    moments: &mut Moments,
    k: &StepConstants,
) -> candle_core::Result<()> {
    match moments {
        Moments::Host { m, v } => with_host_slice::<f32, _>(grad, |g| {
            var.as_tensor().inplace_op1(&HostStep {
                grad: g,
                m: RefCell::new(m),
                v: RefCell::new(v),
                k,
            })
        }),
        Moments::Tensors { m, v } => {
            let (m1, v1, next) = tensor_update(var.as_tensor(), grad, m, v, k)?;
            var.set(&next)?;
            (*m, *v) = (m1, v1);
            Ok(())
        }
    }
}

/// The update as candle tensor ops: `(m, v, θ)` after the step.
fn tensor_update(
    theta: &Tensor,
    grad: &Tensor,
    m: &Tensor,
    v: &Tensor,
    k: &StepConstants,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let theta = theta.detach();
    let m1 = (m.affine(k.beta1, 0.0)? + grad.affine(1.0 - k.beta1, 0.0)?)?;
    let v1 = (v.affine(k.beta2, 0.0)? + grad.sqr()?.affine(1.0 - k.beta2, 0.0)?)?;
    let denom = v1.sqrt()?.affine(k.inv_sqrt_bias2, k.eps)?;
    let delta = (m1.affine(k.step_size, 0.0)? / denom)?;
    let next = (&theta - delta)?;
    if !k.sparse {
        return Ok((m1, v1, next));
    }
    let touched = grad.ne(0.0)?;
    Ok((
        touched.where_cond(&m1, m)?,
        touched.where_cond(&v1, v)?,
        touched.where_cond(&next, &theta)?,
    ))
}

/// Elements per parallel task of [`HostStep`].
const HOST_CHUNK: usize = 1 << 14;

/// The update of an f32 CPU parameter in place, in one parallel pass, op for op in the order
/// and precision of [`tensor_update`] (candle's `affine(a, b)` is `x·a + b` with a and b
/// rounded to f32), so the bits are the same.
struct HostStep<'a> {
    grad: &'a [f32],
    m: RefCell<&'a mut Vec<f32>>,
    v: RefCell<&'a mut Vec<f32>>,
    k: &'a StepConstants,
}

impl InplaceOp1 for HostStep<'_> {
    fn name(&self) -> &'static str {
        "adam-step"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        use rayon::prelude::*;
        let CpuStorage::F32(all) = storage else {
            candle_core::bail!("Adam: the host update needs an f32 parameter");
        };
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("Adam: the host update needs a contiguous parameter");
        };
        let theta = &mut all[start..end];
        let (mut m, mut v) = (self.m.borrow_mut(), self.v.borrow_mut());
        if theta.len() != self.grad.len() || m.len() != theta.len() || v.len() != theta.len() {
            candle_core::bail!("Adam: parameter, gradient and moments differ in size");
        }
        let k = self.k;
        let c = |x: f64| x as f32;
        let (b1, nb1, b2, nb2) = (c(k.beta1), c(1.0 - k.beta1), c(k.beta2), c(1.0 - k.beta2));
        let (inv_b2, eps, step, sparse) = (c(k.inv_sqrt_bias2), c(k.eps), c(k.step_size), k.sparse);
        theta
            .par_chunks_mut(HOST_CHUNK)
            .zip(m.par_chunks_mut(HOST_CHUNK))
            .zip(v.par_chunks_mut(HOST_CHUNK))
            .zip(self.grad.par_chunks(HOST_CHUNK))
            .for_each(|(((th, m), v), g)| {
                for i in 0..th.len() {
                    let gi = g[i];
                    if sparse && gi == 0.0 {
                        continue;
                    }
                    m[i] = (m[i] * b1 + 0.0) + (gi * nb1 + 0.0);
                    v[i] = (v[i] * b2 + 0.0) + ((gi * gi) * nb2 + 0.0);
                    let denom = v[i].sqrt() * inv_b2 + eps;
                    th[i] -= (m[i] * step + 0.0) / denom;
                }
            });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::HostRng;

    /// The in-place host update gives the bits of the tensor ops, dense and sparse, and the
    /// sparse one leaves the entries without a gradient exactly as they were.
    #[test]
    fn host_update_is_the_tensor_update_bit_for_bit() {
        let dev = candle_core::Device::Cpu;
        let mut rng = HostRng::for_param(3, "adam");
        let mut t = |scale: f64| {
            rng.normal_tensor(&[70_001], 0.0, scale, DType::F32, &dev)
                .unwrap()
        };
        let (theta, g, m) = (t(1.0), t(1e-3), t(1e-4));
        let v = t(1e-6).sqr().unwrap();
        // A third of the entries without a gradient, as a table's untouched entries.
        let mut gh: Vec<f32> = g.to_vec1().unwrap();
        for (i, x) in gh.iter_mut().enumerate() {
            if i % 3 == 1 {
                *x = 0.0;
            }
        }
        let grad = Tensor::from_vec(gh, 70_001, &dev).unwrap();
        let constants = |step: u64, eps: f64, sparse: bool| StepConstants {
            beta1: 0.9,
            beta2: 0.999,
            eps,
            step_size: 1e-2 / (1.0 - 0.9f64.powf(step as f64)),
            inv_sqrt_bias2: 1.0 / (1.0 - 0.999f64.powf(step as f64)).sqrt(),
            sparse,
        };
        let bits = |t: &Tensor| -> Vec<u32> {
            t.to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect()
        };
        for (step, eps, sparse) in [
            (1u64, 1e-8, false),
            (2, 1e-15, false),
            (1000, 1e-8, false),
            (1, 1e-8, true),
            (1000, 1e-15, true),
        ] {
            let k = constants(step, eps, sparse);
            let (em, ev, etheta) = tensor_update(&theta, &grad, &m, &v, &k).unwrap();
            let var = Var::from_tensor(&theta).unwrap();
            let mut moments = Moments::of_tensors(&theta, m.clone(), v.clone()).unwrap();
            assert!(matches!(moments, Moments::Host { .. }));
            update(&var, &grad, &mut moments, &k).unwrap();
            let (hm, hv) = moments.to_tensors(&theta).unwrap();
            assert_eq!(bits(&em), bits(&hm));
            assert_eq!(bits(&ev), bits(&hv));
            assert_eq!(bits(&etheta), bits(var.as_tensor()));
            let (before, after) = (bits(&theta), bits(var.as_tensor()));
            let (mb, ma) = (bits(&m), bits(&hm));
            for i in (1..70_001).step_by(3) {
                if sparse {
                    assert_eq!((before[i], mb[i]), (after[i], ma[i]), "entry {i}");
                } else {
                    assert_ne!(mb[i], ma[i], "entry {i}: the dense update decays m");
                }
            }
        }
        // Other dtypes keep tensor moments.
        let f64s = theta.to_dtype(DType::F64).unwrap();
        assert!(matches!(
            Moments::zeros(&f64s).unwrap(),
            Moments::Tensors { .. }
        ));
    }
}
