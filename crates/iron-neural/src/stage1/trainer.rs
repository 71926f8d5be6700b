//! The stage-1 training loop, its run folder, validation renders and mesh extraction.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::camera::{Camera, Ray};
use iron_core::dataset::{IronDataset, View};
use iron_core::geometry::{Grid, TriMesh, largest_component, marching_cubes, write_ply};
use iron_core::image::{Image, PngDepth, decode_gamma, encode_gamma, write_png};
use iron_core::{DMat3, DVec3};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::config::Stage1Config;
use super::model::Stage1Model;
use crate::checkpoint::{Checkpoint, latest_checkpoint};
use crate::fields::{Field, SdfField};
use crate::logging::{MetricsLog, MetricsRecord};
use crate::optim::Adam;
use crate::pixel_sampler::{PixelSampler, PixelSamplerState, TargetEncoding};
use crate::renderers::neus::{NeusRenderer, ShadedSamples};

/// Checkpoint metadata key of the pixel sampler's state (JSON).
pub const META_SAMPLER: &str = "stage1.sampler";
/// Checkpoint metadata key of the accumulated training seconds.
pub const META_SECONDS: &str = "stage1.seconds";
/// Checkpoint metadata key of the resolved config (TOML text), for readers.
pub const META_CONFIG: &str = "stage1.config";

/// What one training iteration measured.
#[derive(Clone, Debug, PartialEq)]
pub struct StepStats {
    /// Completed iterations after this step (the step trained iteration `iteration - 1`).
    pub iteration: u64,
    /// Total loss: colour + eikonal_weight · eikonal.
    pub loss: f64,
    /// L1 colour term (mean over rays of the sum over channels, gamma space).
    pub color: f64,
    /// Eikonal term (unweighted).
    pub eikonal: f64,
    /// PSNR of the batch in dB (gamma space).
    pub psnr: f64,
    /// Learning rate of the step (base × schedule factor).
    pub lr: f64,
    /// The NeuS `inv_s` used by the step.
    pub inv_s: f64,
    /// Wall-clock seconds of the step.
    pub seconds: f64,
    /// Seconds of its phases: sample placement (up-sampling SDF queries, no gradient),
    /// shading and loss (forward), backward pass, optimizer update.
    pub phases: [f64; 4],
    /// How many samples of the batch each field shaded.
    pub shaded: ShadedSamples,
}

/// What [`Stage1Trainer::train`] reports to its caller as it goes (progress bars, messages).
pub trait Stage1Observer {
    /// Training starts (or resumes) at `start` completed iterations out of `total`.
    fn started(&mut self, _start: u64, _total: u64) {}
    /// An iteration finished.
    fn step(&mut self, _stats: &StepStats) {}
    /// Something worth telling the user (checkpoint written, validation, mesh).
    fn note(&mut self, _message: &str) {}
}

/// An observer that ignores everything.
pub struct Silent;
impl Stage1Observer for Silent {}

/// How [`prepare_run`] treats an existing run folder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunMode {
    /// A new run: the folder must not hold a run already.
    Fresh,
    /// Continue the run in the folder from its latest checkpoint.
    Resume,
    /// Start over: the folder's stage-1 outputs and metrics are deleted.
    Force,
}

/// How a call of [`Stage1Trainer::train`] ended.
#[derive(Clone, Debug)]
pub struct Stage1Outcome {
    /// Completed iterations.
    pub iterations: u64,
    /// Stopped by the stop flag (Ctrl-C) before the end; a checkpoint was written.
    pub interrupted: bool,
    /// The final mesh (`RUN/stage1/mesh.ply`), when training finished.
    pub mesh: Option<PathBuf>,
    /// Accumulated training seconds (across resumes).
    pub seconds: f64,
    /// The last step's statistics, if any step ran.
    pub last: Option<StepStats>,
}

/// One rendered view: gamma-space colour, world normals mapped to [0, 1], normalized depth.
#[derive(Clone, Debug)]
pub struct ViewRender {
    /// Rendered colour in gamma space (what the PNGs store), RGB.
    pub color: Image,
    /// Normals `(n + 1) / 2` (weighted, renormalized; 0 where the ray misses), RGB.
    pub normal: Image,
    /// Depth along the ray divided by the weight sum (0 where the ray misses), grey.
    pub depth: Image,
    /// Foreground opacity (weight sum), grey.
    pub opacity: Image,
}

/// The stage-1 trainer: model, renderer, optimizer, pixel sampler and the training views.
pub struct Stage1Trainer {
    config: Stage1Config,
    model: Stage1Model,
    renderer: NeusRenderer,
    adam: Adam,
    sampler: PixelSampler,
    views: Vec<View>,
    val_view: View,
    device: Device,
    iteration: u64,
    seconds: f64,
}

const DTYPE: DType = DType::F32;
/// Stream selector of the renderer's jitter generator.
const STREAM_JITTER: u64 = 0x6a69_7474_6572_3031;

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The renderer's jitter generator of iteration `iteration`: a function of `(seed, iteration)`
/// only, so a resumed run jitters exactly as the uninterrupted one.
pub fn jitter_rng(seed: u64, iteration: u64) -> Pcg64 {
    Pcg64::seed_from_u64(splitmix64(splitmix64(seed ^ STREAM_JITTER) ^ iteration))
}

impl Stage1Trainer {
    /// A trainer at iteration 0 for `dataset`'s training views (validation on the test split's
    /// view `output.val_view`, or the training split's when there is no test split).
    pub fn new(config: Stage1Config, dataset: IronDataset) -> Result<Self> {
        config.validate()?;
        let device = Device::Cpu;
        // Buffers pooled by the fused kernels for an earlier trainer are not needed any more.
        crate::fused::clear_pool();
        let model = Stage1Model::new(&config, DTYPE, &device).context("building the networks")?;
        let renderer = NeusRenderer::new(config.renderer.clone())?;
        let adam = Adam::single(model.named_pairs(), config.train.lr, config.train.adam)?;
        let views = dataset.train.views;
        ensure!(
            !views.is_empty(),
            "the dataset {} has no training views",
            dataset.root.display()
        );
        for v in &views {
            ensure!(
                v.image.channels == 3,
                "training image {} has {} channels, expected RGB",
                v.name,
                v.image.channels
            );
        }
        let sampler = PixelSampler::for_views(&views, config.train.rays_per_batch, config.seed)?;
        let val_split = match &dataset.test {
            Some(t) if !t.is_empty() => &t.views,
            _ => &views,
        };
        let k = config.output.val_view;
        let val_view = val_split
            .get(k)
            .ok_or_else(|| {
                anyhow!(
                    "output.val_view = {k}, but the validation split has {} views",
                    val_split.len()
                )
            })?
            .clone();
        Ok(Self {
            config,
            model,
            renderer,
            adam,
            sampler,
            views,
            val_view,
            device,
            iteration: 0,
            seconds: 0.0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Stage1Config {
        &self.config
    }

    /// The networks.
    pub fn model(&self) -> &Stage1Model {
        &self.model
    }

    /// Completed iterations.
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Accumulated training seconds (carried across resumes).
    pub fn seconds(&self) -> f64 {
        self.seconds
    }

    /// The validation view.
    pub fn val_view(&self) -> &View {
        &self.val_view
    }

    /// One training iteration: a batch of random pixels of one image, NeuS rendering with the
    /// jitter of `(seed, iteration)`, L1 colour + weighted eikonal loss, one Adam step with the
    /// scheduled learning rate. A non-finite loss is an error naming the iteration and the
    /// term; the parameters are then left as they were before the step.
    pub fn step(&mut self) -> Result<StepStats> {
        let start = Instant::now();
        let it = self.iteration;
        let batch = self
            .sampler
            .next_batch(&self.views, TargetEncoding::Gamma)?;
        let rays = batch.rays(&self.views[batch.image].camera);
        let mut rng = jitter_rng(self.config.seed, it);
        let t_sample = Instant::now();
        // The parameter values of the step, built once: differentiable for the shading (the SDF
        // is evaluated with gradient twice, at the shaded samples and in the eikonal shell), and
        // the SDF's detached snapshot for the up-sampling rounds.
        let params = self.model.params()?;
        let frozen = self.model.sdf.detached(&params.sdf)?;
        let samples = self
            .renderer
            .sample(&self.model.sdf.bind(&frozen), &rays, Some(&mut rng))
            .with_context(|| format!("placing the samples of iteration {it}"))?;
        let t_render = Instant::now();
        let out = self
            .renderer
            .render_samples(&self.model.fields(&params), samples, it)
            .with_context(|| format!("rendering the batch of iteration {it}"))?;
        let target = batch.target_tensor(&self.device, DTYPE)?;
        let diff = (&out.color - &target)?;
        let color = diff.abs()?.sum_keepdim(1)?.mean_all()?;
        let total = (&color + out.eikonal.affine(self.config.train.eikonal_weight, 0.0)?)?;
        let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar()?) };
        let (color_v, eik_v, total_v) = (scalar(&color)?, scalar(&out.eikonal)?, scalar(&total)?);
        if !total_v.is_finite() {
            let term = if !color_v.is_finite() {
                "the colour (L1) term"
            } else {
                "the eikonal term"
            };
            bail!(
                "the loss became {total_v} at iteration {it} ({term}: colour {color_v}, eikonal {eik_v}); \
                 training stopped, the parameters were not updated. Lower train.lr or resume from \
                 the last checkpoint"
            );
        }
        let mse = scalar(&diff.sqr()?.mean_all()?)?;
        let inv_s = out
            .inv_s
            .flatten_all()?
            .to_dtype(DType::F64)?
            .to_vec1::<f64>()?[0];
        let t_backward = Instant::now();
        let grads = total.backward()?;
        let t_optim = Instant::now();
        let factor = self.config.train.schedule.factor(it);
        self.adam.step(&grads, factor)?;
        drop(grads);
        let t_end = Instant::now();
        let phases = [
            (t_render - t_sample).as_secs_f64(),
            (t_backward - t_render).as_secs_f64(),
            (t_optim - t_backward).as_secs_f64(),
            (t_end - t_optim).as_secs_f64(),
        ];
        self.iteration += 1;
        let seconds = start.elapsed().as_secs_f64();
        self.seconds += seconds;
        Ok(StepStats {
            iteration: self.iteration,
            loss: total_v,
            color: color_v,
            eikonal: eik_v,
            psnr: -10.0 * mse.max(1e-20).log10(),
            lr: self.config.train.lr * factor,
            inv_s,
            seconds,
            phases,
            shaded: out.shaded,
        })
    }

    /// The trainer's whole state: weights, Adam moments, sampler state, seconds and config.
    /// Fails when a parameter is not finite (a checkpoint is never written from a diverged
    /// model).
    pub fn checkpoint(&self) -> Result<Checkpoint> {
        for (name, var) in self.model.named_pairs() {
            let s = var
                .as_tensor()
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
            ensure!(
                s.is_finite(),
                "parameter `{name}` is not finite at iteration {}; not writing a checkpoint",
                self.iteration
            );
        }
        let mut ck = Checkpoint::from_model(self.iteration, &self.model.named_pairs())?
            .with_optimizer(&self.adam)?;
        ck.set_meta_json(META_SAMPLER, &self.sampler.state())?;
        ck.set_meta(META_SECONDS, format!("{:?}", self.seconds))?;
        ck.set_meta(META_CONFIG, self.config.to_toml()?)?;
        Ok(ck)
    }

    /// Continues from a checkpoint written by [`Stage1Trainer::checkpoint`]: weights, optimizer,
    /// sampler, iteration and seconds. Fails (changing nothing of the model) when the checkpoint
    /// does not fit this configuration.
    pub fn restore(&mut self, ck: &Checkpoint) -> Result<()> {
        let state: PixelSamplerState = ck.meta_json(META_SAMPLER)?;
        self.sampler
            .restore(&state)
            .context("the checkpoint's pixel sampler does not fit this dataset and config")?;
        ck.restore_model(&self.model.named_pairs()).context(
            "the checkpoint's networks do not fit this config (were network sizes changed?)",
        )?;
        ck.restore_optimizer(&mut self.adam)?;
        self.iteration = ck.iteration;
        self.seconds = ck
            .meta(META_SECONDS)
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0);
        Ok(())
    }

    /// Renders `camera`'s every pixel with the current networks (deterministic samples), in
    /// chunks of `output.chunk_rays` rays.
    pub fn render_view(&self, camera: &Camera) -> Result<ViewRender> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let rays: Vec<Ray> = (0..h)
            .flat_map(|j| (0..w).map(move |i| (i, j)))
            .map(|(i, j)| camera.pixel_ray(i as u32, j as u32))
            .collect();
        let mut color = Vec::with_capacity(3 * w * h);
        let mut normal = Vec::with_capacity(3 * w * h);
        let mut depth = Vec::with_capacity(w * h);
        let mut opacity = Vec::with_capacity(w * h);
        let params = self.model.params()?;
        let frozen = self.model.sdf.detached(&params.sdf)?;
        let (sdf, fields) = (self.model.sdf.bind(&frozen), self.model.fields(&params));
        for chunk in rays.chunks(self.config.output.chunk_rays) {
            let out = self
                .renderer
                .render(&sdf, &fields, chunk, self.iteration, None)?;
            let host = |t: &Tensor| -> Result<Vec<f32>> {
                Ok(t.detach().flatten_all()?.to_dtype(DType::F32)?.to_vec1()?)
            };
            let (c, n, d, s) = (
                host(&out.color)?,
                host(&out.normal)?,
                host(&out.depth)?,
                host(&out.weight_sum)?,
            );
            color.extend(c.iter().map(|v| v.clamp(0.0, 1.0)));
            for r in 0..chunk.len() {
                let v = DVec3::new(n[3 * r] as f64, n[3 * r + 1] as f64, n[3 * r + 2] as f64);
                let hit = s[r] > 1e-3;
                let u = if hit {
                    v.normalize_or_zero()
                } else {
                    DVec3::ZERO
                };
                let u = if hit { (u + 1.0) * 0.5 } else { DVec3::ZERO };
                normal.extend([u.x as f32, u.y as f32, u.z as f32]);
                depth.push(if hit { d[r] / s[r] } else { 0.0 });
                opacity.push(s[r].clamp(0.0, 1.0));
            }
        }
        Ok(ViewRender {
            color: Image::from_data(w, h, 3, color)?,
            normal: Image::from_data(w, h, 3, normal)?,
            depth: Image::from_data(w, h, 1, depth)?,
            opacity: Image::from_data(w, h, 1, opacity)?,
        })
    }

    /// Renders the validation view at 1/`output.val_downscale` resolution, writes
    /// `<dir>/<iter>_{color,normal,depth}.png` and returns the PSNR (gamma space) against the
    /// box-downscaled ground truth.
    pub fn validate_images(&self, dir: &Path) -> Result<f64> {
        let ds = self.config.output.val_downscale;
        let cam = downscaled_camera(&self.val_view.camera, ds);
        let r = self.render_view(&cam)?;
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let it = self.iteration;
        // write_png gamma-encodes linear values: pass decoded values so the files store what
        // the images hold (gamma-space colour, normal and depth maps as they are).
        write_png(
            dir.join(format!("{it:06}_color.png")),
            &r.color.map(decode_gamma),
            PngDepth::Eight,
        )?;
        write_png(
            dir.join(format!("{it:06}_normal.png")),
            &r.normal.map(decode_gamma),
            PngDepth::Eight,
        )?;
        let (lo, hi) = r
            .depth
            .data
            .iter()
            .filter(|&&d| d > 0.0)
            .fold((f32::MAX, f32::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
        let span = if hi > lo { hi - lo } else { 1.0 };
        let depth_vis = r.depth.map(|d| {
            if d > 0.0 {
                decode_gamma(1.0 - 0.8 * (d - lo) / span)
            } else {
                0.0
            }
        });
        write_png(
            dir.join(format!("{it:06}_depth.png")),
            &depth_vis,
            PngDepth::Eight,
        )?;
        let gt = box_downscale(&self.val_view.image, ds as usize).map(encode_gamma);
        let mse = r
            .color
            .data
            .iter()
            .zip(&gt.data)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / r.color.data.len().max(1) as f64;
        Ok(-10.0 * mse.max(1e-20).log10())
    }

    /// The SDF sampled on `resolution` points per axis over [-1, 1]³ (forward passes in chunks
    /// of `output.chunk_points`, no gradient kept).
    pub fn sdf_grid(&self, resolution: usize) -> Result<Grid> {
        let n = resolution.max(2);
        let spacing = 2.0 / (n - 1) as f64;
        let total = n * n * n;
        let chunk = self.config.output.chunk_points;
        let mut values = Vec::with_capacity(total);
        let mut pts = Vec::with_capacity(chunk.min(total));
        let frozen = self.model.sdf.params_detached()?;
        let mut start = 0;
        while start < total {
            let end = (start + chunk).min(total);
            pts.clear();
            for idx in start..end {
                let (i, j, k) = (idx % n, (idx / n) % n, idx / (n * n));
                pts.push([
                    (-1.0 + spacing * i as f64) as f32,
                    (-1.0 + spacing * j as f64) as f32,
                    (-1.0 + spacing * k as f64) as f32,
                ]);
            }
            values.extend(
                self.model
                    .sdf
                    .sdf_values(&frozen, &pts, chunk)?
                    .into_iter()
                    .map(f64::from),
            );
            start = end;
        }
        Grid::new(DVec3::splat(-1.0), DVec3::splat(spacing), [n; 3], values)
    }

    /// Marching cubes of the SDF at level 0 on a `resolution`³ grid over [-1, 1]³, largest
    /// connected component. Fails when the SDF has no zero crossing there.
    pub fn extract_mesh(&self, resolution: usize) -> Result<TriMesh> {
        let grid = self.sdf_grid(resolution)?;
        let mesh = largest_component(&marching_cubes(&grid, 0.0));
        ensure!(
            mesh.num_triangles() > 0,
            "the SDF has no zero crossing in [-1, 1]³ at iteration {} (resolution {resolution}): no surface to extract",
            self.iteration
        );
        Ok(mesh)
    }

    /// Writes a checkpoint into `RUN/stage1/`, keeping `output.checkpoints_kept` of them.
    pub fn save_checkpoint(&self, run_dir: &Path) -> Result<PathBuf> {
        self.checkpoint()?.save_in_dir(
            stage_dir(run_dir),
            Some(self.config.output.checkpoints_kept),
        )
    }

    /// Trains until `train.iterations` (from the latest checkpoint of `run_dir` with
    /// `resume`), writing metrics, checkpoints, validation renders and meshes into `run_dir`
    /// (which [`prepare_run`] set up). Checks `stop` before every iteration: when set, writes a
    /// checkpoint and returns with `interrupted`. At the end writes `RUN/stage1/mesh.ply` and
    /// copies it to `RUN/mesh.ply`.
    pub fn train(
        &mut self,
        run_dir: &Path,
        resume: bool,
        stop: &AtomicBool,
        observer: &mut dyn Stage1Observer,
    ) -> Result<Stage1Outcome> {
        let stage = stage_dir(run_dir);
        fs::create_dir_all(&stage).with_context(|| format!("creating {}", stage.display()))?;
        let metrics_path = run_dir.join("metrics.jsonl");
        let mut metrics = if resume {
            let (it, path) = latest_checkpoint(&stage)?.ok_or_else(|| {
                anyhow!(
                    "nothing to resume: no checkpoint in {} (start over with --force)",
                    stage.display()
                )
            })?;
            let ck = Checkpoint::load(&path, &self.device)?;
            self.restore(&ck)
                .with_context(|| format!("resuming from {}", path.display()))?;
            observer.note(&format!(
                "resuming from {} (iteration {it})",
                path.display()
            ));
            MetricsLog::resume(&metrics_path, 1, self.iteration)?
        } else {
            MetricsLog::create(&metrics_path)?
        };
        let total = self.config.train.iterations;
        let o = self.config.output.clone();
        let mut last_saved = if resume { Some(self.iteration) } else { None };
        let mut last_stats = None;
        let due = |it: u64, every: u64| every > 0 && it.is_multiple_of(every);
        observer.started(self.iteration, total);
        while self.iteration < total {
            if stop.load(Ordering::SeqCst) {
                let path = if last_saved == Some(self.iteration) {
                    latest_checkpoint(&stage)?.map(|(_, p)| p)
                } else {
                    Some(self.save_checkpoint(run_dir)?)
                };
                if let Some(p) = path {
                    observer.note(&format!(
                        "interrupted at iteration {}: checkpoint {} (continue with --resume)",
                        self.iteration,
                        p.display()
                    ));
                }
                return Ok(Stage1Outcome {
                    iterations: self.iteration,
                    interrupted: true,
                    mesh: None,
                    seconds: self.seconds,
                    last: last_stats,
                });
            }
            let stats = match self.step() {
                Ok(s) => s,
                Err(e) => {
                    let last = latest_checkpoint(&stage)?;
                    let keep = match last {
                        Some((it, p)) => {
                            format!(
                                "the last good checkpoint is {} (iteration {it})",
                                p.display()
                            )
                        }
                        None => "no checkpoint was written yet".to_string(),
                    };
                    return Err(e.context(format!("stage 1 stopped; {keep}")));
                }
            };
            observer.step(&stats);
            let it = self.iteration;
            let mut val_psnr = None;
            if due(it, o.validate_every) && it < total {
                let val = stage.join("val");
                val_psnr = Some(self.validate_images(&val)?);
                match self.extract_mesh(o.val_mesh_resolution) {
                    Ok(mesh) => write_ply(&val.join(format!("{it:06}_mesh.ply")), &mesh)?,
                    Err(e) => observer.note(&format!("validation mesh skipped: {e}")),
                }
                observer.note(&format!(
                    "validation at iteration {it}: PSNR {:.2} dB, images in {}",
                    val_psnr.unwrap_or(f64::NAN),
                    val.display()
                ));
            }
            if due(it, o.log_every) || it == total || val_psnr.is_some() {
                let mut rec = MetricsRecord::new(1, it, stats.lr, self.seconds)
                    .with_loss("total", stats.loss)
                    .with_loss("color", stats.color)
                    .with_loss("eikonal", stats.eikonal)
                    .with_psnr(stats.psnr);
                rec.extra.insert("inv_s".into(), stats.inv_s.into());
                rec.extra
                    .insert("seconds_per_iter".into(), stats.seconds.into());
                if let Some(p) = val_psnr {
                    rec.extra.insert("val_psnr".into(), p.into());
                }
                metrics.log(&rec)?;
            }
            if due(it, o.checkpoint_every) || it == total {
                self.save_checkpoint(run_dir)?;
                last_saved = Some(it);
            }
            last_stats = Some(stats);
        }
        if last_saved != Some(self.iteration) {
            self.save_checkpoint(run_dir)?;
        }
        observer.note(&format!(
            "extracting the mesh (marching cubes at {}³)",
            o.mesh_resolution
        ));
        let mesh = self.extract_mesh(o.mesh_resolution)?;
        let mesh_path = stage.join("mesh.ply");
        write_ply(&mesh_path, &mesh)?;
        let top = run_dir.join("mesh.ply");
        fs::copy(&mesh_path, &top)
            .with_context(|| format!("copying {} to {}", mesh_path.display(), top.display()))?;
        observer.note(&format!(
            "mesh: {} ({} vertices, {} triangles), copied to {}",
            mesh_path.display(),
            mesh.num_vertices(),
            mesh.num_triangles(),
            top.display()
        ));
        Ok(Stage1Outcome {
            iterations: self.iteration,
            interrupted: false,
            mesh: Some(mesh_path),
            seconds: self.seconds,
            last: last_stats,
        })
    }
}

/// `RUN/stage1`.
pub fn stage_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("stage1")
}

/// `camera` with its image 1/`factor` as wide and high (pixel centres map to the same rays
/// as the centres of the corresponding `factor` x `factor` blocks).
pub fn downscaled_camera(camera: &Camera, factor: u32) -> Camera {
    let f = f64::from(factor.max(1));
    let mut c = camera.clone();
    c.width = (camera.width / factor.max(1)).max(1);
    c.height = (camera.height / factor.max(1)).max(1);
    c.k = DMat3::from_diagonal(DVec3::new(1.0 / f, 1.0 / f, 1.0)) * camera.k;
    c
}

/// Box-filter downscale by an integer factor (partial blocks at the edges are dropped).
pub(crate) fn box_downscale(img: &Image, factor: usize) -> Image {
    let f = factor.max(1);
    let (w, h) = ((img.width / f).max(1), (img.height / f).max(1));
    let ch = img.channels;
    let mut out = Image::new(w, h, ch);
    for y in 0..h {
        for x in 0..w {
            let mut acc = vec![0.0f32; ch];
            let mut n = 0.0f32;
            for yy in y * f..((y + 1) * f).min(img.height) {
                for xx in x * f..((x + 1) * f).min(img.width) {
                    for (a, v) in acc.iter_mut().zip(img.pixel(xx, yy)) {
                        *a += v;
                    }
                    n += 1.0;
                }
            }
            for (o, a) in out.pixel_mut(x, y).iter_mut().zip(&acc) {
                *o = a / n.max(1.0);
            }
        }
    }
    out
}

/// Sets up `run_dir` for a stage-1 run with `config` and writes `RUN/config.toml`:
/// - [`RunMode::Fresh`]: fails when the folder already holds a run (its `config.toml`),
///   saying whether the config differs and how to continue (`--resume`) or start over
///   (`--force`), or when it is a non-empty folder that is not a run;
/// - [`RunMode::Resume`]: the folder must hold a run; its config is replaced by `config`
///   (the caller resolved it from the run's own `config.toml` plus overrides);
/// - [`RunMode::Force`]: deletes `RUN/stage1/` and `RUN/metrics.jsonl`, then starts fresh.
pub fn prepare_run(run_dir: &Path, config: &Stage1Config, mode: RunMode) -> Result<()> {
    let config_path = run_dir.join("config.toml");
    let text = config.to_toml()?;
    let exists = config_path.is_file();
    match mode {
        RunMode::Fresh if exists => {
            let old = fs::read_to_string(&config_path)
                .with_context(|| format!("reading {}", config_path.display()))?;
            let diff = config_diff(&old, &text);
            if diff.is_empty() {
                bail!(
                    "{} already holds a run with this config: pass --resume to continue it, or --force to start over",
                    run_dir.display()
                );
            }
            bail!(
                "{} already holds a run with a different config ({}): pass --resume to continue it \
                 (with --set for the changes), --force to start over, or choose another --out",
                run_dir.display(),
                diff.join("; ")
            );
        }
        RunMode::Fresh if run_dir.is_dir() && fs::read_dir(run_dir)?.next().is_some() => {
            bail!(
                "{} is not empty and is not an iron run (no config.toml): choose another --out, or pass --force to write into it",
                run_dir.display()
            );
        }
        RunMode::Resume if !exists => bail!(
            "nothing to resume: {} does not exist (start a new run without --resume)",
            config_path.display()
        ),
        RunMode::Force => {
            let stage = stage_dir(run_dir);
            if stage.is_dir() {
                fs::remove_dir_all(&stage)
                    .with_context(|| format!("removing {}", stage.display()))?;
            }
            let metrics = run_dir.join("metrics.jsonl");
            if metrics.is_file() {
                fs::remove_file(&metrics)
                    .with_context(|| format!("removing {}", metrics.display()))?;
            }
        }
        _ => {}
    }
    fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    crate::checkpoint::write_atomic(&config_path, text.as_bytes())
}

/// The leaf keys whose values differ between two config texts, as `key: old → new` (at most 6).
fn config_diff(old: &str, new: &str) -> Vec<String> {
    fn flatten(prefix: &str, v: &toml::Value, out: &mut BTreeMap<String, String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let p = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    flatten(&p, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let parse = |s: &str| -> BTreeMap<String, String> {
        let mut out = BTreeMap::new();
        if let Ok(t) = s.parse::<toml::Table>() {
            flatten("", &toml::Value::Table(t), &mut out);
        }
        out
    };
    let (a, b) = (parse(old), parse(new));
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    let none = "(none)".to_string();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .take(6)
        .map(|k| {
            format!(
                "{k}: {} → {}",
                a.get(k).unwrap_or(&none),
                b.get(k).unwrap_or(&none)
            )
        })
        .collect()
}
