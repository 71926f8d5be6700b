//! The five learned parts of stage 2 and the collocated shading of surface points.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};

use super::config::Stage2Config;
use crate::brdf::{ShadedLobes, ShadingDirections, TensorRoughPlastic};
use crate::calibration::flash::ToLight;
use crate::calibration::pose::PoseMotion;
use crate::calibration::{AmbientLight, FlashModel};
use crate::checkpoint::Checkpoint;
use crate::config::RunConfig;
use crate::fields::texture::{HashTexture, TextureParams};
use crate::fields::{AnySdf, AnySdfParams};
use crate::fields::{Field, SdfField, SdfRequest};
use crate::mlp::{MlpBackend, MlpParams};
use crate::optim::ParamGroup;
use crate::params::{NamedVar, Parameters};
use crate::renderers::patch::{SurfaceShader, SurfaceShading};
use iron_core::camera::Camera;

use crate::{PointLight, RadianceNetwork, RoughnessNetwork, SpecularAlbedoNetwork};

/// Parameter-name prefix of the SDF network (the same as stage 1's, so its tensors load as is).
pub const SDF_PREFIX: &str = "sdf";
/// Parameter-name prefix of the diffuse-albedo network β in stage 2.
pub const DIFFUSE_PREFIX: &str = "diffuse";
/// Parameter-name prefix of the materials' hash-grid texture.
pub const TEXTURE_PREFIX: &str = "texture";
/// Parameter-name prefix of stage 1's radiance network, which initializes β.
pub const STAGE1_RADIANCE_PREFIX: &str = "radiance";

/// Stage 2's model (docs/method.md §2, §4): the SDF S (from stage 1), the diffuse albedo β (stage
/// 1's radiance network, queried with n2 = −n̂), the specular albedo κ, the roughness α and the
/// light intensity L; and, when calibration asks for them (docs/method.md §9), the flash's offset
/// and falloff and the ambient light. Parameter names: `sdf.…`, `diffuse.…`, `specular.…`,
/// `roughness.…`, `light.intensity`, `texture.…`, `flash.…`, `ambient.radiance`.
pub struct Stage2Model<S = AnySdf> {
    /// S with its feature f and exact ∇ₓS.
    pub sdf: S,
    /// Diffuse albedo β in (0, 1), linear.
    pub diffuse: RadianceNetwork,
    /// Specular albedo κ (grey unless metal mode).
    pub specular: SpecularAlbedoNetwork,
    /// GGX roughness α.
    pub roughness: RoughnessNetwork,
    /// The learned flash intensity L (collocated with the camera).
    pub light: PointLight,
    /// The hash-grid offsets of the materials, when `stage2.texture.enabled`.
    pub texture: Option<HashTexture>,
    /// The flash's learned offset and falloff, when `stage2.flash` learns either.
    pub flash: Option<FlashModel>,
    /// The learned ambient light, when `stage2.ambient.enabled`.
    pub ambient: Option<AmbientLight>,
}

/// The materials at `N` surface points ([`Stage2Model::materials`]), `[N, ·]` tensors.
#[derive(Clone, Debug)]
pub struct SurfaceMaterials {
    /// Unit normal n̂ `[N, 3]`.
    pub normal: Tensor,
    /// Unnormalized ∇ₓS `[N, 3]`.
    pub gradient: Tensor,
    /// Diffuse albedo β `[N, 3]`.
    pub albedo: Tensor,
    /// Specular albedo κ `[N, 3]`.
    pub specular_albedo: Tensor,
    /// Roughness α `[N, 1]`.
    pub roughness: Tensor,
}

/// The parameter values of one stage-2 step ([`Stage2Model::params`]); the light intensity is
/// read from its variable.
#[derive(Clone)]
pub struct Stage2Params<P = AnySdfParams> {
    /// The SDF's.
    pub sdf: P,
    /// The diffuse-albedo network's.
    pub diffuse: MlpParams,
    /// The specular-albedo head's.
    pub specular: MlpParams,
    /// The roughness head's.
    pub roughness: MlpParams,
    /// The texture's, when the model has one.
    pub texture: Option<TextureParams>,
}

impl<P: Clone> Stage2Params<P> {
    /// A snapshot without gradient, for rendering and export ([`Field::detached`]).
    pub fn detached<S: SdfField<Params = P>>(&self, model: &Stage2Model<S>) -> Result<Self> {
        Ok(Self {
            sdf: model.sdf.detached(&self.sdf)?,
            diffuse: model.diffuse.detached(&self.diffuse)?,
            specular: model.specular.detached(&self.specular)?,
            roughness: model.roughness.detached(&self.roughness)?,
            texture: match (&model.texture, &self.texture) {
                (Some(t), Some(p)) => Some(t.detached(p)?),
                _ => None,
            },
        })
    }
}

impl Stage2Model<AnySdf> {
    /// Builds the networks of the run's config: the SDF and diffuse albedo with stage 1's
    /// shapes (`stage1.sdf`, `stage1.radiance`; initialized from the seed, to be overwritten by
    /// [`Self::load_stage1`]), the material heads of `stage2` on the SDF's feature, and the light
    /// at `light_intensity`; every network on the backend of `stage2.nn`.
    pub fn new(
        run: &RunConfig,
        light_intensity: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let (s1, cfg, seed) = (&run.stage1, &run.stage2, run.seed);
        let b = MlpBackend::of(&cfg.nn);
        let f = s1.sdf.feature_size;
        Ok(Self {
            sdf: AnySdf::new(SDF_PREFIX, &s1.sdf, b, seed, dtype, device)?,
            diffuse: RadianceNetwork::new(DIFFUSE_PREFIX, &s1.radiance, f, b, seed, dtype, device)?,
            specular: SpecularAlbedoNetwork::new(
                "specular",
                &cfg.specular,
                f,
                b,
                seed,
                dtype,
                device,
            )?,
            roughness: RoughnessNetwork::new(
                "roughness",
                &cfg.roughness,
                f,
                b,
                seed,
                dtype,
                device,
            )?,
            light: PointLight::new("light", light_intensity, dtype, device)?,
            texture: if cfg.texture.enabled {
                Some(HashTexture::new(
                    TEXTURE_PREFIX,
                    &cfg.texture,
                    seed,
                    dtype,
                    device,
                )?)
            } else {
                None
            },
            flash: if cfg.flash.enabled() {
                Some(FlashModel::new(&cfg.flash, dtype, device)?)
            } else {
                None
            },
            ambient: if cfg.ambient.enabled {
                Some(AmbientLight::new(dtype, device)?)
            } else {
                None
            },
        })
    }
}

impl<S: SdfField> Stage2Model<S> {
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

    /// Adam's parameter groups: `sdf` (`lr_sdf`), `materials` (diffuse, specular, roughness;
    /// `lr_materials`), `light` (`lr_light`) and, when the model has them, `texture`
    /// (`texture.lr`), `flash` (`flash.lr`) and `ambient` (`ambient.lr`).
    pub fn param_groups(&self, cfg: &Stage2Config) -> Vec<ParamGroup> {
        let mut materials = self.diffuse.named_vars();
        materials.extend(self.specular.named_vars());
        materials.extend(self.roughness.named_vars());
        let mut groups = vec![
            ParamGroup::of_vars("sdf", cfg.train.lr_sdf, self.sdf.named_vars()),
            ParamGroup::of_vars("materials", cfg.train.lr_materials, materials),
            ParamGroup::of_vars("light", cfg.train.lr_light, self.light.named_vars()),
        ];
        if let Some(t) = &self.texture {
            groups.push(ParamGroup::of_vars(
                "texture",
                cfg.texture.lr,
                t.named_vars(),
            ));
        }
        if let Some(f) = &self.flash {
            groups.push(ParamGroup::of_vars("flash", cfg.flash.lr, f.named_vars()));
        }
        if let Some(a) = &self.ambient {
            groups.push(ParamGroup::of_vars(
                "ambient",
                cfg.ambient.lr,
                a.named_vars(),
            ));
        }
        groups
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

    /// The networks' current parameter values, differentiable: built once per step.
    pub fn params(&self) -> Result<Stage2Params<S::Params>> {
        Ok(Stage2Params {
            sdf: self.sdf.params()?,
            diffuse: self.diffuse.params()?,
            specular: self.specular.params()?,
            roughness: self.roughness.params()?,
            texture: self.texture.as_ref().map(|t| t.params()).transpose()?,
        })
    }

    /// The materials at surface points `x` `[N, 3]` (differentiable, e.g. from
    /// [`crate::renderers::surface::differentiable_surface_points`]) with the parameter values
    /// `p`, without shading. β sees the unnormalized gradient as its normal and n2 = −n̂
    /// (docs/method.md §2); κ and α see n̂ (IRON's choice).
    pub fn materials(&self, p: &Stage2Params<S::Params>, x: &Tensor) -> Result<SurfaceMaterials> {
        let out = self.sdf.eval(&p.sdf, x, SdfRequest::ALL)?;
        let (feature, grad) = (out.feature()?, out.gradient()?);
        let len = grad.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
        let normal = grad.broadcast_div(&len)?;
        let offsets = match (&self.texture, &p.texture) {
            (Some(t), Some(tp)) => Some(t.eval(tp, x)?),
            (None, None) => None,
            _ => anyhow::bail!("texture parameters without a texture, or the reverse"),
        };
        let n2 = normal.neg()?;
        let albedo = match &offsets {
            Some(o) => self
                .diffuse
                .eval_with_offset(&p.diffuse, x, grad, &n2, feature, &o.diffuse)?,
            None => self.diffuse.eval(&p.diffuse, x, grad, &n2, feature)?,
        };
        let specular_albedo = self.specular.eval(
            &p.specular,
            x,
            &normal,
            feature,
            offsets.as_ref().map(|o| &o.specular),
        )?;
        let roughness = self.roughness.eval(
            &p.roughness,
            x,
            &normal,
            feature,
            offsets.as_ref().map(|o| &o.roughness),
        )?;
        Ok(SurfaceMaterials {
            normal,
            gradient: grad.clone(),
            albedo,
            specular_albedo,
            roughness,
        })
    }

    /// Shading of surface points `x` `[N, 3]` (differentiable, e.g. from
    /// [`crate::renderers::surface::differentiable_surface_points`]) seen along unit ray
    /// directions `dirs` `[N, 3]` from `origins` `[N, 3]` by `view`'s camera, under the learned
    /// flash (docs/method.md §4, §9):
    /// - without a learned flash, at the camera centre: with v = −d, c = n̂·v,
    ///   E = L / ‖x − o‖² ([`TensorRoughPlastic::shade_collocated`]);
    /// - with one, at `p = C + Rᵀ·o`: wi = v, wo = (p − x)/‖p − x‖, E = L·falloff / ‖x − p‖²
    ///   ([`TensorRoughPlastic::shade`]), without shadows;
    ///
    /// plus the ambient `β·A` in the diffuse lobe, all times `view.gain` when there is one.
    pub fn shade(
        &self,
        p: &Stage2Params<S::Params>,
        brdf: &TensorRoughPlastic,
        rays: &ShadedRays<'_>,
        view: &ViewLight<'_>,
    ) -> Result<SurfaceShading> {
        let ShadedRays { x, dirs, origins } = *rays;
        let SurfaceMaterials {
            normal,
            gradient,
            albedo,
            specular_albedo,
            roughness,
        } = self.materials(p, x)?;
        let to_camera = dirs.neg()?;
        let light = self.light.intensity();
        let ShadedLobes {
            mut diffuse,
            mut specular,
        } = if let (Some(flash), Some(camera)) = (&self.flash, view.camera) {
            let mut f = flash.of_camera(camera)?;
            if let Some(m) = view.motion {
                f = f.moved(m)?;
            }
            let ToLight { dir: wo, dist2 } = f.towards(x)?;
            let l = match f.falloff(&wo)? {
                Some(fall) => fall.broadcast_mul(light)?,
                None => light.clone(),
            };
            let directions = ShadingDirections {
                n: &normal,
                wi: &to_camera,
                wo: &wo,
            };
            brdf.shade(
                &directions,
                &albedo,
                &specular_albedo,
                &roughness,
                &l,
                &dist2,
            )?
        } else {
            let cos = normal.mul(&to_camera)?.sum_keepdim(1)?;
            let dist2 = (x - origins)?.sqr()?.sum_keepdim(1)?;
            brdf.shade_collocated(&cos, &albedo, &specular_albedo, &roughness, light, &dist2)?
        };
        if let Some(a) = &self.ambient {
            // A may be negative (calibration/ambient.rs); the light leaving a point may not.
            diffuse = (diffuse + a.reflected(&albedo)?)?.relu()?;
        }
        if let Some(g) = view.gain {
            diffuse = diffuse.broadcast_mul(g)?;
            specular = specular.broadcast_mul(g)?;
        }
        Ok(SurfaceShading {
            rgb: (&diffuse + &specular)?,
            diffuse,
            specular,
            albedo,
            specular_albedo,
            roughness,
            normal,
            gradient,
        })
    }

    /// [`Self::shade`] without a camera or an exposure: the flash at the rays' origins, without
    /// a learned offset or falloff (the model's ambient light, if it has one, is still added).
    /// IRON's collocated shading for a model without calibration.
    pub fn shade_collocated(
        &self,
        p: &Stage2Params<S::Params>,
        brdf: &TensorRoughPlastic,
        x: &Tensor,
        dirs: &Tensor,
        origins: &Tensor,
    ) -> Result<SurfaceShading> {
        let rays = ShadedRays { x, dirs, origins };
        self.shade(p, brdf, &rays, &ViewLight::default())
    }

    /// The SDF at host points `x`, without gradient, in chunks of `chunk` points.
    pub fn sdf_values(&self, x: &[[f32; 3]], chunk: usize) -> Result<Vec<f32>> {
        let frozen = self.sdf.params_detached()?;
        Ok(self.sdf.sdf_values(&frozen, x, chunk)?)
    }
}

/// Surface points to shade and the rays that found them, `[N, 3]` each: the points `x`
/// (differentiable), the unit ray directions and the ray origins.
#[derive(Clone, Copy)]
pub struct ShadedRays<'a> {
    /// The surface points.
    pub x: &'a Tensor,
    /// The unit directions of the rays.
    pub dirs: &'a Tensor,
    /// The rays' origins (the camera centre).
    pub origins: &'a Tensor,
}

/// What the flash of one view needs besides the model ([`Stage2Model::shade`]).
#[derive(Clone, Copy, Default)]
pub struct ViewLight<'a> {
    /// The camera, for a learned flash offset and falloff (`None`: the flash at the rays'
    /// origins, without falloff).
    pub camera: Option<&'a Camera>,
    /// The image's exposure gain `[1]` (`None`: the reference exposure, the photos' mean).
    pub gain: Option<&'a Tensor>,
    /// The derivatives of the camera's pose correction (`camera` is then the corrected
    /// camera), which carry the learned flash along.
    pub motion: Option<&'a PoseMotion>,
}

/// Shading under the learned flash ([`Stage2Model::shade`]): what training sees.
pub struct FlashShader<'a, S: SdfField = AnySdf> {
    /// The networks.
    pub model: &'a Stage2Model<S>,
    /// Their parameter values.
    pub params: &'a Stage2Params<S::Params>,
    /// The BRDF tables.
    pub brdf: &'a TensorRoughPlastic,
    /// The view's camera and exposure.
    pub view: ViewLight<'a>,
}

impl<S: SdfField> SurfaceShader for FlashShader<'_, S> {
    fn shade(
        &self,
        x: &Tensor,
        _points: &[iron_core::DVec3],
        dirs: &Tensor,
        origins: &Tensor,
    ) -> Result<SurfaceShading> {
        let rays = ShadedRays { x, dirs, origins };
        self.model.shade(self.params, self.brdf, &rays, &self.view)
    }
}

impl<S: SdfField> Parameters for Stage2Model<S> {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = self.sdf.named_vars();
        v.extend(self.diffuse.named_vars());
        v.extend(self.specular.named_vars());
        v.extend(self.roughness.named_vars());
        v.extend(self.light.named_vars());
        if let Some(t) = &self.texture {
            v.extend(t.named_vars());
        }
        if let Some(f) = &self.flash {
            v.extend(f.named_vars());
        }
        if let Some(a) = &self.ambient {
            v.extend(a.named_vars());
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage1::Stage1Model;

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn stage1_sdf_and_radiance_initialize_sdf_and_diffuse() {
        let dev = Device::Cpu;
        let mut s1cfg = RunConfig::named("cpu").unwrap();
        s1cfg.seed = 7;
        let s1 = Stage1Model::new(&s1cfg, DType::F32, &dev).unwrap();
        let ck = Checkpoint::from_model(10, &s1.named_pairs()).unwrap();
        let run = RunConfig::named("cpu").unwrap();
        let m = Stage2Model::new(&run, 3.0, DType::F32, &dev).unwrap();
        // Seeds differ (7 vs 0): before loading the weights differ.
        let x = Tensor::new(&[[0.1f32, -0.2, 0.3], [0.4, 0.0, -0.1]], &dev).unwrap();
        let all = |net: &AnySdf| {
            let o = net
                .eval(&net.params().unwrap(), &x, SdfRequest::ALL)
                .unwrap();
            (o.sdf, o.feature.unwrap(), o.gradient.unwrap())
        };
        let before = values(&all(&m.sdf).0);
        m.load_stage1(&ck).unwrap();
        let (s_ref, f_ref, g_ref) = all(&s1.sdf);
        let (s, f, g) = all(&m.sdf);
        assert_ne!(before, values(&s_ref));
        assert_eq!(values(&s), values(&s_ref));
        assert_eq!(values(&f), values(&f_ref));
        assert_eq!(values(&g), values(&g_ref));
        let n2 = Tensor::new(&[[0.0f32, 0.0, 1.0], [1.0, 0.0, 0.0]], &dev).unwrap();
        let rgb = |net: &RadianceNetwork, g: &Tensor, f: &Tensor| {
            let p = net.params().unwrap();
            values(&net.eval(&p, &x, g, &n2, f).unwrap())
        };
        assert_eq!(rgb(&m.diffuse, &g, &f), rgb(&s1.radiance, &g_ref, &f_ref));
        // The heads take the SDF's feature; the groups cover every parameter.
        let f = run.stage1.sdf.feature_size;
        let p = m.params().unwrap();
        let feat = Tensor::zeros((2, f), DType::F32, &dev).unwrap();
        assert!(m.specular.eval(&p.specular, &x, &n2, &feat, None).is_ok());
        let groups = m.param_groups(&run.stage2);
        let n: usize = groups.iter().map(|g| g.params.len()).sum();
        assert_eq!(n, m.named_vars().len());
        assert_eq!(m.light_intensity().unwrap(), 3.0);
    }

    #[test]
    fn collocated_shading_adds_the_lobes_with_a_grey_specular_albedo() {
        let dev = Device::Cpu;
        let run = RunConfig::named("cpu").unwrap();
        let m = Stage2Model::new(&run, 8.0, DType::F32, &dev).unwrap();
        let brdf = TensorRoughPlastic::iron(DType::F32, &dev).unwrap();
        // A point of the initial SDF (roughly the sphere of radius 0.5) seen from +z.
        let x = Tensor::new(&[[0.0f32, 0.0, 0.5]], &dev).unwrap();
        let d = Tensor::new(&[[0.0f32, 0.0, -1.0]], &dev).unwrap();
        let o = Tensor::new(&[[0.0f32, 0.0, 2.5]], &dev).unwrap();
        let s = m
            .shade_collocated(&m.params().unwrap(), &brdf, &x, &d, &o)
            .unwrap();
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
