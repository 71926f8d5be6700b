//! File writers of an ASSET folder: the OBJ + MTL pair, the texture maps (PNG for viewers, linear
//! EXR copies of every map) and the Mitsuba 3 scene. The GLB is in [`super::gltf`].
//!
//! # Encodings
//! - `diffuse_albedo.png`: 8-bit RGB, **sRGB** transfer curve (IEC 61966-2-1: 12.92·x below
//!   0.0031308, else 1.055·x^(1/2.4) − 0.055), what Blender, glTF viewers and MTL readers
//!   assume for colour maps. (The datasets' PNGs use a pure 2.2 gamma; for textures the sRGB
//!   curve is the one viewers decode, so it is used here.)
//! - `specular_albedo.png`: 8-bit RGB, linear (non-colour data).
//! - `roughness.png`: 8-bit grey, linear, √α (the "perceptual" roughness of glTF and of
//!   Blender's Principled BSDF, which is what `Pr` / `map_Pr` means to the readers of the MTL
//!   PBR extension).
//! - `diffuse_albedo.exr`, `specular_albedo.exr`: linear RGB float; `roughness_alpha.exr`: the
//!   GGX α itself (grey float). These are the exact baked values that [`super::read_asset`]
//!   and the reference renderer use.

use super::{
    AssetMaps, FILE_DIFFUSE_EXR, FILE_DIFFUSE_PNG, FILE_MTL, FILE_OBJ, FILE_ROUGHNESS_EXR,
    FILE_ROUGHNESS_PNG, FILE_SPECULAR_EXR, FILE_SPECULAR_PNG, FILE_XML, MATERIAL_NAME,
};
use crate::brdf::{IRON_EXT_IOR, IRON_INT_IOR};
use crate::camera::Camera;
use crate::geometry::{ObjWriteOptions, TriMesh, write_obj};
use crate::image::{ExrPrecision, write_exr};
use crate::render::Light;
use anyhow::{Context, Result, bail};
use glam::DVec3;
use std::fmt::Write as _;
use std::path::Path;

/// sRGB encoding (IEC 61966-2-1) of a linear value to 8 bits, clamped to [0, 1]; NaN → 0.
pub fn encode_srgb(linear: f32) -> u8 {
    let x = if linear.is_nan() {
        0.0
    } else {
        linear.clamp(0.0, 1.0)
    };
    let e = if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (e * 255.0 + 0.5) as u8
}

/// Inverse of [`encode_srgb`] (8-bit sRGB to linear).
pub fn decode_srgb(v: u8) -> f32 {
    let e = v as f32 / 255.0;
    if e <= 0.040_45 {
        e / 12.92
    } else {
        ((e + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear 8-bit encoding of a value in [0, 1] (clamped; NaN → 0).
pub fn encode_linear(v: f32) -> u8 {
    let x = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    (x * 255.0 + 0.5) as u8
}

/// PNG file bytes of 8-bit pixels (`channels` 1, 3 or 4), rows top to bottom.
pub fn png_bytes(width: usize, height: usize, channels: usize, data: &[u8]) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    use image::codecs::png::PngEncoder;
    let ty = match channels {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        4 => image::ExtendedColorType::Rgba8,
        c => bail!("cannot encode a PNG with {c} channels"),
    };
    if data.len() != width * height * channels {
        bail!(
            "PNG buffer of {} bytes for {width}x{height}x{channels}",
            data.len()
        );
    }
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(data, width as u32, height as u32, ty)
        .context("cannot encode PNG")?;
    Ok(out)
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes the PNG and EXR maps into `dir` (file names and encodings in the module docs).
pub fn write_maps(dir: &Path, maps: &AssetMaps) -> Result<()> {
    let (w, h) = (maps.diffuse.width, maps.diffuse.height);
    let d: Vec<u8> = maps.diffuse.data.iter().map(|&v| encode_srgb(v)).collect();
    write_bytes(&dir.join(FILE_DIFFUSE_PNG), &png_bytes(w, h, 3, &d)?)?;
    let s: Vec<u8> = maps
        .specular
        .data
        .iter()
        .map(|&v| encode_linear(v))
        .collect();
    write_bytes(&dir.join(FILE_SPECULAR_PNG), &png_bytes(w, h, 3, &s)?)?;
    let r: Vec<u8> = maps
        .roughness
        .data
        .iter()
        .map(|&a| encode_linear(a.max(0.0).sqrt()))
        .collect();
    write_bytes(&dir.join(FILE_ROUGHNESS_PNG), &png_bytes(w, h, 1, &r)?)?;
    write_exr(dir.join(FILE_DIFFUSE_EXR), &maps.diffuse, ExrPrecision::F32)?;
    write_exr(
        dir.join(FILE_SPECULAR_EXR),
        &maps.specular,
        ExrPrecision::F32,
    )?;
    write_exr(
        dir.join(FILE_ROUGHNESS_EXR),
        &maps.roughness,
        ExrPrecision::F32,
    )?;
    Ok(())
}

/// The text of `mesh.mtl`: one material with the PBR extension of MTL.
pub fn mtl_text(mean_alpha: f64) -> String {
    format!(
        "# written by iron: IRON's rough-plastic material (Mitsuba 0.6 roughplastic, GGX).\n\
         # map_Kd: diffuse albedo, sRGB PNG. map_Ks: specular albedo, linear PNG.\n\
         # map_Pr: roughness sqrt(alpha) (alpha = GGX alpha), linear PNG (PBR extension of MTL).\n\
         # Linear float copies: {FILE_DIFFUSE_EXR}, {FILE_SPECULAR_EXR}, {FILE_ROUGHNESS_EXR} (alpha).\n\
         newmtl {MATERIAL_NAME}\n\
         Ka 0 0 0\n\
         Kd 1 1 1\n\
         Ks 1 1 1\n\
         Ni {IRON_INT_IOR}\n\
         Pr {pr}\n\
         Pm 0\n\
         d 1\n\
         illum 2\n\
         map_Kd {FILE_DIFFUSE_PNG}\n\
         map_Ks {FILE_SPECULAR_PNG}\n\
         map_Pr {FILE_ROUGHNESS_PNG}\n",
        pr = mean_alpha.max(0.0).sqrt()
    )
}

/// Writes `mesh.obj` (with `mtllib mesh.mtl`, relative to the OBJ) and `mesh.mtl` into `dir`.
pub fn write_obj_mtl(dir: &Path, mesh: &TriMesh, mean_alpha: f64) -> Result<()> {
    write_obj(
        &dir.join(FILE_OBJ),
        mesh,
        &ObjWriteOptions {
            mtllib: Some(FILE_MTL.into()),
            usemtl: Some(MATERIAL_NAME.into()),
        },
    )?;
    write_bytes(&dir.join(FILE_MTL), mtl_text(mean_alpha).as_bytes())
}

fn v3(v: DVec3) -> String {
    format!("{}, {}, {}", v.x, v.y, v.z)
}

/// The text of `scene.xml`: a Mitsuba 3 scene rendering the asset like IRON's flash setup.
///
/// `light`: a collocated flash is placed at the camera centre; a point light at its position.
/// `mean_alpha`: Mitsuba 3's `roughplastic` takes one scalar `alpha`, so the texture's mean is
/// written (the per-texel map stays in `roughness_alpha.exr`).
pub fn mitsuba_xml(camera: &Camera, light: &Light, mean_alpha: f64) -> String {
    let (position, intensity) = match *light {
        Light::Collocated { intensity } => (camera.center(), intensity),
        // `export` refuses a spot before writing anything (`check_export_light`).
        Light::Point {
            position,
            intensity,
        }
        | Light::Spot {
            position,
            intensity,
            ..
        } => (position, intensity),
    };
    let origin = camera.center();
    let target = origin + camera.forward();
    // OpenCV camera: y points down in the image, so "up" is the camera's −y in world space.
    let up = -camera.rotation.row(1);
    let (w, h) = (camera.width as f64, camera.height as f64);
    let fx = camera.k.x_axis.x;
    let (cx, cy) = (camera.k.z_axis.x, camera.k.z_axis.y);
    let fov_x = (2.0 * (0.5 * w / fx).atan()).to_degrees();
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<?xml version="1.0" encoding="utf-8"?>
<!-- Written by iron: the exported asset under IRON's capture setup (a point light at the camera).
     Mitsuba 3 (scalar_rgb or llvm_ad_rgb variants).

     Diffuse convention: IRON follows Mitsuba 0.6's roughplastic (nonlinear=false), whose diffuse
     lobe is kd * T(wi) T(wo) / (pi eta^2 (1 - Fdr(alpha))). Mitsuba 3's divides by
     (1 - R3(alpha)) instead (its own internal reflectance), so the same kd renders darker in
     Mitsuba 3, by the factor (1 - R3(alpha)) / (1 - Fdr(alpha)) (about 1.11 at alpha 0.1,
     1.45 at 0.3, 2.0 at 0.6). The diffuse texture below is IRON's kd unscaled; to match IRON's
     renders, multiply diffuse_albedo.exr by that factor for the scene's alpha (the reference
     data's gt_materials.json calls it mitsuba3_kd_scale).

     Mitsuba 3's roughplastic takes a scalar alpha: the mean GGX alpha of the baked roughness
     map is used here; roughness_alpha.exr has the per-texel values.
     The sensor's fov is from fx only (square pixels assumed); the principal point offsets are
     (cx - W/2) / W and (cy - H/2) / H. -->
<scene version="3.0.0">
    <integrator type="path">
        <integer name="max_depth" value="2"/>
    </integrator>
    <sensor type="perspective">
        <string name="fov_axis" value="x"/>
        <float name="fov" value="{fov_x}"/>
        <float name="principal_point_offset_x" value="{ppx}"/>
        <float name="principal_point_offset_y" value="{ppy}"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="{origin}" target="{target}" up="{up}"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="64"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="{wi}"/>
            <integer name="height" value="{hi}"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <emitter type="point">
        <point name="position" value="{lp}"/>
        <rgb name="intensity" value="{li0}, {li1}, {li2}"/>
    </emitter>
    <bsdf type="roughplastic" id="{MATERIAL_NAME}">
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="{mean_alpha}"/>
        <float name="int_ior" value="{IRON_INT_IOR}"/>
        <float name="ext_ior" value="{IRON_EXT_IOR}"/>
        <boolean name="nonlinear" value="false"/>
        <texture type="bitmap" name="diffuse_reflectance">
            <string name="filename" value="{FILE_DIFFUSE_EXR}"/>
            <boolean name="raw" value="true"/>
        </texture>
        <texture type="bitmap" name="specular_reflectance">
            <string name="filename" value="{FILE_SPECULAR_EXR}"/>
            <boolean name="raw" value="true"/>
        </texture>
    </bsdf>
    <shape type="obj">
        <string name="filename" value="{FILE_OBJ}"/>
        <ref id="{MATERIAL_NAME}"/>
    </shape>
</scene>
"#,
        ppx = (cx - 0.5 * w) / w,
        ppy = (cy - 0.5 * h) / h,
        origin = v3(origin),
        target = v3(target),
        up = v3(up),
        wi = camera.width,
        hi = camera.height,
        lp = v3(position),
        li0 = intensity[0],
        li1 = intensity[1],
        li2 = intensity[2],
    );
    s
}

/// Writes [`mitsuba_xml`] to `dir/scene.xml`.
pub fn write_mitsuba_xml(
    dir: &Path,
    camera: &Camera,
    light: &Light,
    mean_alpha: f64,
) -> Result<()> {
    write_bytes(
        &dir.join(FILE_XML),
        mitsuba_xml(camera, light, mean_alpha).as_bytes(),
    )
}
