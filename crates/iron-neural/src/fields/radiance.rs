//! The radiance network of stage 1, reused as the diffuse-albedo network β of stage 2.
//!
//! Paper shape (docs/method.md §2; IRON's `RenderingNetwork`, mode `idr`): input
//! [γ10(x), γ4(n2), n, f] (63 + 27 + 3 + 256 = 349 dims; the concatenation order of IRON's code,
//! so IRON checkpoints map column for column) → 8 hidden layers of 256 with ReLU; the input is
//! re-concatenated at layer 4 as [h, input]/√2 (layer 4 takes 256 + 349) → 3 outputs, sigmoid.
//! PyTorch default initialization, weight normalization on every layer.
//!
//! In stage 1 `n` is the unnormalized ∇ₓS and `n2` the unit viewing (ray) direction; in stage 2
//! the caller passes n2 = −n̂, which makes β view independent.
//!
//! (IRON's stage 2 reverses the channel order of this network's output, because its stage 1
//! trained on BGR images as OpenCV loads them; this project uses RGB in both stages, so the
//! network is reused as is.)

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::encodings::PositionalEncoding;
use crate::fields::{Field, check_rows};
use crate::mlp::{
    Activation, Mlp, MlpBackend, MlpConfig, MlpInit, MlpParams, MlpRequest, SkipStyle,
};
use crate::params::{NamedVar, Parameters};

/// Shape of the radiance / diffuse-albedo network; every field is a config key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadianceConfig {
    /// Frequencies of γ(x) (10).
    pub pos_freqs: usize,
    /// Frequencies of γ(n2) (4).
    pub dir_freqs: usize,
    /// Hidden layers (8).
    pub hidden_layers: usize,
    /// Hidden width (256).
    pub width: usize,
    /// Skip layers, IRON rendering-network style (`[4]`).
    pub skips: Vec<usize>,
    /// Weight normalization (true).
    pub weight_norm: bool,
}

impl RadianceConfig {
    /// Input width 3(1+2·pos_freqs) + 3(1+2·dir_freqs) + 3 + F for an SDF feature of width F
    /// (349 for the paper's F = 256).
    pub fn input_dim(&self, feature_size: usize) -> usize {
        PositionalEncoding::new(3, self.pos_freqs).out_dim()
            + PositionalEncoding::new(3, self.dir_freqs).out_dim()
            + 3
            + feature_size
    }

    /// The MLP shape for an SDF feature of width `feature_size`.
    pub fn mlp_config(&self, feature_size: usize) -> MlpConfig {
        MlpConfig {
            d_in: self.input_dim(feature_size),
            d_out: 3,
            hidden_layers: self.hidden_layers,
            width: self.width,
            skips: self.skips.clone(),
            skip_style: SkipStyle::IdrWide,
            activation: Activation::Relu,
            weight_norm: self.weight_norm,
        }
    }
}

/// The radiance / diffuse-albedo network (module docs).
pub struct RadianceNetwork {
    cfg: RadianceConfig,
    feature_size: usize,
    pos_enc: PositionalEncoding,
    dir_enc: PositionalEncoding,
    mlp: Mlp,
}

/// What stage 1 shades at a sample ([`crate::fields::SdfField::shade_radiance`]).
#[derive(Clone, Debug)]
pub struct SdfShading {
    /// S `[N, 1]`.
    pub sdf: Tensor,
    /// The unnormalized ∇ₓS `[N, 3]`.
    pub gradient: Tensor,
    /// The colour `[N, 3]` in (0, 1).
    pub rgb: Tensor,
    /// ΔS `[N, 1]` where the field computes it ([`crate::fields::SdfOutput::laplacian`]: the
    /// hash-grid SDF), for the curvature term; `None` for the others.
    pub laplacian: Option<Tensor>,
}

impl RadianceNetwork {
    /// Builds the network for an SDF feature of width `feature_size`, with parameters
    /// `<prefix>.lin<l>.{v,g,b}` initialized from `seed`, evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &RadianceConfig,
        feature_size: usize,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let mlp = Mlp::new(
            prefix,
            &cfg.mlp_config(feature_size),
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
            dir_enc: PositionalEncoding::new(3, cfg.dir_freqs),
            mlp,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &RadianceConfig {
        &self.cfg
    }

    /// The underlying MLP.
    pub fn mlp(&self) -> &Mlp {
        &self.mlp
    }

    /// The encoding of the points.
    pub fn pos_encoding(&self) -> &PositionalEncoding {
        &self.pos_enc
    }

    /// The encoding of the directions n2.
    pub fn dir_encoding(&self) -> &PositionalEncoding {
        &self.dir_enc
    }

    /// Width of the SDF feature it takes.
    pub fn feature_size(&self) -> usize {
        self.feature_size
    }

    /// Colour (or albedo) in (0, 1), `[N,3]`, from points `[N,3]`, normals `[N,3]`, directions
    /// n2 `[N,3]` and SDF features `[N,F]`, with the parameter values `params`.
    pub fn eval(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        dirs: &Tensor,
        features: &Tensor,
    ) -> Result<Tensor> {
        candle_nn::ops::sigmoid(&self.logits(params, points, normals, dirs, features)?)
    }

    /// [`RadianceNetwork::eval`] with `offset` `[N, 3]` added to the logits before the sigmoid
    /// (stage 2's texture, [`crate::fields::texture`]).
    pub fn eval_with_offset(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        dirs: &Tensor,
        features: &Tensor,
        offset: &Tensor,
    ) -> Result<Tensor> {
        let y = self.logits(params, points, normals, dirs, features)?;
        check_rows("radiance offsets", offset, Some(y.dim(0)?), 3)?;
        candle_nn::ops::sigmoid(&(y + offset)?)
    }

    /// The network's output before the sigmoid, `[N, 3]`.
    fn logits(
        &self,
        params: &MlpParams,
        points: &Tensor,
        normals: &Tensor,
        dirs: &Tensor,
        features: &Tensor,
    ) -> Result<Tensor> {
        let n = check_rows("radiance points", points, None, 3)?;
        check_rows("radiance normals", normals, Some(n), 3)?;
        check_rows("radiance directions", dirs, Some(n), 3)?;
        check_rows("radiance features", features, Some(n), self.feature_size)?;
        let input = Tensor::cat(
            &[
                &self.pos_enc.forward(points)?,
                &self.dir_enc.forward(dirs)?,
                normals,
                features,
            ],
            1,
        )?;
        Ok(self.mlp.eval(params, &input, MlpRequest::all(&self.mlp))?.y)
    }
}

impl Field for RadianceNetwork {
    type Params = MlpParams;

    fn params(&self) -> Result<MlpParams> {
        self.mlp.params()
    }

    fn detached(&self, params: &MlpParams) -> Result<MlpParams> {
        params.detached(&self.mlp)
    }
}

impl Parameters for RadianceNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        self.mlp.named_vars()
    }
}
