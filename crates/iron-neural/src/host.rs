//! How iron's candle custom ops reach CPU memory: the elements of a tensor or of a storage as a
//! host slice, and the f32 / f64 dispatch of a `cpu_fwd` ([`cpu_forward`]), shared by the fused
//! MLP and chain ([`crate::fused`]) and the hash encoding's ops ([`crate::encodings::hash`]).

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};

use crate::fused::Real;

/// Runs `f` on a CPU tensor's contiguous elements in place, or on a copy when the tensor is
/// strided.
pub(crate) fn with_host_slice<T: Real, R>(
    t: &Tensor,
    f: impl FnOnce(&[T]) -> Result<R>,
) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let candle_core::Storage::Cpu(cpu) = &*storage
            && layout.is_contiguous()
        {
            return f(host_slice::<T>(cpu, layout)?);
        }
    }
    f(&t.flatten_all()?.to_vec1::<T>()?)
}

/// The elements of CPU storage `s` under the contiguous layout `l`.
pub(crate) fn host_slice<'a, T: candle_core::WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
) -> Result<&'a [T]> {
    let v = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("custom op: inputs must be contiguous"),
    }
}

/// A forward kernel on host slices in both element types the ops support (for
/// [`cpu_forward`]); each method gets the inputs' slices in the op's input order.
pub(crate) trait HostForward {
    /// The op's output in f32.
    fn forward_f32(&self, inputs: &[&[f32]]) -> Result<Vec<f32>>;
    /// The op's output in f64.
    fn forward_f64(&self, inputs: &[&[f64]]) -> Result<Vec<f64>>;
}

/// A custom op's `cpu_fwd`: runs `op` on the inputs' host slices, all f32 or all f64, and
/// returns rows of `cols` columns; `what` names the op in the error of mixed or other dtypes.
pub(crate) fn cpu_forward(
    op: &impl HostForward,
    inputs: &[(&CpuStorage, &Layout)],
    cols: usize,
    what: &str,
) -> Result<(CpuStorage, Shape)> {
    fn slices<'a, T: candle_core::WithDType>(
        inputs: &[(&'a CpuStorage, &Layout)],
    ) -> Result<Vec<&'a [T]>> {
        inputs.iter().map(|(s, l)| host_slice::<T>(s, l)).collect()
    }
    let all = |f: fn(&CpuStorage) -> bool| inputs.iter().all(|(s, _)| f(s));
    let (storage, len) = if all(|s| matches!(s, CpuStorage::F32(_))) {
        let y = op.forward_f32(&slices(inputs)?)?;
        let len = y.len();
        (CpuStorage::F32(y), len)
    } else if all(|s| matches!(s, CpuStorage::F64(_))) {
        let y = op.forward_f64(&slices(inputs)?)?;
        let len = y.len();
        (CpuStorage::F64(y), len)
    } else {
        candle_core::bail!("{what}: f32 or f64 inputs of one dtype")
    };
    Ok((storage, Shape::from((len / cols.max(1), cols))))
}
