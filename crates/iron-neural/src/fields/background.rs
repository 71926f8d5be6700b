//! The NeRF++ background field for what lies outside the unit sphere (stage 1 only).
//!
//! Paper shape (docs/method.md §2; NeuS/IRON's `NeRF` class with `use_viewdirs`): a point p is fed
//! as the inverted-sphere coordinates (p/r, 1/r), r = max(‖p‖, 1), encoded with γ10 (4 → 84 dims);
//! a trunk of 8 layers of 256 with ReLU after every layer, the encoding re-concatenated NeRF style
//! as [γ, h] before the 6th layer (NeRF's `skips=[4]`, skip index 5 here); a linear layer to
//! 1 + 256 (raw density, feature — NeRF's `alpha_linear` and `feature_linear` stacked as one
//! layer, which is the same map); then [feature, γ4(d)] → 128 (ReLU) → 3.
//! Density = softplus(raw) (β = 1), colour = sigmoid — the transforms NeuS applies in its renderer.
//!
//! IRON's NeRF has plain linear layers with PyTorch's default init, *not* weight normalization,
//! so `weight_norm` defaults to false here (weight normalization applies to the SDF and rendering
//! networks, docs/method.md §2; set it to true to normalize).

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::encodings::PositionalEncoding;
use crate::fields::{Field, check_rows};
use crate::fused::chain::{ChainInput, ChainLayout};
use crate::mlp::{
    Activation, Mlp, MlpBackend, MlpConfig, MlpInit, MlpParams, MlpRequest, SkipStyle, softplus,
};
use crate::params::{NamedVar, Parameters};

/// Shape of the background field; every field is a config key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackgroundConfig {
    /// Frequencies of γ of the 4 inverted-sphere coordinates (10).
    pub pos_freqs: usize,
    /// Frequencies of γ of the view direction (4).
    pub dir_freqs: usize,
    /// Trunk layers (8).
    pub hidden_layers: usize,
    /// Trunk width, also the width of the colour feature (256).
    pub width: usize,
    /// Trunk layers whose input re-concatenates the encoding, NeRF style (`[5]` = NeRF's
    /// `skips=[4]`).
    pub skips: Vec<usize>,
    /// Width of the view-dependent colour layer (128).
    pub view_width: usize,
    /// Weight normalization (false: IRON's NeRF has none).
    pub weight_norm: bool,
}

impl BackgroundConfig {
    /// Shape of the trunk MLP (γ(p/r, 1/r) → density and feature).
    pub fn trunk_config(&self) -> MlpConfig {
        MlpConfig {
            d_in: PositionalEncoding::new(4, self.pos_freqs).out_dim(),
            d_out: 1 + self.width,
            hidden_layers: self.hidden_layers,
            width: self.width,
            skips: self.skips.clone(),
            skip_style: SkipStyle::Nerf,
            activation: Activation::Relu,
            weight_norm: self.weight_norm,
        }
    }

    /// Shape of the view-dependent colour head.
    pub fn view_config(&self) -> MlpConfig {
        MlpConfig {
            d_in: self.width + PositionalEncoding::new(3, self.dir_freqs).out_dim(),
            d_out: 3,
            hidden_layers: 1,
            width: self.view_width,
            skips: vec![],
            skip_style: SkipStyle::Nerf,
            activation: Activation::Relu,
            weight_norm: self.weight_norm,
        }
    }
}

/// The background field (module docs).
pub struct BackgroundNetwork {
    cfg: BackgroundConfig,
    pos_enc: PositionalEncoding,
    dir_enc: PositionalEncoding,
    trunk: Mlp,
    view: Mlp,
}

/// The parameter values of one step of a [`BackgroundNetwork`]: its trunk's and view head's.
#[derive(Clone)]
pub struct BackgroundParams {
    /// The trunk's.
    pub trunk: MlpParams,
    /// The view head's.
    pub view: MlpParams,
}

/// What the background field returns at its samples.
#[derive(Clone, Debug)]
pub struct BackgroundOutput {
    /// Density σ ≥ 0 per unit length `[N, 1]`.
    pub density: Tensor,
    /// Colour in (0, 1) `[N, 3]`.
    pub rgb: Tensor,
}

impl BackgroundNetwork {
    /// Builds the field with parameters `<prefix>.trunk.lin<l>.*` and `<prefix>.view.lin<l>.*`
    /// (PyTorch default init) from `seed`, evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &BackgroundConfig,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        if cfg.hidden_layers == 0 {
            candle_core::bail!("background trunk needs at least one layer");
        }
        Ok(Self {
            cfg: cfg.clone(),
            pos_enc: PositionalEncoding::new(4, cfg.pos_freqs),
            dir_enc: PositionalEncoding::new(3, cfg.dir_freqs),
            trunk: Mlp::new(
                &format!("{prefix}.trunk"),
                &cfg.trunk_config(),
                MlpInit::TorchDefault,
                backend,
                seed,
                dtype,
                device,
            )?,
            view: Mlp::new(
                &format!("{prefix}.view"),
                &cfg.view_config(),
                MlpInit::TorchDefault,
                backend,
                seed,
                dtype,
                device,
            )?,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &BackgroundConfig {
        &self.cfg
    }

    /// Density and colour at points `[N,3]` seen along unit directions `[N,3]`, with the
    /// parameter values `params`.
    pub fn eval(
        &self,
        params: &BackgroundParams,
        points: &Tensor,
        dirs: &Tensor,
    ) -> Result<BackgroundOutput> {
        let n = check_rows("background points", points, None, 3)?;
        check_rows("background directions", dirs, Some(n), 3)?;
        let r = points
            .sqr()?
            .sum_keepdim(1)?
            .sqrt()?
            .clamp(1.0, f64::INFINITY)?;
        let inv_r = r.recip()?;
        let p4 = Tensor::cat(&[&points.broadcast_mul(&inv_r)?, &inv_r], 1)?;
        let (pos, dir) = (self.pos_enc.forward(&p4)?, self.dir_enc.forward(dirs)?);
        // With both networks fused and constant inputs, one chained op ([`crate::fused::chain`]):
        // the trunk's feature and the view head's input never become tensors.
        let chained = if points.track_op() || dirs.track_op() {
            None
        } else {
            let (dp, dd) = (pos.dim(1)?, dir.dim(1)?);
            let layout = ChainLayout {
                consts: dp + dd,
                first_input_off: 0,
                gradient: None,
                second_input: vec![
                    ChainInput::First {
                        off: 1,
                        len: self.cfg.width,
                    },
                    ChainInput::Const { off: dp, len: dd },
                ],
                emit_first: (0, 1),
            };
            let consts = Tensor::cat(&[&pos, &dir], 1)?;
            self.trunk
                .chain_into(&params.trunk, &self.view, &params.view, &consts, layout)?
        };
        let (density_raw, colour_raw) = if let Some(out) = chained {
            (out.narrow(1, 0, 1)?, out.narrow(1, 1, 3)?)
        } else {
            let out = self
                .trunk
                .eval(&params.trunk, &pos, MlpRequest::all(&self.trunk))?
                .y;
            let feature = out.narrow(1, 1, self.cfg.width)?;
            let view_in = Tensor::cat(&[&feature, &dir], 1)?;
            let colour = self
                .view
                .eval(&params.view, &view_in, MlpRequest::all(&self.view))?
                .y;
            (out.narrow(1, 0, 1)?, colour)
        };
        Ok(BackgroundOutput {
            density: softplus(&density_raw, 1.0)?,
            rgb: candle_nn::ops::sigmoid(&colour_raw)?,
        })
    }
}

impl Field for BackgroundNetwork {
    type Params = BackgroundParams;

    fn params(&self) -> Result<BackgroundParams> {
        Ok(BackgroundParams {
            trunk: self.trunk.params()?,
            view: self.view.params()?,
        })
    }

    fn detached(&self, params: &BackgroundParams) -> Result<BackgroundParams> {
        Ok(BackgroundParams {
            trunk: params.trunk.detached(&self.trunk)?,
            view: params.view.detached(&self.view)?,
        })
    }
}

impl Parameters for BackgroundNetwork {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = self.trunk.named_vars();
        v.extend(self.view.named_vars());
        v
    }
}
