//! The learned fields of IRON (docs/method.md §2), one file per role.
//!
//! | field | file | output |
//! |---|---|---|
//! | SDF S with feature f and exact ∇ₓS | [`sdf`] | `[N,1]`, `[N,F]`, `[N,3]` |
//! | radiance (stage 1) / diffuse albedo β (stage 2) | [`radiance`] | `[N,3]` in (0, 1) |
//! | specular albedo κ, roughness α | [`materials`] | `[N,3]`, `[N,1]` |
//! | NeRF++ background (outside the unit sphere) | [`background`] | density `[N,1]`, colour `[N,3]` |
//! | NeuS variance inv_s | [`variance`] | `[1]` |
//! | point-light intensity L | [`light`] | `[1]` |

pub mod background;
pub mod light;
pub mod materials;
pub mod radiance;
pub mod sdf;
pub mod variance;

use candle_core::{Result, Tensor};

/// Checks that `t` is `[n, width]` (or `[_, width]` when `n` is `None`) and returns N.
pub(crate) fn check_rows(what: &str, t: &Tensor, n: Option<usize>, width: usize) -> Result<usize> {
    match t.dims() {
        &[rows, w] if w == width && n.is_none_or(|n| n == rows) => Ok(rows),
        dims => match n {
            Some(n) => candle_core::bail!("{what}: expected [{n}, {width}], got {dims:?}"),
            None => candle_core::bail!("{what}: expected [N, {width}], got {dims:?}"),
        },
    }
}
