//! Differentiable Mitsuba 0.6 `roughplastic` (GGX, `nonlinear = false`) as candle tensor ops:
//! the physically based shading of IRON's stage 2 (docs/method.md §4).
//!
//! This is the tensor twin of the scalar [`iron_core::brdf::RoughPlastic`], which is its test
//! oracle: the same formulas, the same transmittance tables (the node values are taken from
//! [`TransmittanceTables`], never recomputed) and the same C¹ Catmull-Rom interpolation in the
//! `x⁴`-warped coordinates `x = cos^{1/4}`, `y = (α/α_max)^{1/4}` ([`iron_core::brdf::interp`]).
//!
//! **Smooth tables.** The Catmull-Rom spline is evaluated in its Hermite form: on the interval
//! `[k, k+1]` of an axis with fraction `f`, `S = p_k + h01(f) (p_{k+1} - p_k) + h10(f) m_k +
//! h11(f) m_{k+1}` (`h01 = 3f² - 2f³ = 1 - h00`, `h10 = f³ - 2f² + f`, `h11 = f³ - f²`) with the
//! Catmull-Rom tangents `m_k` (central differences of the nodes, one-sided at the two ends —
//! exactly the weights of `iron_core::brdf::interp::CubicWeights`). The 2-D table is the tensor
//! product of two such forms: at construction the 16 coefficients of every cell (linear
//! combinations of the node values: value, differences, tangents, cross tangents) are formed on
//! the host in f64; a lookup is one `index_select` of its cell's row of the flattened
//! `[cells, 16]` table and a dot product with the outer product of the two bases
//! `[1, h01, h10, h11]`, polynomials of the fractions `f = t - floor(t)`, `t = (n - 1) ·
//! warp(u)`. So the value is differentiable in the cosine and the roughness (the integer cell
//! index carries no gradient, the spline is C¹ across cells), and the derivative never cancels
//! O(1) node values against each other (important in f32, where the roughness derivative at
//! small α would otherwise lose three digits). Values outside the table are clamped (derivative
//! 0 there), as in the scalar code.
//!
//! **Conventions** (those of `iron_core::brdf` and of this crate): rows are points; cosines,
//! roughness and distances are `[N, 1]`, albedos and radiance `[N, 3]`; albedos and every
//! returned radiance are **linear** RGB (apply [`gamma_encode`] to compare with image values);
//! roughness is the GGX `α` (not squared); the light intensity `L` is a tensor broadcastable to
//! `[N, 1]` (typically [`crate::PointLight::intensity`], shape `[1]`), in the units of the
//! radiance times distance²; directions are unit vectors pointing away from the surface. All
//! inputs must share one float dtype and device (that of the [`TensorRoughPlastic`]).

use std::f64::consts::PI;

use anyhow::{Context, Result, bail, ensure};
use candle_core::{DType, Device, Tensor};
use iron_core::brdf::{MIN_ALPHA, RoughPlastic, TransmittanceTables};

/// Lower clamp of the collocated cosine `c` (docs/method.md §4).
pub const COS_MIN: f64 = 1e-5;
/// Upper clamp of the collocated cosine `c` (docs/method.md §4).
pub const COS_MAX: f64 = 0.99999;
/// Added to the squared distance in the light falloff `E = L / (d² + 1e-10)`.
pub const DIST2_EPS: f64 = 1e-10;
/// Added to the linear radiance before the 1/2.2 gamma of the prediction.
pub const GAMMA_EPS: f64 = 1e-6;
/// Exponent of the gamma encoding applied to predictions, `1/2.2`.
pub const GAMMA: f64 = 1.0 / 2.2;

/// The two shaded lobes, radiance towards the camera (linear RGB, `[N, 3]` each).
#[derive(Clone, Debug)]
pub struct ShadedLobes {
    /// Diffuse (subsurface) radiance `E · kd ·` diffuse factor.
    pub diffuse: Tensor,
    /// Specular (interface reflection) radiance `E · ks ·` specular factor.
    pub specular: Tensor,
}

impl ShadedLobes {
    /// Linear `diffuse + specular`, `[N, 3]`.
    pub fn rgb(&self) -> Result<Tensor> {
        Ok((&self.diffuse + &self.specular)?)
    }
}

/// The directions at shading points of [`TensorRoughPlastic::shade`], `[N, 3]` unit vectors.
#[derive(Clone, Copy, Debug)]
pub struct ShadingDirections<'a> {
    /// The surface normal.
    pub n: &'a Tensor,
    /// To the camera.
    pub wi: &'a Tensor,
    /// To the light.
    pub wo: &'a Tensor,
}

/// The albedo-independent factors of an evaluation, `[N, 1]` each, both already including the
/// light's cosine (BSDF · cos θ_o, Mitsuba's `eval`): radiance = `E · (kd · diffuse + ks ·
/// specular)`.
#[derive(Clone, Debug)]
pub struct TensorLobeFactors {
    /// `T(cos θ_i) T(cos θ_o) cos θ_o / (π η² (1 - Fdr(a)))`.
    pub diffuse: Tensor,
    /// `F D G / (4 cos θ_i)`.
    pub specular: Tensor,
}

/// Mitsuba 0.6 `roughplastic` for tensors: the transmittance tables of one
/// [`RoughPlastic`] uploaded in one dtype on one device, and the differentiable evaluation.
/// Cheap to clone (tensors are reference counted).
#[derive(Clone, Debug)]
pub struct TensorRoughPlastic {
    eta: f64,
    f0: f64,
    inv_eta2: f64,
    n_cos: usize,
    n_alpha: usize,
    alpha_max: f64,
    /// `[(n_alpha - 1) · (n_cos - 1), 16]`: per cell (row-major `[alpha][cos]`) the coefficients
    /// `C[sy · 4 + sx]` of the bases `[1, h01, h10, h11](fy) ⊗ [1, h01, h10, h11](fx)`.
    external: Tensor,
    /// `[n_alpha - 1, 4]`: per roughness cell the coefficients of `[1, h01, h10, h11](fy)` for
    /// the internal diffuse transmittance `1 - Fdr`.
    internal_diffuse: Tensor,
    dtype: DType,
    device: Device,
}

/// Catmull-Rom tangents of `p` (node spacing 1): central differences inside, one-sided at the
/// ends (the scheme of `iron_core::brdf::interp`).
fn catmull_rom_tangents(p: &[f64]) -> Vec<f64> {
    let n = p.len();
    (0..n)
        .map(|k| {
            if k == 0 {
                p[1] - p[0]
            } else if k == n - 1 {
                p[n - 1] - p[n - 2]
            } else {
                0.5 * (p[k + 1] - p[k - 1])
            }
        })
        .collect()
}

/// Applies [`catmull_rom_tangents`] along the slow axis (`rows` of length `cols`, row-major).
fn tangents_along_rows(data: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut out = vec![0.0; rows * cols];
    for j in 0..cols {
        let col: Vec<f64> = (0..rows).map(|i| data[i * cols + j]).collect();
        for (i, t) in catmull_rom_tangents(&col).into_iter().enumerate() {
            out[i * cols + j] = t;
        }
    }
    out
}

/// Applies [`catmull_rom_tangents`] along the fast axis.
fn tangents_along_cols(data: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    (0..rows)
        .flat_map(|i| catmull_rom_tangents(&data[i * cols..(i + 1) * cols]))
        .collect()
}

/// The Hermite basis in difference form at the fractions `f` `[N, 1]`: `[1, h01, h10, h11]`,
/// `[N, 4]` (weights of the left node value, of the difference to the right node, and of the
/// left and right tangents).
fn hermite_basis(f: &Tensor) -> Result<Tensor> {
    let f2 = f.sqr()?;
    let f3 = (&f2 * f)?;
    // h01 = 3f² - 2f³, h10 = f³ - 2f² + f, h11 = f³ - f².
    let h01 = (f2.affine(3.0, 0.0)? - f3.affine(2.0, 0.0)?)?;
    let h10 = ((&f3 - f2.affine(2.0, 0.0)?)? + f)?;
    let h11 = (&f3 - &f2)?;
    Ok(Tensor::cat(&[&f.ones_like()?, &h01, &h10, &h11], 1)?)
}

/// The difference-form coefficients of one axis' cell between nodes `k` and `k + 1`:
/// `[v(k), v(k+1) - v(k), m(k), m(k+1)]` for values `v` and tangents `m`.
fn cell_slots(v: impl Fn(usize) -> f64, m: impl Fn(usize) -> f64, k: usize) -> [f64; 4] {
    [v(k), v(k + 1) - v(k), m(k), m(k + 1)]
}

/// Cell index (float, no gradient) and fraction of the point `u` `[N, 1]` (unwarped, clamped to
/// [0, 1]) on an `n`-node axis warped by `x = u^{1/4}`.
fn warped_cell(u: &Tensor, n: usize) -> Result<(Tensor, Tensor)> {
    let x = u.clamp(0.0, 1.0)?.powf(0.25)?;
    let t = x.affine((n - 1) as f64, 0.0)?;
    let i = t.detach().floor()?.clamp(0.0, (n - 2) as f64)?;
    let f = (&t - &i)?;
    Ok((i, f))
}

/// Checks that `t` is `[N, c]` of the expected dtype and device; returns `N`.
fn check_rows(t: &Tensor, c: usize, what: &str, dtype: DType, device: &Device) -> Result<usize> {
    let dims = t.dims();
    ensure!(
        dims.len() == 2 && dims[1] == c,
        "{what}: expected shape [N, {c}], got {dims:?}"
    );
    ensure!(
        t.dtype() == dtype,
        "{what}: dtype {:?}, the BRDF was built for {dtype:?}",
        t.dtype()
    );
    ensure!(
        t.device().same_device(device),
        "{what}: tensor is on another device than the BRDF tables"
    );
    Ok(dims[0])
}

/// Row-wise dot product of `[N, 3]` tensors, `[N, 1]`.
fn dot(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok((a * b)?.sum_keepdim(1)?)
}

/// Row-wise `|a × b|²` of `[N, 3]` tensors, `[N, 1]` (accurate for nearly parallel vectors).
fn cross_norm2(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = |t: &Tensor, k: usize| t.narrow(1, k, 1);
    let (a0, a1, a2) = (c(a, 0)?, c(a, 1)?, c(a, 2)?);
    let (b0, b1, b2) = (c(b, 0)?, c(b, 1)?, c(b, 2)?);
    let x = ((&a1 * &b2)? - (&a2 * &b1)?)?;
    let y = ((&a2 * &b0)? - (&a0 * &b2)?)?;
    let z = ((&a0 * &b1)? - (&a1 * &b0)?)?;
    Ok(((x.sqr()? + y.sqr()?)? + z.sqr()?)?)
}

/// Light falloff `E = L / (d² + 1e-10)`, `[N, 1]`: `light` broadcastable to `[N, 1]`
/// (e.g. shape `[1]`), `dist2` the squared distance from the surface point to the light `[N, 1]`.
pub fn irradiance(light: &Tensor, dist2: &Tensor) -> Result<Tensor> {
    Ok(light.broadcast_div(&dist2.affine(1.0, DIST2_EPS)?)?)
}

/// Gamma encoding of a predicted linear radiance for comparison with image values:
/// `(rgb + 1e-6)^(1/2.2)` element-wise (any shape). The offset keeps the derivative finite at
/// black; inputs must be ≥ -1e-6 (radiance is non-negative).
pub fn gamma_encode(rgb: &Tensor) -> Result<Tensor> {
    Ok(rgb.affine(1.0, GAMMA_EPS)?.powf(GAMMA)?)
}

impl TensorRoughPlastic {
    /// The tables of `rp` (its external transmittance and internal diffuse transmittance nodes)
    /// uploaded in `dtype` (F32 or F64) on `device`. Errors for other dtypes, and for `η < 1`
    /// (a plastic has its denser medium inside; the general-direction Fresnel below assumes no
    /// total internal reflection from outside).
    pub fn new(rp: &RoughPlastic, dtype: DType, device: &Device) -> Result<Self> {
        ensure!(
            matches!(dtype, DType::F32 | DType::F64),
            "TensorRoughPlastic: dtype must be F32 or F64, got {dtype:?}"
        );
        ensure!(
            rp.eta() >= 1.0,
            "TensorRoughPlastic: relative IOR {} < 1 is not supported",
            rp.eta()
        );
        let tables: &TransmittanceTables = rp.tables();
        let (na, nc) = (tables.n_alpha(), tables.n_cos());
        ensure!(
            na >= 2 && nc >= 2,
            "transmittance tables need ≥ 2 nodes per axis"
        );
        let p: Vec<f64> = (0..na)
            .flat_map(|i| (0..nc).map(move |j| (i, j)))
            .map(|(i, j)| tables.external_node(i, j))
            .collect();
        let px = tangents_along_cols(&p, na, nc);
        let py = tangents_along_rows(&p, na, nc);
        let pxy = tangents_along_rows(&px, na, nc);
        let at = |t: &[f64], i: usize, j: usize| t[i * nc + j];
        let mut ext = Vec::with_capacity(16 * (na - 1) * (nc - 1));
        for i in 0..na - 1 {
            for j in 0..nc - 1 {
                // x-slots of the value-type row a (P, or My for the y tangents) with its
                // x tangent (Mx, or Mxy).
                let xs = |v: &[f64], vx: &[f64], a: usize| {
                    cell_slots(|jj| at(v, i + a, jj), |jj| at(vx, i + a, jj), j)
                };
                let (p0, p1) = (xs(&p, &px, 0), xs(&p, &px, 1));
                let (y0, y1) = (xs(&py, &pxy, 0), xs(&py, &pxy, 1));
                for sy in 0..4 {
                    for sx in 0..4 {
                        ext.push(match sy {
                            0 => p0[sx],
                            1 => p1[sx] - p0[sx],
                            2 => y0[sx],
                            _ => y1[sx],
                        });
                    }
                }
            }
        }
        let d: Vec<f64> = (0..na).map(|i| tables.internal_diffuse_node(i)).collect();
        let dt = catmull_rom_tangents(&d);
        let diff: Vec<f64> = (0..na - 1)
            .flat_map(|i| cell_slots(|k| d[k], |k| dt[k], i))
            .collect();
        let external = Tensor::from_vec(ext, ((na - 1) * (nc - 1), 16), device)?.to_dtype(dtype)?;
        let internal_diffuse = Tensor::from_vec(diff, (na - 1, 4), device)?.to_dtype(dtype)?;
        Ok(Self {
            eta: rp.eta(),
            f0: rp.f0(),
            inv_eta2: 1.0 / (rp.eta() * rp.eta()),
            n_cos: nc,
            n_alpha: na,
            alpha_max: tables.alpha_max(),
            external,
            internal_diffuse,
            dtype,
            device: device.clone(),
        })
    }

    /// IRON's material ([`RoughPlastic::iron`]: intIOR 1.49, extIOR 1.000277) in `dtype` on
    /// `device`.
    pub fn iron(dtype: DType, device: &Device) -> Result<Self> {
        Self::new(&RoughPlastic::iron(), dtype, device)
    }

    /// Relative index of refraction η = intIOR / extIOR.
    pub fn eta(&self) -> f64 {
        self.eta
    }

    /// Fresnel reflectance at normal incidence `((η-1)/(η+1))²`, the collocated `F`.
    pub fn f0(&self) -> f64 {
        self.f0
    }

    /// The dtype of the tables (and of every input).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// External rough-dielectric transmittance `T(cos, α)` `[N, 1]`, the smooth (C¹) bicubic
    /// interpolant of the table, differentiable in both arguments. `cos` and `alpha` are `[N, 1]`;
    /// `cos` is clamped to [0, 1] and `alpha` to [0, α_max] (derivative 0 outside). Equals
    /// [`TransmittanceTables::external`]. Inputs exactly 0 have an infinite warp derivative:
    /// callers clamp (the BRDF uses `c ≥ 1e-5`, `a ≥ 1e-4`).
    pub fn external_transmittance(&self, cos: &Tensor, alpha: &Tensor) -> Result<Tensor> {
        let n = check_rows(cos, 1, "cos", self.dtype, &self.device)?;
        let na = check_rows(alpha, 1, "alpha", self.dtype, &self.device)?;
        ensure!(n == na, "cos has {n} rows, alpha {na}");
        let (ix, fx) = warped_cell(cos, self.n_cos)?;
        let (iy, fy) = warped_cell(&alpha.affine(1.0 / self.alpha_max, 0.0)?, self.n_alpha)?;
        let bx = hermite_basis(&fx)?.reshape((n, 1, 4))?;
        let by = hermite_basis(&fy)?.reshape((n, 4, 1))?;
        let w = by.broadcast_mul(&bx)?.reshape((n, 16))?;
        let cell = (iy.affine((self.n_cos - 1) as f64, 0.0)? + ix)?
            .flatten_all()?
            .to_dtype(DType::U32)?;
        let coef = self.external.index_select(&cell, 0)?;
        Ok((w * coef)?.sum_keepdim(1)?)
    }

    /// Internal diffuse transmittance `1 - Fdr(α)` `[N, 1]` at `alpha` `[N, 1]` (clamped to
    /// [0, α_max]), the smooth interpolant of the table, differentiable in `alpha`. Equals
    /// [`TransmittanceTables::internal_diffuse`].
    pub fn internal_diffuse(&self, alpha: &Tensor) -> Result<Tensor> {
        let n = check_rows(alpha, 1, "alpha", self.dtype, &self.device)?;
        let (iy, fy) = warped_cell(&alpha.affine(1.0 / self.alpha_max, 0.0)?, self.n_alpha)?;
        let w = hermite_basis(&fy)?;
        let cell = iy.flatten_all()?.to_dtype(DType::U32)?;
        let coef = self.internal_diffuse.index_select(&cell, 0)?;
        debug_assert_eq!(coef.dims(), [n, 4]);
        Ok((w * coef)?.sum_keepdim(1)?)
    }

    /// Internal diffuse reflectance `Fdr(α) = 1 - internal_diffuse(α)`, `[N, 1]`.
    pub fn fdr(&self, alpha: &Tensor) -> Result<Tensor> {
        Ok(self.internal_diffuse(alpha)?.affine(-1.0, 1.0)?)
    }

    /// Diffuse normalization `1 / (π η² (1 - Fdr(a)))` at the clamped roughness `a` `[N, 1]`.
    fn diffuse_normalization(&self, a: &Tensor) -> Result<Tensor> {
        Ok(self
            .internal_diffuse(a)?
            .affine(PI / self.inv_eta2, 0.0)?
            .recip()?)
    }

    /// Albedo-independent factors of the collocated case (`wi = wo = h = v`), exactly
    /// docs/method.md §4: with `c = clamp(cos, 1e-5, 0.99999)`, `a = max(alpha, 1e-4)`:
    /// `D = 1 / (π a² (c² + (1 - c²)/a²)²)`, `G1 = 2 / (1 + √(1 + a² tan²θ))`, specular
    /// `F(1) D G1² / (4c)`, diffuse `c T(c, a)² / (π η² (1 - Fdr(a)))`. `1 - c²` is computed as
    /// `(1 - c)(1 + c)` (the same quantity, without cancellation near `c = 1` in f32). As the
    /// scalar [`RoughPlastic::factors_collocated`] there is no below-surface test (cosines
    /// ≤ 1e-5 are clamped). `cos`, `alpha`: `[N, 1]`.
    pub fn factors_collocated(&self, cos: &Tensor, alpha: &Tensor) -> Result<TensorLobeFactors> {
        let n = check_rows(cos, 1, "cos", self.dtype, &self.device)?;
        let na = check_rows(alpha, 1, "alpha", self.dtype, &self.device)?;
        ensure!(n == na, "cos has {n} rows, alpha {na}");
        let c = cos.clamp(COS_MIN, COS_MAX)?;
        let a = alpha.maximum(MIN_ALPHA)?;
        let c2 = c.sqr()?;
        let a2 = a.sqr()?;
        let s2 = (c.affine(-1.0, 1.0)? * c.affine(1.0, 1.0)?)?;
        let q = (&c2 + (&s2 / &a2)?)?;
        let d = (&a2 * q.sqr()?)?.affine(PI, 0.0)?.recip()?;
        let tan2 = (&s2 / &c2)?;
        let g1 = (&a2 * tan2)?
            .affine(1.0, 1.0)?
            .sqrt()?
            .affine(1.0, 1.0)?
            .recip()?
            .affine(2.0, 0.0)?;
        let specular = ((d * g1.sqr()?)? / c.affine(4.0, 0.0)?)?.affine(self.f0, 0.0)?;
        let t = self.external_transmittance(&c, &a)?;
        let diffuse = ((self.diffuse_normalization(&a)? * t.sqr()?)? * &c)?;
        Ok(TensorLobeFactors { diffuse, specular })
    }

    /// Collocated shading (IRON's flash, the training path): radiance towards the camera for a
    /// point light at the camera. `cos` = `n̂·v` `[N, 1]` (v the unit vector to the camera),
    /// `kd`, `ks` linear diffuse and specular albedo `[N, 3]`, `alpha` GGX roughness `[N, 1]`,
    /// `light` the intensity L (broadcastable to `[N, 1]`, e.g. `[1]`), `dist2` = `‖x - o‖²`
    /// `[N, 1]`. Returns `E · kd · diffuse factor` and `E · ks · specular factor` with
    /// `E = L / (d² + 1e-10)` (see [`Self::factors_collocated`]); linear RGB `[N, 3]` each.
    pub fn shade_collocated(
        &self,
        cos: &Tensor,
        kd: &Tensor,
        ks: &Tensor,
        alpha: &Tensor,
        light: &Tensor,
        dist2: &Tensor,
    ) -> Result<ShadedLobes> {
        let f = self.factors_collocated(cos, alpha)?;
        self.apply(&f, kd, ks, light, dist2)
    }

    /// Albedo-independent factors for any pair of directions, Mitsuba's `eval(wi, wo)` (BSDF ·
    /// cos θ_o) as [`RoughPlastic::factors`]: `n` unit normal, `wi` unit direction **to the
    /// camera**, `wo` unit direction **to the light**, all `[N, 3]` (not renormalized); `alpha`
    /// `[N, 1]` (clamped to ≥ 1e-4). With `h = normalize(wi + wo)`: specular
    /// `F(wi·h; η) D(h) G1(wi) G1(wo) / (4 cos θ_i)`, diffuse
    /// `T(cos θ_i) T(cos θ_o) cos θ_o / (π η² (1 - Fdr))`. Both are 0 where `n·wi ≤ 0` or
    /// `n·wo ≤ 0` (with a zero derivative: the masked rows are computed on harmless stand-in
    /// values, so no NaN leaks into the gradient). Unlike the scalar code, NaN inputs give 0.
    pub fn factors(
        &self,
        n: &Tensor,
        wi: &Tensor,
        wo: &Tensor,
        alpha: &Tensor,
    ) -> Result<TensorLobeFactors> {
        let rows = check_rows(n, 3, "n", self.dtype, &self.device)?;
        for (t, what) in [(wi, "wi"), (wo, "wo")] {
            let r = check_rows(t, 3, what, self.dtype, &self.device)?;
            ensure!(r == rows, "{what} has {r} rows, n {rows}");
        }
        let r = check_rows(alpha, 1, "alpha", self.dtype, &self.device)?;
        ensure!(r == rows, "alpha has {r} rows, n {rows}");
        let a = alpha.maximum(MIN_ALPHA)?;
        let a2 = a.sqr()?;
        let cos_i = dot(n, wi)?;
        let cos_o = dot(n, wo)?;
        let valid = cos_i.minimum(&cos_o)?.gt(0.0)?;
        let ones = cos_i.ones_like()?;
        let zeros = cos_i.zeros_like()?;
        let ci = valid.where_cond(&cos_i, &ones)?;
        let co = valid.where_cond(&cos_o, &ones)?;
        // Half vector; wi + wo cannot vanish when both are above the surface.
        let hs = (wi + wo)?;
        let hl = valid.where_cond(&hs.sqr()?.sum_keepdim(1)?.sqrt()?, &ones)?;
        let h = hs.broadcast_div(&hl)?;
        let cos_h = dot(n, &h)?;
        let sin2_h = cross_norm2(n, &h)?;
        // D = a² / (π (cos_h² a² + sin²_h)²); cos_h > 0 on valid rows.
        let s = ((cos_h.sqr()? * &a2)? + sin2_h)?;
        let d = (&a2 / s.sqr()?.affine(PI, 0.0)?)?;
        // G1(v) = 2 / (1 + √(1 + a² sin²/cos²)); v·h > 0 on valid rows (wi·h = wo·h ≥ 0).
        let g1 = |c: &Tensor, v: &Tensor| -> Result<Tensor> {
            let s2 = cross_norm2(n, v)?;
            Ok(((&a2 * s2)? / c.sqr()?)?
                .affine(1.0, 1.0)?
                .sqrt()?
                .affine(1.0, 1.0)?
                .recip()?
                .affine(2.0, 0.0)?)
        };
        let g = (g1(&ci, wi)? * g1(&co, wo)?)?;
        let i_h = valid.where_cond(&dot(wi, &h)?, &ones)?.minimum(1.0)?;
        let fr = self.fresnel(&i_h)?;
        let spec = ((fr * d)? * g)?.broadcast_div(&ci.affine(4.0, 0.0)?)?;
        let specular = valid.where_cond(&spec, &zeros)?;
        let t_i = self.external_transmittance(&ci, &a)?;
        let t_o = self.external_transmittance(&co, &a)?;
        let diff = (((self.diffuse_normalization(&a)? * t_i)? * t_o)? * &co)?;
        let diffuse = valid.where_cond(&diff, &zeros)?;
        Ok(TensorLobeFactors { diffuse, specular })
    }

    /// Unpolarized dielectric Fresnel reflectance for incidence cosines `ci` ∈ (0, 1] from
    /// outside (η ≥ 1: no total internal reflection), as `iron_core::brdf::fresnel`.
    fn fresnel(&self, ci: &Tensor) -> Result<Tensor> {
        let eta = self.eta;
        let sin2_t = ci.sqr()?.affine(-1.0 / (eta * eta), 1.0 / (eta * eta))?;
        let ct = sin2_t.affine(-1.0, 1.0)?.sqrt()?;
        let ect = ct.affine(eta, 0.0)?;
        let eci = ci.affine(eta, 0.0)?;
        let rs = ((ci - &ect)? / (ci + &ect)?)?;
        let rp = ((&eci - &ct)? / (&eci + &ct)?)?;
        Ok((rs.sqr()? + rp.sqr()?)?.affine(0.5, 0.0)?)
    }

    /// General-direction shading, for relighting: radiance towards the camera from a point light
    /// of intensity `light` (broadcastable to `[N, 1]`) at squared distance `dist2` `[N, 1]` from
    /// the surface point, with the shading directions `dirs`; albedos `kd`, `ks` `[N, 3]`,
    /// roughness `alpha` `[N, 1]`. Uses [`Self::factors`] and `E = L / (d² + 1e-10)`; linear
    /// RGB `[N, 3]` each. Shadowing is the caller's business (multiply by visibility).
    pub fn shade(
        &self,
        dirs: &ShadingDirections<'_>,
        kd: &Tensor,
        ks: &Tensor,
        alpha: &Tensor,
        light: &Tensor,
        dist2: &Tensor,
    ) -> Result<ShadedLobes> {
        let f = self.factors(dirs.n, dirs.wi, dirs.wo, alpha)?;
        self.apply(&f, kd, ks, light, dist2)
    }

    /// `E · kd · f.diffuse`, `E · ks · f.specular`.
    fn apply(
        &self,
        f: &TensorLobeFactors,
        kd: &Tensor,
        ks: &Tensor,
        light: &Tensor,
        dist2: &Tensor,
    ) -> Result<ShadedLobes> {
        let n = f.diffuse.dim(0)?;
        for (t, c, what) in [(kd, 3, "kd"), (ks, 3, "ks"), (dist2, 1, "dist2")] {
            let r = check_rows(t, c, what, self.dtype, &self.device)?;
            ensure!(r == n, "{what} has {r} rows, expected {n}");
        }
        ensure!(
            light.dtype() == self.dtype,
            "light: dtype {:?}, expected {:?}",
            light.dtype(),
            self.dtype
        );
        if light.elem_count() != 1 && light.dims() != [n, 1] {
            bail!(
                "light: expected one intensity or [N, 1], got {:?}",
                light.dims()
            );
        }
        let e = irradiance(light, dist2).context("light falloff")?;
        let ed = (&e * &f.diffuse)?;
        let es = (&e * &f.specular)?;
        Ok(ShadedLobes {
            diffuse: kd.broadcast_mul(&ed)?,
            specular: ks.broadcast_mul(&es)?,
        })
    }
}
