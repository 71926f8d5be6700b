//! `model.glb` passes the Khronos glTF validator (npm package `gltf-validator`), run through
//! `scripts/validate_glb.js` with Node.js.
//!
//! The validator is looked up in `$IRON_NPM_PREFIX/node_modules` (default
//! `$HOME/.cache/iron-npm/node_modules`, where `.ci/run` installs it with
//! `npm install --prefix "$HOME/.cache/iron-npm" gltf-validator` and then sets
//! `IRON_REQUIRE_GLTF_VALIDATOR=1`). When that variable is set a missing validator fails the
//! test; otherwise (a machine with only Rust, the README's promise, or a CI machine where npm
//! could not reach its registry) the validator step is reported as not run, loudly, after the
//! structural checks pass.

use iron_core::DVec3;
use iron_core::brdf::Material;
use iron_core::export::gltf::glb_bytes;
use iron_core::export::{
    BakeOptions, ExtractOptions, UnwrapOptions, bake_textures, extract_mesh, unwrap,
};
use iron_core::synth::scenes::{Frame, SyntheticScene};
use std::path::PathBuf;
use std::process::Command;

fn npm_prefix() -> PathBuf {
    match std::env::var_os("IRON_NPM_PREFIX") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(std::env::var_os("HOME").expect("HOME is not set"))
            .join(".cache/iron-npm"),
    }
}

#[test]
fn glb_passes_the_khronos_validator() {
    // A small export of the frame scene (spatially varying specular and roughness).
    let scene = Frame;
    let sdf = |p: &[DVec3]| anyhow::Ok(p.iter().map(|&q| scene.sdf(q)).collect::<Vec<f64>>());
    let mats = |p: &[DVec3], _: &[DVec3]| {
        anyhow::Ok(
            p.iter()
                .map(|&q| scene.material(q))
                .collect::<Vec<Material>>(),
        )
    };
    let ex = extract_mesh(
        &sdf,
        &ExtractOptions {
            samples_shortest: 64,
            coarse_resolution: 64,
            ..Default::default()
        },
    )
    .unwrap();
    let uv = unwrap(
        &ex.mesh,
        &UnwrapOptions {
            texture_size: 128,
            gutter_texels: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let baked = bake_textures(
        &uv.mesh,
        &mats,
        &BakeOptions {
            size: 128,
            ..Default::default()
        },
    )
    .unwrap();
    let bytes = glb_bytes(&uv.mesh, &baked.textures).unwrap();
    assert_eq!(&bytes[0..4], b"glTF");
    assert_eq!(
        u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
        bytes.len()
    );
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("model.glb");
    std::fs::write(&file, &bytes).unwrap();

    let modules = npm_prefix().join("node_modules");
    let script = iron_core::testing::crate_dir().join("../../scripts/validate_glb.js");
    let how = format!(
        "this test needs Node.js and the gltf-validator npm package in {}: run \
         `npm install --prefix {} gltf-validator` (or set IRON_NPM_PREFIX); .ci/run does this",
        modules.display(),
        npm_prefix().display()
    );
    let have_node = Command::new("node").arg("--version").output().is_ok();
    if !(have_node && modules.join("gltf-validator").is_dir()) {
        assert!(
            std::env::var_os("IRON_REQUIRE_GLTF_VALIDATOR").is_none(),
            "gltf-validator not found; {how}"
        );
        eprintln!("NOTE: the Khronos glTF validator was NOT run: {how}");
        return;
    }
    let out = Command::new("node")
        .arg(&script)
        .arg(&file)
        .env("NODE_PATH", &modules)
        .output()
        .unwrap_or_else(|e| panic!("cannot run node ({e}); {how}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{text}");
    assert!(
        out.status.success(),
        "the glTF validator reports errors:\n{text}"
    );
    assert!(text.contains(" 0 errors"), "{text}");
}
