//! Named parameters and their deterministic initialization.
//!
//! Every network of this crate owns its trainable tensors as [`Var`]s and lists them, with stable
//! dotted names, through the [`Parameters`] trait: `<prefix>.lin<l>.v` / `.g` / `.b` for a
//! weight-normalized linear layer (direction, gain, bias), `<prefix>.lin<l>.w` / `.b` for a plain
//! one, and `<prefix>.<name>` for scalars. The names are the keys of checkpoints and of optimizer
//! state, so they never depend on construction order.
//!
//! Initial values are drawn on the host by [`HostRng`]: one PCG-64 stream per parameter, selected
//! by the run seed and a name, so the value of `sdf.lin3.v` depends only on the seed and on that
//! layer's name, shape and init rule. Linear layers draw from the streams `<layer>.w` and
//! `<layer>.b` whether or not they are weight-normalized, so switching weight normalization on or
//! off leaves the initial effective weights unchanged.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::Rng;
use rand_pcg::Pcg64;

/// What a parameter is, so counts can tell weights and biases from weight-norm gains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// A weight matrix: the plain `w` or the weight-norm direction `v`, shape `[out, in]`.
    Weight,
    /// A bias vector, shape `[out]`.
    Bias,
    /// A weight-norm gain `g` (one per output unit), shape `[out]`.
    Gain,
    /// Any other learned quantity (NeuS variance, light intensity), usually shape `[1]`.
    Scalar,
    /// The feature table of a hash encoding, `[E, F]` (its own learning rate).
    Table,
}

/// One trainable variable with its stable name.
#[derive(Debug, Clone)]
pub struct NamedVar {
    /// Dotted, stable name, e.g. `sdf.lin3.v`.
    pub name: String,
    /// The variable itself (shares storage with the network that owns it).
    pub var: Var,
    /// Its role, for counting and for optimizer groups.
    pub kind: ParamKind,
}

/// Number of scalars in a set of parameters, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ParamCount {
    /// Entries of weight matrices (`w` or weight-norm `v`) and of biases: the number PyTorch
    /// reports for the same network without weight normalization.
    pub weights_and_biases: usize,
    /// Entries of weight-norm gains `g` (one per output unit of every normalized layer).
    pub gains: usize,
    /// Entries of other parameters ([`ParamKind::Scalar`], [`ParamKind::Table`]).
    pub other: usize,
}

impl ParamCount {
    /// All trainable scalars.
    pub fn total(&self) -> usize {
        self.weights_and_biases + self.gains + self.other
    }
}

/// Anything that owns trainable variables.
pub trait Parameters {
    /// Every trainable variable with its stable name, in a fixed order (layer by layer, and
    /// within a layer `v`/`w`, `g`, `b`).
    fn named_vars(&self) -> Vec<NamedVar>;

    /// The variables alone, in the order of [`Parameters::named_vars`].
    fn vars(&self) -> Vec<Var> {
        self.named_vars().into_iter().map(|n| n.var).collect()
    }

    /// The variables as `(name, var)` pairs, in the order of [`Parameters::named_vars`] (for the
    /// optimizer and checkpoints).
    fn named_pairs(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .map(|n| (n.name, n.var))
            .collect()
    }

    /// Scalar counts by kind.
    fn param_count(&self) -> ParamCount {
        let mut count = ParamCount::default();
        for p in self.named_vars() {
            let n = p.var.elem_count();
            match p.kind {
                ParamKind::Weight | ParamKind::Bias => count.weights_and_biases += n,
                ParamKind::Gain => count.gains += n,
                ParamKind::Scalar | ParamKind::Table => count.other += n,
            }
        }
        count
    }

    /// Inserts every variable into `varmap` under its name (the variables are shared, not
    /// copied), e.g. to save them with [`VarMap::save`]. Fails if a name is already taken.
    fn register(&self, varmap: &VarMap) -> Result<()> {
        let mut data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap mutex poisoned".into()))?;
        for p in self.named_vars() {
            if data.contains_key(&p.name) {
                candle_core::bail!("parameter name {} registered twice", p.name);
            }
            data.insert(p.name, p.var);
        }
        Ok(())
    }
}

/// Seeded host-side random numbers for initial parameter values.
///
/// One stream per parameter: PCG-64 with its state taken from the seed and its stream selector
/// from the FNV-1a hash of the parameter name.
pub struct HostRng(Pcg64);

impl HostRng {
    /// The stream of parameter `name` for run seed `seed`.
    pub fn for_param(seed: u64, name: &str) -> Self {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in name.bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        let state = (u128::from(seed) << 64) | u128::from(seed ^ 0x9e37_79b9_7f4a_7c15);
        Self(Pcg64::new(state, u128::from(h)))
    }

    /// Uniform sample in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.0.random::<f64>()
    }

    /// Normal sample with mean `mean` and standard deviation `std` (Box–Muller).
    pub fn normal(&mut self, mean: f64, std: f64) -> f64 {
        let u1 = 1.0 - self.0.random::<f64>(); // (0, 1]: log is finite
        let u2 = self.0.random::<f64>();
        mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

impl HostRng {
    /// A tensor of `shape` with entries uniform in `[lo, hi)`, drawn in row-major order.
    pub fn uniform_tensor(
        &mut self,
        shape: &[usize],
        lo: f64,
        hi: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let n = shape.iter().product();
        let data: Vec<f64> = (0..n).map(|_| self.uniform(lo, hi)).collect();
        Tensor::from_vec(data, shape, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(device)
    }

    /// A tensor of `shape` with normal entries N(`mean`, `std`²), drawn in row-major order.
    pub fn normal_tensor(
        &mut self,
        shape: &[usize],
        mean: f64,
        std: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let n = shape.iter().product();
        let data: Vec<f64> = (0..n).map(|_| self.normal(mean, std)).collect();
        Tensor::from_vec(data, shape, &Device::Cpu)?
            .to_dtype(dtype)?
            .to_device(device)
    }
}

/// A `Var` of `dtype` on `device` holding host values `data` of shape `shape`.
pub(crate) fn var_from_host(
    data: Vec<f64>,
    shape: &[usize],
    dtype: DType,
    device: &Device,
) -> Result<Var> {
    let t = Tensor::from_vec(data, shape, &Device::Cpu)?
        .to_dtype(dtype)?
        .to_device(device)?;
    Var::from_tensor(&t)
}

/// Test support: parameter gradients against finite differences.
#[cfg(test)]
pub(crate) mod testing {
    use candle_core::{Device, Tensor};

    use super::NamedVar;

    /// Checks the gradient of the scalar `loss()` with respect to every variable of `vars`
    /// (f64 tensors) against central differences with step `eps`, at about `samples` entries
    /// of each, within `tol · (1 + |fd|)`; returns how many checked entries had a non-zero
    /// gradient. The variables are set back to their values.
    pub fn check_gradients(
        vars: &[NamedVar],
        loss: impl Fn() -> Tensor,
        samples: usize,
        eps: f64,
        tol: f64,
    ) -> usize {
        let grads = loss().backward().unwrap();
        let mut nonzero = 0;
        for nv in vars {
            let g: Vec<f64> = grads
                .get(&nv.var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let base: Vec<f64> = nv.var.flatten_all().unwrap().to_vec1().unwrap();
            let at = |k: usize, v: f64| -> f64 {
                let mut b = base.clone();
                b[k] = v;
                let t = Tensor::from_vec(b, nv.var.shape(), &Device::Cpu).unwrap();
                nv.var.set(&t).unwrap();
                loss().to_scalar::<f64>().unwrap()
            };
            for k in (0..base.len()).step_by((base.len() / samples.max(1)).max(1)) {
                let fd = (at(k, base[k] + eps) - at(k, base[k] - eps)) / (2.0 * eps);
                at(k, base[k]);
                assert!(
                    (fd - g[k]).abs() < tol * (1.0 + fd.abs()),
                    "{}[{k}]: finite difference {fd}, gradient {}",
                    nv.name,
                    g[k]
                );
                nonzero += usize::from(g[k] != 0.0);
            }
        }
        nonzero
    }
}
