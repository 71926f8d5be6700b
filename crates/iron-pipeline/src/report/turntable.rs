//! A turntable of a result relit by a moving point light: the camera circles the object about
//! the capture's up axis while a point light above it sweeps from one side of the camera to the
//! other, so every frame shows the surface under a different light direction (not the flash
//! the photos were taken with) and the lit side stays in view.

use anyhow::{Context, Result, ensure};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_neural::stage2::RenderLight;

use crate::render::Source;
use crate::visualize::strip;

/// The orbit of a turntable, derived from the cameras of a capture.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Orbit {
    /// Unit up axis: the mean of the cameras' up directions (their image −y axes, in world).
    pub up: DVec3,
    /// Median camera distance from the origin (the centre of the normalized scene).
    pub distance: f64,
    /// Elevation of the orbit above the plane normal to `up`, radians (the first camera's).
    pub elevation: f64,
    /// Unit direction in that plane where the turntable starts (towards the first camera).
    pub start: DVec3,
    /// Horizontal field of view, degrees (the first camera's).
    pub fov_x_deg: f64,
}

impl Orbit {
    /// The orbit of `cams` (at least one; cameras looking at the origin of the unit sphere).
    pub fn from_cameras(cams: &[Camera]) -> Result<Self> {
        ensure!(!cams.is_empty(), "a turntable needs at least one camera");
        let up = cams
            .iter()
            .map(|c| -(c.rotation.transpose() * DVec3::Y))
            .sum::<DVec3>()
            .normalize_or_zero();
        ensure!(
            up != DVec3::ZERO,
            "the cameras' up directions cancel out: no up axis for a turntable"
        );
        let mut d: Vec<f64> = cams.iter().map(|c| c.center().length()).collect();
        d.sort_by(f64::total_cmp);
        let first = cams[0].center();
        let height = first.dot(up);
        let flat = first - height * up;
        let start = if flat.length() > 1e-9 {
            flat.normalize()
        } else {
            up.any_orthonormal_vector()
        };
        let fov_x_deg = 2.0
            * (0.5 * cams[0].width as f64 / cams[0].k.x_axis.x)
                .atan()
                .to_degrees();
        Ok(Self {
            up,
            distance: d[d.len() / 2],
            elevation: (height / first.length().max(1e-12)).clamp(-1.0, 1.0).asin(),
            start,
            fov_x_deg,
        })
    }

    /// The point at `azimuth` (radians about `up`, from `start`) and `elevation` on the sphere
    /// of radius `r`.
    pub fn point(&self, azimuth: f64, elevation: f64, r: f64) -> DVec3 {
        let side = self.up.cross(self.start);
        let flat = self.start * azimuth.cos() + side * azimuth.sin();
        r * (flat * elevation.cos() + self.up * elevation.sin())
    }

    /// Frame `i` of `n`: the camera at azimuth 2πi/n, and the light's position at the
    /// camera's distance, 40° above the plane, sweeping from 55° on one side of the camera to
    /// 55° on the other over the frames (so the lit side moves while the object turns).
    pub fn frame(&self, i: usize, n: usize, size: u32) -> (Camera, DVec3) {
        let t = std::f64::consts::TAU * i as f64 / n as f64;
        let eye = self.point(t, self.elevation, self.distance);
        let cam = Camera::look_at(eye, DVec3::ZERO, self.up, self.fov_x_deg, size, size);
        let sweep = if n > 1 {
            i as f64 / (n - 1) as f64
        } else {
            0.5
        };
        let light = self.point(
            t + (110.0 * sweep - 55.0_f64).to_radians(),
            40f64.to_radians(),
            self.distance,
        );
        (cam, light)
    }
}

/// Renders `n` frames of `size`² pixels and returns them as one strip (linear RGB), with the
/// light's intensity equal to the learned flash's (so a frame is about as bright as a photo).
pub fn render_turntable(
    source: &Source,
    orbit: &Orbit,
    n: usize,
    size: u32,
) -> Result<iron_core::image::Image> {
    ensure!(
        n >= 1 && size >= 8,
        "a turntable needs at least 1 frame of 8x8 pixels"
    );
    let intensity = source.flash()?;
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let (cam, position) = orbit.frame(i, n, size);
        let r = source
            .render(
                &cam,
                RenderLight::Point {
                    position,
                    intensity,
                },
            )
            .with_context(|| format!("rendering turntable frame {}", i + 1))?;
        frames.push(r.color.map(|v| v.clamp(0.0, 1.0)));
    }
    Ok(strip(&frames))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_orbit_of_cameras_on_a_sphere_with_y_up_is_y_up_at_their_distance() {
        let cams: Vec<Camera> = (0..6)
            .map(|i| {
                let a = i as f64;
                let eye = DVec3::new(2.5 * a.cos() * 0.8, 2.5 * 0.6, 2.5 * a.sin() * 0.8);
                Camera::look_at(eye, DVec3::ZERO, DVec3::Y, 40.0, 64, 64)
            })
            .collect();
        let o = Orbit::from_cameras(&cams).unwrap();
        assert!((o.up - DVec3::Y).length() < 0.05, "up {:?}", o.up);
        assert!((o.distance - 2.5).abs() < 1e-9);
        assert!((o.fov_x_deg - 40.0).abs() < 1e-9);
        // The first frame's camera sits where the first camera is, up to the up-axis estimate.
        let (c0, light) = o.frame(0, 8, 64);
        assert!((c0.center() - cams[0].center()).length() < 0.1);
        assert!((light.length() - 2.5).abs() < 1e-9);
        // The light is on the camera's side of the object in every frame, never behind it.
        for i in 0..8 {
            let (c, l) = o.frame(i, 8, 64);
            assert!(c.center().dot(l) > 0.0, "frame {i}");
        }
        // Half a turn later the camera is on the other side.
        let (c4, _) = o.frame(4, 8, 64);
        assert!(c4.center().dot(c0.center()) < 0.0);
    }
}
