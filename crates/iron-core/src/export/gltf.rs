//! `model.glb`: a glTF 2.0 binary with one mesh (positions, normals, UVs, `u32` indices) and a
//! metallic-roughness PBR material, its textures embedded as PNG.
//!
//! # Material mapping (IRON → glTF)
//! - `baseColorTexture`: the diffuse albedo, sRGB-encoded (glTF requires sRGB base colour).
//!   The diffuse lobes differ (IRON's rough-plastic diffuse is transmitted twice through a rough
//!   dielectric interface; glTF's is a Lambertian under the specular layer), so this is the
//!   closest available meaning, not an identity.
//! - `metallicRoughnessTexture`: G = glTF roughness = √α, with α the GGX alpha of IRON
//!   (glTF's microfacet model uses α = roughness², so the lobe's width matches exactly);
//!   B = metallic = 0 (a dielectric); R unused (0). `metallicFactor` 0, `roughnessFactor` 1.
//! - `KHR_materials_ior`: `ior` = 1.49 / 1.000277 (IRON's polypropylene in air), so glTF's
//!   dielectric F0 equals IRON's 0.0387 instead of glTF's default 0.04.
//! - `KHR_materials_specular`: IRON scales the whole Fresnel-weighted specular lobe by the
//!   specular albedo `ks`. In the extension, `specular` (the factor times the A channel of
//!   `specularTexture`) scales both F0 and F90, i.e. the whole Fresnel curve: exactly IRON's
//!   grey `ks`. So A = max(ks) (linear), and the RGB of `specularColorTexture` carries the
//!   tint `ks / max(ks)` (sRGB-encoded as the extension requires), which scales F0 only: exact
//!   for grey specular (tint 1), an approximation for tinted (metal-mode) specular. One RGBA
//!   PNG serves both. ks above 1 is clamped to 1 (the extension's range).
//!
//! UVs: glTF's origin is the top-left of the image, so `v_glTF = 1 − v_OBJ` with the same PNG.

use super::writers::{encode_srgb, png_bytes};
use super::{AssetMaps, FILE_GLB};
use crate::brdf::IRON_ETA;
use crate::geometry::TriMesh;
use anyhow::{Context, Result, ensure};
use gltf_json as json;
use json::validation::Checked::Valid;
use json::validation::USize64;
use std::collections::BTreeMap;
use std::path::Path;

fn align4(buf: &mut Vec<u8>, fill: u8) {
    while !buf.len().is_multiple_of(4) {
        buf.push(fill);
    }
}

/// The glTF document being built and its binary chunk, with the one buffer that holds it.
struct Glb {
    root: json::Root,
    bin: Vec<u8>,
    buffer: json::Index<json::Buffer>,
}

/// The accessors of the mesh's vertex attributes and indices.
struct MeshAccessors {
    positions: json::Index<json::Accessor>,
    normals: json::Index<json::Accessor>,
    uvs: json::Index<json::Accessor>,
    indices: json::Index<json::Accessor>,
}

/// The textures of the material.
struct MaterialTextures {
    base: json::texture::Info,
    metallic_roughness: json::texture::Info,
    specular: json::texture::Info,
}

impl Glb {
    fn new() -> Self {
        let mut root = json::Root {
            asset: json::Asset {
                generator: Some(format!("iron {}", env!("CARGO_PKG_VERSION"))),
                ..Default::default()
            },
            ..Default::default()
        };
        let buffer = root.push(json::Buffer {
            byte_length: USize64(0), // set by `finish`
            name: None,
            uri: None,
            extensions: None,
            extras: Default::default(),
        });
        Self {
            root,
            bin: Vec::new(),
            buffer,
        }
    }

    /// Appends `data` to the binary chunk (4-byte aligned) as a buffer view.
    fn view(
        &mut self,
        data: &[u8],
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::buffer::View> {
        align4(&mut self.bin, 0);
        let offset = self.bin.len();
        self.bin.extend_from_slice(data);
        self.root.push(json::buffer::View {
            buffer: self.buffer,
            byte_length: USize64(data.len() as u64),
            byte_offset: Some(USize64(offset as u64)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: Default::default(),
        })
    }

    /// A buffer view of `data` and an accessor of `count` elements of type `ty` over it.
    fn accessor(
        &mut self,
        data: &[u8],
        target: json::buffer::Target,
        (count, ty, comp): (usize, json::accessor::Type, json::accessor::ComponentType),
        bounds: Option<([f32; 3], [f32; 3])>,
    ) -> json::Index<json::Accessor> {
        let view = self.view(data, Some(target));
        let (min, max) = match bounds {
            Some((lo, hi)) => (
                Some(json::Value::from(lo.to_vec())),
                Some(json::Value::from(hi.to_vec())),
            ),
            None => (None, None),
        };
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: None,
            count: USize64(count as u64),
            component_type: Valid(json::accessor::GenericComponentType(comp)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(ty),
            min,
            max,
            name: None,
            normalized: false,
            sparse: None,
        })
    }

    /// The mesh's positions (with their bounds), unit normals, UVs (`v` flipped to glTF's
    /// top-left origin) and `u32` indices.
    fn mesh_accessors(&mut self, mesh: &TriMesh, uvs: &[glam::DVec2]) -> MeshAccessors {
        use json::accessor::{ComponentType as C, Type as T};
        let normals = mesh
            .normals
            .clone()
            .unwrap_or_else(|| mesh.vertex_normals());
        let n = mesh.num_vertices();
        let f32_bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let pos: Vec<f32> = mesh
            .positions
            .iter()
            .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in pos.chunks_exact(3) {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let nrm: Vec<f32> = normals
            .iter()
            .flat_map(|v| {
                let v = v.as_vec3().normalize_or(glam::Vec3::Z);
                [v.x, v.y, v.z]
            })
            .collect();
        let tex: Vec<f32> = uvs
            .iter()
            .flat_map(|t| [t.x as f32, 1.0 - t.y as f32])
            .collect();
        let idx: Vec<u8> = mesh
            .triangles
            .iter()
            .flatten()
            .flat_map(|i| i.to_le_bytes())
            .collect();
        let array = json::buffer::Target::ArrayBuffer;
        let vec3 = (n, T::Vec3, C::F32);
        MeshAccessors {
            positions: self.accessor(&f32_bytes(&pos), array, vec3, Some((lo, hi))),
            normals: self.accessor(&f32_bytes(&nrm), array, vec3, None),
            uvs: self.accessor(&f32_bytes(&tex), array, (n, T::Vec2, C::F32), None),
            indices: self.accessor(
                &idx,
                json::buffer::Target::ElementArrayBuffer,
                (3 * mesh.num_triangles(), T::Scalar, C::U32),
                None,
            ),
        }
    }

    /// A PNG image embedded in the binary chunk and a texture of it with `sampler`.
    fn texture(
        &mut self,
        png: &[u8],
        name: &str,
        sampler: json::Index<json::texture::Sampler>,
    ) -> json::texture::Info {
        let v = self.view(png, None);
        let image = self.root.push(json::Image {
            buffer_view: Some(v),
            mime_type: Some(json::image::MimeType("image/png".into())),
            name: Some(name.into()),
            uri: None,
            extensions: None,
            extras: Default::default(),
        });
        let t = self.root.push(json::Texture {
            name: Some(name.into()),
            sampler: Some(sampler),
            source: image,
            extensions: None,
            extras: Default::default(),
        });
        json::texture::Info {
            index: t,
            tex_coord: 0,
            extensions: None,
            extras: Default::default(),
        }
    }

    /// The three maps as textures (module docs for their encodings).
    fn material_textures(&mut self, maps: &AssetMaps) -> Result<MaterialTextures> {
        let (w, h) = (maps.diffuse.width, maps.diffuse.height);
        let base: Vec<u8> = maps.diffuse.data.iter().map(|&v| encode_srgb(v)).collect();
        let mr: Vec<u8> = maps
            .roughness
            .data
            .iter()
            .flat_map(|&a| [0u8, super::writers::encode_linear(a.max(0.0).sqrt()), 0u8])
            .collect();
        let spec: Vec<u8> = maps
            .specular
            .data
            .chunks_exact(3)
            .flat_map(|ks| {
                let m = ks.iter().fold(0f32, |a, &b| a.max(b));
                let tint = |c: f32| if m > 0.0 { encode_srgb(c / m) } else { 255 };
                [
                    tint(ks[0]),
                    tint(ks[1]),
                    tint(ks[2]),
                    super::writers::encode_linear(m),
                ]
            })
            .collect();
        let sampler = self.root.push(json::texture::Sampler {
            mag_filter: Some(Valid(json::texture::MagFilter::Linear)),
            min_filter: Some(Valid(json::texture::MinFilter::LinearMipmapLinear)),
            ..Default::default()
        });
        Ok(MaterialTextures {
            base: self.texture(&png_bytes(w, h, 3, &base)?, "diffuse_albedo", sampler),
            metallic_roughness: self.texture(&png_bytes(w, h, 3, &mr)?, "roughness", sampler),
            specular: self.texture(&png_bytes(w, h, 4, &spec)?, "specular_albedo", sampler),
        })
    }

    /// The material of the module docs' mapping.
    fn material(&mut self, t: MaterialTextures) -> json::Index<json::Material> {
        use json::extensions::material as ext;
        self.root.push(json::Material {
            name: Some("iron_material".into()),
            pbr_metallic_roughness: json::material::PbrMetallicRoughness {
                base_color_texture: Some(t.base),
                metallic_factor: json::material::StrengthFactor(0.0),
                roughness_factor: json::material::StrengthFactor(1.0),
                metallic_roughness_texture: Some(t.metallic_roughness),
                ..Default::default()
            },
            extensions: Some(ext::Material {
                specular: Some(ext::Specular {
                    specular_factor: ext::SpecularFactor(1.0),
                    specular_texture: Some(t.specular.clone()),
                    specular_color_factor: ext::SpecularColorFactor([1.0; 3]),
                    specular_color_texture: Some(t.specular),
                    extras: Default::default(),
                }),
                ior: Some(ext::Ior {
                    ior: ext::IndexOfRefraction(IRON_ETA as f32),
                    extras: Default::default(),
                }),
                ..Default::default()
            }),
            ..Default::default()
        })
    }

    /// The one mesh of one node of the one scene.
    fn scene(&mut self, a: &MeshAccessors, material: json::Index<json::Material>) {
        let mut attributes = BTreeMap::new();
        attributes.insert(Valid(json::mesh::Semantic::Positions), a.positions);
        attributes.insert(Valid(json::mesh::Semantic::Normals), a.normals);
        attributes.insert(Valid(json::mesh::Semantic::TexCoords(0)), a.uvs);
        let mesh_index = self.root.push(json::Mesh {
            extensions: None,
            extras: Default::default(),
            name: Some("iron_mesh".into()),
            primitives: vec![json::mesh::Primitive {
                attributes,
                extensions: None,
                extras: Default::default(),
                indices: Some(a.indices),
                material: Some(material),
                mode: Valid(json::mesh::Mode::Triangles),
                targets: None,
            }],
            weights: None,
        });
        let node = self.root.push(json::Node {
            mesh: Some(mesh_index),
            name: Some("iron".into()),
            ..Default::default()
        });
        let scene = self.root.push(json::Scene {
            extensions: None,
            extras: Default::default(),
            name: None,
            nodes: vec![node],
        });
        self.root.scene = Some(scene);
        self.root.extensions_used =
            vec!["KHR_materials_specular".into(), "KHR_materials_ior".into()];
    }

    /// The GLB container: the 12-byte header, the JSON chunk (space-padded) and the binary
    /// chunk (zero-padded).
    fn finish(mut self) -> Result<Vec<u8>> {
        align4(&mut self.bin, 0);
        self.root.buffers[0].byte_length = USize64(self.bin.len() as u64);
        let mut json_bytes =
            json::serialize::to_vec(&self.root).context("cannot serialize the glTF JSON")?;
        align4(&mut json_bytes, b' ');
        let bin = self.bin;
        let total = 12 + 8 + json_bytes.len() + 8 + bin.len();
        ensure!(u32::try_from(total).is_ok(), "GLB larger than 4 GiB");
        let mut out = Vec::with_capacity(total);
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&json_bytes);
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
        Ok(out)
    }
}

/// Builds the GLB bytes of `mesh` (with `uvs`; normals computed if absent) and `maps`.
pub fn glb_bytes(mesh: &TriMesh, maps: &AssetMaps) -> Result<Vec<u8>> {
    mesh.validate()?;
    let uvs = mesh.uvs.as_ref().context("the mesh has no UVs")?;
    ensure!(mesh.num_triangles() > 0, "cannot write an empty mesh");
    let mut glb = Glb::new();
    let accessors = glb.mesh_accessors(mesh, uvs);
    let textures = glb.material_textures(maps)?;
    let material = glb.material(textures);
    glb.scene(&accessors, material);
    glb.finish()
}

/// Writes [`glb_bytes`] to `dir/model.glb`.
pub fn write_glb(dir: &Path, mesh: &TriMesh, maps: &AssetMaps) -> Result<()> {
    let path = dir.join(FILE_GLB);
    let bytes = glb_bytes(mesh, maps)?;
    std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))
}
