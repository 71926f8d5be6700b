//! Camera layouts for synthetic datasets: cameras spread evenly on a sphere or on the upper
//! hemisphere (world +y up), all looking at the origin.

use crate::camera::Camera;
use glam::DVec3;

/// Where cameras may sit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// The whole sphere around the object.
    Sphere,
    /// The upper hemisphere (y > 0), as for an object standing on a table.
    Hemisphere,
}

impl std::str::FromStr for Layout {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "sphere" => Ok(Self::Sphere),
            "hemisphere" => Ok(Self::Hemisphere),
            _ => anyhow::bail!("unknown camera layout '{s}' (expected 'sphere' or 'hemisphere')"),
        }
    }
}

/// Settings shared by every camera of a synthetic dataset.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct CameraRig {
    pub layout: Layout,
    /// Distance of every camera centre from the origin (world units).
    pub distance: f64,
    /// Horizontal field of view in degrees.
    pub fov_x_deg: f64,
    pub width: u32,
    pub height: u32,
}

/// `count` unit directions spread evenly by a Fibonacci spiral; `phase` in [0, 1) shifts the
/// spiral so that a second call (the test split) gives directions between the first's.
pub fn fibonacci_directions(count: usize, layout: Layout, phase: f64) -> Vec<DVec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..count)
        .map(|i| {
            let t = (i as f64 + 0.5 + phase) / count as f64;
            // Height: the full sphere spans [-1, 1]; the hemisphere (0.05, 1] keeps a small
            // elevation so no camera looks exactly along the table.
            let y = match layout {
                Layout::Sphere => 1.0 - 2.0 * t,
                Layout::Hemisphere => 1.0 - 0.95 * t,
            };
            let r = (1.0 - y * y).max(0.0).sqrt();
            let phi = golden * (i as f64 + phase * 7.0) + phase * std::f64::consts::PI;
            DVec3::new(r * phi.cos(), y, r * phi.sin())
        })
        .collect()
}

impl CameraRig {
    /// `count` cameras on the rig's layout, looking at the origin with +y up.
    pub fn cameras(&self, count: usize, phase: f64) -> Vec<Camera> {
        fibonacci_directions(count, self.layout, phase)
            .into_iter()
            .map(|d| {
                Camera::look_at(
                    d * self.distance,
                    DVec3::ZERO,
                    DVec3::Y,
                    self.fov_x_deg,
                    self.width,
                    self.height,
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_sit_at_the_distance_and_see_the_origin_at_the_image_centre() {
        let rig = CameraRig {
            layout: Layout::Hemisphere,
            distance: 2.5,
            fov_x_deg: 40.0,
            width: 64,
            height: 48,
        };
        let cams = rig.cameras(30, 0.0);
        for c in &cams {
            assert!((c.center().length() - 2.5).abs() < 1e-12);
            assert!(c.center().y > 0.0);
            let (q, z) = c.project(DVec3::ZERO).unwrap();
            assert!(
                (q.x - 32.0).abs() < 1e-9 && (q.y - 24.0).abs() < 1e-9 && (z - 2.5).abs() < 1e-12
            );
        }
        // Evenly spread: no two cameras closer than a fraction of the mean spacing.
        let min_gap = (0..cams.len())
            .flat_map(|i| (0..i).map(move |j| (i, j)))
            .map(|(i, j)| (cams[i].center() - cams[j].center()).length())
            .fold(f64::INFINITY, f64::min);
        assert!(min_gap > 0.3, "cameras too close: {min_gap}");
    }

    #[test]
    fn test_phase_gives_different_views() {
        let a = fibonacci_directions(8, Layout::Sphere, 0.0);
        let b = fibonacci_directions(8, Layout::Sphere, 0.5);
        for u in &a {
            for v in &b {
                assert!((*u - *v).length() > 1e-3);
            }
        }
    }
}
