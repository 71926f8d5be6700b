//! The five learned parts of stage 2 and the collocated shading of surface points.

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor, Var};

use super::config::Stage2Config;
use crate::brdf::TensorRoughPlastic;
use crate::checkpoint::Checkpoint;
use crate::optim::ParamGroup;
use crate::params::{NamedVar, Parameters};
use crate::{
    PointLight, RadianceConfig, RadianceNetwork, RoughnessNetwork, SdfConfig, SdfNetwork,
    SpecularAlbedoNetwork,
};

/// Parameter-name prefix of the SDF network (the same as stage 1's, so its tensors load as is).
pub const SDF_PREFIX: &str = "sdf";
/// Parameter-name prefix of the diffuse-albedo network β in stage 2.
pub const DIFFUSE_PREFIX: &str = "diffuse";
/// Parameter-name prefix of stage 1's radiance network, which initializes β.
pub const STAGE1_RADIANCE_PREFIX: &str = "radiance";

/// Stage 2's model (docs/method.md §2, §4): the SDF S (from stage 1), the diffuse albedo β (stage
/// 1's radiance network, queried with n2 = −n̂), the specular albedo κ, the roughness α and the
/// light intensity L. Parameter names: `sdf.…`, `diffuse.…`, `specular.…`, `roughness.…`,
/// `light.intensity`.
pub struct Stage2Model {
    /// S with its feature f and exact ∇ₓS.
    pub sdf: SdfNetwork,
    /// Diffuse albedo β in (0, 1), linear.
    pub diffuse: RadianceNetwork,
    /// Specular albedo κ (grey unless metal mode).
    pub specular: SpecularAlbedoNetwork,
    /// GGX roughness α.
    pub roughness: RoughnessNetwork,
    /// The learned flash intensity L (collocated with the camera).
    pub light: PointLight,
}

/// Everything the shading of `N` surface points produces, `[N, ·]` tensors (differentiable).
pub struct SurfaceShading {
    /// Linear radiance towards the camera, diffuse + specular `[N, 3]`.
    pub rgb: Tensor,
    /// Diffuse lobe `[N, 3]` (linear).
    pub diffuse: Tensor,
    /// Specular lobe `[N, 3]` (linear).
    pub specular: Tensor,
    /// Diffuse albedo β `[N, 3]`.
    pub albedo: Tensor,
    /// Specular albedo κ `[N, 3]`.
    pub specular_albedo: Tensor,
    /// Roughness α `[N, 1]`.
    pub roughness: Tensor,
    /// Unit normal n̂ `[N, 3]`.
    pub normal: Tensor,
    /// Unnormalized ∇ₓS at the points `[N, 3]` (for the eikonal term).
    pub gradient: Tensor,
}

impl Stage2Model {
    /// Fused kernels (`true`) or generic candle ops for every MLP (config key `nn.fused`).
    pub fn set_fused(&self, on: bool) {
        self.sdf.set_fused(on);
        self.diffuse.set_fused(on);
        self.specular.set_fused(on);
        self.roughness.set_fused(on);
    }

    /// Builds the networks: the SDF and diffuse albedo with stage 1's shapes `sdf_cfg` and
    /// `diffuse_cfg` (initialized from `cfg.seed`, to be overwritten by
    /// [`Self::load_stage1`]), the material heads of `cfg` with their `feature_size` set to the
    /// SDF's, and the light at `light_intensity`.
    pub fn new(
        sdf_cfg: &SdfConfig,
        diffuse_cfg: &RadianceConfig,
        cfg: &Stage2Config,
        light_intensity: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        ensure!(
            sdf_cfg.feature_size == diffuse_cfg.feature_size,
            "stage 1's sdf.feature_size ({}) differs from radiance.feature_size ({})",
            sdf_cfg.feature_size,
            diffuse_cfg.feature_size
        );
        let (spec_cfg, rough_cfg) = Self::head_configs(sdf_cfg, cfg);
        Ok(Self {
            sdf: SdfNetwork::new(SDF_PREFIX, sdf_cfg, cfg.seed, dtype, device)?,
            diffuse: RadianceNetwork::new(DIFFUSE_PREFIX, diffuse_cfg, cfg.seed, dtype, device)?,
            specular: SpecularAlbedoNetwork::new("specular", &spec_cfg, cfg.seed, dtype, device)?,
            roughness: RoughnessNetwork::new("roughness", &rough_cfg, cfg.seed, dtype, device)?,
            light: PointLight::new("light", light_intensity, dtype, device)?,
        })
    }

    /// The material-head configs of `cfg` with `feature_size` set to the SDF's.
    pub fn head_configs(
        sdf_cfg: &SdfConfig,
        cfg: &Stage2Config,
    ) -> (crate::SpecularAlbedoConfig, crate::MaterialHeadConfig) {
        let mut spec = cfg.specular.clone();
        spec.head.feature_size = sdf_cfg.feature_size;
        let mut rough = cfg.roughness.clone();
        rough.feature_size = sdf_cfg.feature_size;
        (spec, rough)
    }

    /// Copies the SDF (`sdf.…`) and the radiance network (`radiance.…` → `diffuse.…`) of a
    /// stage-1 checkpoint into this model (the background and variance are dropped). Fails,
    /// changing nothing, when a tensor is missing or has another shape.
    pub fn load_stage1(&self, ck: &Checkpoint) -> Result<()> {
        let mut vars: Vec<(String, Var)> = self
            .sdf
            .named_vars()
            .into_iter()
            .map(|n| (n.name, n.var))
            .collect();
        for n in self.diffuse.named_vars() {
            let rest = n
                .name
                .strip_prefix(DIFFUSE_PREFIX)
                .context("diffuse parameter without its prefix")?;
            vars.push((format!("{STAGE1_RADIANCE_PREFIX}{rest}"), n.var));
        }
        ck.restore_model_partial(&vars)
            .context("the stage-1 checkpoint does not fit the stage-2 networks")?;
        Ok(())
    }

    /// The named parameters as `(name, var)` pairs (for checkpoints).
    pub fn named_pairs(&self) -> Vec<(String, Var)> {
        self.named_vars()
            .into_iter()
            .map(|n| (n.name, n.var))
            .collect()
    }

    /// Adam's parameter groups: `sdf` (`lr_sdf`), `materials` (diffuse, specular, roughness;
    /// `lr_materials`) and `light` (`lr_light`).
    pub fn param_groups(&self, cfg: &Stage2Config) -> Vec<ParamGroup> {
        let pairs = |v: Vec<NamedVar>| -> Vec<(String, Var)> {
            v.into_iter().map(|n| (n.name, n.var)).collect()
        };
        let mut materials = pairs(self.diffuse.named_vars());
        materials.extend(pairs(self.specular.named_vars()));
        materials.extend(pairs(self.roughness.named_vars()));
        vec![
            ParamGroup::new("sdf", cfg.train.lr_sdf, pairs(self.sdf.named_vars())),
            ParamGroup::new("materials", cfg.train.lr_materials, materials),
            ParamGroup::new("light", cfg.train.lr_light, pairs(self.light.named_vars())),
        ]
    }

    /// The current light intensity L.
    pub fn light_intensity(&self) -> Result<f64> {
        Ok(self
            .light
            .intensity()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?[0])
    }

    /// The materials at surface points `x` `[N, 3]` (differentiable, e.g. from
    /// [`crate::renderers::surface::differentiable_surface_points`]), without shading: returns
    /// `(n̂, ∇ₓS, β, κ, α)`. β sees the unnormalized gradient as its normal and n2 = −n̂
    /// (docs/method.md §2); κ and α see n̂ (IRON's choice).
    pub fn materials(&self, x: &Tensor) -> Result<[Tensor; 5]> {
        let (_s, feature, grad) = self.sdf.forward_with_gradient(x)?;
        let len = grad.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
        let normal = grad.broadcast_div(&len)?;
        let albedo = self.diffuse.forward(x, &grad, &normal.neg()?, &feature)?;
        let ks = self.specular.forward(x, &normal, &feature)?;
        let alpha = self.roughness.forward(x, &normal, &feature)?;
        Ok([normal, grad, albedo, ks, alpha])
    }

    /// Collocated shading (the flash at the camera centre) of surface points `x` `[N, 3]` seen
    /// along unit ray directions `dirs` `[N, 3]` from `origins` `[N, 3]`: with v = −d,
    /// c = n̂·v, E = L / ‖x − o‖² (docs/method.md §4, [`TensorRoughPlastic::shade_collocated`]).
    pub fn shade_collocated(
        &self,
        brdf: &TensorRoughPlastic,
        x: &Tensor,
        dirs: &Tensor,
        origins: &Tensor,
    ) -> Result<SurfaceShading> {
        let [normal, gradient, albedo, specular_albedo, roughness] = self.materials(x)?;
        let cos = normal.mul(&dirs.neg()?)?.sum_keepdim(1)?;
        let dist2 = (x - origins)?.sqr()?.sum_keepdim(1)?;
        let lobes = brdf.shade_collocated(
            &cos,
            &albedo,
            &specular_albedo,
            &roughness,
            self.light.intensity(),
            &dist2,
        )?;
        Ok(SurfaceShading {
            rgb: lobes.rgb()?,
            diffuse: lobes.diffuse,
            specular: lobes.specular,
            albedo,
            specular_albedo,
            roughness,
            normal,
            gradient,
        })
    }

    /// The SDF at host points `x`, without gradient, in chunks of `chunk` points.
    pub fn sdf_values(&self, x: &[[f32; 3]], chunk: usize, dtype: DType) -> Result<Vec<f32>> {
        let device = self.light.intensity().device().clone();
        Ok(self.sdf.sdf_values(x, chunk, dtype, &device)?)
    }
}

impl Parameters for Stage2Model {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = self.sdf.named_vars();
        v.extend(self.diffuse.named_vars());
        v.extend(self.specular.named_vars());
        v.extend(self.roughness.named_vars());
        v.extend(self.light.named_vars());
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage1::{Stage1Config, Stage1Model};

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn stage1_sdf_and_radiance_initialize_sdf_and_diffuse() {
        let dev = Device::Cpu;
        let mut s1cfg = Stage1Config::named("cpu").unwrap();
        s1cfg.seed = 7;
        let s1 = Stage1Model::new(&s1cfg, DType::F32, &dev).unwrap();
        let ck = Checkpoint::from_model(10, &s1.named_pairs()).unwrap();
        let cfg = Stage2Config::named("cpu").unwrap();
        let m = Stage2Model::new(&s1cfg.sdf, &s1cfg.radiance, &cfg, 3.0, DType::F32, &dev).unwrap();
        // Seeds differ (7 vs 0): before loading the weights differ.
        let x = Tensor::new(&[[0.1f32, -0.2, 0.3], [0.4, 0.0, -0.1]], &dev).unwrap();
        let before = values(&m.sdf.sdf(&x).unwrap());
        m.load_stage1(&ck).unwrap();
        let (s_ref, f_ref, g_ref) = s1.sdf.forward_with_gradient(&x).unwrap();
        let (s, f, g) = m.sdf.forward_with_gradient(&x).unwrap();
        assert_ne!(before, values(&s_ref));
        assert_eq!(values(&s), values(&s_ref));
        assert_eq!(values(&f), values(&f_ref));
        assert_eq!(values(&g), values(&g_ref));
        let n2 = Tensor::new(&[[0.0f32, 0.0, 1.0], [1.0, 0.0, 0.0]], &dev).unwrap();
        assert_eq!(
            values(&m.diffuse.forward(&x, &g, &n2, &f).unwrap()),
            values(&s1.radiance.forward(&x, &g_ref, &n2, &f_ref).unwrap())
        );
        // The heads take the SDF's feature width whatever the preset says; groups cover all.
        assert_eq!(
            m.specular.config().head.feature_size,
            s1cfg.sdf.feature_size
        );
        let groups = m.param_groups(&cfg);
        let n: usize = groups.iter().map(|g| g.params.len()).sum();
        assert_eq!(n, m.named_vars().len());
        assert_eq!(m.light_intensity().unwrap(), 3.0);
    }

    #[test]
    fn collocated_shading_adds_the_lobes_with_a_grey_specular_albedo() {
        let dev = Device::Cpu;
        let s1cfg = Stage1Config::named("cpu").unwrap();
        let cfg = Stage2Config::named("cpu").unwrap();
        let m = Stage2Model::new(&s1cfg.sdf, &s1cfg.radiance, &cfg, 8.0, DType::F32, &dev).unwrap();
        let brdf = TensorRoughPlastic::iron(DType::F32, &dev).unwrap();
        // A point of the initial SDF (roughly the sphere of radius 0.5) seen from +z.
        let x = Tensor::new(&[[0.0f32, 0.0, 0.5]], &dev).unwrap();
        let d = Tensor::new(&[[0.0f32, 0.0, -1.0]], &dev).unwrap();
        let o = Tensor::new(&[[0.0f32, 0.0, 2.5]], &dev).unwrap();
        let s = m.shade_collocated(&brdf, &x, &d, &o).unwrap();
        let ks = values(&s.specular_albedo);
        assert!(ks.iter().all(|&v| (v - ks[0]).abs() < 1e-7), "{ks:?}");
        let n = values(&s.normal);
        let len = n.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((len - 1.0).abs() < 1e-5, "{n:?}");
        let rgb = values(&s.rgb);
        let sum: Vec<f32> = values(&(&s.diffuse + &s.specular).unwrap());
        assert_eq!(rgb, sum);
        assert!(rgb.iter().all(|v| v.is_finite() && *v >= 0.0), "{rgb:?}");
    }
}
