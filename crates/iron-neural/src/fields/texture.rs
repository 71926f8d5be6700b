//! The hash-grid material texture of stage 2 (the `fast` preset): a multiresolution hash
//! encoding h(x) ([`crate::encodings::hash`]) and a linear map W `[5, L·F]` give per surface
//! point offsets `r = W h(x)` added to the raw outputs y of the material networks before their
//! output transforms: r₀..₂ to the diffuse albedo's logits (β = σ(y + r)), r₃ to every channel of
//! the specular head (κ = |0.1 (y + r₃ + 0.4)|) and r₄ to the roughness head
//! (α = |0.1 (y + r₄ + 0.1)| + 0.01) (docs/method.md §2 for the transforms).
//!
//! The networks keep the smooth, view-consistent part they learn from stage 1's radiance; the
//! texture holds the detail at the images' scale that a small MLP on γ6(x) blurs (sharp albedo
//! edges, spots). The table starts at ±`init_scale` and W small, so the offsets start near zero
//! and stage 2 starts from the materials it had without the texture.

use candle_core::{DType, Device, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::encodings::{HashGrid, HashGridConfig};
use crate::fields::{Field, check_rows};
use crate::params::{HostRng, NamedVar, ParamKind, Parameters};

/// Channels of the texture's offsets: diffuse (3), specular (1), roughness (1).
pub const TEXTURE_CHANNELS: usize = 5;

/// The texture's settings (`[stage2.texture]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextureConfig {
    /// Add the texture's offsets to the material networks (false: the paper's materials).
    pub enabled: bool,
    /// Adam learning rate of the table and of W (with stage 2's schedule).
    pub lr: f64,
    /// The hash encoding (its `start_levels` and `level_every` are not used: every level is
    /// open).
    pub hash: HashGridConfig,
}

/// The offsets of the material networks at `N` points ([`HashTexture::eval`]).
#[derive(Clone, Debug)]
pub struct MaterialOffsets {
    /// Diffuse albedo logits `[N, 3]`.
    pub diffuse: Tensor,
    /// Specular head `[N, 1]` (broadcast over its channels).
    pub specular: Tensor,
    /// Roughness head `[N, 1]`.
    pub roughness: Tensor,
}

/// The parameter values of one step of a [`HashTexture`].
#[derive(Clone, Debug)]
pub struct TextureParams {
    /// The table `[E, F]`.
    pub table: Tensor,
    /// W `[5, L·F]`.
    pub head: Tensor,
}

/// The hash-grid texture (module docs). Parameters `<prefix>.hash.table` and `<prefix>.head.w`.
pub struct HashTexture {
    grid: HashGrid,
    table: Var,
    head: Var,
    prefix: String,
}

impl HashTexture {
    /// Builds the texture of `cfg`, initialized from `seed`: the table uniform in
    /// ±`init_scale`, W normal with standard deviation 1/√(L·F).
    pub fn new(
        prefix: &str,
        cfg: &TextureConfig,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let grid = HashGrid::new(&cfg.hash)?;
        let table = grid.init_table(&format!("{prefix}.hash.table"), seed, dtype, device)?;
        let width = grid.out_dim();
        let head = HostRng::for_param(seed, &format!("{prefix}.head.w")).normal_tensor(
            &[TEXTURE_CHANNELS, width],
            0.0,
            1.0 / (width as f64).sqrt(),
            dtype,
            device,
        )?;
        Ok(Self {
            grid,
            table: Var::from_tensor(&table)?,
            head: Var::from_tensor(&head)?,
            prefix: prefix.to_owned(),
        })
    }

    /// The offsets at points `x` `[N, 3]` with the parameter values `params`, differentiable
    /// with respect to them (not to `x`).
    pub fn eval(&self, params: &TextureParams, x: &Tensor) -> Result<MaterialOffsets> {
        check_rows("texture points", x, None, 3)?;
        let levels = self.grid.config().levels;
        let enc = self.grid.encode(x, &params.table, levels)?;
        let r = enc.matmul(&params.head.t()?)?;
        Ok(MaterialOffsets {
            diffuse: r.narrow(1, 0, 3)?,
            specular: r.narrow(1, 3, 1)?,
            roughness: r.narrow(1, 4, 1)?,
        })
    }
}

impl Field for HashTexture {
    type Params = TextureParams;

    fn params(&self) -> Result<TextureParams> {
        Ok(TextureParams {
            table: self.table.as_tensor().clone(),
            head: self.head.as_tensor().clone(),
        })
    }

    fn detached(&self, params: &TextureParams) -> Result<TextureParams> {
        Ok(TextureParams {
            table: params.table.detach(),
            head: params.head.detach(),
        })
    }
}

impl Parameters for HashTexture {
    fn named_vars(&self) -> Vec<NamedVar> {
        vec![
            NamedVar {
                name: format!("{}.hash.table", self.prefix),
                var: self.table.clone(),
                kind: ParamKind::Table,
            },
            NamedVar {
                name: format!("{}.head.w", self.prefix),
                var: self.head.clone(),
                kind: ParamKind::Weight,
            },
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;
    use crate::params::testing::check_gradients;

    fn texture() -> HashTexture {
        let mut cfg = RunConfig::paper().stage2.texture;
        cfg.hash.levels = 3;
        cfg.hash.log2_table = 8;
        cfg.hash.min_resolution = 2;
        cfg.hash.max_resolution = 16;
        cfg.hash.init_scale = 0.2;
        HashTexture::new("texture", &cfg, 1, DType::F64, &Device::Cpu).unwrap()
    }

    /// The offsets are W h(x) (against the encoding and a host product), and the parameter
    /// gradients of a loss of them match finite differences.
    #[test]
    fn offsets_and_their_gradients() {
        let t = texture();
        let x = HostRng::for_param(3, "x")
            .uniform_tensor(&[20, 3], -0.9, 0.9, DType::F64, &Device::Cpu)
            .unwrap();
        let p = t.params().unwrap();
        let out = t.eval(&p, &x).unwrap();
        let enc: Vec<Vec<f64>> = t.grid.encode(&x, &p.table, 3).unwrap().to_vec2().unwrap();
        let w: Vec<Vec<f64>> = p.head.to_vec2().unwrap();
        let all = Tensor::cat(&[&out.diffuse, &out.specular, &out.roughness], 1).unwrap();
        let all: Vec<Vec<f64>> = all.to_vec2().unwrap();
        for i in 0..20 {
            for c in 0..TEXTURE_CHANNELS {
                let e: f64 = w[c].iter().zip(&enc[i]).map(|(a, b)| a * b).sum();
                assert!((all[i][c] - e).abs() < 1e-12);
            }
        }
        let loss = |t: &HashTexture| -> Tensor {
            let o = t.eval(&t.params().unwrap(), &x).unwrap();
            let a = o.diffuse.sqr().unwrap().sum_all().unwrap();
            let b = (o.specular * 3.0).unwrap().sum_all().unwrap();
            let c = o.roughness.sqr().unwrap().sum_all().unwrap();
            ((a + b).unwrap() + c).unwrap()
        };
        let checked = check_gradients(&t.named_vars(), || loss(&t), 15, 1e-6, 1e-6);
        assert!(checked > 10, "{checked} non-zero gradients checked");
    }
}
