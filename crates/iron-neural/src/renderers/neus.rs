//! The NeuS volume renderer of IRON's stage 1 (docs/method.md §3).
//!
//! Per ray (origin `o`, unit direction `d`):
//! 1. **Bounds** `[near, far] = [m - 1, m + 1]`, `m = -o·d` ([`samplers::sphere_near_far`]).
//! 2. **Stratified samples**: `n_samples` depths in `[near, far]` (bin midpoints, or jittered in
//!    their bins when training with `perturb`).
//! 3. **Hierarchical up-sampling**: `up_sample_steps` rounds; round `i` computes NeuS weights
//!    from the SDF at the current samples with the fixed `inv_s = up_sample_inv_s · 2^i` and adds
//!    its share of `n_importance` depths by inverse-CDF sampling, merged in sorted order. All on
//!    the host in `f64`: depths carry no gradient.
//! 4. **Background samples**: `n_outside` depths beyond `far`, uniform in inverse depth.
//! 5. **Shading**: every sample `t_i` owns the section `[t_i, t_i + δ_i]`, `δ_i = t_{i+1} - t_i`
//!    and, for the last one, `δ = (far - near) / n_samples` (NeuS's `sample_dist`); the fields
//!    are evaluated at the section midpoint `t_i + δ_i/2`. An inside sample whose midpoint lies in
//!    the unit sphere gets the NeuS opacity with the annealed cosine,
//!    `c = d·∇S`, `r = min(1, it / anneal_end)`,
//!    `ĉ = -(relu(-c/2 + 1/2)(1 - r) + relu(-c) r)`, `S_prev/next = S ∓ ĉ δ/2`,
//!    `α = clip((σ(s S_prev) - σ(s S_next) + 1e-5) / (σ(s S_prev) + 1e-5), 0, 1)`, `s = inv_s`,
//!    and the radiance-network colour; an inside sample outside the unit sphere, and every
//!    background sample, gets `α = 1 - exp(-density δ)` and the colour of the background field.
//!    Only what reaches the output is evaluated: S, ∇ₓS and the colour at the inside samples in
//!    the unit sphere, ∇ₓS alone at those with `1 <= ‖p‖ < 1.2` (the eikonal term's other
//!    samples), no SDF or colour at the rest (the original evaluates both everywhere and
//!    multiplies by 0; the result is the same).
//! 6. **Compositing** front to back over the inside samples followed by the background samples:
//!    `w_i = α_i Π_{j<i} (1 - α_j + 1e-7)` ([`transmittance`]).
//!
//! Batches of rays are rendered at once: every field is called once per batch (the SDF once per
//! up-sampling round, and for shading once with the colour and once for the eikonal shell), on
//! flat `[N, 3]` point tensors.

use anyhow::{Context, Result, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::DVec3;
use iron_core::camera::Ray;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::calibration::pose::PoseMotion;
use crate::fields::background::BackgroundOutput;
use crate::fields::radiance::SdfShading;
use crate::fields::{Sdf, SdfRequest};
use crate::occupancy::OccupancyGrid;
use crate::samplers;

/// The fields the NeuS renderer shades its samples with, their parameter values bound:
/// IRON's networks (SDF, radiance, NeRF++ background, NeuS variance; [`crate::stage1`]) or, in
/// tests, analytic fields. Sample placement queries only an SDF ([`NeusRenderer::sample`]).
///
/// Point tensors are `[N, 3]` in world (normalized scene) coordinates, of the dtype and on the
/// device of [`NeusFields::inv_s`], which the renderer uses for every tensor it builds.
pub trait NeusFields {
    /// Differentiable S `[N, 1]`, exact ∇ₓS `[N, 3]` and colour `[N, 3]` in [0, 1] at points
    /// `x` seen along unit `dirs`, for the samples inside the unit sphere. The gradient must
    /// itself be differentiable with respect to the parameters (it drives the opacity, the
    /// normals and the eikonal loss).
    fn shade(&self, x: &Tensor, dirs: &Tensor) -> Result<SdfShading>;

    /// Differentiable ∇ₓS `[N, 3]` at points `x`: the eikonal term's samples outside the unit
    /// sphere.
    fn sdf_gradient(&self, x: &Tensor) -> Result<Tensor>;

    /// NeRF++ background at points `x` `[N, 3]` outside the unit sphere (raw world positions; the
    /// field does its own inverted-sphere parametrization) seen along unit `dirs` `[N, 3]`.
    /// Density is per unit length.
    fn background(&self, x: &Tensor, dirs: &Tensor) -> Result<BackgroundOutput>;

    /// The NeuS inverse standard deviation `inv_s`: a tensor of one element (`[]`, `[1]` or
    /// `[1, 1]`), differentiable. Its dtype and device are those the renderer works in.
    fn inv_s(&self) -> Result<Tensor>;
}

/// Settings of the NeuS renderer (docs/method.md §3; `stage1.renderer` of the run's config, whose
/// `paper` preset holds IRON's values).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeusConfig {
    /// Stratified samples per ray in `[near, far]`.
    pub n_samples: usize,
    /// Importance samples per ray, added over the up-sampling rounds (the total is
    /// `n_samples + n_importance` inside samples).
    pub n_importance: usize,
    /// Up-sampling rounds; round `i` adds `n_importance / up_sample_steps` samples (the
    /// remainder goes to the first rounds).
    pub up_sample_steps: usize,
    /// Fixed `inv_s` of the first up-sampling round; round `i` uses `up_sample_inv_s · 2^i`.
    pub up_sample_inv_s: f64,
    /// Background samples per ray beyond `far`, uniform in inverse depth.
    pub n_outside: usize,
    /// Iterations over which the cosine is annealed from the "always half visible" estimate to
    /// the true one; 0 means annealed from the start.
    pub anneal_end: u64,
    /// Jitter the stratified and background samples inside their bins when training.
    pub perturb: bool,
    /// Draw the up-sampling quantiles at random when training. NeuS and IRON always up-sample
    /// deterministically (`det = True`), hence `false` in the paper preset.
    pub importance_perturb: bool,
    /// Smallest `near` distance (cameras inside the sphere, rays pointing away from it).
    pub near_min: f64,
}

impl NeusConfig {
    /// Inside samples per ray: `n_samples + n_importance`.
    pub fn n_inside(&self) -> usize {
        self.n_samples + self.n_importance
    }

    /// Checks that the settings describe a renderer that can run.
    pub fn validate(&self) -> Result<()> {
        ensure!(self.n_samples >= 1, "n_samples must be at least 1");
        ensure!(
            self.n_importance == 0 || self.up_sample_steps >= 1,
            "n_importance = {} needs up_sample_steps >= 1",
            self.n_importance
        );
        ensure!(
            self.up_sample_steps <= 30,
            "up_sample_steps = {} is absurd (inv_s doubles each round)",
            self.up_sample_steps
        );
        ensure!(
            self.up_sample_inv_s.is_finite() && self.up_sample_inv_s > 0.0,
            "up_sample_inv_s must be positive, got {}",
            self.up_sample_inv_s
        );
        ensure!(
            self.near_min.is_finite() && self.near_min > 0.0,
            "near_min must be positive, got {}",
            self.near_min
        );
        Ok(())
    }

    /// Samples added by up-sampling round `round` (0-based).
    pub fn importance_in_round(&self, round: usize) -> usize {
        if self.up_sample_steps == 0 {
            return 0;
        }
        let base = self.n_importance / self.up_sample_steps;
        base + usize::from(round < self.n_importance % self.up_sample_steps)
    }

    /// The cosine annealing ratio `r = min(1, iteration / anneal_end)`.
    pub fn cos_anneal_ratio(&self, iteration: u64) -> f64 {
        if self.anneal_end == 0 {
            1.0
        } else {
            (iteration as f64 / self.anneal_end as f64).min(1.0)
        }
    }
}

/// The sample depths of a batch of rays (host, `f64`, no gradient).
#[derive(Clone, Debug, PartialEq)]
pub struct RaySamples {
    /// Ray origins.
    pub origins: Vec<DVec3>,
    /// Unit ray directions.
    pub dirs: Vec<DVec3>,
    /// Per ray `near` of the inside segment.
    pub near: Vec<f64>,
    /// Per ray `far` of the inside segment.
    pub far: Vec<f64>,
    /// Per ray NeuS's `sample_dist = (far - near) / n_samples`: the section length given to the
    /// last inside and the last background sample.
    pub sample_dist: Vec<f64>,
    /// Inside samples per ray (`n_samples + n_importance`).
    pub n_inside: usize,
    /// Background samples per ray.
    pub n_outside: usize,
    /// Sorted inside depths, `[rays x n_inside]` row-major: sample `i` stands for the section
    /// `[t_i, t_{i+1}]` (the last one `[t_i, t_i + sample_dist]`), shaded at its midpoint.
    pub inside: Vec<f64>,
    /// Sorted background depths, `[rays x n_outside]` row-major, sections as for `inside`.
    pub outside: Vec<f64>,
    /// Empty-space skipping: inside samples in the unit sphere whose midpoint lies in an empty
    /// cell of this grid are neither shaded nor given opacity ([`crate::occupancy`]). `None`
    /// (what [`NeusRenderer::sample`] returns) shades every sample.
    pub skip: Option<std::sync::Arc<OccupancyGrid>>,
}

impl RaySamples {
    /// Number of rays.
    pub fn len(&self) -> usize {
        self.origins.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.origins.is_empty()
    }

    /// The inside depths of ray `r`.
    pub fn inside_of(&self, r: usize) -> &[f64] {
        &self.inside[r * self.n_inside..(r + 1) * self.n_inside]
    }

    /// The background depths of ray `r`.
    pub fn outside_of(&self, r: usize) -> &[f64] {
        &self.outside[r * self.n_outside..(r + 1) * self.n_outside]
    }
}

/// How many samples of a batch each field shaded (see the module documentation, step 5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShadedSamples {
    /// Inside samples in the unit sphere: S, ∇ₓS and the colour.
    pub foreground: usize,
    /// Inside samples in the eikonal shell `1 <= ‖p‖ < 1.2`: ∇ₓS only.
    pub shell: usize,
    /// Background-field samples: the inside samples outside the unit sphere and every
    /// background sample.
    pub background: usize,
    /// Inside samples in the unit sphere skipped in empty cells ([`RaySamples::skip`]): no
    /// field evaluated, no opacity.
    pub skipped: usize,
}

/// What the renderer returns for a batch of `R` rays with `N_in` inside and `N_out` background
/// samples each. All tensors are differentiable with respect to the fields' parameters.
#[derive(Clone, Debug)]
pub struct NeusOutput {
    /// Composited colour `[R, 3]`: inside samples followed by background samples.
    pub color: Tensor,
    /// Expected depth of the foreground `[R, 1]`: `Σ w_i t_i` over the inside samples whose
    /// midpoint lies in the unit sphere, with `t_i` the midpoint depth (distance along the unit
    /// direction). Not normalized: divide by `weight_sum` for the depth of a partly covered ray.
    pub depth: Tensor,
    /// Weighted sum `Σ w_i ∇S_i/‖∇S_i‖` over the same samples `[R, 3]` (not renormalized).
    pub normal: Tensor,
    /// Foreground opacity `Σ w_i` over the same samples `[R, 1]`: ≈ 1 for rays that hit the
    /// surface, ≈ 0 for rays that miss it.
    pub weight_sum: Tensor,
    /// Compositing weights of all samples `[R, N_in + N_out]`, inside samples first.
    pub weights: Tensor,
    /// SDF gradients at the inside samples `[R, N_in, 3]` where `eikonal_mask` is 1; 0 at the
    /// others (not evaluated: nothing depends on them).
    pub gradients: Tensor,
    /// 1 where an inside sample's midpoint has `‖p‖ < 1.2`, else 0 `[R, N_in]` (constant).
    pub eikonal_mask: Tensor,
    /// The eikonal term of docs/method.md §3, a scalar: mean of `(‖∇S‖ - 1)²` over the samples of
    /// `eikonal_mask` (0 when there are none).
    pub eikonal: Tensor,
    /// ΔS `[N_fg, 1]` at the samples in the unit sphere, for the curvature term
    /// ([`crate::losses::curvature_loss`]). `None` when the SDF does not compute ΔS (only the
    /// hash-grid SDF does) or no sample lay in the sphere.
    pub laplacian: Option<Tensor>,
    /// The clamped `inv_s` used for the opacity `[1, 1]` (NeuS clamps to [1e-6, 1e6]).
    pub inv_s: Tensor,
    /// The sample depths.
    pub samples: RaySamples,
    /// How many samples each field shaded.
    pub shaded: ShadedSamples,
}

/// The NeuS volume renderer. See the module documentation for the algorithm.
#[derive(Clone, Debug)]
pub struct NeusRenderer {
    config: NeusConfig,
}

impl NeusRenderer {
    /// A renderer with the given settings; fails when they are invalid.
    pub fn new(config: NeusConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings.
    pub fn config(&self) -> &NeusConfig {
        &self.config
    }

    /// Renders a batch of rays: sample placement ([`NeusRenderer::sample`], querying `sdf`)
    /// followed by shading and compositing with `fields` ([`NeusRenderer::render_samples`]).
    ///
    /// `iteration` drives the cosine annealing. `rng` is `Some` when training: it jitters the
    /// samples (with `perturb`, and the up-sampling quantiles with `importance_perturb`); `None`
    /// renders deterministically. Ray directions are normalized first, so depths are distances.
    pub fn render(
        &self,
        sdf: &dyn Sdf,
        fields: &dyn NeusFields,
        rays: &[Ray],
        iteration: u64,
        rng: Option<&mut dyn RngCore>,
    ) -> Result<NeusOutput> {
        let samples = self.sample(sdf, rays, rng)?;
        self.render_samples(fields, samples, iteration, None)
    }

    /// Places the samples of a batch of rays (no gradient): bounds, stratified samples,
    /// `up_sample_steps` rounds of NeuS up-sampling with `inv_s = up_sample_inv_s · 2^i` (`sdf`
    /// is queried once per round, except after the last; bind it to detached parameters: its
    /// values only place samples), and the background samples. `rng` as in
    /// [`NeusRenderer::render`].
    pub fn sample(
        &self,
        sdf: &dyn Sdf,
        rays: &[Ray],
        mut rng: Option<&mut dyn RngCore>,
    ) -> Result<RaySamples> {
        ensure!(!rays.is_empty(), "no rays to render");
        let c = &self.config;
        c.validate()?;
        let (device, dtype) = (sdf.device(), sdf.dtype());
        let n_rays = rays.len();
        let mut origins = Vec::with_capacity(n_rays);
        let mut dirs = Vec::with_capacity(n_rays);
        for (k, ray) in rays.iter().enumerate() {
            let len = ray.dir.length();
            if !ray.origin.is_finite() || !len.is_finite() || len < 1e-12 {
                bail!(
                    "ray {k} has an invalid origin {} or direction {}",
                    ray.origin,
                    ray.dir
                );
            }
            origins.push(ray.origin);
            dirs.push(ray.dir / len);
        }
        let mut near = Vec::with_capacity(n_rays);
        let mut far = Vec::with_capacity(n_rays);
        let mut t_rows = Vec::with_capacity(n_rays);
        for r in 0..n_rays {
            let (n, f) = samplers::sphere_near_far(origins[r], dirs[r], c.near_min);
            near.push(n);
            far.push(f);
            let jitter = if c.perturb { reborrow(&mut rng) } else { None };
            t_rows.push(samplers::stratified(n, f, c.n_samples, jitter));
        }

        let rounds: Vec<usize> = (0..c.up_sample_steps)
            .filter(|&i| c.importance_in_round(i) > 0)
            .collect();
        if !rounds.is_empty() {
            let mut sdf_rows = eval_sdf_rows(sdf, &origins, &dirs, &t_rows, &device, dtype)?;
            for (k, &round) in rounds.iter().enumerate() {
                let n_new = c.importance_in_round(round);
                let inv_s_round = c.up_sample_inv_s * 2f64.powi(round as i32);
                let mut new_rows = Vec::with_capacity(n_rays);
                for r in 0..n_rays {
                    let w = samplers::neus_section_weights(
                        &t_rows[r],
                        &sdf_rows[r],
                        origins[r],
                        dirs[r],
                        inv_s_round,
                    )?;
                    let quantiles = if c.importance_perturb {
                        reborrow(&mut rng)
                    } else {
                        None
                    };
                    let new = samplers::sample_pdf(&t_rows[r], &w, n_new, quantiles)
                        .with_context(|| format!("up-sampling ray {r}, round {round}"))?;
                    new_rows.push(new);
                }
                let last = k + 1 == rounds.len();
                let new_sdf = if last {
                    new_rows.iter().map(|row| vec![0.0; row.len()]).collect()
                } else {
                    eval_sdf_rows(sdf, &origins, &dirs, &new_rows, &device, dtype)?
                };
                for r in 0..n_rays {
                    let (t, s) =
                        samplers::merge_sorted(&t_rows[r], &sdf_rows[r], &new_rows[r], &new_sdf[r]);
                    t_rows[r] = t;
                    sdf_rows[r] = s;
                }
            }
        }

        let mut outside = Vec::with_capacity(n_rays * c.n_outside);
        for &f in &far {
            let jitter = if c.perturb { reborrow(&mut rng) } else { None };
            outside.extend(samplers::inverse_depth(f, c.n_outside, jitter));
        }
        let sample_dist = near
            .iter()
            .zip(&far)
            .map(|(n, f)| (f - n) / c.n_samples as f64)
            .collect();
        Ok(RaySamples {
            origins,
            dirs,
            near,
            far,
            sample_dist,
            n_inside: c.n_inside(),
            n_outside: c.n_outside,
            inside: t_rows.concat(),
            outside,
            skip: None,
        })
    }

    /// Shades and composites placed samples (differentiable): the samples are classified
    /// ([`SampleLayout::classify`]), the foreground gets the NeuS opacity with the cosine
    /// annealed at `iteration` ([`neus_alpha`]), the background the density opacity
    /// ([`density_alpha`]), and both are composited front to back ([`composite`]). See the
    /// module documentation and [`NeusOutput`].
    pub fn render_samples(
        &self,
        fields: &dyn NeusFields,
        samples: RaySamples,
        iteration: u64,
        pose: Option<&PoseMotion>,
    ) -> Result<NeusOutput> {
        let layout = SampleLayout::classify(&samples)?;
        let (n_rays, n_in) = (samples.len(), samples.n_inside);
        let inv_s = fields.inv_s()?;
        ensure!(
            inv_s.elem_count() == 1,
            "inv_s must have one element, got shape {:?}",
            inv_s.dims()
        );
        let (device, dtype) = (inv_s.device().clone(), inv_s.dtype());
        let inv_s = inv_s.reshape((1, 1))?.clamp(1e-6, 1e6)?;
        let (n_fg, n_shell, n_bg) = (
            layout.n_foreground(),
            layout.n_shell(),
            layout.n_background(),
        );

        // Foreground: NeuS opacity from the SDF with the annealed cosine, and the colour.
        let fg = if n_fg > 0 {
            let x = host_tensor(layout.fg_x.clone(), (n_fg, 3), &device, dtype)?;
            let dirs = host_tensor(layout.fg_d.clone(), (n_fg, 3), &device, dtype)?;
            let SdfShading {
                sdf,
                gradient,
                rgb,
                laplacian,
            } = fields.shade(&x, &dirs)?;
            expect_dims(&sdf, &[n_fg, 1], "sdf")?;
            expect_dims(&gradient, &[n_fg, 3], "SDF gradient")?;
            expect_dims(&rgb, &[n_fg, 3], "radiance")?;
            let (sdf, dirs) = match pose {
                Some(m) => moved_samples(m, &x, &dirs, &sdf, &gradient)?,
                None => (sdf, dirs),
            };
            let half_delta = host_tensor(layout.fg_half_delta.clone(), (n_fg, 1), &device, dtype)?;
            let ratio = self.config.cos_anneal_ratio(iteration);
            let alpha = neus_alpha(&sdf, &gradient, &dirs, &half_delta, &inv_s, ratio)?;
            Some((alpha, rgb, gradient, laplacian))
        } else {
            None
        };
        // The shell: ∇ₓS only, for the eikonal term.
        let shell_gradient = if n_shell > 0 {
            let x = host_tensor(layout.shell_x.clone(), (n_shell, 3), &device, dtype)?;
            let gradient = fields.sdf_gradient(&x)?;
            expect_dims(&gradient, &[n_shell, 3], "SDF gradient")?;
            Some(gradient)
        } else {
            None
        };
        // Background: NeRF++ field at the samples outside the unit sphere.
        let bg = if n_bg > 0 {
            let bx = host_tensor(layout.bg_x.clone(), (n_bg, 3), &device, dtype)?;
            let bd = host_tensor(layout.bg_d.clone(), (n_bg, 3), &device, dtype)?;
            let BackgroundOutput {
                density,
                rgb: bg_rgb,
            } = fields.background(&bx, &bd)?;
            expect_dims(&density, &[n_bg, 1], "background density")?;
            expect_dims(&bg_rgb, &[n_bg, 3], "background rgb")?;
            let delta = host_tensor(layout.bg_delta.clone(), (n_bg, 1), &device, dtype)?;
            Some((density_alpha(&density, &delta)?, bg_rgb))
        } else {
            None
        };
        // Skipped samples read a last row of zero opacity and colour.
        let empty = if layout.skipped > 0 {
            Some((
                Tensor::zeros((1, 1), dtype, &device)?,
                Tensor::zeros((1, 3), dtype, &device)?,
            ))
        } else {
            None
        };
        let (alphas, rgbs): (Vec<&Tensor>, Vec<&Tensor>) = fg
            .iter()
            .map(|(a, c, _, _)| (a, c))
            .chain(bg.iter().map(|(a, c)| (a, c)))
            .chain(empty.iter().map(|(a, c)| (a, c)))
            .unzip();
        let n_total = layout.n_total();
        let slot = Tensor::from_vec(layout.slots(), n_rays * n_total, &device)?;
        let alpha = Tensor::cat(&alphas, 0)?
            .index_select(&slot, 0)?
            .reshape((n_rays, n_total))?;
        let colors = Tensor::cat(&rgbs, 0)?
            .index_select(&slot, 0)?
            .reshape((n_rays, n_total, 3))?;
        let Composite { weights, color } = composite(&alpha, &colors)?;

        let in_sphere = layout.mask(false, &device, dtype)?;
        let w_fg = (weights.narrow(1, 0, n_in)? * in_sphere)?;
        let weight_sum = w_fg.sum_keepdim(1)?;
        let t_mid = host_tensor(layout.t_mid.clone(), (n_rays, n_in), &device, dtype)?;
        let depth = (&w_fg * t_mid)?.sum_keepdim(1)?;

        // ∇ₓS of the foreground and shell samples (a zero row last, for every other sample),
        // and its norm.
        let zero_row = Tensor::zeros((1, 3), dtype, &device)?;
        let mut evaluated: Vec<&Tensor> = fg.iter().map(|(_, _, g, _)| g).collect();
        evaluated.extend(shell_gradient.iter());
        evaluated.push(&zero_row);
        let evaluated = Tensor::cat(&evaluated, 0)?;
        let grad_norm = (evaluated.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        let m = n_rays * n_in;
        let rows =
            |with_shell: bool| Tensor::from_vec(layout.gradient_rows(with_shell), m, &device);
        let unit = evaluated
            .broadcast_div(&grad_norm)?
            .index_select(&rows(false)?, 0)?;
        let normal = w_fg
            .reshape((m, 1))?
            .broadcast_mul(&unit)?
            .reshape((n_rays, n_in, 3))?
            .sum(1)?;
        let gradients = evaluated
            .index_select(&rows(true)?, 0)?
            .reshape((n_rays, n_in, 3))?;

        let eikonal_mask = layout.mask(true, &device, dtype)?;
        let n_relax = n_fg + n_shell;
        let eikonal = if n_relax > 0 {
            let err = (grad_norm.narrow(0, 0, n_relax)? - 1.0)?.sqr()?;
            (err.sum_all()? / n_relax as f64)?
        } else {
            Tensor::zeros((), dtype, &device)?
        };

        Ok(NeusOutput {
            color,
            depth,
            normal,
            weight_sum,
            weights,
            gradients,
            eikonal_mask,
            eikonal,
            laplacian: fg.and_then(|(_, _, _, l)| l),
            inv_s,
            samples,
            shaded: ShadedSamples {
                foreground: n_fg,
                shell: n_shell,
                background: n_bg,
                skipped: layout.skipped,
            },
        })
    }
}

/// Where every sample of a batch goes (module documentation, step 5), computed on the host:
/// the section midpoints and lengths, and which field shades each sample: the foreground
/// (inside samples with `‖p‖ < 1`: S, ∇ₓS and the colour), the eikonal shell (inside samples
/// with `1 <= ‖p‖ < 1.2`: ∇ₓS only) and the background (the other inside samples and every
/// background sample).
#[derive(Clone, Debug, PartialEq)]
pub struct SampleLayout {
    /// Rays.
    pub n_rays: usize,
    /// Inside samples per ray.
    pub n_inside: usize,
    /// Background samples per ray.
    pub n_outside: usize,
    /// Foreground midpoints, `3 x n_foreground` row-major.
    pub fg_x: Vec<f64>,
    /// Foreground ray directions, row-major.
    pub fg_d: Vec<f64>,
    /// Half the section length of every foreground sample.
    pub fg_half_delta: Vec<f64>,
    /// Shell midpoints, row-major.
    pub shell_x: Vec<f64>,
    /// Background midpoints (inside samples outside the unit sphere, then per ray its background
    /// samples, in ray order), row-major.
    pub bg_x: Vec<f64>,
    /// Background ray directions, row-major.
    pub bg_d: Vec<f64>,
    /// Section length of every background sample.
    pub bg_delta: Vec<f64>,
    /// Midpoint depth of every inside sample, `[rays x n_inside]` row-major.
    pub t_mid: Vec<f64>,
    /// Per inside sample, its foreground row or [`NONE`].
    pub fg_row: Vec<u32>,
    /// Per inside sample, its shell row or [`NONE`].
    pub shell_row: Vec<u32>,
    /// Per sample (inside then background, ray by ray), its background row ([`SKIPPED`] for an
    /// inside sample in an empty cell).
    bg_row: Vec<u32>,
    /// Inside samples skipped in empty cells.
    pub skipped: usize,
}

/// The background row of a skipped sample: it reads the zero row after the background's.
const SKIPPED: u32 = u32::MAX - 1;

impl SampleLayout {
    /// Classifies the samples of `samples`; fails when its lengths are inconsistent.
    pub fn classify(samples: &RaySamples) -> Result<Self> {
        let n_rays = samples.len();
        let (n_in, n_out) = (samples.n_inside, samples.n_outside);
        ensure!(n_rays > 0 && n_in > 0, "nothing to render");
        ensure!(
            samples.dirs.len() == n_rays
                && samples.near.len() == n_rays
                && samples.far.len() == n_rays
                && samples.sample_dist.len() == n_rays
                && samples.inside.len() == n_rays * n_in
                && samples.outside.len() == n_rays * n_out,
            "inconsistent RaySamples: lengths do not match {n_rays} rays of {n_in} + {n_out} samples"
        );
        ensure!(
            n_rays * (n_in + n_out) < BG as usize,
            "too many samples in one batch"
        );
        let m = n_rays * n_in;
        let mut l = Self {
            n_rays,
            n_inside: n_in,
            n_outside: n_out,
            fg_x: Vec::new(),
            fg_d: Vec::new(),
            fg_half_delta: Vec::new(),
            shell_x: Vec::new(),
            bg_x: Vec::new(),
            bg_d: Vec::new(),
            bg_delta: Vec::new(),
            t_mid: Vec::with_capacity(m),
            fg_row: Vec::with_capacity(m),
            shell_row: Vec::with_capacity(m),
            bg_row: Vec::with_capacity(n_rays * (n_in + n_out)),
            skipped: 0,
        };
        let skip = samples.skip.as_deref();
        for r in 0..n_rays {
            let (o, d, last) = (samples.origins[r], samples.dirs[r], samples.sample_dist[r]);
            let t = samples.inside_of(r);
            for i in 0..n_in {
                let delta = if i + 1 < n_in { t[i + 1] - t[i] } else { last };
                let tm = t[i] + 0.5 * delta;
                let p = o + d * tm;
                l.t_mid.push(tm);
                let norm = p.length();
                if norm < 1.0 && skip.is_some_and(|g| !g.is_occupied(p)) {
                    l.fg_row.push(NONE);
                    l.shell_row.push(NONE);
                    l.bg_row.push(SKIPPED);
                    l.skipped += 1;
                } else if norm < 1.0 {
                    l.fg_row.push(l.fg_half_delta.len() as u32);
                    l.shell_row.push(NONE);
                    l.bg_row.push(NONE);
                    l.fg_x.extend_from_slice(&[p.x, p.y, p.z]);
                    l.fg_d.extend_from_slice(&[d.x, d.y, d.z]);
                    l.fg_half_delta.push(0.5 * delta);
                } else {
                    l.fg_row.push(NONE);
                    if norm < 1.2 {
                        l.shell_row.push((l.shell_x.len() / 3) as u32);
                        l.shell_x.extend_from_slice(&[p.x, p.y, p.z]);
                    } else {
                        l.shell_row.push(NONE);
                    }
                    l.push_background(p, d, delta);
                }
            }
            let t = samples.outside_of(r);
            for j in 0..n_out {
                let delta = if j + 1 < n_out { t[j + 1] - t[j] } else { last };
                l.push_background(o + d * (t[j] + 0.5 * delta), d, delta);
            }
        }
        Ok(l)
    }

    fn push_background(&mut self, p: DVec3, d: DVec3, delta: f64) {
        self.bg_row.push(self.bg_delta.len() as u32);
        self.bg_x.extend_from_slice(&[p.x, p.y, p.z]);
        self.bg_d.extend_from_slice(&[d.x, d.y, d.z]);
        self.bg_delta.push(delta);
    }

    /// Samples per ray, inside and background.
    pub fn n_total(&self) -> usize {
        self.n_inside + self.n_outside
    }

    /// Foreground samples.
    pub fn n_foreground(&self) -> usize {
        self.fg_half_delta.len()
    }

    /// Shell samples.
    pub fn n_shell(&self) -> usize {
        self.shell_x.len() / 3
    }

    /// Background-field samples.
    pub fn n_background(&self) -> usize {
        self.bg_delta.len()
    }

    /// Each sample's row (ray by ray, inside samples then background samples) in the rows of the
    /// foreground followed by the rows of the background.
    pub fn slots(&self) -> Vec<u32> {
        let n_fg = self.n_foreground() as u32;
        let (n_in, n_total) = (self.n_inside, self.n_total());
        (0..self.n_rays * n_total)
            .map(|k| {
                let (r, i) = (k / n_total, k % n_total);
                let fg = if i < n_in {
                    self.fg_row[r * n_in + i]
                } else {
                    NONE
                };
                match (fg, self.bg_row[k]) {
                    (fg, _) if fg != NONE => fg,
                    (_, SKIPPED) => n_fg + self.n_background() as u32,
                    (_, bg) => n_fg + bg,
                }
            })
            .collect()
    }

    /// Per inside sample, 1 where it is in the foreground (or, `with_shell`, in the shell too),
    /// else 0, `[rays, n_inside]`.
    pub fn mask(&self, with_shell: bool, device: &Device, dtype: DType) -> Result<Tensor> {
        let m01 = self
            .fg_row
            .iter()
            .zip(&self.shell_row)
            .map(|(&f, &s)| f64::from(u8::from(f != NONE || (with_shell && s != NONE))))
            .collect();
        host_tensor(m01, (self.n_rays, self.n_inside), device, dtype)
    }

    /// Per inside sample, its row among the evaluated gradients (the foreground's, then the
    /// shell's, then one zero row): its foreground row, its shell row (`with_shell`) or the
    /// zero row.
    pub fn gradient_rows(&self, with_shell: bool) -> Vec<u32> {
        let (n_fg, none) = (
            self.n_foreground() as u32,
            (self.n_foreground() + self.n_shell()) as u32,
        );
        self.fg_row
            .iter()
            .zip(&self.shell_row)
            .map(|(&f, &s)| match (f, s) {
                (f, _) if f != NONE => f,
                (_, s) if with_shell && s != NONE => n_fg + s,
                _ => none,
            })
            .collect()
    }
}

/// The NeuS opacity of sections with SDF `sdf` `[N, 1]` at their midpoints, gradient `gradient`
/// `[N, 3]`, unit directions `dirs` `[N, 3]` and half lengths `half_delta` `[N, 1]`, for
/// `inv_s` `[1, 1]` and the cosine annealing ratio `ratio` (docs/method.md §3):
/// `c = d·∇S`, `ĉ = -(relu(-c/2 + 1/2)(1 - r) + relu(-c) r)`, `S_prev/next = S ∓ ĉ δ/2`,
/// `α = clip((σ(s S_prev) - σ(s S_next) + 1e-5) / (σ(s S_prev) + 1e-5), 0, 1)`. `[N, 1]`.
pub fn neus_alpha(
    sdf: &Tensor,
    gradient: &Tensor,
    dirs: &Tensor,
    half_delta: &Tensor,
    inv_s: &Tensor,
    ratio: f64,
) -> Result<Tensor> {
    let cos = (dirs * gradient)?.sum_keepdim(1)?;
    let relaxed = (cos.affine(-0.5, 0.5)?.relu()? * (1.0 - ratio))?;
    let true_cos = (cos.neg()?.relu()? * ratio)?;
    let iter_cos = (relaxed + true_cos)?.neg()?;
    let step = (iter_cos * half_delta)?;
    let cdf_prev = candle_nn::ops::sigmoid(&(sdf - &step)?.broadcast_mul(inv_s)?)?;
    let cdf_next = candle_nn::ops::sigmoid(&(sdf + &step)?.broadcast_mul(inv_s)?)?;
    Ok((((&cdf_prev - &cdf_next)? + 1e-5)? / (&cdf_prev + 1e-5)?)?.clamp(0.0, 1.0)?)
}

/// The SDF values and directions of samples `x` `[N, 3]` along rays `dirs` of a camera whose
/// pose correction has the derivatives `motion` ([`crate::calibration::pose`]): the samples move
/// with the rays by `δx = τ + ω × (x − C)`, S to first order `S + ∇S·δx`, and the directions by
/// `ω × d` (all zero-valued). The change of ∇S along `δx` (the surface's curvature) is left
/// out, and so is the colour's dependence on `x` and `d`: the radiance network sees its inputs
/// as constants. The pose then learns from where the rays cross the surface (depth and
/// silhouette), not from the texture.
fn moved_samples(
    motion: &PoseMotion,
    x: &Tensor,
    dirs: &Tensor,
    sdf: &Tensor,
    gradient: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let dx = motion.of_ray_points(x)?;
    let sdf = (sdf + dx.mul(&gradient.detach())?.sum_keepdim(1)?)?;
    let dirs = (dirs + motion.of_directions(dirs)?)?;
    Ok((sdf, dirs))
}

/// The opacity `1 - exp(-σ δ)` of sections of density `density` and length `delta` (`[N, 1]`).
pub fn density_alpha(density: &Tensor, delta: &Tensor) -> Result<Tensor> {
    Ok((density * delta)?.neg()?.exp()?.affine(-1.0, 1.0)?)
}

/// Front-to-back compositing of one batch ([`composite`]).
#[derive(Clone, Debug)]
pub struct Composite {
    /// `w_i = α_i Π_{j<i} (1 - α_j + 1e-7)` `[R, N]`.
    pub weights: Tensor,
    /// `Σ w_i c_i` `[R, 3]`.
    pub color: Tensor,
}

/// Composites samples of opacity `alpha` `[R, N]` and colour `colors` `[R, N, 3]` front to back
/// (docs/method.md §3; [`transmittance`]).
pub fn composite(alpha: &Tensor, colors: &Tensor) -> Result<Composite> {
    let weights = (alpha * transmittance(alpha)?)?;
    let color = weights.unsqueeze(2)?.broadcast_mul(colors)?.sum(1)?;
    Ok(Composite { weights, color })
}

/// No row: a sample that is not among the evaluated ones.
pub const NONE: u32 = u32::MAX;
/// Tag of a background row while the foreground rows are still being counted.
const BG: u32 = 1 << 31;

/// Exclusive transmittance of front-to-back compositing, differentiable:
/// `T_i = Π_{j<i} (1 - α_j + 1e-7)` for `alpha` `[R, N]`, computed as
/// `exp(exclusive_cumsum(log(1 - α + 1e-7)))` (the `1e-7` of NeuS keeps the logarithm finite at
/// `α = 1`). Returns `[R, N]` with `T_0 = 1`.
pub fn transmittance(alpha: &Tensor) -> Result<Tensor> {
    let (rows, n) = alpha.dims2()?;
    if n <= 1 {
        return Ok(alpha.ones_like()?);
    }
    let log_keep = (alpha.affine(-1.0, 1.0)? + 1e-7)?.log()?;
    let inclusive = log_keep.cumsum(1)?;
    let zero = Tensor::zeros((rows, 1), alpha.dtype(), alpha.device())?;
    let exclusive = Tensor::cat(&[&zero, &inclusive.narrow(1, 0, n - 1)?], 1)?;
    Ok(exclusive.exp()?)
}

/// Reborrows an optional random generator for one call (a plain `as_deref_mut` would tie the
/// borrow to the trait object's lifetime, as `Option` does not coerce).
fn reborrow<'a>(rng: &'a mut Option<&mut dyn RngCore>) -> Option<&'a mut dyn RngCore> {
    match rng {
        Some(r) => Some(&mut **r),
        None => None,
    }
}

/// A tensor of `dtype` on `device` from host `f64` values.
fn host_tensor<S: Into<candle_core::Shape>>(
    values: Vec<f64>,
    shape: S,
    device: &Device,
    dtype: DType,
) -> Result<Tensor> {
    Ok(Tensor::from_vec(values, shape, device)?.to_dtype(dtype)?)
}

fn expect_dims(t: &Tensor, dims: &[usize], what: &str) -> Result<()> {
    ensure!(
        t.dims() == dims,
        "{what} has shape {:?}, expected {dims:?}",
        t.dims()
    );
    Ok(())
}

/// SDF values (host `f64`) at the depths `rows[r]` of each ray, in one field call.
fn eval_sdf_rows(
    sdf: &dyn Sdf,
    origins: &[DVec3],
    dirs: &[DVec3],
    rows: &[Vec<f64>],
    device: &Device,
    dtype: DType,
) -> Result<Vec<Vec<f64>>> {
    let n: usize = rows.iter().map(Vec::len).sum();
    if n == 0 {
        return Ok(rows.iter().map(|_| Vec::new()).collect());
    }
    let mut pts = Vec::with_capacity(3 * n);
    for (r, row) in rows.iter().enumerate() {
        for &t in row {
            let p = origins[r] + dirs[r] * t;
            pts.extend_from_slice(&[p.x, p.y, p.z]);
        }
    }
    let x = host_tensor(pts, (n, 3), device, dtype)?;
    let sdf = sdf.eval(&x, SdfRequest::VALUE)?.sdf.detach();
    ensure!(
        sdf.elem_count() == n,
        "sdf returned shape {:?} for {n} points",
        sdf.dims()
    );
    let values = sdf.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let mut out = Vec::with_capacity(rows.len());
    let mut offset = 0;
    for row in rows {
        out.push(values[offset..offset + row.len()].to_vec());
        offset += row.len();
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: Vec<f64>, shape: (usize, usize)) -> Tensor {
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn col(x: &Tensor) -> Vec<f64> {
        x.flatten_all().unwrap().to_vec1::<f64>().unwrap()
    }

    /// Two rays of 4 inside and 2 background samples: one through the unit sphere, one past it.
    fn samples() -> RaySamples {
        let o = DVec3::new(0.0, 0.0, -3.0);
        let (d1, d2) = (DVec3::Z, DVec3::new(0.45, 0.0, 1.0).normalize());
        RaySamples {
            origins: vec![o, o],
            dirs: vec![d1, d2],
            near: vec![2.0, 2.0],
            far: vec![4.0, 4.0],
            sample_dist: vec![0.5, 0.5],
            n_inside: 4,
            n_outside: 2,
            skip: None,
            inside: vec![1.6, 2.5, 3.0, 3.9, 1.6, 2.5, 3.0, 3.9],
            outside: vec![5.0, 8.0, 5.0, 8.0],
        }
    }

    /// Every sample goes to exactly one of the foreground and the background, by the norm of
    /// its section midpoint; the shell is the inside samples with 1 <= ‖p‖ < 1.2; the slots
    /// address each foreground and background row once.
    #[test]
    fn classification_follows_the_section_midpoints() {
        let s = samples();
        let l = SampleLayout::classify(&s).unwrap();
        let mut fg = 0;
        let mut shell = 0;
        for r in 0..2 {
            let t = s.inside_of(r);
            for i in 0..4 {
                let delta = if i < 3 { t[i + 1] - t[i] } else { 0.5 };
                let tm = t[i] + 0.5 * delta;
                let p = (s.origins[r] + s.dirs[r] * tm).length();
                let k = r * 4 + i;
                assert_eq!(l.t_mid[k], tm);
                assert_eq!(l.fg_row[k] != NONE, p < 1.0, "ray {r} sample {i}: ‖p‖ {p}");
                assert_eq!(l.shell_row[k] != NONE, (1.0..1.2).contains(&p), "‖p‖ {p}");
                fg += usize::from(p < 1.0);
                shell += usize::from((1.0..1.2).contains(&p));
            }
        }
        assert!(fg > 0 && shell > 0, "the test rays must cross both regions");
        assert_eq!((l.n_foreground(), l.n_shell()), (fg, shell));
        assert_eq!(l.n_foreground() + l.n_background(), 2 * 6);
        let mut slots = l.slots();
        slots.sort();
        assert_eq!(slots, (0..12).collect::<Vec<u32>>());
        let rows = l.gradient_rows(true);
        let zero = (fg + shell) as u32;
        assert_eq!(rows.iter().filter(|&&r| r == zero).count(), 8 - fg - shell);
        let mut bad = samples();
        bad.inside.pop();
        assert!(SampleLayout::classify(&bad).is_err());
    }

    /// The NeuS opacity against the scalar formula of docs/method.md §3, for every annealing
    /// ratio and both orientations of the gradient.
    #[test]
    fn neus_alpha_is_the_formula() {
        let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
        let (s, g, d, h) = (
            vec![0.02, -0.01, 0.3],
            vec![0.0, 0.0, -1.2, 0.6, 0.0, 0.8, 0.0, -1.0, 0.0],
            vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0],
            vec![0.01, 0.02, 0.05],
        );
        let inv_s = t(vec![40.0], (1, 1));
        for ratio in [0.0, 0.3, 1.0] {
            let a = neus_alpha(
                &t(s.clone(), (3, 1)),
                &t(g.clone(), (3, 3)),
                &t(d.clone(), (3, 3)),
                &t(h.clone(), (3, 1)),
                &inv_s,
                ratio,
            )
            .unwrap();
            for (i, &got) in col(&a).iter().enumerate() {
                let c: f64 = (0..3).map(|k| g[3 * i + k] * d[3 * i + k]).sum();
                let relaxed = (-c / 2.0 + 0.5).max(0.0) * (1.0 - ratio);
                let iter_cos = -(relaxed + (-c).max(0.0) * ratio);
                let (prev, next) = (s[i] - iter_cos * h[i], s[i] + iter_cos * h[i]);
                let (p, n) = (sigmoid(40.0 * prev), sigmoid(40.0 * next));
                let want = ((p - n + 1e-5) / (p + 1e-5)).clamp(0.0, 1.0);
                assert!(
                    (got - want).abs() < 1e-12,
                    "ratio {ratio}, {i}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn density_alpha_is_one_minus_the_transmission() {
        let a = density_alpha(
            &t(vec![0.0, 2.0, 50.0], (3, 1)),
            &t(vec![0.5, 0.25, 1.0], (3, 1)),
        );
        let want = [0.0, 1.0 - (-0.5f64).exp(), 1.0 - (-50.0f64).exp()];
        for (got, want) in col(&a.unwrap()).iter().zip(want) {
            assert!((got - want).abs() < 1e-15, "{got} vs {want}");
        }
    }

    /// Weights are α times the exclusive product of (1 − α + 1e-7), the colour their weighted
    /// sum; an opaque sample hides everything behind it.
    #[test]
    fn compositing_is_front_to_back() {
        let alpha = [0.5, 0.25, 1.0, 0.7];
        let colors: Vec<f64> = (0..12).map(|k| k as f64 / 12.0).collect();
        let c = composite(
            &t(alpha.to_vec(), (1, 4)),
            &Tensor::from_vec(colors.clone(), (1, 4, 3), &Device::Cpu).unwrap(),
        )
        .unwrap();
        let (mut keep, mut want_w, mut want_c) = (1.0, Vec::new(), [0.0; 3]);
        for (i, &a) in alpha.iter().enumerate() {
            want_w.push(a * keep);
            for k in 0..3 {
                want_c[k] += a * keep * colors[3 * i + k];
            }
            keep *= 1.0 - a + 1e-7;
        }
        for (got, want) in col(&c.weights).iter().zip(&want_w) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert!(want_w[3] < 1e-6, "behind an opaque sample");
        for (got, want) in col(&c.color).iter().zip(want_c) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
    }
}
