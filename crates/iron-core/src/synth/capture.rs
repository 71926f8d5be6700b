//! What a real flash capture does to a photo, simulated so that each effect can be tested and
//! shown: a flash LED beside the lens, per-photo exposure, sensor noise, JPEG, camera poses with
//! errors. The ideal capture (IRON's assumptions) is [`CaptureEffects::default`], under which
//! `iron synth` writes exactly what it writes without this module.
//!
//! - **Light offset**: the flash is a point light at `C + Rᵀ·offset` (the camera centre `C`
//!   plus the offset given in the camera frame, OpenCV axes: x right, y down, z forward, scene
//!   units), for every view; with an offset the object can shadow itself.
//! - **Flash cone**: the flash's beam falls off with the angle θ from the camera's axis as
//!   `cos(θ)^k`, `k` such that the intensity halves at the given angle (a phone's LED lights the
//!   centre of the picture more than its corners).
//! - **Ambient light**: a constant environment of radiance `R` lights the object besides the
//!   flash (a dim room), with its occlusion; the background stays dark.
//! - **Exposure jitter**: training photo `k` is multiplied by `2^(σ·z_k)`, `z_k` a standard
//!   normal draw and `σ` the jitter in stops (auto exposure left on).
//! - **Noise**: each linear training value `v` gets `v + n`, `n` normal with variance
//!   `σ² + σ·v` (read noise of deviation σ plus shot noise whose variance grows with the
//!   signal), then clipped at 0 (a sensor records no negative light).
//! - **JPEG**: training photos written as JPEG of the given quality.
//! - **Pose noise**: the training cameras *written* are the true ones turned by a rotation of
//!   `|N(0, σ_deg)|` degrees about a uniformly random axis through the camera centre and moved by
//!   a uniformly random direction times `|N(0, σ_t)|` scene units; the photos are rendered with
//!   the true cameras, which are kept in `train/cam_dict_true.json` (the camera dictionary format)
//!   for tests and `iron eval`.
//!
//! - **No-flash photos**: every view is also written without the flash (`image_noflash/`, the
//!   ambient light alone), with the same exposure and JPEG and noise of its own, as a capture
//!   that takes each photo twice, flash on and off, with a locked exposure.
//!
//! Every draw comes from a named stream ([`crate::rng::stream_rng`]) of the capture's seed and the
//! view's index, so a dataset is reproducible and one effect's draws do not move another's.

use glam::{DMat3, DVec3};
use rand::Rng;
use serde::Serialize;

use crate::camera::Camera;
use crate::image::Image;
use crate::render::Light;
use crate::rng::stream_rng;

/// Exposure gains, per training view.
pub const STREAM_EXPOSURE: u64 = 0x6578_706f_7375_7265;
/// Sensor noise, per training view.
pub const STREAM_NOISE: u64 = 0x6e6f_6973_6573_6e73;
/// Sensor noise of the no-flash photos, per training view.
pub const STREAM_NOISE_NOFLASH: u64 = 0x6e6f_666c_6173_686e;
/// Pose errors, per training view.
pub const STREAM_POSE: u64 = 0x706f_7365_6e6f_6973;

/// The simulated capture (module docs). All zero / `None`: the ideal capture.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct CaptureEffects {
    /// Flash position in the camera frame (OpenCV axes, scene units).
    pub light_offset: [f64; 3],
    /// Angle from the camera's axis at which the flash's intensity halves, in degrees (0: a
    /// uniform point light).
    pub flash_cone_deg: f64,
    /// Radiance of a constant environment lighting the object (0: a dark room).
    pub ambient: f64,
    /// Deviation of the per-photo exposure, in stops.
    pub exposure_jitter: f64,
    /// Read-noise deviation σ on linear values (shot-noise variance σ·v).
    pub noise: f64,
    /// JPEG quality of the training photos (1-100), or PNG.
    pub jpeg: Option<u8>,
    /// Deviation of the written cameras' rotation error, in degrees.
    pub pose_noise_deg: f64,
    /// Deviation of the written cameras' translation error, in scene units.
    pub pose_noise_t: f64,
    /// Whether every view also gets a no-flash photo (`image_noflash/`).
    pub noflash: bool,
    /// Seed of every draw.
    pub seed: u64,
}

/// A standard normal draw (Box–Muller on two uniform draws).
pub(crate) fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]: ln is finite
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A uniformly random unit vector.
fn unit_vector(rng: &mut impl Rng) -> DVec3 {
    let z: f64 = 2.0 * rng.random::<f64>() - 1.0;
    let phi = std::f64::consts::TAU * rng.random::<f64>();
    let r = (1.0 - z * z).max(0.0).sqrt();
    DVec3::new(r * phi.cos(), r * phi.sin(), z)
}

impl CaptureEffects {
    /// Whether this is the ideal capture (nothing simulated).
    pub fn is_ideal(&self) -> bool {
        Self {
            seed: self.seed,
            ..Self::default()
        } == *self
    }

    /// Whether the written training cameras differ from the true ones.
    pub fn has_pose_noise(&self) -> bool {
        self.pose_noise_deg > 0.0 || self.pose_noise_t > 0.0
    }

    /// The flash of a view seen by `camera`: collocated without an offset or cone, else a point
    /// light at `C + Rᵀ·offset`, with the cone's falloff about the camera's axis when there is
    /// one.
    pub fn flash(&self, camera: &Camera, intensity: f64) -> Light {
        let offset = DVec3::from(self.light_offset);
        let position = camera.center() + camera.rotation.transpose() * offset;
        if self.flash_cone_deg > 0.0 {
            return Light::Spot {
                position,
                axis: camera.forward(),
                intensity: [intensity; 3],
                exponent: self.cone_exponent(),
            };
        }
        if offset == DVec3::ZERO {
            return Light::flash(intensity);
        }
        Light::Point {
            position,
            intensity: [intensity; 3],
        }
    }

    /// The exponent `k` of the flash's `cos(θ)^k` falloff: `cos(cone)^k = 1/2`.
    pub fn cone_exponent(&self) -> f64 {
        0.5f64.ln() / self.flash_cone_deg.to_radians().cos().ln()
    }

    /// The exposure gain of training view `view`: `2^(σ·z)`.
    pub fn exposure(&self, view: usize) -> f64 {
        if self.exposure_jitter == 0.0 {
            return 1.0;
        }
        let mut rng = stream_rng(self.seed, STREAM_EXPOSURE, view as u64);
        (self.exposure_jitter * normal(&mut rng)).exp2()
    }

    /// What the sensor makes of training view `view`'s linear photo: the exposure gain, then
    /// the noise (module docs).
    pub fn expose(&self, image: &mut Image, view: usize) {
        self.expose_with(image, view, STREAM_NOISE);
    }

    /// What the sensor makes of training view `view`'s no-flash photo: the same gain as its
    /// photo, noise of its own.
    pub fn expose_noflash(&self, image: &mut Image, view: usize) {
        self.expose_with(image, view, STREAM_NOISE_NOFLASH);
    }

    fn expose_with(&self, image: &mut Image, view: usize, noise_stream: u64) {
        let gain = self.exposure(view);
        if gain != 1.0 {
            for v in &mut image.data {
                *v = (f64::from(*v) * gain) as f32;
            }
        }
        if self.noise > 0.0 {
            let mut rng = stream_rng(self.seed, noise_stream, view as u64);
            let s = self.noise;
            for v in &mut image.data {
                let x = f64::from(*v).max(0.0);
                *v = (x + (s * s + s * x).sqrt() * normal(&mut rng)).max(0.0) as f32;
            }
        }
    }

    /// The camera written for training view `view` whose true camera is `camera` (module docs);
    /// `camera` itself without pose noise.
    pub fn written_camera(&self, camera: &Camera, view: usize) -> Camera {
        if !self.has_pose_noise() {
            return camera.clone();
        }
        let mut rng = stream_rng(self.seed, STREAM_POSE, view as u64);
        let axis = unit_vector(&mut rng);
        let angle = (self.pose_noise_deg * normal(&mut rng)).abs().to_radians();
        let shift = unit_vector(&mut rng) * (self.pose_noise_t * normal(&mut rng)).abs();
        camera.with_pose_change(DMat3::from_axis_angle(axis, angle), shift)
    }
}

/// The rotation angle between two cameras' orientations, in degrees.
pub fn rotation_error_deg(a: &Camera, b: &Camera) -> f64 {
    let r = a.rotation * b.rotation.transpose();
    let cos = ((r.x_axis.x + r.y_axis.y + r.z_axis.z - 1.0) / 2.0).clamp(-1.0, 1.0);
    cos.acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera::look_at(
            DVec3::new(0.3, -2.0, 1.5),
            DVec3::ZERO,
            DVec3::Y,
            40.0,
            64,
            48,
        )
    }

    #[test]
    fn the_ideal_capture_changes_nothing() {
        let c = CaptureEffects::default();
        assert!(c.is_ideal() && !c.has_pose_noise());
        let cam = camera();
        assert_eq!(c.flash(&cam, 20.0), Light::flash(20.0));
        assert_eq!(c.exposure(3), 1.0);
        let mut img = Image::from_fn(4, 3, 3, |x, y, ch| (x + y + ch) as f32 * 0.1);
        let before = img.clone();
        c.expose(&mut img, 3);
        assert_eq!(img, before);
        assert_eq!(c.written_camera(&cam, 2), cam);
    }

    #[test]
    fn the_flash_sits_at_the_offset_in_the_camera_frame() {
        let cam = camera();
        let c = CaptureEffects {
            light_offset: [0.04, -0.05, 0.0],
            ..CaptureEffects::default()
        };
        let Light::Point { position, .. } = c.flash(&cam, 20.0) else {
            panic!("a point light expected");
        };
        // In the camera frame the light is at the offset.
        let local = cam.rotation * position + cam.translation;
        assert!(
            (local - DVec3::new(0.04, -0.05, 0.0)).length() < 1e-12,
            "{local}"
        );
    }

    #[test]
    fn the_flash_cone_halves_the_intensity_at_its_angle() {
        let cam = camera();
        let c = CaptureEffects {
            flash_cone_deg: 30.0,
            ..CaptureEffects::default()
        };
        let Light::Spot {
            position,
            axis,
            exponent,
            ..
        } = c.flash(&cam, 20.0)
        else {
            panic!("a spot light expected");
        };
        assert!((position - cam.center()).length() < 1e-12);
        assert!((axis - cam.forward()).length() < 1e-12);
        let half = 30f64.to_radians().cos().powf(exponent);
        assert!((half - 0.5).abs() < 1e-12, "{half}");
    }

    #[test]
    fn exposures_have_the_asked_spread_in_stops() {
        let c = CaptureEffects {
            exposure_jitter: 0.2,
            seed: 7,
            ..CaptureEffects::default()
        };
        let stops: Vec<f64> = (0..4000).map(|k| c.exposure(k).log2()).collect();
        let mean = stops.iter().sum::<f64>() / stops.len() as f64;
        let sd =
            (stops.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / stops.len() as f64).sqrt();
        assert!(mean.abs() < 0.02 && (sd - 0.2).abs() < 0.01, "{mean} {sd}");
        assert_eq!(c.exposure(5), c.exposure(5));
        assert_ne!(c.exposure(5), c.exposure(6));
    }

    #[test]
    fn noise_has_read_and_shot_variance_and_no_negative_light() {
        let c = CaptureEffects {
            noise: 0.005,
            seed: 3,
            ..CaptureEffects::default()
        };
        let v = 0.3f32;
        let mut img = Image::filled(200, 200, &[v, v, v]);
        c.expose(&mut img, 0);
        let n = img.data.len() as f64;
        let mean = img.data.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = img
            .data
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / n;
        let want = 0.005f64.powi(2) + 0.005 * 0.3;
        assert!((mean - 0.3).abs() < 1e-3, "{mean}");
        assert!((var / want - 1.0).abs() < 0.03, "{var} vs {want}");
        let mut dark = Image::new(50, 50, 3);
        c.expose(&mut dark, 1);
        assert!(dark.data.iter().all(|&x| x >= 0.0) && dark.data.iter().any(|&x| x > 0.0));
    }

    #[test]
    fn written_cameras_are_off_by_the_asked_pose_error() {
        let c = CaptureEffects {
            pose_noise_deg: 0.15,
            pose_noise_t: 0.003,
            seed: 11,
            ..CaptureEffects::default()
        };
        let cam = camera();
        let (mut angles, mut shifts) = (Vec::new(), Vec::new());
        for k in 0..2000 {
            let w = c.written_camera(&cam, k);
            assert_eq!((w.width, w.height, w.k), (cam.width, cam.height, cam.k));
            let det = w.rotation.determinant();
            assert!((det - 1.0).abs() < 1e-12);
            angles.push(rotation_error_deg(&w, &cam));
            shifts.push((w.center() - cam.center()).length());
        }
        // |N(0, σ)| has mean σ·sqrt(2/π).
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let half_normal = (2.0 / std::f64::consts::PI).sqrt();
        assert!(
            (mean(&angles) / (0.15 * half_normal) - 1.0).abs() < 0.05,
            "{}",
            mean(&angles)
        );
        assert!(
            (mean(&shifts) / (0.003 * half_normal) - 1.0).abs() < 0.05,
            "{}",
            mean(&shifts)
        );
    }
}
