//! xatlas, for `iron bench unwrap` only (feature `xatlas-compare`).
//!
//! The C++ comes from the `xatlas-rs` crate (0.1.3, the only xatlas binding on crates.io): its
//! build script compiles the xatlas it vendors (a 2019 version) with `cc` and links it. Its
//! Rust API cannot be used on Linux: its generated bindings name the functions by their MSVC
//! mangled names (`?Create@xatlas@@...`), which do not exist in a GCC/Clang build, so linking
//! fails. This module declares the same six functions by their Itanium names (GCC and Clang on
//! Linux and macOS) with `#[repr(C)]` copies of the 2019 header's structs; every option and
//! output struct there is trivially copyable, so by-value passing follows the C ABI.

#![allow(non_snake_case)]

use std::ffi::c_void;
use std::time::Instant;

use anyhow::{Result, bail, ensure};
use iron_core::geometry::TriMesh;
use iron_core::{DVec2, DVec3};

// Links xatlas-rs's static library (its Rust side is never called, see the module docs).
use xatlas_rs as _;

#[repr(C)]
struct Chart {
    atlas_index: u32,
    index_array: *mut u32,
    index_count: u32,
}

#[repr(C)]
struct Vertex {
    atlas_index: i32,
    uv: [f32; 2],
    xref: u32,
}

#[repr(C)]
struct Mesh {
    chart_array: *mut Chart,
    chart_count: u32,
    index_array: *mut u32,
    index_count: u32,
    vertex_array: *mut Vertex,
    vertex_count: u32,
}

#[repr(C)]
struct Atlas {
    width: u32,
    height: u32,
    atlas_count: u32,
    chart_count: u32,
    mesh_count: u32,
    meshes: *mut Mesh,
    utilization: *mut f32,
    texels_per_unit: f32,
}

#[repr(C)]
struct MeshDecl {
    vertex_count: u32,
    vertex_position_data: *const c_void,
    vertex_position_stride: u32,
    vertex_normal_data: *const c_void,
    vertex_normal_stride: u32,
    vertex_uv_data: *const c_void,
    vertex_uv_stride: u32,
    index_count: u32,
    index_data: *const c_void,
    index_offset: i32,
    index_format: i32, // IndexFormat::Enum: 0 UInt16, 1 UInt32
    face_ignore_data: *const bool,
}

/// `xatlas::ChartOptions` (defaults of the 2019 header in [`ChartOptions::default`]).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ChartOptions {
    pub max_chart_area: f32,
    pub max_boundary_length: f32,
    pub proxy_fit_metric_weight: f32,
    pub roundness_metric_weight: f32,
    pub straightness_metric_weight: f32,
    pub normal_seam_metric_weight: f32,
    pub texture_seam_metric_weight: f32,
    pub max_threshold: f32,
    pub grow_face_count: u32,
    pub max_iterations: u32,
}

impl Default for ChartOptions {
    fn default() -> Self {
        Self {
            max_chart_area: 0.0,
            max_boundary_length: 0.0,
            proxy_fit_metric_weight: 2.0,
            roundness_metric_weight: 0.01,
            straightness_metric_weight: 6.0,
            normal_seam_metric_weight: 4.0,
            texture_seam_metric_weight: 0.5,
            max_threshold: 2.0,
            grow_face_count: 32,
            max_iterations: 1,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
struct PackOptions {
    attempts: i32,
    texels_per_unit: f32,
    resolution: u32,
    max_chart_size: u32,
    block_align: bool,
    conservative: bool,
    padding: u32,
}

type ProgressFunc = Option<unsafe extern "C" fn(i32, i32, *mut c_void)>;
type ParameterizeFunc =
    Option<unsafe extern "C" fn(*const f32, *mut f32, u32, *const u32, u32, bool)>;

unsafe extern "C" {
    #[link_name = "_ZN6xatlas6CreateEv"]
    fn xatlas_create() -> *mut Atlas;
    #[link_name = "_ZN6xatlas7DestroyEPNS_5AtlasE"]
    fn xatlas_destroy(atlas: *mut Atlas);
    #[link_name = "_ZN6xatlas7AddMeshEPNS_5AtlasERKNS_8MeshDeclE"]
    fn xatlas_add_mesh(atlas: *mut Atlas, decl: *const MeshDecl) -> i32;
    #[link_name = "_ZN6xatlas13ComputeChartsEPNS_5AtlasENS_12ChartOptionsEPFvNS_16ProgressCategory4EnumEiPvES5_"]
    fn xatlas_compute_charts(
        atlas: *mut Atlas,
        options: ChartOptions,
        progress: ProgressFunc,
        user: *mut c_void,
    );
    #[link_name = "_ZN6xatlas18ParameterizeChartsEPNS_5AtlasEPFvPKfPfjPKjjbEPFvNS_16ProgressCategory4EnumEiPvESB_"]
    fn xatlas_parameterize_charts(
        atlas: *mut Atlas,
        func: ParameterizeFunc,
        progress: ProgressFunc,
        user: *mut c_void,
    );
    #[link_name = "_ZN6xatlas10PackChartsEPNS_5AtlasENS_11PackOptionsEPFvNS_16ProgressCategory4EnumEiPvES5_"]
    fn xatlas_pack_charts(
        atlas: *mut Atlas,
        options: PackOptions,
        progress: ProgressFunc,
        user: *mut c_void,
    );
}

/// Owns an `xatlas::Atlas`.
struct Handle(*mut Atlas);

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: the pointer came from xatlas::Create and is destroyed once.
        unsafe { xatlas_destroy(self.0) }
    }
}

/// Settings of [`unwrap`].
#[derive(Clone, Debug)]
pub struct XatlasSettings {
    /// Side of the one square atlas, texels.
    pub texture_size: u32,
    /// xatlas's `PackOptions::padding` (with `conservative`): each chart's raster is dilated by
    /// this many texels and dilated rasters may not overlap.
    pub padding: u32,
    /// `PackOptions::attempts` (random placements tried per chart; 0 is brute force).
    pub attempts: i32,
    /// Steps of the search for the largest texels-per-unit that packs into one atlas.
    pub search_steps: usize,
    pub charts: ChartOptions,
    /// Print each step to stderr.
    pub verbose: bool,
}

/// What [`unwrap`] produced.
pub struct XatlasResult {
    /// The mesh split along xatlas's seams, UVs in [0, 1]² (OBJ convention up to a mirror,
    /// which the shared metrics ignore), without the triangles xatlas left unmapped.
    pub mesh: TriMesh,
    /// Charts xatlas reports.
    pub charts: usize,
    /// Input triangles xatlas put in no chart (left out of `mesh`).
    pub unmapped_triangles: usize,
    /// Texels per world unit of the final packing.
    pub texels_per_unit: f64,
    /// xatlas's own utilization figure (texels covered by dilated chart rasters).
    pub utilization: f64,
    /// Seconds for charting + parameterization, and for all the packing attempts.
    pub seconds_charts: f64,
    pub seconds_pack: f64,
    /// PackCharts calls made by the density search.
    pub packs: usize,
}

/// Charts, parameterizes and packs `mesh` with xatlas into ONE `texture_size`² atlas at the
/// largest texel density for which xatlas fits every chart into it (a bisection on
/// `texelsPerUnit`, as iron's packer searches its scale), with `maxChartSize` = the texture
/// size so that no chart is scaled on its own.
pub fn unwrap(mesh: &TriMesh, s: &XatlasSettings) -> Result<XatlasResult> {
    ensure!(mesh.num_triangles() > 0, "empty mesh");
    let positions: Vec<f32> = mesh
        .positions
        .iter()
        .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    let indices: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    // SAFETY: plain C-style calls into xatlas; MeshDecl data is copied by AddMesh; output
    // arrays are read while the atlas is alive and have the counts xatlas reports.
    unsafe {
        let atlas = Handle(xatlas_create());
        let decl = MeshDecl {
            vertex_count: mesh.num_vertices() as u32,
            vertex_position_data: positions.as_ptr().cast(),
            vertex_position_stride: 12,
            vertex_normal_data: std::ptr::null(),
            vertex_normal_stride: 0,
            vertex_uv_data: std::ptr::null(),
            vertex_uv_stride: 0,
            index_count: indices.len() as u32,
            index_data: indices.as_ptr().cast(),
            index_offset: 0,
            index_format: 1,
            face_ignore_data: std::ptr::null(),
        };
        let err = xatlas_add_mesh(atlas.0, &decl);
        ensure!(err == 0, "xatlas::AddMesh failed with error {err}");
        let t0 = Instant::now();
        xatlas_compute_charts(atlas.0, s.charts, None, std::ptr::null_mut());
        xatlas_parameterize_charts(atlas.0, None, None, std::ptr::null_mut());
        let seconds_charts = t0.elapsed().as_secs_f64();
        if s.verbose {
            eprintln!(
                "  xatlas charts + parameterization: {} charts, {seconds_charts:.2} s",
                (*atlas.0).chart_count
            );
        }

        let t1 = Instant::now();
        let mut packs = 0;
        // Charts larger than maxChartSize are scaled down by xatlas; 2019 xatlas corrupts its
        // heap when a chart does not fit an empty atlas, so maxChartSize is the atlas less its
        // padding. (A chart that reaches it keeps a lower density than the others: that is
        // xatlas's own behaviour and shows in the area stretch. Degenerate charts, whose
        // parametric area is near zero, always reach it.)
        let max_chart = s.texture_size.saturating_sub(2 * s.padding + 4).max(1);
        let mut pack = |tpu: f32| -> bool {
            packs += 1;
            let o = PackOptions {
                attempts: s.attempts,
                texels_per_unit: tpu,
                resolution: s.texture_size,
                max_chart_size: max_chart,
                block_align: false,
                conservative: true,
                padding: s.padding,
            };
            let t = Instant::now();
            xatlas_pack_charts(atlas.0, o, None, std::ptr::null_mut());
            let a = &*atlas.0;
            let mut largest = 0.0f32;
            if a.mesh_count == 1 {
                let m = &*a.meshes;
                let verts = std::slice::from_raw_parts(m.vertex_array, m.vertex_count as usize);
                let charts = std::slice::from_raw_parts(m.chart_array, m.chart_count as usize);
                for c in charts {
                    let idx = std::slice::from_raw_parts(c.index_array, c.index_count as usize);
                    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
                    for &i in idx {
                        if verts[i as usize].atlas_index != 0 {
                            continue;
                        }
                        let uv = verts[i as usize].uv;
                        for k in 0..2 {
                            lo[k] = lo[k].min(uv[k]);
                            hi[k] = hi[k].max(uv[k]);
                        }
                    }
                    largest = largest.max(hi[0] - lo[0]).max(hi[1] - lo[1]);
                }
            }
            let fits = a.atlas_count == 1;
            if s.verbose {
                eprintln!(
                    "  xatlas PackCharts at {:.2} texels/unit: {} atlas(es), largest chart {:.0} \
                     texels, {:.2} s",
                    a.texels_per_unit,
                    a.atlas_count,
                    largest,
                    t.elapsed().as_secs_f64()
                );
            }
            fits
        };
        // xatlas's own estimate (75% utilization) to start from.
        let first = pack(0.0);
        let estimate = (*atlas.0).texels_per_unit;
        ensure!(estimate > 0.0, "xatlas gave no texel density");
        let (mut lo, mut hi) = if first {
            let mut lo = estimate;
            let mut hi = estimate * 1.25;
            while pack(hi) {
                lo = hi;
                hi *= 1.25;
                ensure!(hi.is_finite(), "xatlas: density search diverged");
            }
            (lo, hi)
        } else {
            let mut hi = estimate;
            let mut lo = estimate * 0.8;
            while !pack(lo) {
                hi = lo;
                lo *= 0.8;
                ensure!(lo > 0.0, "xatlas: nothing fits one atlas");
            }
            (lo, hi)
        };
        for _ in 0..s.search_steps {
            let mid = 0.5 * (lo + hi);
            if pack(mid) { lo = mid } else { hi = mid }
        }
        if !pack(lo) {
            bail!("xatlas: the final packing does not fit one atlas");
        }
        let seconds_pack = t1.elapsed().as_secs_f64();

        let a = &*atlas.0;
        ensure!(a.mesh_count == 1, "xatlas returned {} meshes", a.mesh_count);
        let m = &*a.meshes;
        let verts = std::slice::from_raw_parts(m.vertex_array, m.vertex_count as usize);
        let idx = std::slice::from_raw_parts(m.index_array, m.index_count as usize);
        let (w, h) = (a.width as f64, a.height as f64);
        let uvs: Vec<DVec2> = verts
            .iter()
            .map(|v| DVec2::new(v.uv[0] as f64 / w, v.uv[1] as f64 / h))
            .collect();
        let outside = verts.iter().filter(|v| v.atlas_index != 0).count();
        if outside > 0 && s.verbose {
            let mut kinds: Vec<i32> = verts.iter().map(|v| v.atlas_index).collect();
            kinds.sort_unstable();
            kinds.dedup();
            eprintln!(
                "  xatlas: {outside} of {} vertices outside atlas 0 (atlas indices {kinds:?})",
                verts.len()
            );
        }
        let positions: Vec<DVec3> = verts
            .iter()
            .map(|v| mesh.positions[v.xref as usize])
            .collect();
        // Triangles xatlas left out of every chart (their vertices have atlas index -1 and UV
        // (0, 0)) are dropped and counted.
        let all = idx.len() / 3;
        let triangles: Vec<[u32; 3]> = idx
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .filter(|t| t.iter().all(|&v| verts[v as usize].atlas_index == 0))
            .collect();
        let unmapped_triangles = all - triangles.len();
        let utilization = if a.utilization.is_null() || a.atlas_count == 0 {
            f64::NAN
        } else {
            *a.utilization as f64
        };
        Ok(XatlasResult {
            mesh: TriMesh {
                positions,
                triangles,
                normals: None,
                uvs: Some(uvs),
                materials: None,
            },
            charts: a.chart_count as usize,
            unmapped_triangles,
            texels_per_unit: a.texels_per_unit as f64,
            utilization,
            seconds_charts,
            seconds_pack,
            packs,
        })
    }
}
