//! Fuzzing of checkpoint reading (issue 22, item 6): `Checkpoint::from_bytes` (the safetensors
//! container, its JSON header and iron's metadata), then what resuming does with the result
//! (sampler state, model and optimizer restore), from valid checkpoints mutated by the engine
//! of iron-core's fuzz tests. The reader must return `Ok` or an error naming the file, without
//! a panic, an allocation sized by an unchecked header value, or a hang.
//!
//! `IRON_FUZZ_SECONDS=600 cargo test --release -p iron-neural --test fuzz_checkpoint --
//! --nocapture` runs it for ten minutes.

#[path = "../../iron-core/tests/fuzz_common/mod.rs"]
mod fuzz_common;

use std::path::Path;

use candle_core::{Device, Tensor, Var};
use fuzz_common::{Seed, Target, fuzz};
use iron_neural::checkpoint::Checkpoint;
use iron_neural::optim::{Adam, AdamConfig, ParamGroup};
use iron_neural::pixel_sampler::{PixelSampler, PixelSamplerState};

const TOKENS: &[&str] = &[
    "dtype",
    "shape",
    "data_offsets",
    "__metadata__",
    "iron.format",
    "iron.iteration",
    "iron-checkpoint-1",
    "iron-checkpoint-2",
    "model/",
    "optim/",
    "m/",
    "v/",
    "step/",
    "sampler",
    "F32",
    "F64",
    "F16",
    "BF16",
    "BOOL",
    "U8",
    "I8",
    "I16",
    "U16",
    "I32",
    "U32",
    "I64",
    "U64",
    "C64",
    "F8_E4M3",
    "F8_E5M2",
    "F8_E8M0",
    "F6_E2M3",
    "F6_E3M2",
    "F4",
    "E8M0",
    "1099511627776",
];

/// A small model: an f32 matrix, an f64 vector, an f64 scalar-like parameter.
fn model(dev: &Device) -> Vec<(String, Var)> {
    let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
    let b: Vec<f64> = (0..4).map(|i| f64::from(i) * 1e-3).collect();
    vec![
        (
            "sdf.lin0.w".into(),
            Var::from_slice(&w, (3, 4), dev).unwrap(),
        ),
        ("sdf.lin0.b".into(), Var::from_slice(&b, 4, dev).unwrap()),
        ("light".into(), Var::from_slice(&[8.0f64], 1, dev).unwrap()),
    ]
}

fn adam(vars: &[(String, Var)]) -> Adam {
    Adam::new(
        vec![
            ParamGroup::new("sdf", 1e-4, vars[..2].to_vec()),
            ParamGroup::new("light", 1e-2, vars[2..].to_vec()),
        ],
        AdamConfig::default(),
    )
    .unwrap()
}

fn seeds() -> Vec<Seed> {
    let dev = Device::Cpu;
    let vars = model(&dev);
    let mut opt = adam(&vars);
    let mut g = candle_core::backprop::GradStore::default();
    for (_, v) in &vars {
        g.insert(v.as_tensor(), v.as_tensor().affine(0.5, 0.1).unwrap());
    }
    opt.step(&g, 1.0).unwrap();
    let mut sampler = PixelSampler::new(vec![(8, 8); 3], 16, 7).unwrap();
    sampler.next_pixels();
    let mut full = Checkpoint::from_model(1234, &vars)
        .unwrap()
        .with_optimizer(&opt)
        .unwrap();
    full.set_meta_json("sampler", &sampler.state()).unwrap();
    full.set_meta("seconds", "12.5").unwrap();
    full.set_meta("config", "[train]\nlr = 5e-4\n").unwrap();
    // Other dtypes a checkpoint may hold, and an empty tensor.
    let mut odd = Checkpoint::new(3);
    odd.model.insert(
        "ints".into(),
        Tensor::from_slice(&[1i64, -2, 3], 3, &dev).unwrap(),
    );
    odd.model.insert(
        "bytes".into(),
        Tensor::from_slice(&[1u8, 2, 3, 4], (2, 2), &dev).unwrap(),
    );
    odd.model.insert(
        "empty".into(),
        Tensor::zeros((0, 3, 2), candle_core::DType::F32, &dev).unwrap(),
    );
    odd.optimizer.insert(
        "u32".into(),
        Tensor::from_slice(&[7u32], (1, 1, 1), &dev).unwrap(),
    );
    vec![
        Seed::new("ckpt_1234.safetensors", full.to_bytes().unwrap()),
        Seed::new("ckpt_1234.safetensors", odd.to_bytes().unwrap()),
    ]
}

#[test]
fn checkpoint_from_bytes_never_panics_or_overallocates() {
    let dev = Device::Cpu;
    let target = Target {
        name: "checkpoint",
        seeds: seeds(),
        tokens: TOKENS,
        default_cases: 2000,
        // The JSON header's maps and shape vectors, and the tensors (copied once).
        alloc_per_byte: 64,
        alloc_slack: 1 << 16,
    };
    let origin = Path::new("run/stage1/ckpt_1234.safetensors");
    fuzz(&target, |_, bytes| {
        let ck = Checkpoint::from_bytes(bytes, &dev, origin)?;
        // What resuming does with it; these fail cleanly on a checkpoint of another model.
        if let Ok(state) = ck.meta_json::<PixelSamplerState>("sampler") {
            let mut sampler = PixelSampler::new(vec![(8, 8); 3], 16, 7).unwrap();
            let _ = sampler.restore(&state);
        }
        let vars = model(&dev);
        let mut opt = adam(&vars);
        if ck.restore_model(&vars).is_ok() {
            let _ = ck.restore_optimizer(&mut opt);
        }
        Ok(())
    });
}

/// A checkpoint of one tensor `model/x` of `dtype` and `shape` holding `data`.
fn one_tensor(dtype: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let header = format!(
        "{{\"__metadata__\":{{\"iron.format\":\"iron-checkpoint-1\",\"iron.iteration\":\"1\"}},\
         \"model/x\":{{\"dtype\":\"{dtype}\",\"shape\":{shape},\"data_offsets\":[0,{}]}}}}",
        data.len()
    );
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend(header.as_bytes());
    b.extend(data);
    b
}

/// A tensor with a zero dimension and others whose product overflows `usize` has no data, so
/// safetensors accepts it. Before: candle's stride computation overflowed ("attempt to multiply
/// with overflow" in debug builds; wrapped strides in release). Now: an error naming the file
/// and the tensor.
#[test]
fn checkpoint_zero_sized_tensor_with_overflowing_dims_is_an_error() {
    let origin = Path::new("run/ckpt_1.safetensors");
    for shape in [
        "[0,4294967296,4294967296,4294967296]",
        "[0,18446744073709551615,2]",
    ] {
        let e = Checkpoint::from_bytes(&one_tensor("F32", shape, &[]), &Device::Cpu, origin)
            .unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("ckpt_1.safetensors") && e.contains("model/x"),
            "{e}"
        );
    }
    // Zero-sized tensors with sensible shapes still load.
    let ck =
        Checkpoint::from_bytes(&one_tensor("F32", "[0,3,2]", &[]), &Device::Cpu, origin).unwrap();
    assert_eq!(ck.model["x"].dims(), [0, 3, 2]);
}
