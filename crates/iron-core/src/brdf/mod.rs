//! Mitsuba 0.6 `roughplastic` (GGX) as IRON uses it, and the rough-dielectric transmittance
//! tables it needs.

/// Surface material of IRON's model at one point.
///
/// `diffuse` is the linear diffuse albedo in the Mitsuba 0.6 / IRON convention, `specular` the
/// linear specular albedo (grey unless metal mode), `roughness` the GGX alpha (not squared).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Material {
    pub diffuse: [f64; 3],
    pub specular: [f64; 3],
    pub roughness: f64,
}

impl Default for Material {
    fn default() -> Self {
        Self {
            diffuse: [0.5; 3],
            specular: [1.0; 3],
            roughness: 0.3,
        }
    }
}
