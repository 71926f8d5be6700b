//! The hash-grid SDF: instant-NGP's multiresolution hash encoding of x ([`crate::encodings::hash`])
//! with the raw position, [x, h(x)] (3 + L·F), decoded by a small MLP into S and the geometry
//! feature f (the `fast` preset: 1 hidden layer of 64, Softplus β = 100). The MLP's shape,
//! activation, weight normalization and geometric initialization are the `stage1.sdf` keys the
//! [`crate::SdfNetwork`] uses; the encoding's are `stage1.sdf.hash`.
//!
//! **Initialization.** Geometric initialization on the x columns and zeros on the encoding's
//! (the IDR rule of [`crate::mlp::MlpInit::Geometric`]), so S starts as ‖x‖ − r whatever the
//! table holds: the sphere start of NeuS2 and instant-nsr-pl.
//!
//! **∇ₓS by finite differences** (Neuralangelo, Li et al. 2023, §3.1, with the tetrahedral
//! stencil of instant-nsr-pl instead of central differences: four evaluations instead of six):
//! `∇ₓS ≈ Σ_i v_i S(x + h v_i) / 4h` over the tetrahedron v ∈ {(1,−1,−1), (−1,−1,1), (−1,1,−1),
//! (1,1,1)} (Σ v_i = 0 and Σ v_i v_iᵀ = 4I make it exact for linear S, error O(h²)), with
//! `h = 2c/N_a` in world units, `c` cells (`stage1.sdf.gradient_step`, 0.5 by default: half a
//! cell) of the finest active level N_a (cells are 2/N_a wide across [−1, 1]). The four extra
//! evaluations are ordinary differentiable evaluations, so a first-order backward of a loss of
//! ∇ₓS (eikonal, NeuS's cosine, the normals the colour network sees) trains the table and the
//! MLP, and the step's back-propagated gradient reaches the neighbouring cells, which smooths
//! the surface while the fine levels are young. As levels open (coarse to fine,
//! [`crate::encodings::HashGridConfig::active_levels`]) h shrinks with N_a.
//!
//! **Analytic ∇ₓS** (`stage1.sdf.gradient = "analytic"`, NeuS2's path): ∇ₓS = ∂S/∂x +
//! (∂h/∂x)ᵀ ∂S/∂h, the decoder's reverse sweep giving ∂S/∂[x, h] ([`crate::mlp`]) and
//! [`HashGrid::position_vjp`] the second product. Both are differentiable with respect to the
//! parameters (the fused backward carries the sweep's second-order terms back to h and so to
//! the table), so a first-order backward of a loss of ∇ₓS trains them exactly. One evaluation
//! per point instead of five, but no ΔS, so no curvature term, and no smoothing across cells:
//! each sample's gradient reaches only its own cells.
//!
//! **ΔS from the same stencil**, for Neuralangelo's curvature term
//! ([`crate::losses::curvature_loss`]): Taylor-expanding, `Σ_i S(x + h v_i) = 4 S(x) +
//! h ∇S·Σ v_i + (h²/2) Σ v_iᵀ H v_i + O(h³) = 4 S(x) + 2h² tr H + O(h³)`, so `ΔS ≈ (Σ_i S_i −
//! 4 S_0) / 2h²`, exact for a quadratic S; the error is O(h) (the tetrahedron's third moment
//! Σ v_x v_y v_z does not vanish), which a regularizer tolerates. It costs nothing: the five
//! values are those of ∇ₓS.

use candle_core::{DType, Device, Result, Tensor, Var};

use crate::SdfConfig;
use crate::encodings::HashGrid;
use crate::fields::sdf::SdfGradient;
use crate::fields::{Field, SdfField, SdfOutput, SdfRequest, check_rows};
use crate::mlp::{Mlp, MlpBackend, MlpParams, MlpRequest};
use crate::params::{NamedVar, ParamKind, Parameters};

/// The stencil of the finite-difference ∇ₓS (module docs).
pub const TETRAHEDRON: [[f64; 3]; 4] = [
    [1.0, -1.0, -1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, 1.0, -1.0],
    [1.0, 1.0, 1.0],
];

/// The hash-grid SDF (module docs).
pub struct HashSdf {
    cfg: SdfConfig,
    grid: HashGrid,
    /// The table `[E, F]`, parameter `<prefix>.hash.table`.
    table: Var,
    table_name: String,
    mlp: Mlp,
    /// Levels in use ([`SdfField::set_iteration`]); all of them until a trainer sets it.
    active: usize,
}

/// The parameter values of one step of a [`HashSdf`].
#[derive(Clone)]
pub struct HashSdfParams {
    /// The table's values.
    pub table: Tensor,
    /// The decoder's.
    pub mlp: MlpParams,
    /// The levels in use.
    pub active: usize,
}

impl HashSdf {
    /// Builds the field with parameters `<prefix>.hash.table` and `<prefix>.lin<l>.…`, initialized
    /// from `seed`, its decoder evaluated by `backend`.
    pub fn new(
        prefix: &str,
        cfg: &SdfConfig,
        backend: MlpBackend,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> anyhow::Result<Self> {
        cfg.validate_gradient_step("stage1.sdf")?;
        let grid = HashGrid::new(&cfg.hash)?;
        let table_name = format!("{prefix}.hash.table");
        let table = Var::from_tensor(&grid.init_table(&table_name, seed, dtype, device)?)?;
        let mlp = cfg.build_mlp(prefix, backend, seed, dtype, device)?;
        Ok(Self {
            active: cfg.hash.levels,
            cfg: cfg.clone(),
            grid,
            table,
            table_name,
            mlp,
        })
    }

    /// The encoding's geometry.
    pub fn grid(&self) -> &HashGrid {
        &self.grid
    }

    /// The levels in use.
    pub fn active_levels(&self) -> usize {
        self.active
    }

    /// The finite-difference step h of `params` (module docs), in world units: `gradient_step`
    /// cells of the finest active level, whose cells are 2/N_a wide.
    pub fn gradient_step(&self, params: &HashSdfParams) -> f64 {
        let res = self.grid.resolutions();
        2.0 * self.cfg.gradient_step / f64::from(res[params.active.clamp(1, res.len()) - 1])
    }

    /// S (and f) at x with the exact ∇ₓS (module docs, "Analytic ∇ₓS"): the decoder's reverse
    /// sweep gives ∂S/∂[x, h] and the encoding's vector-Jacobian product carries its h-part to
    /// x.
    fn eval_analytic(
        &self,
        params: &HashSdfParams,
        x: &Tensor,
        request: SdfRequest,
    ) -> Result<SdfOutput> {
        let mlp_request = MlpRequest {
            outputs: self.cfg.head_outputs(request),
            input_grad: Some(0),
        };
        let out = self
            .mlp
            .eval(&params.mlp, &self.input(params, x)?, mlp_request)?;
        let g = out
            .input_grad
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("MLP input gradient missing".into()))?;
        let width = self.grid.out_dim();
        let through_encoding =
            self.grid
                .position_vjp(x, &params.table, &g.narrow(1, 3, width)?, params.active)?;
        let gradient = (g.narrow(1, 0, 3)? + through_encoding)?;
        SdfOutput::from_head(&out.y, self.cfg.feature_size, request, Some(gradient))
    }

    /// The decoder's input [x, h(x)] `[N, 3 + L·F]`.
    fn input(&self, params: &HashSdfParams, x: &Tensor) -> Result<Tensor> {
        let enc = self.grid.encode(x, &params.table, params.active)?;
        Tensor::cat(&[&x.detach(), &enc], 1)
    }
}

impl Field for HashSdf {
    type Params = HashSdfParams;

    fn params(&self) -> Result<HashSdfParams> {
        Ok(HashSdfParams {
            table: self.table.as_tensor().clone(),
            mlp: self.mlp.params()?,
            active: self.active,
        })
    }

    fn detached(&self, params: &HashSdfParams) -> Result<HashSdfParams> {
        Ok(HashSdfParams {
            table: params.table.detach(),
            mlp: params.mlp.detached(&self.mlp)?,
            active: params.active,
        })
    }
}

impl SdfField for HashSdf {
    fn feature_size(&self) -> usize {
        self.cfg.feature_size
    }

    fn dtype_device(&self) -> (DType, Device) {
        self.mlp.dtype_device()
    }

    /// S (and f) at x; ∇ₓS by finite differences: one evaluation of the 5N points
    /// [x, x + h v_i] (module docs).
    fn eval(&self, params: &HashSdfParams, x: &Tensor, request: SdfRequest) -> Result<SdfOutput> {
        let n = check_rows("SDF input", x, None, 3)?;
        let x = x.detach();
        let mlp_request = MlpRequest {
            outputs: self.cfg.head_outputs(request),
            input_grad: None,
        };
        if !request.gradient {
            let input = self.input(params, &x)?;
            let y = self.mlp.eval(&params.mlp, &input, mlp_request)?.y;
            return SdfOutput::from_head(&y, self.cfg.feature_size, request, None);
        }
        if self.cfg.gradient == SdfGradient::Analytic {
            return self.eval_analytic(params, &x, request);
        }
        let h = self.gradient_step(params);
        let (dtype, device) = (x.dtype(), x.device().clone());
        let mut points = vec![x.clone()];
        for v in TETRAHEDRON {
            let step = Tensor::from_vec(v.map(|c| c * h).to_vec(), (1, 3), &device)?;
            points.push(x.broadcast_add(&step.to_dtype(dtype)?)?);
        }
        let all = Tensor::cat(&points, 0)?;
        let y = self
            .mlp
            .eval(&params.mlp, &self.input(params, &all)?, mlp_request)?
            .y;
        let s = y.narrow(1, 0, 1)?;
        // Σ_i v_i S_i as one product: [S_0 … S_3] `[N, 4]` times V `[4, 3]`.
        let corners = Tensor::cat(
            &(1..=4)
                .map(|i| s.narrow(0, i * n, n))
                .collect::<Result<Vec<_>>>()?,
            1,
        )?;
        let v = Tensor::from_vec(TETRAHEDRON.concat(), (4, 3), &device)?.to_dtype(dtype)?;
        let gradient = (corners.matmul(&v)? * (0.25 / h))?;
        let centre = y.narrow(0, 0, n)?;
        // ΔS ≈ (Σ_i S_i − 4 S_0) / 2h² (module docs).
        let laplacian =
            ((corners.sum_keepdim(1)? - (s.narrow(0, 0, n)? * 4.0)?)? * (0.5 / (h * h)))?;
        Ok(SdfOutput {
            laplacian: Some(laplacian),
            ..SdfOutput::from_head(&centre, self.cfg.feature_size, request, Some(gradient))?
        })
    }

    fn set_iteration(&mut self, iteration: u64) {
        self.active = self.cfg.hash.active_levels(iteration);
    }

    fn level_refinement(&self) -> f64 {
        let res = self.grid.resolutions();
        f64::from(res[self.active.clamp(1, res.len()) - 1]) / f64::from(res[0])
    }
}

impl Parameters for HashSdf {
    fn named_vars(&self) -> Vec<NamedVar> {
        let mut v = vec![NamedVar {
            name: self.table_name.clone(),
            var: self.table.clone(),
            kind: ParamKind::Table,
        }];
        v.extend(self.mlp.named_vars());
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;
    use crate::fields::SdfFieldKind;
    use crate::params::HostRng;
    use crate::params::testing::check_gradients;

    fn config() -> SdfConfig {
        let mut cfg = RunConfig::paper().stage1.sdf;
        cfg.field = SdfFieldKind::Hash;
        cfg.hidden_layers = 1;
        cfg.width = 16;
        cfg.skips = vec![];
        cfg.feature_size = 4;
        cfg.hash.levels = 4;
        cfg.hash.log2_table = 10;
        cfg.hash.min_resolution = 4;
        cfg.hash.max_resolution = 32;
        cfg.hash.init_scale = 0.3;
        cfg.hash.start_levels = 2;
        cfg.hash.level_every = 100;
        cfg
    }

    fn field(dtype: DType) -> HashSdf {
        HashSdf::new("sdf", &config(), MlpBackend::Fused, 3, dtype, &Device::Cpu).unwrap()
    }

    /// S of `f` at `pts` with the values `p`, alone (no stencil).
    fn values(f: &HashSdf, p: &HashSdfParams, pts: &Tensor) -> Vec<f64> {
        f.eval(p, pts, SdfRequest::VALUE)
            .unwrap()
            .sdf
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// A loss of S, f and ∇ₓS (eikonal-like) at `x`, plus `laplacian_weight` times Σ (ΔS)²
    /// where the weight is not 0.
    fn test_loss(f: &HashSdf, x: &Tensor, laplacian_weight: f64) -> Tensor {
        let out = f.eval(&f.params().unwrap(), x, SdfRequest::ALL).unwrap();
        let g = out.gradient.unwrap();
        let norm = g.sqr().unwrap().sum_keepdim(1).unwrap().sqrt().unwrap();
        let eik = (norm - 1.0).unwrap().sqr().unwrap().sum_all().unwrap();
        let s = out.sdf.sqr().unwrap().sum_all().unwrap();
        let feat = out.feature.unwrap().sum_all().unwrap();
        let loss = ((eik + s).unwrap() + feat).unwrap();
        if laplacian_weight == 0.0 {
            return loss;
        }
        let lap = out.laplacian.unwrap().sqr().unwrap().sum_all().unwrap();
        (loss + lap.affine(laplacian_weight, 0.0).unwrap()).unwrap()
    }

    /// `pts + h v` for the stencil's direction `v`.
    fn shifted(pts: &Tensor, v: [f64; 3], h: f64) -> Tensor {
        let step = Tensor::from_vec(v.map(|c| c * h).to_vec(), (1, 3), &Device::Cpu).unwrap();
        pts.broadcast_add(&step).unwrap()
    }

    #[test]
    fn starts_as_a_sphere_and_opens_levels_coarse_to_fine() {
        // The `fast` preset's decoder width; the table's ±1e-4 cannot move S.
        let cfg = SdfConfig {
            width: 64,
            hash: crate::encodings::HashGridConfig {
                init_scale: 1e-4,
                ..config().hash
            },
            ..config()
        };
        let mut f =
            HashSdf::new("sdf", &cfg, MlpBackend::Fused, 3, DType::F64, &Device::Cpu).unwrap();
        let x = HostRng::for_param(1, "x")
            .uniform_tensor(&[400, 3], -0.9, 0.9, DType::F64, &Device::Cpu)
            .unwrap();
        let s: Vec<f64> = f
            .eval(&f.params_detached().unwrap(), &x, SdfRequest::VALUE)
            .unwrap()
            .sdf
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let xs: Vec<Vec<f64>> = x.to_vec2().unwrap();
        let mut sq = 0.0;
        for (p, s) in xs.iter().zip(&s) {
            let norm = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            sq += (s - (norm - cfg.init_radius)).powi(2);
            if norm < 0.3 {
                assert!(*s < 0.0, "inside at |x| = {norm}: S = {s}");
            }
            if norm > 0.8 {
                assert!(*s > 0.0, "outside at |x| = {norm}: S = {s}");
            }
        }
        let rms = (sq / s.len() as f64).sqrt();
        assert!(rms < 0.2, "rms deviation from the sphere {rms}");
        assert_eq!(f.active_levels(), 4);
        // Resolutions 4, 8, 16, 32 (growth 2): N_a / N_0 is 2^(active − 1).
        assert_eq!(f.level_refinement(), 8.0);
        f.set_iteration(0);
        assert_eq!(f.active_levels(), 2);
        assert_eq!(f.level_refinement(), 2.0);
        f.set_iteration(150);
        assert_eq!((f.active_levels(), f.level_refinement()), (3, 4.0));
        f.set_iteration(250);
        assert_eq!(f.active_levels(), 4);
        assert_eq!(f.level_refinement(), 8.0);
    }

    /// ∇ₓS is the tetrahedral difference of S with the documented step, and it is exact for a
    /// linear S.
    #[test]
    fn gradient_is_the_tetrahedral_difference() {
        let mut f = field(DType::F64);
        f.set_iteration(0);
        let p = f.params_detached().unwrap();
        let h = f.gradient_step(&p);
        assert_eq!(h, 1.0 / f64::from(f.grid().resolutions()[1]));
        // `gradient_step` cells of the finest active level (cells 2/N_a wide).
        let whole = SdfConfig {
            gradient_step: 1.0,
            ..config()
        };
        let mut g1 = HashSdf::new(
            "sdf",
            &whole,
            MlpBackend::Fused,
            3,
            DType::F64,
            &Device::Cpu,
        )
        .unwrap();
        g1.set_iteration(0);
        assert_eq!(g1.gradient_step(&g1.params_detached().unwrap()), 2.0 * h);
        let zero = SdfConfig {
            gradient_step: 0.0,
            ..config()
        };
        assert!(
            HashSdf::new("sdf", &zero, MlpBackend::Fused, 3, DType::F64, &Device::Cpu).is_err()
        );
        // A config with such a step is refused when it is resolved, naming the key.
        let e = RunConfig::resolve(RunConfig::paper_document(), &["stage1.sdf.gradient_step=0"])
            .unwrap_err();
        assert!(format!("{e:#}").contains("sdf.gradient_step"), "{e:#}");
        let x = HostRng::for_param(2, "x")
            .uniform_tensor(&[50, 3], -0.8, 0.8, DType::F64, &Device::Cpu)
            .unwrap();
        let out = f.eval(&p, &x, SdfRequest::ALL).unwrap();
        let g: Vec<Vec<f64>> = out.gradient.unwrap().to_vec2().unwrap();
        let s_at = |pts: &Tensor| values(&f, &p, pts);
        let s0 = s_at(&x);
        let s_ref: Vec<f64> = out.sdf.flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in s0.iter().zip(&s_ref) {
            // S alone and S with the feature take different product blockings.
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        let mut expected = vec![[0.0; 3]; 50];
        for v in TETRAHEDRON {
            let sv = s_at(&shifted(&x, v, h));
            for i in 0..50 {
                for d in 0..3 {
                    expected[i][d] += v[d] * sv[i] / (4.0 * h);
                }
            }
        }
        for i in 0..50 {
            for d in 0..3 {
                let e = expected[i][d];
                assert!((g[i][d] - e).abs() < 1e-9, "{i} {d}: {} vs {e}", g[i][d]);
            }
        }
        // The stencil is exact for a linear function: Σ v_i (a·v_i) / 4 = a.
        let a = [0.3, -1.2, 0.7];
        for d in 0..3 {
            let sum: f64 = TETRAHEDRON
                .iter()
                .map(|v| v[d] * (a[0] * v[0] + a[1] * v[1] + a[2] * v[2]))
                .sum();
            assert!((sum / 4.0 - a[d]).abs() < 1e-15);
        }
        let feature = out.feature.unwrap();
        assert_eq!(feature.dims(), &[50, 4]);
    }

    /// ΔS is `(Σ_i S(x + h v_i) − 4 S(x)) / 2h²` of the field's own values, and that stencil is
    /// exact for a quadratic.
    #[test]
    fn laplacian_is_the_tetrahedral_second_difference() {
        let mut f = field(DType::F64);
        f.set_iteration(150);
        let p = f.params_detached().unwrap();
        let h = f.gradient_step(&p);
        let x = HostRng::for_param(5, "x")
            .uniform_tensor(&[40, 3], -0.8, 0.8, DType::F64, &Device::Cpu)
            .unwrap();
        let s_at = |pts: &Tensor| values(&f, &p, pts);
        let out = f.eval(&p, &x, SdfRequest::GRADIENT).unwrap();
        let lap: Vec<f64> = out
            .laplacian()
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut expected: Vec<f64> = s_at(&x).iter().map(|s| -4.0 * s).collect();
        for v in TETRAHEDRON {
            for (e, s) in expected.iter_mut().zip(s_at(&shifted(&x, v, h))) {
                *e += s;
            }
        }
        for (l, e) in lap.iter().zip(&expected) {
            let e = e / (2.0 * h * h);
            assert!((l - e).abs() < 1e-6 * e.abs().max(1.0), "{l} vs {e}");
        }
        // Exact for S = xᵀAx/2 + b·x + c, whose Laplacian is tr A.
        let a = [[0.7, 0.2, -0.4], [0.2, -1.1, 0.3], [-0.4, 0.3, 2.5]];
        let quad = |p: [f64; 3]| -> f64 {
            let mut q = 0.4 * p[0] - 0.2 * p[1] + 0.9 * p[2] + 0.3;
            for i in 0..3 {
                for j in 0..3 {
                    q += 0.5 * a[i][j] * p[i] * p[j];
                }
            }
            q
        };
        let (x0, hq) = ([0.3, -0.2, 0.5], 0.05);
        let sum: f64 = TETRAHEDRON
            .iter()
            .map(|v| quad([x0[0] + hq * v[0], x0[1] + hq * v[1], x0[2] + hq * v[2]]))
            .sum();
        let estimate = (sum - 4.0 * quad(x0)) / (2.0 * hq * hq);
        assert!((estimate - (0.7 - 1.1 + 2.5)).abs() < 1e-9, "{estimate}");
        // No Laplacian without the gradient.
        assert!(
            f.eval(&p, &x, SdfRequest::VALUE)
                .unwrap()
                .laplacian
                .is_none()
        );
    }

    /// With `gradient = "analytic"` ∇ₓS is the field's exact gradient (central differences of S
    /// with a tiny step), there is no ΔS, and the parameter gradients of a loss of S, f and
    /// ∇ₓS match finite differences: the table's through both h(x) and the encoding's Jacobian.
    #[test]
    fn analytic_gradient_is_exact_with_exact_parameter_gradients() {
        let cfg = SdfConfig {
            gradient: SdfGradient::Analytic,
            ..config()
        };
        let mut f =
            HashSdf::new("sdf", &cfg, MlpBackend::Fused, 3, DType::F64, &Device::Cpu).unwrap();
        f.set_iteration(150);
        let p = f.params_detached().unwrap();
        let x = HostRng::for_param(6, "x")
            .uniform_tensor(&[40, 3], -0.8, 0.8, DType::F64, &Device::Cpu)
            .unwrap();
        let out = f.eval(&p, &x, SdfRequest::ALL).unwrap();
        assert!(out.laplacian.is_none());
        let g: Vec<Vec<f64>> = out.gradient.unwrap().to_vec2().unwrap();
        let eps = 1e-7;
        for d in 0..3 {
            let mut v = [0.0; 3];
            v[d] = 1.0;
            let plus = values(&f, &p, &shifted(&x, v, eps));
            let minus = values(&f, &p, &shifted(&x, v, -eps));
            for i in 0..40 {
                let fd = (plus[i] - minus[i]) / (2.0 * eps);
                assert!(
                    (g[i][d] - fd).abs() < 1e-5 * (1.0 + fd.abs()),
                    "{i} {d}: {} vs {fd}",
                    g[i][d]
                );
            }
        }
        let checked = check_gradients(&f.named_vars(), || test_loss(&f, &x, 0.0), 12, 1e-6, 1e-5);
        assert!(checked > 20, "{checked} non-zero gradients checked");
        // The curvature term needs ΔS: refused with the analytic gradient, naming the key.
        let over = [
            "stage1.sdf.gradient=\"analytic\"",
            "stage1.train.curvature_weight=5e-4",
        ];
        let e = RunConfig::resolve(RunConfig::builtin("fast").unwrap(), &over).unwrap_err();
        assert!(format!("{e:#}").contains("stage1.sdf.gradient"), "{e:#}");
    }

    /// The parameter gradients of a loss of S, f, ∇ₓS (eikonal-like) and ΔS against finite
    /// differences of the loss, for table entries and decoder weights.
    #[test]
    fn parameter_gradients_match_finite_differences() {
        let mut f = field(DType::F64);
        f.set_iteration(150);
        let x = HostRng::for_param(4, "x")
            .uniform_tensor(&[30, 3], -0.7, 0.7, DType::F64, &Device::Cpu)
            .unwrap();
        let checked = check_gradients(&f.named_vars(), || test_loss(&f, &x, 1e-4), 12, 1e-6, 1e-5);
        assert!(checked > 20, "{checked} non-zero gradients checked");
    }
}
