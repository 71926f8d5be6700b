//! Upper bounds of the training sizes a user can set (`--set`, a preset file, a run's
//! `config.toml`), checked when the config is resolved ([`crate::config::RunConfig::resolve`],
//! through the stages' `validate`), before anything is allocated: a size above its bound is an
//! error naming the key, instead of an allocation failure or a run that cannot end.
//!
//! Each bound lies far above what the paper (`paper` preset) and big machines use, and below
//! sizes that ask for more memory than a machine has even with the smallest networks:
//!
//! | keys | bound | paper |
//! |---|---|---|
//! | `stage{1,2}.train.iterations` | [`MAX_ITERATIONS`] | 100k, 50k |
//! | `stage1.train.rays_per_batch` | [`MAX_RAYS_PER_BATCH`] | 512 |
//! | `stage1.renderer.{n_samples, n_importance, n_outside}` | [`MAX_SAMPLES`] each | 64, 64, 32 |
//! | `stage2.train.patch_size` | [`MAX_PATCH_SIZE`] | 128 |
//! | `stage2.train.eikonal_points` | [`MAX_EIKONAL_POINTS`] | 8192 |
//! | `stage2.intersect.dense_samples` | [`MAX_SAMPLES`] | 128 |
//! | `stage2.{intersect,edges}.max_steps` | [`MAX_STEPS`] | 16 |
//! | `stage2.{intersect,edges}.max_points_per_eval` | [`MAX_POINTS_PER_EVAL`] | 65536 |
//! | every network's `width`, `view_width`, `stage1.sdf.feature_size` | [`MAX_WIDTH`] | 256 |
//! | every network's `hidden_layers` | [`MAX_HIDDEN_LAYERS`] | 8, 4 |
//! | every network's `n_freqs`, `pos_freqs`, `dir_freqs` | [`MAX_FREQS`] | 4–10 |
//! | `stage{1,2}.output.{mesh_resolution, val_mesh_resolution}` | [`MAX_MESH_RESOLUTION`] | 512, 64 |
//! | `stage{1,2}.output.chunk_rays` | [`MAX_CHUNK_RAYS`] | 512, 4096 |
//! | `stage{1,2}.output.chunk_points` | [`MAX_CHUNK_POINTS`] | 32768, 65536 |
//! | `stage{1,2}.output.val_downscale` | [`MAX_VAL_DOWNSCALE`] | 4, 2 |

use anyhow::{Result, ensure};

/// Iterations of a stage: 100 times the paper's stage 1 (at a second an iteration, months).
pub const MAX_ITERATIONS: u64 = 10_000_000;
/// Rays of one stage-1 batch: 32 times the paper's 512 (which already needs about 7 GB with the
/// paper's networks).
pub const MAX_RAYS_PER_BATCH: u64 = 16_384;
/// Samples along a ray, per kind (stage 1's stratified, importance and background samples,
/// stage 2's dense intersection samples): 16 times the paper's 64.
pub const MAX_SAMPLES: u64 = 1024;
/// Side of stage 2's square patch in pixels: 4 times the paper's 128 (16 times the pixels).
pub const MAX_PATCH_SIZE: u64 = 512;
/// Uniform eikonal points of a stage-2 iteration: 128 times the paper's 8192.
pub const MAX_EIKONAL_POINTS: u64 = 1 << 20;
/// Sphere-tracing and edge-search steps: 64 times the paper's 16.
pub const MAX_STEPS: u64 = 1024;
/// Points of one network evaluation during intersection and edge search: 64 times the
/// paper's 65536.
pub const MAX_POINTS_PER_EVAL: u64 = 1 << 22;
/// Width of a network's hidden layers (and of the SDF feature): 16 times the paper's 256.
pub const MAX_WIDTH: u64 = 4096;
/// Hidden layers of a network: 8 times the paper's 8.
pub const MAX_HIDDEN_LAYERS: u64 = 64;
/// Frequencies of a positional encoding: beyond about 24, `2^k · x` in f32 is noise.
pub const MAX_FREQS: u64 = 32;
/// Marching-cubes samples per axis: the grid of 1024³ SDF values takes 8 GB (f64), the
/// paper's 512³ 1 GB.
pub const MAX_MESH_RESOLUTION: u64 = 1024;
/// Rays rendered at once outside training: 32 times stage 1's 512, 4 times stage 2's 4096.
pub const MAX_CHUNK_RAYS: u64 = 16_384;
/// SDF points evaluated at once outside training: 16 times the paper's 65536.
pub const MAX_CHUNK_POINTS: u64 = 1 << 20;
/// Downscale factor of the validation view (an image 64 times smaller is a few pixels).
pub const MAX_VAL_DOWNSCALE: u64 = 64;

/// Checks that the size `key = value` is at most `max`, the key's upper bound (module docs).
pub fn ensure_at_most(key: &str, value: impl Into<u64>, max: u64) -> Result<()> {
    let value = value.into();
    ensure!(
        value <= max,
        "{key} = {value} is above its upper bound {max} (larger sizes ask for more memory or \
         time than a run can have): lower it"
    );
    Ok(())
}

/// [`ensure_at_most`] for a `usize` value.
pub fn ensure_size_at_most(key: &str, value: usize, max: u64) -> Result<()> {
    ensure_at_most(key, u64::try_from(value).unwrap_or(u64::MAX), max)
}

/// The bounds of a network's shape: `{prefix}.width`, `.hidden_layers` and the frequency
/// counts named in `freqs` (key suffix, value).
pub fn ensure_network_bounds(
    prefix: &str,
    width: usize,
    hidden_layers: usize,
    freqs: &[(&str, usize)],
) -> Result<()> {
    ensure_size_at_most(&format!("{prefix}.width"), width, MAX_WIDTH)?;
    ensure_size_at_most(
        &format!("{prefix}.hidden_layers"),
        hidden_layers,
        MAX_HIDDEN_LAYERS,
    )?;
    for (name, n) in freqs {
        ensure_size_at_most(&format!("{prefix}.{name}"), *n, MAX_FREQS)?;
    }
    Ok(())
}

/// Bytes of activations, their derivatives and gradients kept per point and per hidden unit
/// through a training step (forward values, φ', the ∇ₓS sweep, the backward): measured about
/// 7 GB for the paper's stage 1 at 512 rays, which this factor reproduces.
const BYTES_PER_POINT_UNIT: u64 = 4 * 6;

/// An estimate of the memory a training iteration of stage `stage` of `config` needs, in
/// bytes: the points a batch evaluates times the hidden units of the networks that see them.
/// Checked against what the machine has ([`iron_core::limits::check_memory`]) when a run is
/// planned, so that a batch too large for the machine is refused with the keys to lower instead
/// of ending in an allocation failure.
pub fn training_memory(config: &crate::config::RunConfig, stage: u32) -> u64 {
    if stage == 1 {
        stage1_rays_memory(config, config.stage1.train.rays_per_batch)
    } else {
        let s2 = &config.stage2;
        // Surface points of the patch, the inside and outside rays of its edge pixels (at most
        // one each per pixel), and the eikonal points.
        let pixels = u64::from(s2.train.patch_size).pow(2);
        let eikonal = s2.train.eikonal_points as u64 * sdf_units(config);
        (3 * pixels * stage2_units(config) + eikonal) * BYTES_PER_POINT_UNIT
    }
}

/// An estimate of the memory a validation (or eval) render of stage `stage` needs, in bytes:
/// one chunk of `output.chunk_rays` rays evaluated as a training batch is (the normals need the
/// same sweep), the stage-2 rays without their edge rays.
pub fn render_memory(config: &crate::config::RunConfig, stage: u32) -> u64 {
    if stage == 1 {
        stage1_rays_memory(config, config.stage1.output.chunk_rays)
    } else {
        config.stage2.output.chunk_rays as u64 * stage2_units(config) * BYTES_PER_POINT_UNIT
    }
}

/// The bytes the hash tables of stage `stage` of `config` hold while training: each f32 entry
/// with its gradient and two Adam moments (4 × 4 bytes), for the hash SDF's table (both stages)
/// and the material texture's (stage 2). 0 without hash fields.
pub fn table_memory(config: &crate::config::RunConfig, stage: u32) -> u64 {
    use crate::encodings::HashGrid;
    use crate::fields::SdfFieldKind;
    let bytes = |cfg: &crate::encodings::HashGridConfig| {
        HashGrid::new(cfg).map_or(0, |g| {
            let (entries, features) = g.table_shape();
            (entries * features) as u64 * 16
        })
    };
    let sdf = match config.stage1.sdf.field {
        SdfFieldKind::Hash => bytes(&config.stage1.sdf.hash),
        SdfFieldKind::Mlp => 0,
    };
    let texture = &config.stage2.texture;
    if stage == 2 && texture.enabled {
        sdf + bytes(&texture.hash)
    } else {
        sdf
    }
}

fn units(layers: usize, width: usize) -> u64 {
    (layers * width) as u64
}

fn sdf_units(config: &crate::config::RunConfig) -> u64 {
    units(config.stage1.sdf.hidden_layers, config.stage1.sdf.width)
}

/// Hidden units a stage-2 surface point meets: SDF, diffuse albedo, specular and roughness heads.
fn stage2_units(config: &crate::config::RunConfig) -> u64 {
    let (s1, s2) = (&config.stage1, &config.stage2);
    sdf_units(config)
        + units(s1.radiance.hidden_layers, s1.radiance.width)
        + units(s2.specular.head.hidden_layers, s2.specular.head.width)
        + units(s2.roughness.hidden_layers, s2.roughness.width)
}

/// Bytes of `rays` stage-1 rays: their samples inside the unit sphere through the SDF and
/// colour networks, outside it through the background network.
fn stage1_rays_memory(config: &crate::config::RunConfig, rays: usize) -> u64 {
    let s1 = &config.stage1;
    let rays = rays as u64;
    let inside = rays * (s1.renderer.n_samples + s1.renderer.n_importance) as u64;
    let outside = rays * s1.renderer.n_outside as u64;
    let radiance = units(s1.radiance.hidden_layers, s1.radiance.width);
    let background = units(s1.background.hidden_layers, s1.background.width);
    (inside * (sdf_units(config) + radiance) + outside * background) * BYTES_PER_POINT_UNIT
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RunConfig;

    fn config(preset: &str, overrides: &[&str]) -> RunConfig {
        RunConfig::resolve(RunConfig::preset(preset).unwrap(), overrides).unwrap()
    }

    #[test]
    fn training_memory_matches_the_measured_paper_stage1_and_grows_with_the_batch() {
        let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
        let paper = gib(training_memory(&config("paper", &[]), 1));
        assert!((5.0..9.0).contains(&paper), "paper stage 1: {paper:.2} GiB");
        let cpu = gib(training_memory(&config("cpu", &[]), 1));
        assert!(cpu < 0.5, "cpu stage 1: {cpu:.2} GiB");
        let big = config("paper", &["stage1.train.rays_per_batch=16384"]);
        assert!(gib(training_memory(&big, 1)) > 30.0 * paper);
        let s2 = gib(training_memory(&config("paper", &[]), 2));
        assert!((0.5..10.0).contains(&s2), "paper stage 2: {s2:.2} GiB");
        // The cpu preset's stage-1 validation chunk of 1024 rays: measured about 0.55 GiB more
        // at the peak than a chunk of 256 (`iron train --stage 1` on 1024² photos).
        let chunk = |n: usize| {
            let c = config("cpu", &[&format!("stage1.output.chunk_rays={n}")]);
            gib(render_memory(&c, 1))
        };
        let measured = chunk(1024) - chunk(256);
        assert!((0.4..0.7).contains(&measured), "{measured:.2} GiB");
    }

    /// The tables' bytes are 16 per entry of the variables of kind `Table` the stage-2 model of
    /// the config builds (the SDF's table, and the texture's when it is on), and 0 without.
    #[test]
    fn table_memory_counts_the_models_tables() {
        use crate::params::{ParamKind, Parameters};
        let tables = |c: &RunConfig| -> u64 {
            let m = crate::stage2::Stage2Model::new(
                c,
                1.0,
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap();
            m.named_vars()
                .iter()
                .filter(|v| v.kind == ParamKind::Table)
                .map(|v| v.var.elem_count() as u64 * 16)
                .sum()
        };
        let small = [
            "stage1.sdf.hash.log2_table=12",
            "stage2.texture.hash.log2_table=12",
        ];
        let fast = config("fast", &small);
        let sdf_only = config(
            "fast",
            &[&small[..], &["stage2.texture.enabled=false"]].concat(),
        );
        let texture_only = config("cpu", &["stage2.texture.enabled=true"]);
        assert_eq!(table_memory(&fast, 2), tables(&fast));
        assert_eq!(table_memory(&sdf_only, 2), tables(&sdf_only));
        assert_eq!(table_memory(&fast, 1), tables(&sdf_only));
        assert_eq!(table_memory(&texture_only, 2), tables(&texture_only));
        assert_eq!(table_memory(&texture_only, 1), 0);
        assert!(table_memory(&sdf_only, 1) > 0);
        assert_eq!(table_memory(&config("cpu", &[]), 2), 0);
    }
}
