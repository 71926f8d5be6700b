//! Adam against a scalar implementation, parameter groups, skipped parameters, and state
//! export/import.

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use iron_neural::optim::{Adam, AdamConfig, ParamGroup};

const B1: f64 = 0.9;
const B2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// One element's Adam state in the scalar reference.
#[derive(Clone, Copy, Default)]
struct Scalar {
    theta: f64,
    m: f64,
    v: f64,
    t: u64,
}

/// The scalar reference, in the same operation order as the tensor code (so f64 results must
/// agree bit for bit).
fn scalar_step(s: &mut Scalar, g: f64, lr: f64) {
    s.t += 1;
    s.m = (s.m * B1 + 0.0) + (g * (1.0 - B1) + 0.0);
    s.v = (s.v * B2 + 0.0) + ((g * g) * (1.0 - B2) + 0.0);
    let bias1 = 1.0 - B1.powf(s.t as f64);
    let bias2 = 1.0 - B2.powf(s.t as f64);
    let denom = s.v.sqrt() * (1.0 / bias2.sqrt()) + EPS;
    s.theta -= (s.m * (lr / bias1) + 0.0) / denom;
}

/// The textbook form (Kingma & Ba, with PyTorch's ε placement): θ -= lr m̂ / (√v̂ + ε).
fn textbook_step(s: &mut Scalar, g: f64, lr: f64) {
    s.t += 1;
    s.m = B1 * s.m + (1.0 - B1) * g;
    s.v = B2 * s.v + (1.0 - B2) * g * g;
    let m_hat = s.m / (1.0 - B1.powi(s.t as i32));
    let v_hat = s.v / (1.0 - B2.powi(s.t as i32));
    s.theta -= lr * m_hat / (v_hat.sqrt() + EPS);
}

/// A deterministic "gradient" for element `i` at step `k`, spanning several magnitudes.
fn grad_value(k: usize, i: usize) -> f64 {
    let x = (k * 7 + i * 13) as f64;
    (x * 0.37).sin() * 10f64.powi((i % 5) as i32 - 2)
}

fn values(var: &Var) -> Vec<f64> {
    var.as_tensor()
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn var_f64(data: &[f64], shape: &[usize]) -> Var {
    Var::from_tensor(&Tensor::from_slice(data, shape, &Device::Cpu).unwrap()).unwrap()
}

/// Two groups (lr 1e-3 and 1e-2), a varying lr_scale, parameter `b` without a gradient on
/// every third step: f64 tensors equal the scalar reference bit for bit, and the textbook
/// formula to 1e-12 relative.
#[test]
fn adam_matches_scalar_reference_bit_for_bit() {
    let a0: Vec<f64> = (0..6).map(|i| 0.1 * i as f64 - 0.2).collect();
    let b0: Vec<f64> = vec![1.5, -2.0, 0.25];
    let a = var_f64(&a0, &[2, 3]);
    let b = var_f64(&b0, &[3]);
    let mut adam = Adam::new(
        vec![
            ParamGroup::new("sdf", 1e-3, vec![("a".into(), a.clone())]),
            ParamGroup::new("light", 1e-2, vec![("b".into(), b.clone())]),
        ],
        AdamConfig::default(),
    )
    .unwrap();
    let mut ref_a: Vec<Scalar> = a0
        .iter()
        .map(|&t| Scalar {
            theta: t,
            ..Default::default()
        })
        .collect();
    let mut ref_b: Vec<Scalar> = b0
        .iter()
        .map(|&t| Scalar {
            theta: t,
            ..Default::default()
        })
        .collect();
    let mut tb_a = ref_a.clone();
    let mut tb_b = ref_b.clone();

    for k in 0..25 {
        let scale = 0.5 + 0.5 * (k as f64 * 0.3).cos();
        let ga: Vec<f64> = (0..6).map(|i| grad_value(k, i)).collect();
        let gb: Vec<f64> = (0..3).map(|i| grad_value(k, i + 6)).collect();
        let mut grads = GradStore::default();
        grads.insert(
            a.as_tensor(),
            Tensor::from_slice(&ga, (2, 3), &Device::Cpu).unwrap(),
        );
        let b_has_grad = k % 3 != 2;
        if b_has_grad {
            grads.insert(
                b.as_tensor(),
                Tensor::from_slice(&gb, 3, &Device::Cpu).unwrap(),
            );
        }
        adam.step(&grads, scale).unwrap();
        for i in 0..6 {
            scalar_step(&mut ref_a[i], ga[i], 1e-3 * scale);
            textbook_step(&mut tb_a[i], ga[i], 1e-3 * scale);
        }
        if b_has_grad {
            for i in 0..3 {
                scalar_step(&mut ref_b[i], gb[i], 1e-2 * scale);
                textbook_step(&mut tb_b[i], gb[i], 1e-2 * scale);
            }
        }
        for (var, r, tb) in [(&a, &ref_a, &tb_a), (&b, &ref_b, &tb_b)] {
            for ((x, r), tb) in values(var).iter().zip(r.iter()).zip(tb.iter()) {
                assert_eq!(
                    x.to_bits(),
                    r.theta.to_bits(),
                    "step {k}: {x} vs {}",
                    r.theta
                );
                let rel = (x - tb.theta).abs() / tb.theta.abs().max(1e-300);
                assert!(
                    rel < 1e-12,
                    "step {k}: {x} vs textbook {} (rel {rel:e})",
                    tb.theta
                );
            }
        }
    }
    assert_eq!(adam.step_count("a"), Some(25));
    assert_eq!(adam.step_count("b"), Some(25 - 8));
    assert_eq!(adam.step_count("nope"), None);
}

/// Real gradients from candle's backward on f32 parameters: agrees with the f64 scalar
/// reference fed the same gradients to f32 precision.
#[test]
fn adam_f32_with_backward() {
    let dev = Device::Cpu;
    let w0 = [0.3f32, -0.7, 1.1, 0.05];
    let w = Var::from_slice(&w0, 4, &dev).unwrap();
    let x = Tensor::from_slice(&[1.0f32, 2.0, -1.0, 0.5], 4, &dev).unwrap();
    let y = Tensor::from_slice(&[0.5f32, 0.5, 0.5, 0.5], 4, &dev).unwrap();
    let mut adam =
        Adam::single(vec![("w".into(), w.clone())], 0.05, AdamConfig::default()).unwrap();
    let mut r: Vec<Scalar> = w0
        .iter()
        .map(|&t| Scalar {
            theta: t as f64,
            ..Default::default()
        })
        .collect();
    for _ in 0..40 {
        let loss = ((w.as_tensor() * &x).unwrap() - &y)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let g: Vec<f32> = grads.get(w.as_tensor()).unwrap().to_vec1().unwrap();
        adam.step(&grads, 1.0).unwrap();
        for i in 0..4 {
            scalar_step(&mut r[i], g[i] as f64, 0.05);
        }
        // Compare, then follow the f32 parameters so that rounding differences do not accumulate.
        let now: Vec<f32> = w.as_tensor().to_vec1().unwrap();
        for i in 0..4 {
            let d = (now[i] as f64 - r[i].theta).abs();
            assert!(
                d <= 1e-6 * r[i].theta.abs().max(1.0),
                "{} vs {}",
                now[i],
                r[i].theta
            );
            r[i].theta = now[i] as f64;
        }
    }
    // The loss went down a lot: w·x → y.
    let loss = |w: &[f32]| -> f32 {
        let xs = [1.0f32, 2.0, -1.0, 0.5];
        (0..4).map(|i| (w[i] * xs[i] - 0.5).powi(2)).sum()
    };
    let now: Vec<f32> = w.as_tensor().to_vec1().unwrap();
    assert!(
        loss(&now) < 0.05 * loss(&w0),
        "{} -> {}",
        loss(&w0),
        loss(&now)
    );
}

/// Runs `steps` of a fixed gradient sequence starting at step index `from`.
fn run(adam: &mut Adam, vars: &[Var], from: usize, steps: usize) {
    for k in from..from + steps {
        let mut grads = GradStore::default();
        for (j, v) in vars.iter().enumerate() {
            if (k + j) % 4 == 3 {
                continue; // some steps without a gradient for some parameters
            }
            let n = v.as_tensor().elem_count();
            let g: Vec<f64> = (0..n).map(|i| grad_value(k, i + 10 * j)).collect();
            let t = Tensor::from_slice(&g, v.dims(), &Device::Cpu)
                .unwrap()
                .to_dtype(v.dtype())
                .unwrap();
            grads.insert(v.as_tensor(), t);
        }
        adam.step(&grads, 1.0 - k as f64 / 100.0).unwrap();
    }
}

fn make(dtype: DType) -> (Vec<Var>, Adam) {
    let dev = Device::Cpu;
    let p = Var::from_tensor(
        &Tensor::arange(0f64, 12.0, &dev)
            .unwrap()
            .reshape((3, 4))
            .unwrap()
            .to_dtype(dtype)
            .unwrap(),
    )
    .unwrap();
    let q = Var::from_tensor(
        &Tensor::new(&[0.5f64, -0.5], &dev)
            .unwrap()
            .to_dtype(dtype)
            .unwrap(),
    )
    .unwrap();
    let adam = Adam::new(
        vec![
            ParamGroup::new("g1", 1e-2, vec![("p".into(), p.clone())]),
            ParamGroup::new("g2", 3e-3, vec![("q".into(), q.clone())]),
        ],
        AdamConfig::default(),
    )
    .unwrap();
    (vec![p, q], adam)
}

/// 7 steps, export, import into a fresh optimizer over fresh variables holding the same
/// values, 9 more steps == 16 uninterrupted steps, bit for bit (f32 and f64).
#[test]
fn export_import_continue_is_bit_exact() {
    for dtype in [DType::F32, DType::F64] {
        let (vars_a, mut adam_a) = make(dtype);
        run(&mut adam_a, &vars_a, 0, 16);

        let (vars_b, mut adam_b) = make(dtype);
        run(&mut adam_b, &vars_b, 0, 7);
        let state = adam_b.export_state().unwrap();
        let names: Vec<&str> = state.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["m/p", "v/p", "step/p", "m/q", "v/q", "step/q"]);
        // Exported tensors are snapshots: stepping the old optimizer must not change them.
        let snapshot: Vec<Vec<f64>> = state
            .iter()
            .map(|(_, t)| {
                t.flatten_all()
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect();
        run(&mut adam_b, &vars_b, 7, 3);
        for ((_, t), s) in state.iter().zip(&snapshot) {
            let now: Vec<f64> = t
                .flatten_all()
                .unwrap()
                .to_dtype(DType::F64)
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(&now, s);
        }

        let (vars_c, mut adam_c) = make(dtype);
        let (vars_b7, mut adam_b7) = make(dtype);
        run(&mut adam_b7, &vars_b7, 0, 7);
        for (c, b) in vars_c.iter().zip(&vars_b7) {
            c.set(&b.as_tensor().copy().unwrap()).unwrap();
        }
        adam_c
            .import_state(adam_b7.export_state().unwrap())
            .unwrap();
        assert_eq!(adam_c.step_count("p"), adam_b7.step_count("p"));
        run(&mut adam_c, &vars_c, 7, 9);

        for (a, c) in vars_a.iter().zip(&vars_c) {
            let (va, vc) = (values(a), values(c));
            assert!(
                va.iter().zip(&vc).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{dtype:?}: {va:?} vs {vc:?}"
            );
        }
    }
}

#[test]
fn parameter_without_gradient_is_untouched() {
    let (vars, mut adam) = make(DType::F64);
    let before = values(&vars[1]);
    let mut grads = GradStore::default();
    grads.insert(
        vars[0].as_tensor(),
        vars[0].as_tensor().ones_like().unwrap(),
    );
    adam.step(&grads, 1.0).unwrap();
    assert_eq!(values(&vars[1]), before);
    assert_eq!(adam.step_count("q"), Some(0));
    assert_eq!(adam.step_count("p"), Some(1));
    // No state exported for a parameter that never had a gradient.
    assert!(
        adam.export_state()
            .unwrap()
            .iter()
            .all(|(n, _)| !n.ends_with("/q"))
    );
}

#[test]
fn invalid_setups_and_states_are_rejected() {
    let dev = Device::Cpu;
    let p = Var::zeros(3, DType::F32, &dev).unwrap();
    let dup = Adam::new(
        vec![
            ParamGroup::new("a", 1e-3, vec![("p".into(), p.clone())]),
            ParamGroup::new("b", 1e-3, vec![("p".into(), p)]),
        ],
        AdamConfig::default(),
    );
    assert!(format!("{:#}", dup.unwrap_err()).contains("`p` appears twice"));
    assert!(Adam::single(vec![], -1.0, AdamConfig::default()).is_err());
    let bad = AdamConfig {
        beta1: 1.0,
        ..Default::default()
    };
    assert!(Adam::single(vec![], 1e-3, bad).is_err());

    let (_, mut adam) = make(DType::F64);
    let err = |r: anyhow::Result<()>| format!("{:#}", r.unwrap_err());
    let z = |shape: &[usize]| Tensor::zeros(shape, DType::F64, &dev).unwrap();
    let one = Tensor::new(1i64, &dev).unwrap();
    let e = err(adam.import_state(vec![("m/zz".into(), z(&[2]))]));
    assert!(e.contains("`zz`"), "{e}");
    let e = err(adam.import_state(vec![
        ("m/q".into(), z(&[3])),
        ("v/q".into(), z(&[2])),
        ("step/q".into(), one.clone()),
    ]));
    assert!(
        e.contains("m/q") && e.contains("[3]") && e.contains("[2]"),
        "{e}"
    );
    let e = err(adam.import_state(vec![("m/q".into(), z(&[2])), ("step/q".into(), one)]));
    assert!(e.contains("v/q") && e.contains("missing"), "{e}");
    let e = err(adam.import_state(vec![("w/q".into(), z(&[2]))]));
    assert!(e.contains("w/q"), "{e}");
    // A failed import changes nothing; an empty one resets the state.
    adam.import_state(Vec::new()).unwrap();
    assert_eq!(adam.step_count("p"), Some(0));
    assert!(adam.set_group_lr("g9", 1.0).is_err());
    adam.set_group_lr("g2", 0.5).unwrap();
    assert_eq!(adam.group_lr("g2"), Some(0.5));
}

/// `sparse_tables`: in a hash table ([`ParamKind::Table`]) an entry whose gradient is 0 keeps
/// its value and moments, and the others follow the scalar reference with the parameter's
/// step count, bit for bit in f64; a weight in the same group is updated densely; without the
/// flag the table is dense too. f32 (the host path) keeps the skipped entries' bits and
/// follows the f64 run to f32 precision.
#[test]
fn sparse_tables_skip_the_entries_without_gradient() {
    use iron_neural::params::{NamedVar, ParamKind};
    let named = |name: &str, var: &Var, kind| NamedVar {
        name: name.into(),
        var: var.clone(),
        kind,
    };
    // Table entry i has no gradient when i % 3 == 0, and entry 1 none on even steps.
    let g_at = |k: usize, i: usize| {
        if i.is_multiple_of(3) || (i == 1 && k.is_multiple_of(2)) {
            0.0
        } else {
            grad_value(k, i)
        }
    };
    let t0: Vec<f64> = (0..12).map(|i| 0.1 * i as f64 - 0.4).collect();
    let run = |dtype: DType, sparse: bool| -> (Vec<f64>, Vec<f64>) {
        let dev = Device::Cpu;
        let table = Var::from_tensor(
            &Tensor::from_slice(&t0, (6, 2), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let weight = Var::from_tensor(
            &Tensor::from_slice(&[0.5f64, -0.25, 2.0], 3, &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let group = ParamGroup::of_vars(
            "g",
            1e-2,
            vec![
                named("t", &table, ParamKind::Table),
                named("w", &weight, ParamKind::Weight),
            ],
        );
        assert_eq!(group.tables.iter().collect::<Vec<_>>(), ["t"]);
        let config = AdamConfig {
            sparse_tables: sparse,
            ..Default::default()
        };
        let mut adam = Adam::new(vec![group], config).unwrap();
        for k in 0..30 {
            let gt: Vec<f64> = (0..12).map(|i| g_at(k, i)).collect();
            let gw: Vec<f64> = (0..3)
                .map(|i| if i == 0 { 0.0 } else { grad_value(k, i + 20) })
                .collect();
            let mut grads = GradStore::default();
            let t = |v: &[f64], shape: &[usize]| {
                Tensor::from_slice(v, shape, &dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap()
            };
            grads.insert(table.as_tensor(), t(&gt, &[6, 2]));
            grads.insert(weight.as_tensor(), t(&gw, &[3]));
            adam.step(&grads, 1.0).unwrap();
        }
        (values(&table), values(&weight))
    };
    // The references: the table's entries skip their gradient-free steps (but count them),
    // the weight's are dense.
    let reference = |sparse: bool| -> (Vec<f64>, Vec<f64>) {
        let mut tab: Vec<Scalar> = t0
            .iter()
            .map(|&theta| Scalar {
                theta,
                ..Default::default()
            })
            .collect();
        let mut w: Vec<Scalar> = [0.5, -0.25, 2.0]
            .iter()
            .map(|&theta| Scalar {
                theta,
                ..Default::default()
            })
            .collect();
        for k in 0..30 {
            for (i, s) in tab.iter_mut().enumerate() {
                let g = g_at(k, i);
                if sparse && g == 0.0 {
                    s.t += 1;
                } else {
                    scalar_step(s, g, 1e-2);
                }
            }
            for (i, s) in w.iter_mut().enumerate() {
                scalar_step(s, if i == 0 { 0.0 } else { grad_value(k, i + 20) }, 1e-2);
            }
        }
        (
            tab.iter().map(|s| s.theta).collect(),
            w.iter().map(|s| s.theta).collect(),
        )
    };
    for sparse in [true, false] {
        let (tab, w) = run(DType::F64, sparse);
        let (rt, rw) = reference(sparse);
        let same = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same(&tab, &rt), "sparse {sparse}: {tab:?} vs {rt:?}");
        assert!(same(&w, &rw), "sparse {sparse}: {w:?} vs {rw:?}");
        for i in (0..12).step_by(3) {
            // Never a gradient: untouched when sparse; moved by nothing when dense either
            // (m stays 0), so the skipped entry 1 is the one that tells them apart.
            assert_eq!(tab[i], t0[i]);
        }
        let moved_on_skipped_steps = tab[1] != reference(true).0[1];
        assert_eq!(moved_on_skipped_steps, !sparse, "entry 1");
        // The weight's element 0 has no gradient either, and is updated densely (m = 0).
        assert_eq!(w[0], 0.5);

        let (t32, w32) = run(DType::F32, sparse);
        for (a, b) in t32.iter().zip(&tab).chain(w32.iter().zip(&w)) {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "f32 {a} vs f64 {b}"
            );
        }
        for i in (0..12).step_by(3) {
            assert_eq!(t32[i], t0[i] as f32 as f64);
        }
    }
}
