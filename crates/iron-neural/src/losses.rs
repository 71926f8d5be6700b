//! The losses of IRON's stage 2 (docs/method.md §4), differentiable candle ops.
//!
//! **Image layout.** Images are `[H, W, C]` tensors (rows of pixels, channels last: a rendered
//! patch of `H · W` rows `[H·W, C]` reshaped), compared in whatever space they are given — the
//! trainer passes the gamma-encoded prediction ([`crate::brdf::gamma_encode`]) and the image
//! values / 255. Masks are `[H, W]` or `[H, W, 1]`, a pixel being inside when its value is
//! > 0.5; they carry no gradient.
//!
//! **Filters as matrices.** Both image losses filter with separable kernels, written as banded
//! matrices built on the host: a filtered channel is `A_H · X · A_Wᵀ` (batched matmuls over the
//! channels), which is exact, differentiable and fast on every device.
//!
//! - [`pyramid_l2_loss`]: Gaussian-pyramid L2, 5 levels.
//! - [`ssim_map`], [`masked_ssim`], [`ssim_loss`]: SSIM with the scalar metric's conventions
//!   (`iron_core::metrics::ssim`: 11x11 Gaussian window σ 1.5, 'valid' border, masked by window
//!   centre).
//! - [`eikonal_loss`], [`curvature_loss`] and [`roughness_range_loss`].
//! - [`saturation_bound`]: a photo's clipped pixels as lower bounds (docs/method.md §9), for both
//!   stages' colour terms when `stage<N>.train.saturation_bound` is on.
//!
//! The weights of the terms in the total loss are config keys (`stage2.train.*_weight`).

use anyhow::{Result, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::metrics::SsimOptions;

/// Number of levels of the Gaussian-pyramid L2 (the image and 4 down-sampled levels).
pub const PYRAMID_LEVELS: usize = 5;
/// Taps of the pyramid's Gaussian kernel.
pub const PYRAMID_TAPS: usize = 7;
/// Standard deviation of the pyramid's Gaussian kernel, in pixels.
pub const PYRAMID_SIGMA: f64 = 1.0;
/// Roughness above which the roughness-range term penalizes, `relu(α - 0.5)`.
pub const ROUGHNESS_RANGE_MAX: f64 = 0.5;

/// The normalized 7-tap Gaussian of σ = 1 (`exp(-k²/2)` for k = -3..3, divided by its sum); the
/// 2-D kernel is its outer product.
pub fn pyramid_kernel() -> [f64; PYRAMID_TAPS] {
    let r = (PYRAMID_TAPS / 2) as f64;
    let mut w = [0.0; PYRAMID_TAPS];
    for (k, v) in w.iter_mut().enumerate() {
        let d = k as f64 - r;
        *v = (-d * d / (2.0 * PYRAMID_SIGMA * PYRAMID_SIGMA)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// `[⌊n/2⌋, n]`: the 'same' convolution with [`pyramid_kernel`] (zero padding) followed by 2x
/// average pooling (floor: a trailing odd row is dropped).
fn blur_pool_matrix(n: usize) -> Vec<f64> {
    let g = pyramid_kernel();
    let r = (PYRAMID_TAPS / 2) as isize;
    let m = n / 2;
    let mut a = vec![0.0; m * n];
    for i in 0..m {
        for row in [2 * i, 2 * i + 1] {
            for (k, &gk) in g.iter().enumerate() {
                let x = row as isize + k as isize - r;
                if x >= 0 && (x as usize) < n {
                    a[i * n + x as usize] += 0.5 * gk;
                }
            }
        }
    }
    a
}

/// `[n - w + 1, n]`: the 'valid' correlation with the weights `g` (`w = g.len()`).
fn valid_filter_matrix(n: usize, g: &[f64]) -> Vec<f64> {
    let m = n + 1 - g.len();
    let mut a = vec![0.0; m * n];
    for i in 0..m {
        a[i * n + i..i * n + i + g.len()].copy_from_slice(g);
    }
    a
}

fn matrix(data: Vec<f64>, rows: usize, cols: usize, dtype: DType, dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(data, (rows, cols), dev)?.to_dtype(dtype)?)
}

/// Checks two `[H, W, C]` images of one float dtype; returns `(H, W, C)`.
fn check_pair(pred: &Tensor, gt: &Tensor, what: &str) -> Result<(usize, usize, usize)> {
    let dims = pred.dims();
    ensure!(
        dims.len() == 3,
        "{what}: images must be [H, W, C], got {dims:?}"
    );
    ensure!(
        gt.dims() == dims,
        "{what}: prediction {dims:?} and target {:?} differ in shape",
        gt.dims()
    );
    ensure!(
        matches!(pred.dtype(), DType::F32 | DType::F64) && gt.dtype() == pred.dtype(),
        "{what}: images must share a float dtype, got {:?} and {:?}",
        pred.dtype(),
        gt.dtype()
    );
    ensure!(
        pred.device().same_device(gt.device()),
        "{what}: images are on different devices"
    );
    Ok((dims[0], dims[1], dims[2]))
}

/// `[H, W, C]` → `[C, H, W]` (contiguous).
fn channels_first(t: &Tensor) -> Result<Tensor> {
    Ok(t.permute((2, 0, 1))?.contiguous()?)
}

/// Gaussian-pyramid L2 of docs/method.md §4: `Δ0 = pred - gt` over the whole `[H, W, C]` patch,
/// `Δ(k+1) = avgpool2(G ⋆ Δk)` with `G` the normalized 7x7 Gaussian of σ = 1 ([`pyramid_kernel`],
/// zero padding, 'same' size) and 2x2 average pooling (floor for odd sizes), and
/// `loss = Σ_{k=0}^{4} ‖Δk‖² / (H_k W_k)`: the squared norm sums over all channels and is divided
/// by the number of **pixels** of the level (not pixels x channels). Returns a scalar (rank-0)
/// tensor. Errors when `H` or `W` is below 16 (level 4 would be empty) or on shape/dtype mismatch.
pub fn pyramid_l2_loss(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let (h, w, _) = check_pair(pred, gt, "pyramid L2")?;
    let min = 1usize << (PYRAMID_LEVELS - 1);
    ensure!(
        h >= min && w >= min,
        "pyramid L2: a {h}x{w} patch is too small for {PYRAMID_LEVELS} levels (need ≥ {min})"
    );
    let (dtype, dev) = (pred.dtype(), pred.device());
    let mut delta = channels_first(&(pred - gt)?)?;
    let (mut hk, mut wk) = (h, w);
    let mut loss = Tensor::zeros((), dtype, dev)?;
    for level in 0..PYRAMID_LEVELS {
        let term = (delta.sqr()?.sum_all()? / (hk * wk) as f64)?;
        loss = (loss + term)?;
        if level + 1 < PYRAMID_LEVELS {
            let ah = matrix(blur_pool_matrix(hk), hk / 2, hk, dtype, dev)?;
            let awt = matrix(blur_pool_matrix(wk), wk / 2, wk, dtype, dev)?.t()?;
            delta = ah.broadcast_matmul(&delta)?.broadcast_matmul(&awt)?;
            hk /= 2;
            wk /= 2;
        }
    }
    Ok(loss)
}

fn check_ssim_options(opt: &SsimOptions) -> Result<()> {
    if opt.window == 0 || opt.window.is_multiple_of(2) {
        bail!("SSIM: window must be odd, got {}", opt.window);
    }
    if !(opt.sigma > 0.0 && opt.sigma.is_finite()) {
        bail!("SSIM: sigma must be positive, got {}", opt.sigma);
    }
    if !(opt.data_range > 0.0 && opt.data_range.is_finite()) {
        bail!("SSIM: data range must be positive, got {}", opt.data_range);
    }
    if !(opt.k1 > 0.0 && opt.k2 > 0.0) {
        bail!("SSIM: K1 and K2 must be positive");
    }
    Ok(())
}

/// The SSIM map of two `[H, W, C]` images, 'valid' region, channels first:
/// `[C, H - win + 1, W - win + 1]`; entry `(c, i, j)` is the SSIM of channel `c` in the window
/// centred on pixel `(i + r, j + r)`, `r = win/2`. Same definition as
/// [`iron_core::metrics::ssim_map`]: Gaussian weights [`SsimOptions::weights`], population
/// moments, `C1 = (K1 L)²`, `C2 = (K2 L)²`. Errors when the image is smaller than the window.
pub fn ssim_map(pred: &Tensor, gt: &Tensor, opt: &SsimOptions) -> Result<Tensor> {
    ssim_map_denoised(pred, gt, opt, 0.0)
}

/// [`ssim_map`] with the target's window variance taken as `max(σ_y² − gt_noise_var, 0)`: a
/// photo's independent noise of variance `gt_noise_var` adds that much to `σ_y²` but nothing to
/// the covariance, so the plain contrast term is largest for a prediction whose contrast is
/// `√(1 + gt_noise_var/σ_t²)` times the noise-free target's (σ_t² its variance, `C2` aside):
/// SSIM against a noisy photo asks for exaggerated contrast, most in flat regions. Removing the
/// noise's share puts the optimum back at the target's contrast. 0 is [`ssim_map`] exactly.
pub fn ssim_map_denoised(
    pred: &Tensor,
    gt: &Tensor,
    opt: &SsimOptions,
    gt_noise_var: f64,
) -> Result<Tensor> {
    ensure!(
        gt_noise_var.is_finite() && gt_noise_var >= 0.0,
        "SSIM: the target's noise variance must be finite and non-negative, got {gt_noise_var}"
    );
    let (h, w, _) = check_pair(pred, gt, "SSIM")?;
    check_ssim_options(opt)?;
    let win = opt.window;
    ensure!(
        h >= win && w >= win,
        "SSIM: image {w}x{h} is smaller than the {win}x{win} window"
    );
    let (dtype, dev) = (pred.dtype(), pred.device());
    let g = opt.weights();
    let vh = matrix(valid_filter_matrix(h, &g), h + 1 - win, h, dtype, dev)?;
    let vwt = matrix(valid_filter_matrix(w, &g), w + 1 - win, w, dtype, dev)?.t()?;
    let filt =
        |t: &Tensor| -> Result<Tensor> { Ok(vh.broadcast_matmul(t)?.broadcast_matmul(&vwt)?) };
    let x = channels_first(pred)?;
    let y = channels_first(gt)?;
    let mx = filt(&x)?;
    let my = filt(&y)?;
    let mxx = filt(&x.sqr()?)?;
    let myy = filt(&y.sqr()?)?;
    let mxy = filt(&(&x * &y)?)?;
    let c1 = (opt.k1 * opt.data_range).powi(2);
    let c2 = (opt.k2 * opt.data_range).powi(2);
    let mx2 = mx.sqr()?;
    let my2 = my.sqr()?;
    let mxmy = (&mx * &my)?;
    let vx = (mxx - &mx2)?;
    let vy = (myy - &my2)?;
    let vy = if gt_noise_var > 0.0 {
        vy.affine(1.0, -gt_noise_var)?.relu()?
    } else {
        vy
    };
    let cxy = (mxy - &mxmy)?;
    let num = (mxmy.affine(2.0, c1)? * cxy.affine(2.0, c2)?)?;
    let den = ((mx2 + my2)?.affine(1.0, c1)? * (vx + vy)?.affine(1.0, c2)?)?;
    Ok((num / den)?)
}

/// Mean SSIM over the channels and over the map entries whose **window centre** is inside
/// `mask` (> 0.5; `[H, W]` or `[H, W, 1]`, no gradient), or over the whole map without a mask —
/// exactly [`iron_core::metrics::ssim_with`]. With the 'valid' convention, mask pixels closer
/// than `win/2` to the patch border are not window centres and do not count; windows centred on
/// mask pixels still see their unmasked neighbours. Returns a scalar (rank-0) tensor, or `None`
/// when no window centre is inside the mask (the scalar metric errors there; a training patch
/// may legitimately have no hit pixel away from its border).
pub fn masked_ssim(
    pred: &Tensor,
    gt: &Tensor,
    mask: Option<&Tensor>,
    opt: &SsimOptions,
) -> Result<Option<Tensor>> {
    masked_ssim_denoised(pred, gt, mask, opt, 0.0)
}

/// [`masked_ssim`] on [`ssim_map_denoised`].
pub fn masked_ssim_denoised(
    pred: &Tensor,
    gt: &Tensor,
    mask: Option<&Tensor>,
    opt: &SsimOptions,
    gt_noise_var: f64,
) -> Result<Option<Tensor>> {
    let map = ssim_map_denoised(pred, gt, opt, gt_noise_var)?;
    let (c, mh, mw) = map.dims3()?;
    let Some(mask) = mask else {
        return Ok(Some(map.mean_all()?));
    };
    let (h, w) = (pred.dim(0)?, pred.dim(1)?);
    let m = match mask.dims() {
        [mh_, mw_] if (*mh_, *mw_) == (h, w) => mask.clone(),
        [mh_, mw_, 1] if (*mh_, *mw_) == (h, w) => mask.squeeze(2)?,
        d => bail!("SSIM: mask must be [{h}, {w}] or [{h}, {w}, 1], got {d:?}"),
    };
    let r = opt.window / 2;
    let inside = m
        .detach()
        .narrow(0, r, mh)?
        .narrow(1, r, mw)?
        .gt(0.5)?
        .to_dtype(map.dtype())?;
    let count = inside.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>()?;
    if count == 0.0 {
        return Ok(None);
    }
    let total = map.broadcast_mul(&inside.unsqueeze(0)?)?.sum_all()?;
    Ok(Some((total / (c as f64 * count))?))
}

/// The SSIM loss `1 - SSIM` of docs/method.md §4 with the standard window (11x11 Gaussian, σ 1.5,
/// [`SsimOptions::default`]) over the hit/edge pixels `mask` (see [`masked_ssim`]); a scalar
/// (rank-0) tensor, 0 (no gradient) when no window centre is inside the mask. Weighted by
/// `stage2.train.ssim_weight` in the total loss. `gt_noise` is the photo's noise deviation
/// (`stage2.train.ssim_noise`; 0 for none), whose variance [`ssim_map_denoised`] removes from
/// the photo's.
pub fn ssim_loss(
    pred: &Tensor,
    gt: &Tensor,
    mask: Option<&Tensor>,
    gt_noise: f64,
) -> Result<Tensor> {
    let opt = SsimOptions::default();
    match masked_ssim_denoised(pred, gt, mask, &opt, gt_noise * gt_noise)? {
        Some(s) => Ok(s.affine(-1.0, 1.0)?),
        None => Ok(Tensor::zeros((), pred.dtype(), pred.device())?),
    }
}

/// Eikonal regularizer `mean over rows of (‖g‖ - 1)²` of SDF gradients `grad` `[N, 3]` (the
/// differentiable ∇ₓS at the uniform and surface points). A scalar (rank-0) tensor; 0 for
/// `N = 0`. A row that is exactly zero has an undefined (NaN) derivative of `‖g‖`.
pub fn eikonal_loss(grad: &Tensor) -> Result<Tensor> {
    let dims = grad.dims();
    ensure!(
        dims.len() == 2 && dims[1] == 3,
        "eikonal: gradients must be [N, 3], got {dims:?}"
    );
    if dims[0] == 0 {
        return Ok(Tensor::zeros((), grad.dtype(), grad.device())?);
    }
    let norm = grad.sqr()?.sum_keepdim(1)?.sqrt()?;
    Ok(norm.affine(1.0, -1.0)?.sqr()?.mean_all()?)
}

/// Neuralangelo's curvature regularizer `mean over rows of |ΔS|` of SDF Laplacians `laplacian`
/// `[N, 1]` (the hash SDF's finite-difference ΔS at the surface points,
/// [`crate::fields::SdfOutput::laplacian`]): it penalizes the bumps a hash table can hold at
/// the scale of its cells. A scalar (rank-0) tensor; 0 for `N = 0`. Weighted by
/// `stage2.train.curvature_weight`.
pub fn curvature_loss(laplacian: &Tensor) -> Result<Tensor> {
    let dims = laplacian.dims();
    ensure!(
        dims.len() == 2 && dims[1] == 1,
        "curvature: Laplacians must be [N, 1], got {dims:?}"
    );
    if dims[0] == 0 {
        return Ok(Tensor::zeros((), laplacian.dtype(), laplacian.device())?);
    }
    Ok(laplacian.abs()?.mean_all()?)
}

/// Roughness range regularizer `mean over surface pixels of relu(α - 0.5)`, `alpha` `[N, 1]` or
/// `[N]` the roughness at the surface pixels' points. A scalar (rank-0) tensor; 0 for `N = 0`.
/// Weighted by `stage2.train.roughness_range_weight` in the total loss.
pub fn roughness_range_loss(alpha: &Tensor) -> Result<Tensor> {
    let dims = alpha.dims();
    ensure!(
        dims.len() == 1 || (dims.len() == 2 && dims[1] == 1),
        "roughness range: roughness must be [N, 1] or [N], got {dims:?}"
    );
    if dims[0] == 0 {
        return Ok(Tensor::zeros((), alpha.dtype(), alpha.device())?);
    }
    Ok(alpha
        .affine(1.0, -ROUGHNESS_RANGE_MAX)?
        .relu()?
        .mean_all()?)
}

/// Display value (gamma-encoded, in `[0, 1]`) at and above which a photo's pixel counts as
/// clipped by the sensor: 252/255 and up, a margin for JPEG's ringing about 255.
pub const SATURATED: f64 = 252.0 / 255.0;

/// `pred` with its excess over the photo's clipped pixels removed (docs/method.md §9):
/// `pred − s·relu(pred − gt)` with `s = [gt ≥ SATURATED]` per value, no gradient through `s`. A
/// clipped pixel says only that the light was at least that bright, so a prediction above it
/// matches it and gets no gradient, while one below it is pulled up as before. `pred` and `gt`
/// have the same shape and are in the same (display) space.
pub fn saturation_bound(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    ensure!(
        pred.dims() == gt.dims(),
        "saturation bound: prediction {:?} and photo {:?} differ in shape",
        pred.dims(),
        gt.dims()
    );
    let clipped = gt.ge(SATURATED)?.to_dtype(pred.dtype())?;
    let excess = (pred - gt)?.relu()?;
    Ok((pred - (excess * clipped)?)?)
}
