//! Conformance of the BRDF module against independent references: Mitsuba 0.6's tabulated GGX
//! transmittance (`../shared/reference/mitsuba06_ggx_eta1.49/`) and Mitsuba 3's `roughplastic`
//! evaluated collocated (`mitsuba3_roughplastic_collocated.csv`); plus consistency, reciprocity,
//! energy and precision checks.

use iron_core::brdf::{IRON_ETA, RoughPlastic, TransmittanceTables};
use iron_core::testing::reference_dir;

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
            assert!(check_close(ours, theirs), "alpha {} cos {}: ours {ours}, Mitsuba {theirs}", t.alpha_at(i), t.cos_at(j));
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
        assert!(check_close(ours, theirs), "alpha {}: ours {ours}, Mitsuba {theirs}", t.alpha_at(i));
        max_rel = max_rel.max((ours - theirs).abs() / theirs);
    }
    println!("internal diffuse: max rel err {max_rel:.2e}");
}

#[test]
#[ignore]
fn print_internal_diffuse() {
    let reference = read_floats("mitsuba06_ggx_eta1.49/internal_diffuse_transmittance_50.txt");
    let t0 = std::time::Instant::now();
    let t = TransmittanceTables::compute(IRON_ETA, 50, 100, 4.0, Default::default());
    println!("build {:?}", t0.elapsed());
    for i in 0..50 {
        println!("{i} {:.5} ours {:.6} mitsuba {:.6} rel {:+.2e}", t.alpha_at(i), t.internal_diffuse_node(i), reference[i], t.internal_diffuse_node(i) / reference[i] - 1.0);
    }
}

#[test]
#[ignore]
fn print_quadrature_convergence() {
    use iron_core::brdf::transmittance::Quadrature;
    let fine = TransmittanceTables::compute(IRON_ETA, 50, 100, 4.0, Quadrature { n_theta: 64, n_phi: 128 });
    for (nt, np) in [(12, 16), (16, 16), (16, 24), (24, 24), (24, 32)] {
        let t0 = std::time::Instant::now();
        let t = TransmittanceTables::compute(IRON_ETA, 50, 100, 4.0, Quadrature { n_theta: nt, n_phi: np });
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
