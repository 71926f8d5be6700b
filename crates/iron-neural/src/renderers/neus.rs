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

use crate::fields::background::BackgroundOutput;
use crate::fields::radiance::SdfShading;
use crate::fields::{Sdf, SdfRequest};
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
        self.render_samples(fields, samples, iteration)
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
        })
    }

    /// Shades and composites placed samples (differentiable): NeuS opacity with the cosine
    /// annealed at `iteration` inside the unit sphere, background opacity outside it, front to
    /// back compositing. See the module documentation and [`NeusOutput`].
    pub fn render_samples(
        &self,
        fields: &dyn NeusFields,
        samples: RaySamples,
        iteration: u64,
    ) -> Result<NeusOutput> {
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
        let n_total = n_in + n_out;
        let m = n_rays * n_in;
        ensure!(
            n_rays * n_total < BG as usize,
            "too many samples in one batch"
        );

        let inv_s = fields.inv_s()?;
        ensure!(
            inv_s.elem_count() == 1,
            "inv_s must have one element, got shape {:?}",
            inv_s.dims()
        );
        let (device, dtype) = (inv_s.device().clone(), inv_s.dtype());
        let inv_s = inv_s.reshape((1, 1))?.clamp(1e-6, 1e6)?;

        // Host-side geometry of every sample: midpoints, section lengths, which field shades it:
        // the foreground (‖p‖ < 1), the eikonal shell (1 <= ‖p‖ < 1.2, ∇ₓS only) or the
        // background (module documentation, step 5).
        let mut fg_x = Vec::new();
        let mut fg_d = Vec::new();
        let mut fg_half_delta = Vec::new();
        let mut shell_x = Vec::new();
        let mut t_mid = Vec::with_capacity(m);
        // Per inside sample: its foreground row and its shell row, or NONE.
        let mut fg_row = Vec::with_capacity(m);
        let mut shell_row = Vec::with_capacity(m);
        let mut bg_x = Vec::new();
        let mut bg_d = Vec::new();
        let mut bg_delta = Vec::new();
        // Each sample's row in [foreground; background]; background rows carry the BG tag until
        // the number of foreground rows is known.
        let mut slot = Vec::with_capacity(n_rays * n_total);
        for r in 0..n_rays {
            let (o, d, last) = (samples.origins[r], samples.dirs[r], samples.sample_dist[r]);
            let t = samples.inside_of(r);
            for i in 0..n_in {
                let delta = if i + 1 < n_in { t[i + 1] - t[i] } else { last };
                let tm = t[i] + 0.5 * delta;
                let p = o + d * tm;
                t_mid.push(tm);
                let norm = p.length();
                if norm < 1.0 {
                    fg_row.push(fg_half_delta.len() as u32);
                    shell_row.push(NONE);
                    slot.push(fg_half_delta.len() as u32);
                    fg_x.extend_from_slice(&[p.x, p.y, p.z]);
                    fg_d.extend_from_slice(&[d.x, d.y, d.z]);
                    fg_half_delta.push(0.5 * delta);
                } else {
                    fg_row.push(NONE);
                    if norm < 1.2 {
                        shell_row.push((shell_x.len() / 3) as u32);
                        shell_x.extend_from_slice(&[p.x, p.y, p.z]);
                    } else {
                        shell_row.push(NONE);
                    }
                    slot.push(BG | bg_delta.len() as u32);
                    bg_x.extend_from_slice(&[p.x, p.y, p.z]);
                    bg_d.extend_from_slice(&[d.x, d.y, d.z]);
                    bg_delta.push(delta);
                }
            }
            let t = samples.outside_of(r);
            for j in 0..n_out {
                let delta = if j + 1 < n_out { t[j + 1] - t[j] } else { last };
                let p = o + d * (t[j] + 0.5 * delta);
                slot.push(BG | bg_delta.len() as u32);
                bg_x.extend_from_slice(&[p.x, p.y, p.z]);
                bg_d.extend_from_slice(&[d.x, d.y, d.z]);
                bg_delta.push(delta);
            }
        }
        let (n_fg, n_shell, n_bg) = (fg_half_delta.len(), shell_x.len() / 3, bg_delta.len());
        for s in &mut slot {
            if *s & BG != 0 {
                *s = (*s & !BG) + n_fg as u32;
            }
        }

        // Foreground: NeuS opacity from the SDF with the annealed cosine, and the colour.
        let fg = if n_fg > 0 {
            let x = host_tensor(fg_x, (n_fg, 3), &device, dtype)?;
            let dirs = host_tensor(fg_d, (n_fg, 3), &device, dtype)?;
            let SdfShading { sdf, gradient, rgb } = fields.shade(&x, &dirs)?;
            expect_dims(&sdf, &[n_fg, 1], "sdf")?;
            expect_dims(&gradient, &[n_fg, 3], "SDF gradient")?;
            expect_dims(&rgb, &[n_fg, 3], "radiance")?;
            let ratio = self.config.cos_anneal_ratio(iteration);
            let cos = (&dirs * &gradient)?.sum_keepdim(1)?;
            let relaxed = (cos.affine(-0.5, 0.5)?.relu()? * (1.0 - ratio))?;
            let true_cos = (cos.neg()?.relu()? * ratio)?;
            let iter_cos = (relaxed + true_cos)?.neg()?;
            let half_delta = host_tensor(fg_half_delta, (n_fg, 1), &device, dtype)?;
            let step = (iter_cos * half_delta)?;
            let cdf_prev = candle_nn::ops::sigmoid(&(&sdf - &step)?.broadcast_mul(&inv_s)?)?;
            let cdf_next = candle_nn::ops::sigmoid(&(&sdf + &step)?.broadcast_mul(&inv_s)?)?;
            let alpha =
                (((&cdf_prev - &cdf_next)? + 1e-5)? / (&cdf_prev + 1e-5)?)?.clamp(0.0, 1.0)?;
            Some((alpha, rgb, gradient))
        } else {
            None
        };
        // The shell: ∇ₓS only, for the eikonal term.
        let shell_gradient = if n_shell > 0 {
            let x = host_tensor(shell_x, (n_shell, 3), &device, dtype)?;
            let gradient = fields.sdf_gradient(&x)?;
            expect_dims(&gradient, &[n_shell, 3], "SDF gradient")?;
            Some(gradient)
        } else {
            None
        };

        // Background: NeRF++ field at the samples outside the unit sphere.
        let bg = if n_bg > 0 {
            let bx = host_tensor(bg_x, (n_bg, 3), &device, dtype)?;
            let bd = host_tensor(bg_d, (n_bg, 3), &device, dtype)?;
            let BackgroundOutput {
                density,
                rgb: bg_rgb,
            } = fields.background(&bx, &bd)?;
            expect_dims(&density, &[n_bg, 1], "background density")?;
            expect_dims(&bg_rgb, &[n_bg, 3], "background rgb")?;
            let delta = host_tensor(bg_delta, (n_bg, 1), &device, dtype)?;
            let alpha_bg = (density * delta)?.neg()?.exp()?.affine(-1.0, 1.0)?;
            Some((alpha_bg, bg_rgb))
        } else {
            None
        };
        let (alphas, rgbs): (Vec<&Tensor>, Vec<&Tensor>) = fg
            .iter()
            .map(|(a, c, _)| (a, c))
            .chain(bg.iter().map(|(a, c)| (a, c)))
            .unzip();
        let slot = Tensor::from_vec(slot, n_rays * n_total, &device)?;
        let alpha = Tensor::cat(&alphas, 0)?
            .index_select(&slot, 0)?
            .reshape((n_rays, n_total))?;
        let colors = Tensor::cat(&rgbs, 0)?
            .index_select(&slot, 0)?
            .reshape((n_rays, n_total, 3))?;

        let weights = (&alpha * transmittance(&alpha)?)?;
        let color = weights.unsqueeze(2)?.broadcast_mul(&colors)?.sum(1)?;
        // 1 at the foreground samples and, for the eikonal mask, the shell samples too.
        let mask = |with_shell: bool| -> Result<Tensor> {
            let m01 = fg_row
                .iter()
                .zip(&shell_row)
                .map(|(&f, &s)| f64::from(u8::from(f != NONE || (with_shell && s != NONE))))
                .collect();
            host_tensor(m01, (n_rays, n_in), &device, dtype)
        };
        let in_sphere = mask(false)?;
        let w_fg = (weights.narrow(1, 0, n_in)? * in_sphere)?;
        let weight_sum = w_fg.sum_keepdim(1)?;
        let t_mid = host_tensor(t_mid, (n_rays, n_in), &device, dtype)?;
        let depth = (&w_fg * t_mid)?.sum_keepdim(1)?;

        // ∇ₓS of the foreground and shell samples (a zero row last, for every other sample),
        // and its norm.
        let zero_row = Tensor::zeros((1, 3), dtype, &device)?;
        let mut evaluated: Vec<&Tensor> = fg.iter().map(|(_, _, g)| g).collect();
        evaluated.extend(shell_gradient.iter());
        evaluated.push(&zero_row);
        let evaluated = Tensor::cat(&evaluated, 0)?;
        let grad_norm = (evaluated.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
        // Each inside sample's row of `evaluated`: its foreground row, its shell row (when
        // `with_shell`) or the zero row.
        let rows = |with_shell: bool| -> Result<Tensor> {
            let none = (n_fg + n_shell) as u32;
            let ix: Vec<u32> = fg_row
                .iter()
                .zip(&shell_row)
                .map(|(&f, &s)| match (f, s) {
                    (f, _) if f != NONE => f,
                    (_, s) if with_shell && s != NONE => n_fg as u32 + s,
                    _ => none,
                })
                .collect();
            Ok(Tensor::from_vec(ix, m, &device)?)
        };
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

        let eikonal_mask = mask(true)?;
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
            inv_s,
            samples,
            shaded: ShadedSamples {
                foreground: n_fg,
                shell: n_shell,
                background: n_bg,
            },
        })
    }
}

/// No row: a sample that is not among the evaluated ones.
const NONE: u32 = u32::MAX;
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
