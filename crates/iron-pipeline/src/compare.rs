//! The metrics of a render against the ground truth of a dataset split ([`Truth`],
//! [`compare_view`], [`summarize`] into a [`Summary`]), shared by [`crate::render`] (its
//! summary lines) and [`crate::eval`] (per-view table and `metrics.json`).
//!
//! Conventions (those of `iron synth` and `iron_core::render::Aovs`, and of the stage-2 render):
//! - `image/<name>`: gamma-2.2 encoded photo, read back as linear; PSNR and SSIM compare the
//!   gamma-encoded, clamped values (what one looks at), peak 1;
//! - `aov/<stem>_mask.exr`: 1 where the pixel-centre ray hits the object (the stage-2 mask is
//!   also a pixel-centre hit); without it `mask/<name>` (plain PNG) is the mask;
//! - `aov/<stem>_normal.exr`: unit world-space shading normal facing the camera; the stage-2
//!   normal is the unit SDF gradient (outwards, so facing the camera at a first hit) and is
//!   compared as it is: a normal pointing away is a real error;
//! - `aov/<stem>_{diffuse_albedo,specular_albedo}.exr`: linear RGB; `_roughness.exr`: GGX
//!   alpha, the same parameter as the network's roughness.
//!
//! Material and normal errors are taken over the pixels both masks cover.

use std::path::Path;

use anyhow::{Context, Result, ensure};
use iron_core::dataset::{NoFlash, find_noflash_photo, subtract_noflash};
use iron_core::image::{ChannelMode, Image, read_exr, read_image, read_mask};
use iron_core::metrics::{psnr, ssim};
use iron_neural::stage2::Stage2Render;

/// The ground truth of one view found in a split folder; each part is optional.
pub struct Truth {
    /// The photo, linear RGB (`image/<name>`).
    pub image: Option<Image>,
    /// The object mask, 1 channel (`aov/<stem>_mask.exr`, else `mask/<name>`).
    pub mask: Option<Image>,
    /// Unit world normals facing the camera (`aov/<stem>_normal.exr`).
    pub normal: Option<Image>,
    /// (diffuse albedo, specular albedo, roughness) when all three AOVs exist.
    pub materials: Option<(Image, Image, Image)>,
}

impl Truth {
    /// Reads what exists of the ground truth of view `name` (file stem `stem`) in `split_dir`;
    /// files that exist but cannot be read are errors. With [`NoFlash::Subtract`], a split with
    /// no-flash photos (`image_noflash/`) has the view's one subtracted from its photo, as
    /// training does; the view must then have one.
    pub fn load(split_dir: &Path, name: &str, stem: &str, noflash: NoFlash) -> Result<Self> {
        let image_path = split_dir.join("image").join(name);
        let image = if image_path.is_file() {
            let photo = read_image(&image_path, ChannelMode::Rgb)?;
            let dark = match noflash {
                NoFlash::Ignore => None,
                NoFlash::Subtract => find_noflash_photo(split_dir, stem)?,
            };
            Some(match dark {
                Some(dark) => subtract_noflash(&photo, &read_image(&dark, ChannelMode::Rgb)?)
                    .with_context(|| {
                        format!(
                            "subtracting the no-flash photo of `{name}` in {}",
                            split_dir.display()
                        )
                    })?,
                None => photo,
            })
        } else {
            None
        };
        let aov = |kind: &str| -> Result<Option<Image>> {
            let p = split_dir.join("aov").join(format!("{stem}_{kind}.exr"));
            if p.is_file() {
                Ok(Some(read_exr(&p, ChannelMode::AsStored)?))
            } else {
                Ok(None)
            }
        };
        let mask = if let Some(m) = aov("mask")? {
            Some(m)
        } else {
            let p = split_dir
                .join("mask")
                .join(Path::new(name).with_extension("png"));
            if p.is_file() {
                Some(read_mask(&p)?)
            } else {
                None
            }
        };
        let normal = aov("normal")?;
        let materials = match (
            aov("diffuse_albedo")?,
            aov("specular_albedo")?,
            aov("roughness")?,
        ) {
            (Some(kd), Some(ks), Some(r)) => Some((kd, ks, r)),
            _ => None,
        };
        Ok(Self {
            image,
            mask,
            normal,
            materials,
        })
    }
}

/// Sums over the surface pixels of one view (both masks) of the diffuse-albedo comparison, so
/// that a global scale can be fitted over all views afterwards: with rendered a and true g,
/// `Σ (s a − g)² = s² Σa² − 2 s Σag + Σg²`.
#[derive(Clone, Copy, Debug, Default)]
pub struct AlbedoSums {
    /// Σ a², every channel.
    pub aa: f64,
    /// Σ a g.
    pub ag: f64,
    /// Σ g².
    pub gg: f64,
    /// Number of values (3 per pixel).
    pub n: f64,
}

impl AlbedoSums {
    fn add(&mut self, o: &Self) {
        self.aa += o.aa;
        self.ag += o.ag;
        self.gg += o.gg;
        self.n += o.n;
    }

    /// The least-squares scale `s = Σag / Σa²` (1 when the render is black).
    pub fn scale(&self) -> f64 {
        if self.aa > 0.0 {
            self.ag / self.aa
        } else {
            1.0
        }
    }

    /// PSNR (peak 1) of `s a` against g.
    pub fn psnr(&self, s: f64) -> f64 {
        let mse = (s * s * self.aa - 2.0 * s * self.ag + self.gg).max(0.0) / self.n.max(1.0);
        -10.0 * mse.max(1e-20).log10()
    }
}

/// Image, geometry and material scores against the ground truth; `None` where the ground truth
/// lacks what a score needs. For one view they are that view's; in a [`Summary`] the image
/// scores (PSNR, SSIM) are means of the views' and the others are taken over all views' pixels.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Scores {
    /// PSNR (dB) of the gamma-encoded image, every pixel.
    pub psnr: Option<f64>,
    /// PSNR (dB) of the gamma-encoded image, inside the true mask.
    pub psnr_masked: Option<f64>,
    /// SSIM of the gamma-encoded image, every pixel (11x11 Gaussian window).
    pub ssim: Option<f64>,
    /// Silhouette IoU of the rendered and true masks.
    pub mask_iou: Option<f64>,
    /// Pixels both masks cover (those the errors below are taken over).
    pub surface_pixels: usize,
    /// Mean angle (degrees) between rendered and true normals.
    pub normal_error_deg: Option<f64>,
    /// Diffuse-albedo PSNR (dB), as rendered.
    pub diffuse_albedo_psnr: Option<f64>,
    /// Diffuse-albedo PSNR (dB) after the one global scale of the whole split (the
    /// light-albedo ambiguity).
    pub diffuse_albedo_psnr_scaled: Option<f64>,
    /// Mean |κ − κ_true| of the specular albedo, every channel.
    pub specular_albedo_mae: Option<f64>,
    /// Mean |s κ − κ_true| with the global diffuse-albedo scale s (the light scales both).
    pub specular_albedo_mae_scaled: Option<f64>,
    /// Median |α − α_true| of the roughness.
    pub roughness_median_abs_error: Option<f64>,
    /// Mean |α − α_true| of the roughness.
    pub roughness_mean_abs_error: Option<f64>,
}

impl Scores {
    /// The scores in the column order of `iron eval`'s table ([`Scores::COLUMNS`]).
    pub fn columns(&self) -> [Option<f64>; 11] {
        [
            self.psnr,
            self.psnr_masked,
            self.ssim,
            self.mask_iou,
            self.normal_error_deg,
            self.diffuse_albedo_psnr,
            self.diffuse_albedo_psnr_scaled,
            self.specular_albedo_mae,
            self.specular_albedo_mae_scaled,
            self.roughness_median_abs_error,
            self.roughness_mean_abs_error,
        ]
    }

    /// Short headings of [`Scores::columns`].
    pub const COLUMNS: [&str; 11] = [
        "PSNR", "PSNR_m", "SSIM", "IoU", "normal°", "kd", "kd_s", "ks_err", "ks_s", "α_med",
        "α_mean",
    ];
}

/// The scores of one view, with the sums a [`Summary`] needs.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ViewMetrics {
    /// Camera name in the split.
    pub name: String,
    #[serde(flatten)]
    pub scores: Scores,
    #[serde(skip)]
    mask_counts: Option<(f64, f64)>,
    #[serde(skip)]
    normal_sum: f64,
    #[serde(skip)]
    albedo: Option<AlbedoSums>,
    #[serde(skip)]
    specular_pairs: Vec<(f32, f32)>,
    #[serde(skip)]
    roughness_errors: Vec<f64>,
}

/// The scores of a whole split.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Summary {
    /// Views compared.
    pub views: usize,
    #[serde(flatten)]
    pub scores: Scores,
    /// The global diffuse-albedo scale, `s = Σ a g / Σ a²`.
    pub diffuse_albedo_scale: Option<f64>,
}

/// Mean |s κ − κ_true| over (rendered, true) pairs.
fn specular_mae(pairs: &[(f32, f32)], s: f64) -> f64 {
    pairs
        .iter()
        .map(|&(a, g)| (s * f64::from(a) - f64::from(g)).abs())
        .sum::<f64>()
        / pairs.len().max(1) as f64
}

fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

fn mean(v: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (s, n) = v
        .into_iter()
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Compares one render with its ground truth. `compare_image` is false when the render's light
/// is not the dataset's flash (relighting), so the photo says nothing about it.
pub fn compare_view(
    name: &str,
    r: &Stage2Render,
    truth: &Truth,
    compare_image: bool,
) -> Result<ViewMetrics> {
    let (w, h) = (r.mask.width, r.mask.height);
    let mut m = ViewMetrics {
        name: name.to_owned(),
        ..ViewMetrics::default()
    };
    let sized = |img: &Image, what: &str| -> Result<()> {
        ensure!(
            (img.width, img.height) == (w, h),
            "view `{name}`: the true {what} is {}x{}, the render {w}x{h}",
            img.width,
            img.height
        );
        Ok(())
    };
    if compare_image && let Some(gt) = &truth.image {
        sized(gt, "image")?;
        let (p, g) = (r.color.to_gamma(), gt.to_gamma());
        m.scores.psnr = Some(psnr(&p, &g, None)?);
        m.scores.ssim = Some(ssim(&p, &g, None).with_context(|| format!("SSIM of view `{name}`"))?);
        if let Some(mask) = &truth.mask {
            sized(mask, "mask")?;
            // A view whose mask is empty has no masked PSNR.
            m.scores.psnr_masked = psnr(&p, &g, Some(mask)).ok();
        }
    }
    let Some(mask) = &truth.mask else {
        return Ok(m);
    };
    sized(mask, "mask")?;
    let inside = |x: usize, y: usize| mask.get(x, y, 0) > 0.5 && r.mask.get(x, y, 0) > 0.5;
    let (mut inter, mut union) = (0.0, 0.0);
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (mask.get(x, y, 0) > 0.5, r.mask.get(x, y, 0) > 0.5);
            inter += f64::from(u8::from(a && b));
            union += f64::from(u8::from(a || b));
        }
    }
    m.mask_counts = Some((inter, union));
    m.scores.mask_iou = (union > 0.0).then(|| inter / union);
    m.scores.surface_pixels = inter as usize;
    let pixels = || (0..h).flat_map(move |y| (0..w).map(move |x| (x, y)));
    if let Some(n) = &truth.normal {
        sized(n, "normal")?;
        ensure!(n.channels == 3, "view `{name}`: the true normal is not RGB");
        for (x, y) in pixels().filter(|&(x, y)| inside(x, y)) {
            let v = |img: &Image| {
                let p = img.pixel(x, y);
                iron_core::DVec3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
                    .normalize_or_zero()
            };
            let cos = v(&r.normal).dot(v(n)).clamp(-1.0, 1.0);
            m.normal_sum += cos.acos().to_degrees();
        }
        m.scores.normal_error_deg = (inter > 0.0).then(|| m.normal_sum / inter);
    }
    if let Some((kd, ks, rough)) = &truth.materials {
        for (img, what, c) in [
            (kd, "diffuse albedo", 3),
            (ks, "specular albedo", 3),
            (rough, "roughness", 1),
        ] {
            sized(img, what)?;
            ensure!(
                img.channels == c,
                "view `{name}`: the true {what} has {} channels, not {c}",
                img.channels
            );
        }
        let mut sums = AlbedoSums::default();
        for (x, y) in pixels().filter(|&(x, y)| inside(x, y)) {
            for c in 0..3 {
                let (a, g) = (f64::from(r.albedo.get(x, y, c)), f64::from(kd.get(x, y, c)));
                sums.aa += a * a;
                sums.ag += a * g;
                sums.gg += g * g;
                sums.n += 1.0;
                m.specular_pairs
                    .push((r.specular_albedo.get(x, y, c), ks.get(x, y, c)));
            }
            m.roughness_errors
                .push((f64::from(r.roughness.get(x, y, 0)) - f64::from(rough.get(x, y, 0))).abs());
        }
        if inter > 0.0 {
            m.scores.diffuse_albedo_psnr = Some(sums.psnr(1.0));
            m.scores.specular_albedo_mae = Some(specular_mae(&m.specular_pairs, 1.0));
            m.scores.roughness_mean_abs_error = mean(m.roughness_errors.iter().copied());
            m.scores.roughness_median_abs_error = median(&mut m.roughness_errors.clone());
            m.albedo = Some(sums);
        }
    }
    Ok(m)
}

/// Fills each view's scaled diffuse-albedo PSNR with the one scale fitted over all views, and
/// returns the summary.
pub fn summarize(views: &mut [ViewMetrics]) -> Summary {
    let opt_mean = |f: &dyn Fn(&ViewMetrics) -> Option<f64>| mean(views.iter().filter_map(f));
    let mut s = Summary {
        views: views.len(),
        scores: Scores {
            psnr: opt_mean(&|v| v.scores.psnr),
            psnr_masked: opt_mean(&|v| v.scores.psnr_masked),
            ssim: opt_mean(&|v| v.scores.ssim),
            surface_pixels: views.iter().map(|v| v.scores.surface_pixels).sum(),
            ..Scores::default()
        },
        ..Summary::default()
    };
    let (inter, union) = views
        .iter()
        .filter_map(|v| v.mask_counts)
        .fold((0.0, 0.0), |(i, u), (a, b)| (i + a, u + b));
    s.scores.mask_iou = (union > 0.0).then(|| inter / union);
    let with_normals: Vec<_> = views
        .iter()
        .filter(|v| v.scores.normal_error_deg.is_some())
        .collect();
    let n_px: usize = with_normals.iter().map(|v| v.scores.surface_pixels).sum();
    if n_px > 0 {
        s.scores.normal_error_deg =
            Some(with_normals.iter().map(|v| v.normal_sum).sum::<f64>() / n_px as f64);
    }
    let mut total = AlbedoSums::default();
    let mut spec = Vec::new();
    let mut rough = Vec::new();
    for v in views.iter() {
        if let Some(a) = &v.albedo {
            total.add(a);
            spec.extend_from_slice(&v.specular_pairs);
            rough.extend_from_slice(&v.roughness_errors);
        }
    }
    if total.n > 0.0 {
        let scale = total.scale();
        for v in views.iter_mut() {
            if let Some(a) = &v.albedo {
                v.scores.diffuse_albedo_psnr_scaled = Some(a.psnr(scale));
                v.scores.specular_albedo_mae_scaled = Some(specular_mae(&v.specular_pairs, scale));
            }
        }
        s.diffuse_albedo_scale = Some(scale);
        s.scores.diffuse_albedo_psnr = Some(total.psnr(1.0));
        s.scores.diffuse_albedo_psnr_scaled = Some(total.psnr(scale));
        s.scores.specular_albedo_mae = Some(specular_mae(&spec, 1.0));
        s.scores.specular_albedo_mae_scaled = Some(specular_mae(&spec, scale));
        s.scores.roughness_mean_abs_error = mean(rough.iter().copied());
        s.scores.roughness_median_abs_error = median(&mut rough);
    }
    s
}

impl Summary {
    /// The few lines `iron render` prints after rendering a split with ground truth (none
    /// when nothing was compared).
    pub fn short_lines(&self) -> Vec<String> {
        let mut lines = Vec::new();
        if let Some(p) = self.scores.psnr {
            lines.push(format!(
                "PSNR against the images (gamma space, whole image): mean {p:.2} dB over {} \
                 views{}; SSIM {:.4}",
                self.views,
                self.scores
                    .psnr_masked
                    .map(|m| format!(" ({m:.2} dB inside the true mask)"))
                    .unwrap_or_default(),
                self.scores.ssim.unwrap_or(f64::NAN),
            ));
        }
        if let (Some(scaled), Some(scale), Some(med)) = (
            self.scores.diffuse_albedo_psnr_scaled,
            self.diffuse_albedo_scale,
            self.scores.roughness_median_abs_error,
        ) {
            lines.push(format!(
                "against the true materials ({} surface pixels): diffuse albedo PSNR \
                 {scaled:.2} dB after one global scale ({scale:.3}), roughness median |error| \
                 {med:.4}; silhouette IoU {:.4}",
                self.scores.surface_pixels,
                self.scores.mask_iou.unwrap_or(f64::NAN)
            ));
        } else if let Some(iou) = self.scores.mask_iou {
            lines.push(format!("silhouette IoU against the true masks: {iou:.4}"));
        }
        lines
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 16x16 render of a disc of radius 5 with constant materials and +z normals.
    fn render(albedo: f32, spec: f32, rough: f32, radius: f64) -> Stage2Render {
        let (w, h) = (16, 16);
        let inside = |x: usize, y: usize| {
            ((x as f64 - 7.5).powi(2) + (y as f64 - 7.5).powi(2)).sqrt() < radius
        };
        let on = |v: f32, c: usize| {
            Image::from_fn(w, h, c, |x, y, _| if inside(x, y) { v } else { 0.0 })
        };
        Stage2Render {
            color: Image::from_fn(w, h, 3, |x, y, c| {
                if inside(x, y) {
                    0.2 + 0.1 * c as f32
                } else {
                    0.0
                }
            }),
            diffuse: Image::new(w, h, 3),
            specular: Image::new(w, h, 3),
            albedo: on(albedo, 3),
            specular_albedo: on(spec, 3),
            roughness: on(rough, 1),
            normal: Image::from_fn(
                w,
                h,
                3,
                |x, y, c| {
                    if inside(x, y) && c == 2 { 1.0 } else { 0.0 }
                },
            ),
            depth: Image::new(w, h, 1),
            mask: on(1.0, 1),
            edges: Image::new(w, h, 1),
        }
    }

    fn truth_of(r: &Stage2Render) -> Truth {
        Truth {
            image: Some(r.color.clone()),
            mask: Some(r.mask.clone()),
            normal: Some(r.normal.clone()),
            materials: Some((
                r.albedo.clone(),
                r.specular_albedo.clone(),
                r.roughness.clone(),
            )),
        }
    }

    #[test]
    fn a_render_of_the_truth_is_perfect_and_one_scale_absorbs_the_light_ambiguity() {
        let gt = render(0.5, 1.0, 0.3, 5.0);
        let truth = truth_of(&gt);
        // The same render: no error at all.
        let mut v = vec![compare_view("a", &gt, &truth, true).unwrap()];
        let s = summarize(&mut v);
        assert_eq!(s.scores.mask_iou, Some(1.0));
        assert!(s.scores.normal_error_deg.unwrap() < 1e-6);
        assert!(s.scores.psnr.unwrap() > 100.0 && s.scores.ssim.unwrap() > 0.9999);
        assert_eq!(s.scores.roughness_median_abs_error, Some(0.0));
        // Albedos at half the truth (a light twice too strong): raw errors, none after the
        // global scale 2; roughness off by 0.1; a wrong normal (90°) everywhere.
        let mut r = render(0.25, 0.5, 0.4, 5.0);
        r.normal = r.normal.map(|_| 0.0);
        for y in 0..16 {
            for x in 0..16 {
                if r.mask.get(x, y, 0) > 0.5 {
                    r.normal.pixel_mut(x, y)[0] = 1.0;
                }
            }
        }
        let mut v = vec![compare_view("b", &r, &truth, true).unwrap()];
        let s = summarize(&mut v);
        assert!((s.diffuse_albedo_scale.unwrap() - 2.0).abs() < 1e-6);
        assert!((s.scores.diffuse_albedo_psnr.unwrap() - -10.0 * 0.0625f64.log10()).abs() < 1e-4);
        assert!(s.scores.diffuse_albedo_psnr_scaled.unwrap() > 100.0);
        assert!((s.scores.specular_albedo_mae.unwrap() - 0.5).abs() < 1e-6);
        assert!(s.scores.specular_albedo_mae_scaled.unwrap() < 1e-6);
        assert!((s.scores.roughness_mean_abs_error.unwrap() - 0.1).abs() < 1e-6);
        assert!((s.scores.normal_error_deg.unwrap() - 90.0).abs() < 1e-4);
        assert_eq!(
            v[0].scores.diffuse_albedo_psnr_scaled,
            s.scores.diffuse_albedo_psnr_scaled
        );
        // A smaller silhouette: IoU below 1, errors over the shared pixels only.
        let small = render(0.5, 1.0, 0.3, 3.0);
        let v = compare_view("c", &small, &truth, false).unwrap();
        let iou = v.scores.mask_iou.unwrap();
        assert!(iou > 0.2 && iou < 0.6, "IoU {iou}");
        assert!(v.scores.psnr.is_none() && v.scores.ssim.is_none());
        assert_eq!(v.scores.roughness_median_abs_error, Some(0.0));
    }

    #[test]
    fn a_summary_pools_pixels_and_averages_image_scores() {
        let gt = render(0.5, 1.0, 0.3, 5.0);
        let truth = truth_of(&gt);
        // Two views with smaller silhouettes (radius 4 and 3 inside radius 5).
        let mut views = vec![
            compare_view("a", &render(0.5, 1.0, 0.3, 4.0), &truth, true).unwrap(),
            compare_view("b", &render(0.5, 1.0, 0.3, 3.0), &truth, true).unwrap(),
        ];
        let (ia, ib) = (views[0].mask_counts.unwrap(), views[1].mask_counts.unwrap());
        let s = summarize(&mut views);
        assert_eq!(s.views, 2);
        // IoU over all pixels of both views, not the mean of the views' IoUs.
        let pooled = (ia.0 + ib.0) / (ia.1 + ib.1);
        assert!((s.scores.mask_iou.unwrap() - pooled).abs() < 1e-12);
        assert_eq!(
            s.scores.surface_pixels,
            views[0].scores.surface_pixels + views[1].scores.surface_pixels
        );
        let psnrs = [views[0].scores.psnr.unwrap(), views[1].scores.psnr.unwrap()];
        assert!((s.scores.psnr.unwrap() - 0.5 * (psnrs[0] + psnrs[1])).abs() < 1e-9);
        // Same materials where both masks cover: scale 1, no material error.
        assert!((s.diffuse_albedo_scale.unwrap() - 1.0).abs() < 1e-9);
        assert_eq!(s.scores.roughness_median_abs_error, Some(0.0));
        let lines = s.short_lines();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(lines[0].starts_with("PSNR against the images") && lines[0].contains("2 views"));
        assert!(lines[1].contains("diffuse albedo PSNR") && lines[1].contains("(1.000)"));
        // Nothing compared: no lines.
        assert!(summarize(&mut []).short_lines().is_empty());
    }

    #[test]
    fn a_truth_of_another_size_is_an_error() {
        let gt = render(0.5, 1.0, 0.3, 5.0);
        let mut truth = truth_of(&gt);
        truth.mask = Some(Image::new(8, 8, 1));
        let err = compare_view("a", &gt, &truth, true)
            .unwrap_err()
            .to_string();
        assert!(err.contains("8x8"), "{err}");
    }

    /// The photo of a split with no-flash photos is compared minus its no-flash photo, as
    /// training reads it, unless the run ignored them; a missing one is an error.
    #[test]
    fn the_truth_subtracts_the_noflash_photo_as_training_does() {
        use iron_core::dataset::NOFLASH_DIR;
        use iron_core::image::{ExrPrecision, write_exr};
        let dir = tempfile::tempdir().unwrap();
        let split = dir.path();
        let photo = Image::from_fn(4, 3, 3, |x, y, c| 0.1 * (x + y + c) as f32);
        let dark = Image::filled(4, 3, &[0.05, 0.1, 0.02]);
        std::fs::create_dir_all(split.join("image")).unwrap();
        write_exr(split.join("image/0.exr"), &photo, ExrPrecision::F32).unwrap();
        let load = |p| Truth::load(split, "0.exr", "0", p);
        // Without the folder, nothing to subtract.
        assert_eq!(load(NoFlash::Subtract).unwrap().image.unwrap(), photo);
        std::fs::create_dir_all(split.join(NOFLASH_DIR)).unwrap();
        let e = format!("{:#}", load(NoFlash::Subtract).err().unwrap());
        assert!(e.contains("no no-flash photo") && e.contains("`0`"), "{e}");
        write_exr(split.join("image_noflash/0.exr"), &dark, ExrPrecision::F32).unwrap();
        let want = subtract_noflash(&photo, &dark).unwrap();
        assert_eq!(load(NoFlash::Subtract).unwrap().image.unwrap(), want);
        assert_eq!(load(NoFlash::Ignore).unwrap().image.unwrap(), photo);
    }
}
