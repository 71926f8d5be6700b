//! The stage-2 material heads: specular albedo κ and GGX roughness α.
//!
//! Paper shape (docs/method.md §2; IRON's `RenderingNetwork`, mode `no_view_dir`): input
//! [γ6(x), n, f] (39 + 3 + 256 = 298 dims) → 4 hidden layers of 256 with ReLU → raw output y,
//! PyTorch default initialization, weight normalization on every layer. Output transforms:
//! - κ = |0.1 (y + 0.4)| (3 channels), replaced by its channel mean (grey) unless metal mode;
//! - α = |0.1 (y + 0.1)| + 0.01 (1 channel).
//!
//! IRON feeds these heads the normalized normal n̂; that is the caller's choice.

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::encodings::PositionalEncoding;
use crate::fields::{Field, check_rows};
use crate::mlp::{
    Activation, Mlp, MlpBackend, MlpConfig, MlpInit, MlpParams, MlpRequest, SkipStyle,
};
use crate::params::{NamedVar, Parameters};

/// Shape and output transform of a material head: value = |scale · (y + bias)| + offset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaterialHeadConfig {
    /// Frequencies of γ(x) (6).
    pub pos_freqs: usize,
    /// Hidden layers (4).
    pub hidden_layers: usize,
    /// Hidden width (256).
    pub width: usize,
    /// Skip layers, IRON rendering-network style (none).
    pub skips: Vec<usize>,
    /// Weight normalization (true).
    pub weight_norm: bool,
    /// Output scale (0.1).
    pub output_scale: f64,
    /// Output bias, added before scaling (0.4 for κ, 0.1 for α).
    pub output_bias: f64,
    /// Offset added after the absolute value (0 for κ, 0.01 for α: the minimum roughness).
    pub output_offset: f64,
}

impl MaterialHeadConfig {
    /// Input width 3(1 + 2·pos_freqs) + 3 + F for an SDF feature of width F (298 for the
    /// paper's F = 256).
    pub fn input_dim(&self, feature_size: usize) -> usize {
        PositionalEncoding::new(3, self.pos_freqs).out_dim() + 3 + feature_size
    }

    /// Shape of the head's MLP with `d_out` outputs for an SDF feature of width `feature_size`.
    pub fn mlp_config(&self, d_out: usize, feature_size: usize) -> MlpConfig {
        MlpConfig {
            d_in: self.input_dim(feature_size),
            d_out,
            hidden_layers: self.hidden_layers,
            width: self.width,
            skips: self.skips.clone(),
            skip_style: SkipStyle::IdrWide,
            activation: Activation::Relu,
            weight_norm: self.weight_norm,
        }
    }
}

/// The specular-albedo head's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpecularAlbedoConfig {
    /// Network shape and output transform.
    pub head: MaterialHeadConfig,
    /// Metal mode: keep 3 coloured channels instead of their grey mean (false).
    pub metal: bool,
}

/// Shared body of both heads: the MLP (`(outputs, SDF feature width)`) and the output transform.
struct MaterialHead {
    cfg: MaterialHeadConfig,
    feature_size: usize,
    pos_enc: PositionalEncoding,
    mlp: Mlp,
}

impl MaterialHead {
    fn new(
        prefix: &str,
        cfg: &MaterialHeadConfig,
        (d_out, feature_size): (usize, usize),
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let mlp = Mlp::new(
            prefix,
            &cfg.mlp_config(d_out, feature_size),
            MlpInit::TorchDefault,
            backend,
            seed,
            dtype,
            device,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            feature_size,
            pos_enc: PositionalEncoding::new(3, cfg.pos_freqs),
            mlp,
        })
    }

    /// The head's output transform of y (+ `offset` `[N, 1]`, broadcast over the channels, when
    /// given: the texture's, [`crate::fields::texture`]).
    fn eval(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        features: &Tensor,
        offset: Option<&Tensor>,
    ) -> Result<Tensor> {
        let n = check_rows("material points", points, None, 3)?;
        check_rows("material normals", normals, Some(n), 3)?;
        check_rows("material features", features, Some(n), self.feature_size)?;
        let input = Tensor::cat(&[&self.pos_enc.forward(points)?, normals, features], 1)?;
        let y = self.mlp.eval(params, &input, MlpRequest::all(&self.mlp))?.y;
        let y = match offset {
            Some(r) => y.broadcast_add(r)?,
            None => y,
        };
        let c = &self.cfg;
        y.affine(c.output_scale, c.output_scale * c.output_bias)?
            .abs()?
            .affine(1.0, c.output_offset)
    }
}

/// Specular albedo κ (module docs).
pub struct SpecularAlbedoNetwork {
    cfg: SpecularAlbedoConfig,
    head: MaterialHead,
}

impl SpecularAlbedoNetwork {
    /// Builds the head for an SDF feature of width `feature_size`, with parameters
    /// `<prefix>.lin<l>.{v,g,b}` initialized from `seed`, evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &SpecularAlbedoConfig,
        feature_size: usize,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let head = MaterialHead::new(
            prefix,
            &cfg.head,
            (3, feature_size),
            backend,
            seed,
            dtype,
            device,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            head,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &SpecularAlbedoConfig {
        &self.cfg
    }

    /// κ `[N,3]` (equal channels unless metal mode) from points, normals `[N,3]` and features
    /// `[N,F]`, with the parameter values `params`, and the texture's offset `[N, 1]` of the
    /// raw output when given.
    pub fn eval(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        features: &Tensor,
        offset: Option<&Tensor>,
    ) -> Result<Tensor> {
        let k = self.head.eval(params, points, normals, features, offset)?;
        if self.cfg.metal {
            Ok(k)
        } else {
            k.mean_keepdim(1)?.broadcast_as(k.shape())?.contiguous()
        }
    }
}

impl Field for SpecularAlbedoNetwork {
    type Params = MlpParams;

    fn params(&self) -> Result<MlpParams> {
        self.head.mlp.params()
    }

    fn detached(&self, params: &MlpParams) -> Result<MlpParams> {
        params.detached(&self.head.mlp)
    }
}

impl Field for RoughnessNetwork {
    type Params = MlpParams;

    fn params(&self) -> Result<MlpParams> {
        self.head.mlp.params()
    }

    fn detached(&self, params: &MlpParams) -> Result<MlpParams> {
        params.detached(&self.head.mlp)
    }
}

impl Parameters for SpecularAlbedoNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        self.head.mlp.named_vars()
    }
}

/// GGX roughness α (module docs).
pub struct RoughnessNetwork {
    head: MaterialHead,
}

impl RoughnessNetwork {
    /// Builds the head for an SDF feature of width `feature_size`, with parameters
    /// `<prefix>.lin<l>.{v,g,b}` initialized from `seed`, evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &MaterialHeadConfig,
        feature_size: usize,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        Ok(Self {
            head: MaterialHead::new(prefix, cfg, (1, feature_size), backend, seed, dtype, device)?,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &MaterialHeadConfig {
        &self.head.cfg
    }

    /// α `[N,1]` from points, normals `[N,3]` and features `[N,F]`, with the parameter values
    /// `params`, and the texture's offset `[N, 1]` of the raw output when given.
    pub fn eval(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        features: &Tensor,
        offset: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.head.eval(params, points, normals, features, offset)
    }
}

impl Parameters for RoughnessNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        self.head.mlp.named_vars()
    }
}
