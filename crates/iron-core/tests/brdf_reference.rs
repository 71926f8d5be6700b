//! Conformance of the BRDF module against independent references: Mitsuba 0.6's tabulated GGX
//! transmittance (`reference/mitsuba06_ggx_eta1.49/`) and Mitsuba 3's `roughplastic`
//! evaluated collocated (`mitsuba3_roughplastic_collocated.csv`); plus consistency, reciprocity,
//! energy and precision checks.

use iron_core::brdf::{IRON_ETA, RoughPlastic, TransmittanceTables};
use iron_core::testing::reference_dir;
use rand::{Rng, SeedableRng};
use std::f64::consts::PI;

const N: [f64; 3] = [0.0, 0.0, 1.0];

/// Unit direction at polar angle `acos(c)` and azimuth `phi` around `N`.
fn dir(c: f64, phi: f64) -> [f64; 3] {
    let s = (1.0 - c * c).max(0.0).sqrt();
    [s * phi.cos(), s * phi.sin(), c]
}

/// Rows of the Mitsuba 3 CSV: (alpha, cos, specular_ks1, diffuse_mitsuba3_kd1).
fn mitsuba3_rows() -> Vec<[f64; 4]> {
    let path = reference_dir().join("mitsuba3_roughplastic_collocated.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap().trim(),
        "alpha,cos,specular_ks1,diffuse_mitsuba3_kd1"
    );
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.trim().parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect()
}

fn read_floats(name: &str) -> Vec<f64> {
    let path = reference_dir().join(name);
    std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.trim().parse().unwrap())
        .collect()
}

/// Relative error, or absolute where the reference is small (|ref| < 0.5): within 1% or 0.005.
fn check_close(ours: f64, theirs: f64) -> bool {
    (ours - theirs).abs() <= 0.01 * theirs.abs() || (ours - theirs).abs() <= 0.005
}

#[test]
fn external_table_matches_mitsuba06() {
    let t = TransmittanceTables::for_eta(IRON_ETA).unwrap();
    let reference = read_floats("mitsuba06_ggx_eta1.49/external_transmittance_50x100.txt");
    assert_eq!(reference.len(), 5000);
    assert_eq!((t.n_alpha(), t.n_cos()), (50, 100));
    let (mut max_abs, mut max_rel_big) = (0.0f64, 0.0f64);
    for i in 0..50 {
        for j in 0..100 {
            let (ours, theirs) = (t.external_node(i, j), reference[i * 100 + j]);
            assert!(
                check_close(ours, theirs),
                "alpha {} cos {}: ours {ours}, Mitsuba {theirs}",
                t.alpha_at(i),
                t.cos_at(j)
            );
            max_abs = max_abs.max((ours - theirs).abs());
            if theirs > 0.05 {
                max_rel_big = max_rel_big.max((ours - theirs).abs() / theirs);
            }
        }
    }
    println!("external: max abs err {max_abs:.2e}, max rel err (T > 0.05) {max_rel_big:.2e}");
}

#[test]
fn internal_diffuse_matches_mitsuba06() {
    let t = TransmittanceTables::for_eta(IRON_ETA).unwrap();
    let reference = read_floats("mitsuba06_ggx_eta1.49/internal_diffuse_transmittance_50.txt");
    assert_eq!(reference.len(), 50);
    let mut max_rel = 0.0f64;
    for i in 0..50 {
        let (ours, theirs) = (t.internal_diffuse_node(i), reference[i]);
        assert!(
            check_close(ours, theirs),
            "alpha {}: ours {ours}, Mitsuba {theirs}",
            t.alpha_at(i)
        );
        max_rel = max_rel.max((ours - theirs).abs() / theirs);
    }
    println!("internal diffuse: max rel err {max_rel:.2e}");
}

/// Diagnostic (`--ignored --nocapture`): build time and the internal diffuse average per alpha
/// against Mitsuba's.
#[test]
#[ignore]
fn print_internal_diffuse() {
    let reference = read_floats("mitsuba06_ggx_eta1.49/internal_diffuse_transmittance_50.txt");
    let t0 = std::time::Instant::now();
    let t = TransmittanceTables::compute(IRON_ETA, 50, 100, 4.0, Default::default());
    println!("build {:?}", t0.elapsed());
    for i in 0..50 {
        println!(
            "{i} {:.5} ours {:.6} mitsuba {:.6} rel {:+.2e}",
            t.alpha_at(i),
            t.internal_diffuse_node(i),
            reference[i],
            t.internal_diffuse_node(i) / reference[i] - 1.0
        );
    }
}

/// Diagnostic (`--ignored --nocapture`): table differences between quadrature resolutions.
#[test]
#[ignore]
fn print_quadrature_convergence() {
    use iron_core::brdf::transmittance::Quadrature;
    let fine = TransmittanceTables::compute(
        IRON_ETA,
        50,
        100,
        4.0,
        Quadrature {
            n_theta: 64,
            n_phi: 128,
        },
    );
    for (nt, np) in [(12, 16), (16, 16), (16, 24), (24, 24), (24, 32)] {
        let t0 = std::time::Instant::now();
        let t = TransmittanceTables::compute(
            IRON_ETA,
            50,
            100,
            4.0,
            Quadrature {
                n_theta: nt,
                n_phi: np,
            },
        );
        let el = t0.elapsed();
        let (mut de, mut di, mut dd) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..50 {
            dd = dd.max((t.internal_diffuse_node(i) - fine.internal_diffuse_node(i)).abs());
            for j in 0..100 {
                de = de.max((t.external_node(i, j) - fine.external_node(i, j)).abs());
                di = di.max((t.internal_node(i, j) - fine.internal_node(i, j)).abs());
            }
        }
        println!("{nt}x{np}: build {el:?}, max |diff| ext {de:.1e} int {di:.1e} diffuse {dd:.1e}");
    }
}

/// The specular lobe (D, G = G1², F(1)) against Mitsuba 3's `roughplastic`, collocated, at every
/// row of the CSV: the general path everywhere, the collocated fast path where `cos` lies inside
/// its clamping range.
#[test]
fn specular_matches_mitsuba3_collocated() {
    let rp = RoughPlastic::iron();
    let mut max_rel = 0.0f64;
    for [alpha, c, spec, _] in mitsuba3_rows() {
        let v = dir(c, 0.3);
        let ours = rp.factors(N, v, v, alpha).specular;
        let rel = (ours / spec - 1.0).abs();
        assert!(
            rel < 1e-3,
            "alpha {alpha} cos {c}: ours {ours}, Mitsuba 3 {spec}"
        );
        max_rel = max_rel.max(rel);
        if c <= 0.99 {
            let fast = rp.factors_collocated(c, alpha).specular;
            assert!(
                (fast / spec - 1.0).abs() < 1e-3,
                "collocated alpha {alpha} cos {c}: {fast} vs {spec}"
            );
        }
    }
    println!("specular vs Mitsuba 3: max rel err {max_rel:.2e}");
}

/// The diffuse lobe has Mitsuba's angular shape `T(cos)² cos` up to a per-alpha constant; that
/// constant is `(1 - R3(alpha)) / (1 - Fdr(alpha))`, which the reference README quotes as
/// 1.11, 1.45, 2.0 at alpha 0.1, 0.3, 0.6.
#[test]
fn diffuse_shape_matches_mitsuba3_collocated() {
    let rp = RoughPlastic::iron();
    let rows = mitsuba3_rows();
    let mut alphas: Vec<f64> = rows.iter().map(|r| r[0]).collect();
    alphas.dedup();
    let mut worst = 0.0f64;
    for alpha in alphas {
        let ratios: Vec<f64> = rows
            .iter()
            .filter(|r| r[0] == alpha)
            .map(|&[_, c, _, d3]| rp.factors(N, dir(c, 1.0), dir(c, 1.0), alpha).diffuse / d3)
            .collect();
        // Compare the shape where the lobe is not tiny (cos ≥ 0.1), with the mean ratio.
        let sel: Vec<f64> = rows
            .iter()
            .filter(|r| r[0] == alpha)
            .zip(&ratios)
            .filter(|(r, _)| r[1] >= 0.1)
            .map(|(_, &q)| q)
            .collect();
        let mean = sel.iter().sum::<f64>() / sel.len() as f64;
        for q in &sel {
            worst = worst.max((q / mean - 1.0).abs());
            assert!(
                (q / mean - 1.0).abs() < 5e-3,
                "alpha {alpha}: ratio {q} vs mean {mean} ({ratios:?})"
            );
        }
        for (a, expected) in [(0.1, 1.11), (0.3, 1.45), (0.6, 2.0)] {
            if alpha == a {
                assert!(
                    (mean / expected - 1.0).abs() < 0.01,
                    "alpha {alpha}: constant {mean}, README {expected}"
                );
            }
        }
        println!("alpha {alpha}: ours / Mitsuba 3 diffuse = {mean:.4}");
    }
    println!("diffuse shape vs Mitsuba 3: max deviation from constant {worst:.2e}");
}

#[test]
fn collocated_equals_general() {
    let rp = RoughPlastic::iron();
    let (kd, ks) = ([0.5, 0.3, 0.2], [1.0, 0.9, 0.8]);
    for &alpha in &[1e-4, 0.01, 0.1, 0.3, 0.7, 2.0, 4.0] {
        for k in 1..100 {
            let c = k as f64 / 100.0;
            let v = dir(c, 0.1 * k as f64);
            let g = rp.eval(N, v, v, kd, ks, alpha);
            let f = rp.eval_collocated(v[2], kd, ks, alpha);
            for ch in 0..3 {
                for (a, b) in [
                    (g.diffuse[ch], f.diffuse[ch]),
                    (g.specular[ch], f.specular[ch]),
                ] {
                    assert!(
                        (a - b).abs() <= 1e-9 * a.abs().max(1e-300),
                        "alpha {alpha} c {c}: {a} vs {b}"
                    );
                }
            }
        }
    }
}

#[test]
fn reciprocity() {
    let rp = RoughPlastic::iron();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
    let (kd, ks) = ([0.5, 0.3, 0.2], [1.0, 1.0, 1.0]);
    for _ in 0..2000 {
        let alpha: f64 = 4.0 * rng.random::<f64>().powi(3);
        let a = dir(rng.random::<f64>(), 2.0 * PI * rng.random::<f64>());
        let b = dir(rng.random::<f64>(), 2.0 * PI * rng.random::<f64>());
        let ab = rp.eval(N, a, b, kd, ks, alpha);
        let ba = rp.eval(N, b, a, kd, ks, alpha);
        for ch in 0..3 {
            for (x, y) in [
                (ab.diffuse[ch] / b[2], ba.diffuse[ch] / a[2]),
                (ab.specular[ch] / b[2], ba.specular[ch] / a[2]),
            ] {
                assert!(
                    (x - y).abs() <= 1e-12 * x.abs().max(y.abs()),
                    "alpha {alpha}: {x} vs {y}"
                );
            }
        }
    }
}

/// Directional albedo `∫ value(wi, wo) dω_o` (value includes cos θ_o). The specular part is
/// integrated over half vectors `h` drawn through GGX's inverse CDF (`tan²θ_h = a² u/(1-u)`),
/// `dω_o = 4 (wi·h) dω_h`, `dω_h = du dφ / (2π D(h) cos θ_h) · 2π`; the diffuse part over
/// `cos θ_o` (Gauss-Legendre-free midpoint on cos θ_o, the integrand is smooth).
fn albedos(rp: &RoughPlastic, alpha: f64, ci: f64) -> (f64, f64) {
    let wi = dir(ci, 0.0);
    let (nu, np) = (600, 300);
    let a = alpha.max(1e-4);
    let mut spec = 0.0;
    for k in 0..nu {
        let u = (k as f64 + 0.5) / nu as f64;
        let t2 = a * a * u / (1.0 - u);
        let ch = 1.0 / (1.0 + t2).sqrt();
        let d = a * a / (PI * (ch * ch * (a * a - 1.0) + 1.0).powi(2));
        for l in 0..np {
            let h = dir(ch, 2.0 * PI * (l as f64 + 0.5) / np as f64);
            let ih = wi[0] * h[0] + wi[1] * h[1] + wi[2] * h[2];
            if ih <= 0.0 {
                continue;
            }
            let wo = [
                2.0 * ih * h[0] - wi[0],
                2.0 * ih * h[1] - wi[1],
                2.0 * ih * h[2] - wi[2],
            ];
            let f = rp.factors(N, wi, wo, alpha).specular;
            // pdf of h: D cos θ_h; Jacobian dω_o/dω_h = 4 (wi·h).
            spec += f * 4.0 * ih / (d * ch) / (nu * np) as f64;
        }
    }
    let nc = 2000;
    let mut diff = 0.0;
    for k in 0..nc {
        let co = (k as f64 + 0.5) / nc as f64;
        // Isotropic in azimuth: ∫ dω_o = 2π ∫ dcos.
        diff += rp.factors(N, wi, dir(co, 1.0), alpha).diffuse * 2.0 * PI / nc as f64;
    }
    (spec, diff)
}

/// Energy: the specular albedo (ks = 1) never exceeds 1; Mitsuba 0.6's linear diffuse model
/// gives the diffuse albedo `kd · T(cos θ_i) · ρ(alpha)` with
/// `ρ = (1/η²) ∫ 2c T_ext(c) dc / (1 - Fdr)`. For exact tables `ρ = 1` by reciprocity of the
/// interface (light that enters and leaves diffusely is all accounted for); with Mitsuba's
/// definition of Fdr (the average of the spline, see `transmittance`) it is within ~1.5% of 1.
/// Together, specular + diffuse with kd = ks = 1 stays below 1 (plus the 1.5%): the interface
/// splits the light into what it reflects and what it transmits, `E[F G1] + E[(1-F) G1] ≤ 1`.
#[test]
fn energy_sanity() {
    let rp = RoughPlastic::iron();
    let t = rp.tables();
    for &alpha in &[0.01, 0.05, 0.1, 0.3, 0.6, 1.0, 2.0] {
        // ρ from the tables alone.
        let nc = 4000;
        let ext_avg: f64 = (0..nc)
            .map(|k| {
                let c = (k as f64 + 0.5) / nc as f64;
                2.0 * c * t.external(c, alpha) / nc as f64
            })
            .sum();
        let rho = ext_avg / (IRON_ETA * IRON_ETA) / t.internal_diffuse(alpha);
        assert!((rho - 1.0).abs() < 0.015, "alpha {alpha}: rho {rho}");
        for &ci in &[0.05, 0.2, 0.5, 0.8, 1.0] {
            let (spec, diff) = albedos(&rp, alpha, ci);
            let tr = t.external(ci, alpha);
            assert!(
                spec <= 1.0 && spec > 0.0,
                "alpha {alpha} ci {ci}: specular albedo {spec}"
            );
            assert!(
                (diff / (tr * rho) - 1.0).abs() < 2e-3,
                "alpha {alpha} ci {ci}: diffuse albedo {diff}, T rho {}",
                tr * rho
            );
            assert!(
                spec + diff <= 1.0 + 0.015,
                "alpha {alpha} ci {ci}: total albedo {}",
                spec + diff
            );
            // The specular lobe alone is at least F0 of the flat interface at normal incidence.
            if alpha <= 0.1 && ci == 1.0 {
                assert!(
                    (spec - rp.f0()).abs() < 2e-3,
                    "alpha {alpha}: {spec} vs F0 {}",
                    rp.f0()
                );
            }
        }
        println!("alpha {alpha}: rho {rho:.4}");
    }
}

#[test]
fn f32_agrees_with_f64() {
    let rp = RoughPlastic::iron();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
    let mut worst = 0.0f64;
    for _ in 0..2000 {
        let alpha = (0.05 + 1.5 * rng.random::<f64>()) as f32;
        let norm = |v: [f64; 3]| v.map(|x| x as f32);
        let a = norm(dir(
            0.05 + 0.95 * rng.random::<f64>(),
            2.0 * PI * rng.random::<f64>(),
        ));
        let b = norm(dir(
            0.05 + 0.95 * rng.random::<f64>(),
            2.0 * PI * rng.random::<f64>(),
        ));
        let n32 = [0.0f32, 0.0, 1.0];
        let f32v = rp.factors(n32, a, b, alpha);
        let f64v = rp.factors(N, a.map(|x| x as f64), b.map(|x| x as f64), alpha as f64);
        for (x, y) in [
            (f32v.diffuse as f64, f64v.diffuse),
            (f32v.specular as f64, f64v.specular),
        ] {
            let rel = (x - y).abs() / y.abs().max(1e-30);
            worst = worst.max(rel);
            assert!(rel < 2e-5, "alpha {alpha}: f32 {x} vs f64 {y}");
        }
        let c = a[2];
        let (x, y) = (
            rp.factors_collocated(c, alpha),
            rp.factors_collocated(c as f64, alpha as f64),
        );
        assert!(((x.specular as f64) / y.specular - 1.0).abs() < 2e-5);
        assert!(((x.diffuse as f64) / y.diffuse - 1.0).abs() < 2e-5);
    }
    println!("f32 vs f64: max rel diff {worst:.2e}");
}

/// The table interpolant: exact at the nodes, C¹ across nodes, analytic gradient equal to
/// central finite differences in cos and alpha.
#[test]
fn table_interpolant_is_exact_smooth_and_differentiable() {
    let t = TransmittanceTables::for_eta(IRON_ETA).unwrap();
    for i in 0..t.n_alpha() {
        for j in 1..t.n_cos() {
            let v = t.external(t.cos_at(j), t.alpha_at(i));
            assert!((v - t.external_node(i, j)).abs() < 1e-12, "node {i} {j}");
        }
        assert!((t.internal_diffuse(t.alpha_at(i)) - t.internal_diffuse_node(i)).abs() < 1e-12);
    }
    // Gradients against central differences at random interior points.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    for _ in 0..500 {
        let c = 0.01 + 0.98 * rng.random::<f64>();
        let alpha = 1e-3 + 3.9 * rng.random::<f64>().powi(2);
        let (v, dc, da) = t.external_value_and_gradient(c, alpha);
        let (hc, ha) = (1e-6 * c, 1e-6 * alpha);
        let fdc = (t.external(c + hc, alpha) - t.external(c - hc, alpha)) / (2.0 * hc);
        let fda = (t.external(c, alpha + ha) - t.external(c, alpha - ha)) / (2.0 * ha);
        assert!(
            (dc - fdc).abs() < 1e-5 * (1.0 + dc.abs()),
            "c {c} alpha {alpha}: {dc} vs {fdc}"
        );
        assert!(
            (da - fda).abs() < 1e-5 * (1.0 + da.abs()),
            "c {c} alpha {alpha}: {da} vs {fda}"
        );
        assert!(v.is_finite());
        let (_, dd) = t.internal_diffuse_value_and_gradient(alpha);
        let fdd = (t.internal_diffuse(alpha + ha) - t.internal_diffuse(alpha - ha)) / (2.0 * ha);
        assert!(
            (dd - fdd).abs() < 1e-5 * (1.0 + dd.abs()),
            "alpha {alpha}: {dd} vs {fdd}"
        );
    }
    // C¹: value and both derivatives continuous across cosine and roughness nodes.
    let eps = 1e-10;
    for i in [3usize, 17, 30, 45] {
        for j in [5usize, 40, 80, 98] {
            let (c, a) = (t.cos_at(j), t.alpha_at(i) + 1e-3);
            let l = t.external_value_and_gradient(c * (1.0 - eps), a);
            let r = t.external_value_and_gradient(c * (1.0 + eps), a);
            assert!(
                (l.0 - r.0).abs() < 1e-8 && (l.1 - r.1).abs() < 1e-4 * (1.0 + l.1.abs()),
                "cos node {j}: {l:?} {r:?}"
            );
            let (c, a) = (t.cos_at(j) + 1e-3, t.alpha_at(i));
            let l = t.external_value_and_gradient(c, a * (1.0 - eps));
            let r = t.external_value_and_gradient(c, a * (1.0 + eps));
            assert!(
                (l.0 - r.0).abs() < 1e-8 && (l.2 - r.2).abs() < 1e-4 * (1.0 + l.2.abs()),
                "alpha node {i}: {l:?} {r:?}"
            );
        }
    }
    // Clamping outside the ranges, NaN propagation.
    assert_eq!(t.external(1.5, 0.3), t.external(1.0, 0.3));
    assert_eq!(t.external(0.5, 10.0), t.external(0.5, 4.0));
    assert_eq!(t.external_value_and_gradient(0.5, 10.0).2, 0.0);
    assert!(t.external(f64::NAN, 0.3).is_nan() && t.internal_diffuse(f64::NAN).is_nan());
}

/// Tables for another eta come from the same code path and are cached.
#[test]
fn other_eta_and_cache() {
    let a = TransmittanceTables::for_eta(1.33).unwrap();
    let b = TransmittanceTables::for_eta(1.33).unwrap();
    assert!(std::sync::Arc::ptr_eq(&a, &b));
    // Smooth-interface limit at alpha = 0: T = 1 - F, internal diffuse near 1 - Fdr(1/1.33).
    assert!((a.external(1.0, 0.0) - (1.0 - ((0.33f64) / 2.33).powi(2))).abs() < 1e-12);
    let rp = RoughPlastic::new(1.33, 1.0).unwrap();
    assert!((rp.f0() - (0.33f64 / 2.33).powi(2)).abs() < 1e-15);
    assert!(TransmittanceTables::for_eta(f64::NAN).is_err());
    assert!(TransmittanceTables::for_eta(-1.0).is_err());
}
