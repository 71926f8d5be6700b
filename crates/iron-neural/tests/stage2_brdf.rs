//! The tensor roughplastic against its oracle, the scalar `iron_core::brdf::RoughPlastic`:
//! values (f64 and f32), table lookups and their gradients, and gradients of the shading by
//! finite differences.

use anyhow::Result;
use candle_core::{DType, Device, Tensor, Var};
use iron_core::brdf::RoughPlastic;
use iron_neural::brdf::{
    COS_MAX, COS_MIN, ShadingDirections, TensorRoughPlastic, gamma_encode, irradiance,
};
use iron_neural::params::HostRng;

const DEV: Device = Device::Cpu;

fn col(v: &[f64], dtype: DType) -> Result<Tensor> {
    Ok(Tensor::from_vec(v.to_vec(), (v.len(), 1), &DEV)?.to_dtype(dtype)?)
}

fn rows3(v: &[[f64; 3]], dtype: DType) -> Result<Tensor> {
    let flat: Vec<f64> = v.iter().flatten().copied().collect();
    Ok(Tensor::from_vec(flat, (v.len(), 3), &DEV)?.to_dtype(dtype)?)
}

fn host(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
}

/// Relative error with a floor on the denominator.
fn rel(a: f64, b: f64, floor: f64) -> f64 {
    (a - b).abs() / b.abs().max(floor)
}

/// Cosines over the whole range: uniform, grazing, near and beyond the clamps, and the table's
/// cosine nodes.
fn cosines(rng: &mut HostRng, n: usize) -> Vec<f64> {
    let mut c: Vec<f64> = (0..n).map(|_| rng.uniform(0.0, 1.0)).collect();
    c.extend([
        -0.3, 0.0, 1e-7, 1e-5, 1.2e-5, 3e-5, 1e-4, 1e-3, 0.01, 0.5, 0.9999, 0.99999, 0.999995, 1.0,
    ]);
    for j in [1usize, 2, 5, 50, 98, 99] {
        let cj = (j as f64 / 99.0).powi(4);
        c.extend([cj, cj * (1.0 + 1e-7), cj * (1.0 - 1e-7)]);
    }
    c
}

/// Roughness over the whole range: uniform in the warped coordinate, the clamps, both ends of
/// the table and values at / just around its nodes.
fn roughnesses(rng: &mut HostRng, n: usize, rp: &RoughPlastic) -> Vec<f64> {
    let mut a: Vec<f64> = (0..n)
        .map(|_| 4.5 * rng.uniform(0.0, 1.0).powi(4))
        .collect();
    a.extend([
        0.0, -0.2, 1e-5, 1e-4, 1.5e-4, 0.01, 0.5, 1.0, 3.99, 4.0, 4.3,
    ]);
    for i in [1usize, 2, 10, 30, 48, 49] {
        let ai = rp.tables().alpha_at(i);
        a.extend([ai, ai * (1.0 + 1e-7), ai * (1.0 - 1e-7)]);
    }
    a
}

/// Pairs every cosine with a roughness (cycling), so all special values meet.
fn grid(rng: &mut HostRng, rp: &RoughPlastic) -> (Vec<f64>, Vec<f64>) {
    let cs = cosines(rng, 400);
    let al = roughnesses(rng, 300, rp);
    let mut c = Vec::new();
    let mut a = Vec::new();
    for (k, &ck) in cs.iter().enumerate() {
        c.push(ck);
        a.push(al[k % al.len()]);
    }
    for (k, &ak) in al.iter().enumerate() {
        c.push(cs[(7 * k + 3) % cs.len()]);
        a.push(ak);
    }
    (c, a)
}

fn random_rgb(rng: &mut HostRng, n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.uniform(0.0, 1.0)))
        .collect()
}

#[test]
fn tables_match_scalar_values_and_gradients() -> Result<()> {
    let rp = RoughPlastic::iron();
    let t = TensorRoughPlastic::new(&rp, DType::F64, &DEV)?;
    let mut rng = HostRng::for_param(1, "tables");
    let (mut c, mut a) = grid(&mut rng, &rp);
    // Strictly inside the table's domain for gradient comparisons (clamped sides have 0
    // derivative in both; exact ends split candle's clamp gradient).
    for (ck, ak) in c.iter_mut().zip(a.iter_mut()) {
        *ck = ck.clamp(1e-5, 0.9999999);
        *ak = ak.clamp(1e-4, 3.9999999);
    }
    let cv = Var::from_tensor(&col(&c, DType::F64)?)?;
    let av = Var::from_tensor(&col(&a, DType::F64)?)?;
    let ext = t.external_transmittance(cv.as_tensor(), av.as_tensor())?;
    let dif = t.internal_diffuse(av.as_tensor())?;
    let g = (ext.sum_all()? + dif.sum_all()?)?.backward()?;
    let gc = host(g.get(cv.as_tensor()).unwrap())?;
    let ga = host(g.get(av.as_tensor()).unwrap())?;
    let (ev, dv) = (host(&ext)?, host(&dif)?);
    let (mut worst_v, mut worst_gc, mut worst_ga) = (0.0f64, 0.0f64, 0.0f64);
    for k in 0..c.len() {
        let (v, dc, da) = rp.tables().external_value_and_gradient(c[k], a[k]);
        let (d, dd) = rp.tables().internal_diffuse_value_and_gradient(a[k]);
        worst_v = worst_v.max(rel(ev[k], v, 1e-12)).max(rel(dv[k], d, 1e-12));
        worst_gc = worst_gc.max((gc[k] - dc).abs() / dc.abs().max(1.0));
        worst_ga = worst_ga.max((ga[k] - (da + dd)).abs() / (da + dd).abs().max(1.0));
    }
    println!("f64 tables: value rel {worst_v:.2e}, dT/dc {worst_gc:.2e}, d/dα {worst_ga:.2e}");
    assert!(worst_v < 1e-10, "table values off by {worst_v}");
    assert!(worst_gc < 1e-8, "dT/dcos off by {worst_gc}");
    assert!(worst_ga < 1e-8, "dT/dalpha off by {worst_ga}");

    // Clamped outside the domain, like the scalar lookups.
    let c2 = [-0.5, 0.0, 1.0, 1.5];
    let a2 = [5.0, 4.0, 0.0, -1.0];
    let ext = host(&t.external_transmittance(&col(&c2, DType::F64)?, &col(&a2, DType::F64)?)?)?;
    let fdr = host(&t.fdr(&col(&a2, DType::F64)?)?)?;
    for k in 0..4 {
        assert!((ext[k] - rp.tables().external(c2[k], a2[k])).abs() < 1e-12);
        assert!((fdr[k] - rp.tables().fdr(a2[k])).abs() < 1e-12);
    }
    Ok(())
}

struct Case {
    c: Vec<f64>,
    a: Vec<f64>,
    kd: Vec<[f64; 3]>,
    ks: Vec<[f64; 3]>,
    light: f64,
    d2: Vec<f64>,
}

fn collocated_case(seed: u64, rp: &RoughPlastic) -> Case {
    let mut rng = HostRng::for_param(seed, "collocated");
    let (c, a) = grid(&mut rng, rp);
    let n = c.len();
    Case {
        kd: random_rgb(&mut rng, n),
        ks: random_rgb(&mut rng, n),
        light: rng.uniform(5.0, 40.0),
        d2: (0..n).map(|_| rng.uniform(1.0, 9.0)).collect(),
        c,
        a,
    }
}

/// Worst relative errors (diffuse, specular) of the tensor collocated shading against the
/// scalar oracle on `case` (inputs as given; the oracle in f64).
fn collocated_errors(rp: &RoughPlastic, case: &Case, dtype: DType) -> Result<(f64, f64)> {
    let t = TensorRoughPlastic::new(rp, dtype, &DEV)?;
    let light = Tensor::new(&[case.light], &DEV)?.to_dtype(dtype)?;
    let out = t.shade_collocated(
        &col(&case.c, dtype)?,
        &rows3(&case.kd, dtype)?,
        &rows3(&case.ks, dtype)?,
        &col(&case.a, dtype)?,
        &light,
        &col(&case.d2, dtype)?,
    )?;
    let (d, s) = (host(&out.diffuse)?, host(&out.specular)?);
    let (mut wd, mut ws) = (0.0f64, 0.0f64);
    for k in 0..case.c.len() {
        let e = case.light / (case.d2[k] + 1e-10);
        let l = rp.eval_collocated(case.c[k], case.kd[k], case.ks[k], case.a[k]);
        for ch in 0..3 {
            wd = wd.max(rel(d[3 * k + ch], e * l.diffuse[ch], 1e-30));
            ws = ws.max(rel(s[3 * k + ch], e * l.specular[ch], 1e-30));
        }
    }
    Ok((wd, ws))
}

#[test]
fn collocated_matches_scalar_f64() -> Result<()> {
    let rp = RoughPlastic::iron();
    let case = collocated_case(2, &rp);
    let (wd, ws) = collocated_errors(&rp, &case, DType::F64)?;
    println!(
        "f64 collocated ({} points): diffuse rel {wd:.2e}, specular rel {ws:.2e}",
        case.c.len()
    );
    assert!(wd < 1e-10 && ws < 1e-10, "diffuse {wd}, specular {ws}");
    Ok(())
}

#[test]
fn collocated_matches_scalar_f32() -> Result<()> {
    let rp = RoughPlastic::iron();
    let mut case = collocated_case(3, &rp);
    // The oracle sees exactly the f32 inputs. The clamp constants themselves round in f32
    // (0.99999f32 = 0.99998999…, 1e-5f32 = 0.99999997e-5): cosines are given already clamped
    // in f32, so both sides evaluate the same c.
    let f = |v: f64| v as f32 as f64;
    for c in &mut case.c {
        *c = (*c as f32).clamp(COS_MIN as f32, COS_MAX as f32) as f64;
        *c = c.max(COS_MIN); // 1e-5f32 < 1e-5: the f64 oracle would raise it
    }
    for c in &mut case.c {
        *c = f(*c);
    }
    for a in &mut case.a {
        *a = f(*a);
    }
    for v in case.kd.iter_mut().chain(case.ks.iter_mut()) {
        *v = v.map(f);
    }
    case.light = f(case.light);
    for d in &mut case.d2 {
        *d = f(*d);
    }
    let (wd, ws) = collocated_errors(&rp, &case, DType::F32)?;
    println!("f32 collocated: diffuse rel {wd:.2e}, specular rel {ws:.2e}");
    assert!(wd < 1e-5 && ws < 1e-5, "diffuse {wd}, specular {ws}");
    Ok(())
}

/// Σ w · (diffuse + specular) of the collocated shading, with fixed weights `w` per entry.
fn collocated_objective(
    t: &TensorRoughPlastic,
    vars: &[Tensor; 5],
    d2: &Tensor,
    w: &Tensor,
) -> Result<Tensor> {
    let [c, a, kd, ks, l] = vars;
    let out = t.shade_collocated(c, kd, ks, a, l, d2)?;
    Ok((out.rgb()? * w)?.sum_all()?)
}

#[test]
fn collocated_gradients_match_finite_differences() -> Result<()> {
    let rp = RoughPlastic::iron();
    let t = TensorRoughPlastic::new(&rp, DType::F64, &DEV)?;
    let mut rng = HostRng::for_param(4, "grad");
    // Away from the clamps (there both sides are flat), but grazing and glossy included.
    let (mut c, mut a) = grid(&mut rng, &rp);
    for (ck, ak) in c.iter_mut().zip(a.iter_mut()) {
        *ck = ck.clamp(2e-5, 0.9999);
        *ak = ak.clamp(2e-4, 3.99);
    }
    let n = c.len();
    let kd = random_rgb(&mut rng, n);
    let ks = random_rgb(&mut rng, n);
    let d2 = col(
        &(0..n).map(|_| rng.uniform(1.0, 9.0)).collect::<Vec<_>>(),
        DType::F64,
    )?;
    let w = rows3(&random_rgb(&mut rng, n), DType::F64)?;
    let light = 17.0;
    let x0: [Tensor; 5] = [
        col(&c, DType::F64)?,
        col(&a, DType::F64)?,
        rows3(&kd, DType::F64)?,
        rows3(&ks, DType::F64)?,
        Tensor::new(&[light], &DEV)?,
    ];
    let vars: Vec<Var> = x0.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let vt: [Tensor; 5] = std::array::from_fn(|k| vars[k].as_tensor().clone());
    let g = collocated_objective(&t, &vt, &d2, &w)?.backward()?;
    let grads: Vec<Vec<f64>> = vt
        .iter()
        .map(|v| host(g.get(v).unwrap()))
        .collect::<Result<_>>()?;
    // Rows are independent: perturbing a whole column at once gives every row's partial
    // derivative from the per-row objective; the per-row objective is Σ_ch w (d + s).
    let per_row = |x: &[Tensor; 5]| -> Result<Vec<f64>> {
        let out = t.shade_collocated(&x[0], &x[2], &x[3], &x[1], &x[4], &d2)?;
        host(&(out.rgb()? * &w)?.sum_keepdim(1)?)
    };
    let f0 = per_row(&x0)?;
    let names = ["cos", "alpha", "kd", "ks", "light"];
    for k in 0..5 {
        let width = x0[k].dim(x0[k].rank() - 1)?;
        let entries = if k == 4 { 1 } else { width };
        for e in 0..entries {
            // Relative steps for the multiplicatively-warped cos and alpha.
            let base = host(&x0[k])?;
            let step: Vec<f64> = base
                .iter()
                .enumerate()
                .map(|(i, &v)| {
                    let on = k == 4 || i % width == e;
                    if !on {
                        0.0
                    } else if k == 0 {
                        // The glossy peak varies on the scale 1 - c near c = 1.
                        1e-6 * v.min(1.0 - v)
                    } else if k == 1 {
                        1e-6 * v
                    } else {
                        // Linear in the albedos and the light: a large step is exact.
                        1e-2
                    }
                })
                .collect();
            let shift = |s: f64| -> Result<[Tensor; 5]> {
                let mut x = x0.clone();
                let v: Vec<f64> = base.iter().zip(&step).map(|(b, h)| b + s * h).collect();
                x[k] = Tensor::from_vec(v, x0[k].dims(), &DEV)?;
                Ok(x)
            };
            let (fp, fm) = (per_row(&shift(1.0)?)?, per_row(&shift(-1.0)?)?);
            let mut worst = 0.0f64;
            if k == 4 {
                let fd: f64 = fp.iter().zip(&fm).map(|(p, m)| p - m).sum::<f64>() / 2e-2;
                worst = rel(grads[4][0], fd, 1e-8);
            } else {
                for r in 0..n {
                    let h = step[r * width + e];
                    let fd = (fp[r] - fm[r]) / (2.0 * h);
                    let an = grads[k][r * width + e];
                    // Relative, with a floor at 1e-6 of the row's value per unit of the
                    // (relative) variable, where the derivative itself nearly vanishes.
                    // FD round-off is about 1e-16 |f| / h; the floor is 1e6 times that.
                    let floor = 1e-10 * f0[r].abs() / h.abs();
                    worst = worst.max((an - fd).abs() / fd.abs().max(floor));
                }
            }
            println!("d/d{}[{e}]: worst rel vs FD {worst:.2e}", names[k]);
            assert!(worst < 1e-5, "d/d{} off by {worst}", names[k]);
        }
    }

    // Against the scalar oracle: central differences of RoughPlastic::eval_collocated in cos and
    // alpha (no tensor code involved).
    let (mut wc, mut wa) = (0.0f64, 0.0f64);
    let wv = host(&w)?;
    for r in 0..n {
        let e = light / (host(&d2)?[r] + 1e-10);
        let f = |cc: f64, aa: f64| -> f64 {
            let l = rp.eval_collocated(cc, kd[r], ks[r], aa).total();
            e * (0..3).map(|ch| wv[3 * r + ch] * l[ch]).sum::<f64>()
        };
        let (hc, ha) = (1e-6 * c[r].min(1.0 - c[r]), 1e-6 * a[r]);
        let fdc = (f(c[r] + hc, a[r]) - f(c[r] - hc, a[r])) / (2.0 * hc);
        let fda = (f(c[r], a[r] + ha) - f(c[r], a[r] - ha)) / (2.0 * ha);
        let v = f(c[r], a[r]);
        wc = wc.max((grads[0][r] - fdc).abs() / fdc.abs().max(1e-12 * v / hc));
        wa = wa.max((grads[1][r] - fda).abs() / fda.abs().max(1e-6 * v / a[r]));
    }
    println!("vs scalar-oracle FD: d/dcos {wc:.2e}, d/dalpha {wa:.2e}");
    assert!(wc < 1e-5 && wa < 1e-5, "cos {wc}, alpha {wa}");
    Ok(())
}

#[test]
fn collocated_f32_gradients_track_f64() -> Result<()> {
    let rp = RoughPlastic::iron();
    let mut rng = HostRng::for_param(5, "grad32");
    let (mut c, mut a) = grid(&mut rng, &rp);
    for (ck, ak) in c.iter_mut().zip(a.iter_mut()) {
        *ck = (ck.clamp(2e-5, 0.9999) as f32) as f64;
        *ak = (ak.clamp(2e-4, 3.99) as f32) as f64;
    }
    let n = c.len();
    let kd = random_rgb(&mut rng, n)
        .iter()
        .map(|v| v.map(|x| x as f32 as f64))
        .collect::<Vec<_>>();
    let ks = kd.iter().map(|v| [v[2], v[0], v[1]]).collect::<Vec<_>>();
    let d2: Vec<f64> = (0..n)
        .map(|_| rng.uniform(1.0, 9.0) as f32 as f64)
        .collect();
    let run = |dtype: DType| -> Result<(Vec<f64>, Vec<f64>)> {
        let t = TensorRoughPlastic::new(&rp, dtype, &DEV)?;
        let cv = Var::from_tensor(&col(&c, dtype)?)?;
        let av = Var::from_tensor(&col(&a, dtype)?)?;
        let l = Tensor::new(&[12.0f64], &DEV)?.to_dtype(dtype)?;
        let out = t.shade_collocated(
            cv.as_tensor(),
            &rows3(&kd, dtype)?,
            &rows3(&ks, dtype)?,
            av.as_tensor(),
            &l,
            &col(&d2, dtype)?,
        )?;
        let g = out.rgb()?.sum_all()?.backward()?;
        Ok((
            host(g.get(cv.as_tensor()).unwrap())?,
            host(g.get(av.as_tensor()).unwrap())?,
        ))
    };
    let (c64, a64) = run(DType::F64)?;
    let (c32, a32) = run(DType::F32)?;
    let (mut wc, mut wa) = (0.0f64, 0.0f64);
    for r in 0..n {
        wc = wc.max(rel(c32[r], c64[r], 1e-3 * c64[r].abs().max(1.0)));
        wa = wa.max(rel(a32[r], a64[r], 1e-3 * a64[r].abs().max(1.0)));
    }
    println!("f32 vs f64 autograd: d/dcos {wc:.2e}, d/dalpha {wa:.2e}");
    assert!(wc < 2e-4 && wa < 2e-4, "cos {wc}, alpha {wa}");
    Ok(())
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    v.map(|x| x / l)
}

struct Directions {
    n: Vec<[f64; 3]>,
    wi: Vec<[f64; 3]>,
    wo: Vec<[f64; 3]>,
}

/// Random unit normals and directions; about a quarter of the pairs are below the surface.
/// `round32` rounds the directions to f32 (after normalization) so both sides see them.
fn directions(rng: &mut HostRng, count: usize, round32: bool) -> Directions {
    let mut d = Directions {
        n: vec![],
        wi: vec![],
        wo: vec![],
    };
    let r3 = |rng: &mut HostRng| unit(std::array::from_fn(|_| rng.uniform(-1.0, 1.0)));
    for k in 0..count {
        let n = r3(rng);
        let mut wi = r3(rng);
        let mut wo = r3(rng);
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        if k % 4 != 0 {
            if dot(n, wi) < 0.0 {
                wi = wi.map(|x| -x);
            }
            if dot(n, wo) < 0.0 {
                wo = wo.map(|x| -x);
            }
        }
        if k % 17 == 1 {
            wo = wi; // collocated
        }
        let f = |v: [f64; 3]| {
            if round32 {
                v.map(|x| x as f32 as f64)
            } else {
                v
            }
        };
        d.n.push(f(n));
        d.wi.push(f(wi));
        d.wo.push(f(wo));
    }
    d
}

fn general_errors(dtype: DType, seed: u64) -> Result<(f64, f64, usize)> {
    let rp = RoughPlastic::iron();
    let t = TensorRoughPlastic::new(&rp, dtype, &DEV)?;
    let mut rng = HostRng::for_param(seed, "general");
    let count = 600;
    let dirs = directions(&mut rng, count, dtype == DType::F32);
    let al = roughnesses(&mut rng, count, &rp);
    let a: Vec<f64> = (0..count).map(|k| al[k % al.len()] as f32 as f64).collect();
    let kd = random_rgb(&mut rng, count)
        .iter()
        .map(|v| v.map(|x| x as f32 as f64))
        .collect::<Vec<_>>();
    let ks = random_rgb(&mut rng, count)
        .iter()
        .map(|v| v.map(|x| x as f32 as f64))
        .collect::<Vec<_>>();
    let d2: Vec<f64> = (0..count)
        .map(|_| rng.uniform(1.0, 9.0) as f32 as f64)
        .collect();
    let light = 9.5;
    let (n, wi, wo) = (
        rows3(&dirs.n, dtype)?,
        rows3(&dirs.wi, dtype)?,
        rows3(&dirs.wo, dtype)?,
    );
    let out = t.shade(
        &ShadingDirections {
            n: &n,
            wi: &wi,
            wo: &wo,
        },
        &rows3(&kd, dtype)?,
        &rows3(&ks, dtype)?,
        &col(&a, dtype)?,
        &Tensor::new(&[light], &DEV)?.to_dtype(dtype)?,
        &col(&d2, dtype)?,
    )?;
    let (dv, sv) = (host(&out.diffuse)?, host(&out.specular)?);
    let (mut wd, mut ws, mut zeros) = (0.0f64, 0.0f64, 0usize);
    for k in 0..count {
        let l = rp.eval(dirs.n[k], dirs.wi[k], dirs.wo[k], kd[k], ks[k], a[k]);
        let e = light / (d2[k] + 1e-10);
        if l.total() == [0.0; 3] {
            zeros += 1;
        }
        for ch in 0..3 {
            let (rd, rs) = (e * l.diffuse[ch], e * l.specular[ch]);
            // Exact zeros must stay zero; otherwise relative.
            wd = wd.max(if rd == 0.0 {
                dv[3 * k + ch].abs()
            } else {
                rel(dv[3 * k + ch], rd, 0.0)
            });
            ws = ws.max(if rs == 0.0 {
                sv[3 * k + ch].abs()
            } else {
                rel(sv[3 * k + ch], rs, 0.0)
            });
        }
    }
    Ok((wd, ws, zeros))
}

#[test]
fn general_directions_match_scalar() -> Result<()> {
    let (wd, ws, zeros) = general_errors(DType::F64, 6)?;
    println!("f64 general: diffuse rel {wd:.2e}, specular rel {ws:.2e} ({zeros} below surface)");
    assert!(zeros > 50);
    assert!(wd < 1e-10 && ws < 1e-10, "diffuse {wd}, specular {ws}");
    let (wd, ws, _) = general_errors(DType::F32, 7)?;
    println!("f32 general: diffuse rel {wd:.2e}, specular rel {ws:.2e}");
    assert!(wd < 1e-5 && ws < 1e-4, "diffuse {wd}, specular {ws}");
    Ok(())
}

#[test]
fn general_gradients_match_finite_differences() -> Result<()> {
    let rp = RoughPlastic::iron();
    let t = TensorRoughPlastic::new(&rp, DType::F64, &DEV)?;
    let mut rng = HostRng::for_param(8, "general-grad");
    let count = 200;
    let dirs = directions(&mut rng, count, false);
    let a: Vec<f64> = (0..count)
        .map(|_| 0.02 + 1.5 * rng.uniform(0.0, 1.0).powi(2))
        .collect();
    let kd = rows3(&random_rgb(&mut rng, count), DType::F64)?;
    let ks = rows3(&random_rgb(&mut rng, count), DType::F64)?;
    let d2 = col(&vec![2.0; count], DType::F64)?;
    let l = Tensor::new(&[3.0f64], &DEV)?;
    let x0 = [
        rows3(&dirs.n, DType::F64)?,
        rows3(&dirs.wi, DType::F64)?,
        rows3(&dirs.wo, DType::F64)?,
        col(&a, DType::F64)?,
    ];
    let per_row = |x: &[Tensor; 4]| -> Result<Vec<f64>> {
        let dirs = ShadingDirections {
            n: &x[0],
            wi: &x[1],
            wo: &x[2],
        };
        let out = t.shade(&dirs, &kd, &ks, &x[3], &l, &d2)?;
        host(&out.rgb()?.sum_keepdim(1)?)
    };
    let vars: Vec<Var> = x0.iter().map(Var::from_tensor).collect::<Result<_, _>>()?;
    let vt: [Tensor; 4] = std::array::from_fn(|k| vars[k].as_tensor().clone());
    let g = {
        let dirs = ShadingDirections {
            n: &vt[0],
            wi: &vt[1],
            wo: &vt[2],
        };
        let out = t.shade(&dirs, &kd, &ks, &vt[3], &l, &d2)?;
        out.rgb()?.sum_all()?.backward()?
    };
    let f0 = per_row(&x0)?;
    for k in 0..4 {
        let gk = host(g.get(&vt[k]).unwrap())?;
        assert!(gk.iter().all(|v| v.is_finite()), "NaN in gradient {k}");
        let width = x0[k].dim(1)?;
        let base = host(&x0[k])?;
        for e in 0..width {
            let h = 1e-6;
            let shift = |s: f64| -> Result<[Tensor; 4]> {
                let mut x = x0.clone();
                let v: Vec<f64> = base
                    .iter()
                    .enumerate()
                    .map(|(i, &b)| if i % width == e { b + s * h } else { b })
                    .collect();
                x[k] = Tensor::from_vec(v, x0[k].dims(), &DEV)?;
                Ok(x)
            };
            let (fp, fm) = (per_row(&shift(1.0)?)?, per_row(&shift(-1.0)?)?);
            let mut worst = 0.0f64;
            for r in 0..count {
                // Skip rows that cross the horizon within the step (the function jumps there).
                if (fp[r] == 0.0) != (fm[r] == 0.0) || (f0[r] == 0.0) != (fp[r] == 0.0) {
                    continue;
                }
                let fd = (fp[r] - fm[r]) / (2.0 * h);
                let an = gk[r * width + e];
                worst = worst.max((an - fd).abs() / fd.abs().max(1e-4 * f0[r].abs()).max(1e-9));
            }
            println!("general: d/dx{k}[{e}] worst rel vs FD {worst:.2e}");
            assert!(worst < 1e-4, "input {k} component {e}: {worst}");
        }
    }
    Ok(())
}

#[test]
fn helpers_and_errors() -> Result<()> {
    let t = TensorRoughPlastic::iron(DType::F32, &DEV)?;
    let x = Tensor::new(&[0.0f32, 0.25, 1.0], &DEV)?;
    let y = host(&gamma_encode(&x)?)?;
    for (v, g) in [0.0f64, 0.25, 1.0].iter().zip(&y) {
        assert!((g - (v + 1e-6).powf(1.0 / 2.2)).abs() < 1e-6);
    }
    let e = host(&irradiance(
        &Tensor::new(&[8.0f32], &DEV)?,
        &Tensor::new(&[[4.0f32], [0.0]], &DEV)?,
    )?)?;
    assert!((e[0] - 2.0).abs() < 1e-6 && (e[1] - 8e10).abs() < 1e5);
    let c = Tensor::new(&[[0.5f32]], &DEV)?;
    let rgb = Tensor::new(&[[0.5f32, 0.5, 0.5]], &DEV)?;
    let l = Tensor::new(&[1.0f32], &DEV)?;
    // Wrong shape, wrong dtype, mismatched rows.
    assert!(t.shade_collocated(&rgb, &rgb, &rgb, &c, &l, &c).is_err());
    assert!(
        t.shade_collocated(&c.to_dtype(DType::F64)?, &rgb, &rgb, &c, &l, &c)
            .is_err()
    );
    let c2 = Tensor::new(&[[0.5f32], [0.4]], &DEV)?;
    assert!(t.shade_collocated(&c2, &rgb, &rgb, &c, &l, &c).is_err());
    assert!(
        t.shade_collocated(&c, &rgb, &rgb, &c, &Tensor::new(&[1.0f32, 2.0], &DEV)?, &c)
            .is_err()
    );
    assert!(TensorRoughPlastic::iron(DType::BF16, &DEV).is_err());
    assert!(TensorRoughPlastic::new(&RoughPlastic::new(1.0, 1.5)?, DType::F32, &DEV).is_err());
    Ok(())
}

/// Prints the cost of shading one 128x128 training patch (forward + backward, f32, CPU) and
/// checks that every gradient is finite there.
#[test]
fn collocated_patch_cost() -> Result<()> {
    let t = TensorRoughPlastic::iron(DType::F32, &DEV)?;
    let n = 128 * 128;
    let mut rng = HostRng::for_param(9, "patch");
    let u = |rng: &mut HostRng, k: usize, lo: f64, hi: f64| -> Vec<f64> {
        (0..k).map(|_| rng.uniform(lo, hi)).collect()
    };
    let c = Var::from_tensor(&col(&u(&mut rng, n, -0.1, 1.0), DType::F32)?)?;
    let a = Var::from_tensor(&col(&u(&mut rng, n, 0.0, 1.0), DType::F32)?)?;
    let kd = Var::from_tensor(
        &Tensor::from_vec(u(&mut rng, 3 * n, 0.0, 1.0), (n, 3), &DEV)?.to_dtype(DType::F32)?,
    )?;
    let ks = Tensor::ones((n, 3), DType::F32, &DEV)?;
    let l = Var::from_tensor(&Tensor::new(&[20.0f32], &DEV)?)?;
    let d2 = col(&u(&mut rng, n, 1.0, 9.0), DType::F32)?;
    let start = std::time::Instant::now();
    let out = t.shade_collocated(
        c.as_tensor(),
        kd.as_tensor(),
        &ks,
        a.as_tensor(),
        l.as_tensor(),
        &d2,
    )?;
    let loss = gamma_encode(&out.rgb()?)?.sum_all()?;
    let g = loss.backward()?;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "128x128 collocated shading, forward + backward (f32, CPU): {:.1} ms",
        1e3 * secs
    );
    for v in [&c, &a, &kd, &l] {
        assert!(
            host(g.get(v.as_tensor()).unwrap())?
                .iter()
                .all(|x| x.is_finite())
        );
    }
    Ok(())
}
