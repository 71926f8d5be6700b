//! What a run learned about the capture (docs/method.md §9) and, for a capture simulated by
//! `iron synth`, how far that is from the truth (`DATA/train/capture_truth.json`): the flash
//! offset and falloff, the ambient light, the exposure of each training image and the
//! corrections of the training cameras' poses (against `DATA/train/cam_dict_true.json`). `iron eval`
//! writes it to `metrics.json` (`calibration`) and prints it; `iron report` shows it.

use std::path::Path;

use anyhow::{Context, Result};
use iron_core::DVec3;
use iron_core::camera::Camera;
use iron_core::dataset::{dataset_layout, read_cam_dict, read_light};
use iron_core::synth::CaptureEffects;
use iron_core::synth::capture::rotation_error_deg;
use iron_core::synth::generate::{CAPTURE_TRUTH, TRUE_CAM_DICT};
use iron_neural::calibration::pose::{PoseCorrection, PoseSpread};
use serde::{Deserialize, Serialize};

use iron_neural::stage2::LoadedRun;

/// The learned calibration and its errors (`None`: not learned, or no truth to compare with).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CalibrationReport {
    /// Learned flash offset in the camera frame (scene units).
    pub flash_offset: Option<[f64; 3]>,
    /// The true one.
    pub flash_offset_truth: Option<[f64; 3]>,
    /// `‖learned − true‖ / ‖true‖` (when the true offset is not 0).
    pub flash_offset_relative_error: Option<f64>,
    /// Learned exponent `k` of the flash's `cos(θ)^k` falloff.
    pub flash_cone: Option<f64>,
    /// The true one (0 for a uniform flash).
    pub flash_cone_truth: Option<f64>,
    /// Learned ambient radiance `A`, RGB (the model reflects `β·A`).
    pub ambient: Option<[f64; 3]>,
    /// The true constant environment's radiance (the simulation reflects it with the whole
    /// BRDF and occlusion, so `A` is expected a little below it at the run's scale,
    /// [`Self::ambient_truth_scaled`]).
    pub ambient_truth: Option<f64>,
    /// The learned flash intensity `L` of the run that learned `A`.
    pub light_intensity: Option<f64>,
    /// The true flash intensity (the dataset's `light.txt`).
    pub light_intensity_truth: Option<f64>,
    /// The true radiance at the run's scale, `ambient_truth · L / L_true`: the photos fix the
    /// albedos and the light only up to a common factor (β/k with k·L and k·A render the same
    /// pixels), so `A` is to be compared with the truth scaled by the run's factor.
    pub ambient_truth_scaled: Option<f64>,
    /// `|mean(A) − ambient_truth_scaled| / ambient_truth_scaled` (mean over RGB; when the
    /// truth is not 0).
    pub ambient_relative_error: Option<f64>,
    /// Learned exposure of each training image in stops, the first 0.
    pub exposure_stops: Option<Vec<f64>>,
    /// The true exposures relative to the first image's, in stops.
    pub exposure_truth_stops: Option<Vec<f64>>,
    /// Largest |learned − true| exposure, stops.
    pub exposure_max_error: Option<f64>,
    /// Root-mean-square exposure error, stops.
    pub exposure_rms_error: Option<f64>,
    /// Mean signed exposure error, stops. The exposures are learned relative to the first
    /// image's, so a misfit of the first image alone shifts every other image's error by the
    /// same amount; this is that common part.
    pub exposure_common_error: Option<f64>,
    /// Largest and RMS exposure error once that common scale is removed: how well the images'
    /// exposures are told apart.
    pub exposure_max_error_relative: Option<f64>,
    pub exposure_rms_error_relative: Option<f64>,
    /// Size of the learned corrections of the training cameras' poses.
    pub pose_corrections: Option<PoseSpread>,
    /// The written cameras' errors against the true ones (before refinement).
    pub pose_error_before: Option<PoseSpread>,
    /// The corrected cameras' errors against the true ones.
    pub pose_error_after: Option<PoseSpread>,
    /// Mean distance in pixels between where a written camera and its true one see points of
    /// the object's scale (module [`reprojection_px`]), over the cameras.
    pub reprojection_before_px: Option<f64>,
    /// The same for the corrected cameras.
    pub reprojection_after_px: Option<f64>,
}

/// Mean distance in pixels between the projections by `a` and by `b` of points on the sphere of
/// radius 0.5 about the origin (the scale of an object normalized into the unit sphere) that
/// face `b`'s centre: what a camera error does to the image, where a turn and a shift of the
/// camera that nearly cancel on the object count as the little they change.
pub fn reprojection_px(a: &Camera, b: &Camera) -> f64 {
    let towards = b.center().normalize_or_zero();
    let (mut sum, mut n) = (0.0, 0usize);
    for i in 0..24 {
        for j in 0..12 {
            let phi = i as f64 * std::f64::consts::TAU / 24.0;
            let z = -1.0 + (j as f64 + 0.5) / 6.0;
            let r = (1.0 - z * z).sqrt();
            let u = DVec3::new(r * phi.cos(), r * phi.sin(), z);
            if u.dot(towards) < 0.2 {
                continue;
            }
            if let (Some((pa, _)), Some((pb, _))) = (a.project(u * 0.5), b.project(u * 0.5)) {
                sum += (pa - pb).length();
                n += 1;
            }
        }
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}

/// The true capture of `DATA/train/capture_truth.json`.
struct CaptureTruth {
    light_offset: [f64; 3],
    cone_exponent: f64,
    ambient: f64,
    /// The flash intensity of the dataset's `light.txt` ([`dataset_layout`]), when there is one.
    light_intensity: Option<f64>,
    /// Stops of each training image (cam_dict order) relative to the first.
    exposure_stops: Vec<f64>,
    /// The training cameras as written (cam_dict order).
    written_cameras: Vec<Camera>,
    /// The true training cameras, when the written ones have errors.
    true_cameras: Option<Vec<Camera>>,
}

fn read_truth(data: &Path) -> Result<Option<CaptureTruth>> {
    let path = data.join("train").join(CAPTURE_TRUTH);
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let json: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let c = &json["capture"];
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
    let o = &c["light_offset"];
    let cone_deg = f(&c["flash_cone_deg"]);
    let cone_exponent = if cone_deg > 0.0 {
        CaptureEffects {
            flash_cone_deg: cone_deg,
            ..CaptureEffects::default()
        }
        .cone_exponent()
    } else {
        0.0
    };
    let cams = read_cam_dict(data.join("train").join("cam_dict_norm.json"))?;
    let gains: Vec<f64> = cams
        .iter()
        .map(|(name, _)| json["exposure_gain"][name].as_f64().unwrap_or(1.0))
        .collect();
    let first = gains.first().copied().unwrap_or(1.0);
    let light_intensity = dataset_layout(data)?.light.map(read_light).transpose()?;
    let true_path = data.join("train").join(TRUE_CAM_DICT);
    let true_cameras = if true_path.is_file() {
        let t = read_cam_dict(&true_path)?;
        anyhow::ensure!(
            t.len() == cams.len() && t.iter().zip(&cams).all(|(a, b)| a.0 == b.0),
            "{} does not list the images of cam_dict_norm.json in the same order",
            true_path.display()
        );
        Some(t.into_iter().map(|(_, c)| c).collect())
    } else {
        None
    };
    Ok(Some(CaptureTruth {
        light_offset: [f(&o[0]), f(&o[1]), f(&o[2])],
        cone_exponent,
        ambient: f(&c["ambient"]),
        light_intensity,
        exposure_stops: gains.iter().map(|g| (g / first).log2()).collect(),
        written_cameras: cams.into_iter().map(|(_, c)| c).collect(),
        true_cameras,
    }))
}

/// Largest absolute value and root mean square of `errors` (`None` for none).
fn max_and_rms(errors: &[f64]) -> (Option<f64>, Option<f64>) {
    if errors.is_empty() {
        return (None, None);
    }
    let max = errors.iter().map(|x| x.abs()).fold(0.0, f64::max);
    let rms = (errors.iter().map(|x| x * x).sum::<f64>() / errors.len() as f64).sqrt();
    (Some(max), Some(rms))
}

impl CalibrationReport {
    /// What `run` learned, compared with the truth of `data` when it has one. `None` when the
    /// run learned no calibration.
    pub fn gather(run: &LoadedRun, data: &Path) -> Result<Option<Self>> {
        let m = &run.model;
        let mut r = Self::default();
        if let Some(f) = &m.flash {
            if run.config.stage2.flash.offset {
                r.flash_offset = Some(f.offset()?.to_array());
            }
            if run.config.stage2.flash.cone {
                r.flash_cone = Some(f.cone_exponent()?);
            }
        }
        if let Some(a) = &m.ambient {
            r.ambient = Some(a.rgb()?);
            r.light_intensity = Some(m.light_intensity()?);
        }
        r.exposure_stops = run.exposure_stops.clone();
        let poses = run.pose_corrections.as_deref();
        r.pose_corrections = poses.map(PoseSpread::of);
        if r == Self::default() {
            return Ok(None);
        }
        if let Some(t) = read_truth(data)? {
            r.compare(&t);
            if let Some(p) = poses {
                r.compare_poses(p, &t);
            }
        }
        Ok(Some(r))
    }

    fn compare(&mut self, t: &CaptureTruth) {
        if let Some(o) = self.flash_offset {
            self.flash_offset_truth = Some(t.light_offset);
            let norm = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            let d = [
                o[0] - t.light_offset[0],
                o[1] - t.light_offset[1],
                o[2] - t.light_offset[2],
            ];
            let n = norm(t.light_offset);
            self.flash_offset_relative_error = (n > 0.0).then(|| norm(d) / n);
        }
        if self.flash_cone.is_some() {
            self.flash_cone_truth = Some(t.cone_exponent);
        }
        if let Some(a) = self.ambient {
            self.ambient_truth = Some(t.ambient);
            self.light_intensity_truth = t.light_intensity;
            if let (Some(l), Some(lt)) = (self.light_intensity, t.light_intensity) {
                let scaled = t.ambient * l / lt;
                self.ambient_truth_scaled = Some(scaled);
                let mean = (a[0] + a[1] + a[2]) / 3.0;
                self.ambient_relative_error =
                    (scaled > 0.0).then(|| (mean - scaled).abs() / scaled);
            }
        }
        if let Some(e) = &self.exposure_stops
            && e.len() == t.exposure_stops.len()
        {
            let signed: Vec<f64> = e
                .iter()
                .zip(&t.exposure_stops)
                .map(|(a, b)| a - b)
                .collect();
            let common = signed.iter().sum::<f64>() / signed.len().max(1) as f64;
            let relative: Vec<f64> = signed.iter().map(|s| s - common).collect();
            let (max, rms) = max_and_rms(&signed);
            self.exposure_max_error = max;
            self.exposure_rms_error = rms;
            self.exposure_common_error = Some(common);
            let (max, rms) = max_and_rms(&relative);
            self.exposure_max_error_relative = max;
            self.exposure_rms_error_relative = rms;
            self.exposure_truth_stops = Some(t.exposure_stops.clone());
        }
    }

    /// The written and the corrected training cameras against the true ones, when the capture
    /// has them and the corrections are one per camera.
    fn compare_poses(&mut self, corrections: &[PoseCorrection], t: &CaptureTruth) {
        let Some(truth) = &t.true_cameras else {
            return;
        };
        if corrections.len() != truth.len() {
            return;
        }
        let spread = |cams: &[Camera]| {
            let angles: Vec<f64> = cams
                .iter()
                .zip(truth)
                .map(|(c, t)| rotation_error_deg(c, t))
                .collect();
            let moves: Vec<f64> = cams
                .iter()
                .zip(truth)
                .map(|(c, t)| (c.center() - t.center()).length())
                .collect();
            PoseSpread::of_sizes(&angles, &moves)
        };
        let corrected: Vec<Camera> = corrections
            .iter()
            .zip(&t.written_cameras)
            .map(|(p, c)| p.apply(c))
            .collect();
        self.pose_error_before = Some(spread(&t.written_cameras));
        self.pose_error_after = Some(spread(&corrected));
        let mean_px = |cams: &[Camera]| {
            cams.iter()
                .zip(truth)
                .map(|(c, t)| reprojection_px(c, t))
                .sum::<f64>()
                / truth.len().max(1) as f64
        };
        self.reprojection_before_px = Some(mean_px(&t.written_cameras));
        self.reprojection_after_px = Some(mean_px(&corrected));
    }

    /// One line per learned part, with its error where the truth is known (what `iron eval`
    /// prints).
    pub fn lines(&self) -> Vec<String> {
        let v3 = |v: [f64; 3]| format!("({:.4}, {:.4}, {:.4})", v[0], v[1], v[2]);
        let mut out = Vec::new();
        if let Some(o) = self.flash_offset {
            let mut l = format!("flash offset {} (camera frame, scene units)", v3(o));
            if let Some(t) = self.flash_offset_truth {
                l += &format!(", true {}", v3(t));
            }
            if let Some(e) = self.flash_offset_relative_error {
                l += &format!(", error {:.1}% of its length", 100.0 * e);
            }
            out.push(l);
        }
        if let Some(k) = self.flash_cone {
            let mut l = format!("flash falloff cos(θ)^{k:.3}");
            if let Some(t) = self.flash_cone_truth {
                l += &format!(", true exponent {t:.3}");
            }
            out.push(l);
        }
        if let Some(a) = self.ambient {
            let mut l = format!("ambient radiance {}", v3(a));
            if let Some(t) = self.ambient_truth {
                l += &format!(", true environment {t:.4}");
            }
            if let (Some(ts), Some(li), Some(lt)) = (
                self.ambient_truth_scaled,
                self.light_intensity,
                self.light_intensity_truth,
            ) {
                l += &format!(" ({ts:.4} at the run's scale: flash {li:.2} against {lt:.2})");
            }
            if let Some(e) = self.ambient_relative_error {
                l += &format!(", error {:.1}%", 100.0 * e);
            }
            out.push(l);
        }
        if let Some(e) = &self.exposure_stops {
            let (lo, hi) = e
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                    (a.min(x), b.max(x))
                });
            let mut l = format!(
                "exposures of {} training images: {lo:+.3} to {hi:+.3} stops from the first",
                e.len()
            );
            if let (Some(m), Some(r)) = (self.exposure_max_error, self.exposure_rms_error) {
                l += &format!(", error {r:.3} stops RMS, {m:.3} at most");
            }
            if let (Some(c), Some(m), Some(r)) = (
                self.exposure_common_error,
                self.exposure_max_error_relative,
                self.exposure_rms_error_relative,
            ) {
                l += &format!(" ({c:+.3} common to all; without it {r:.3} RMS, {m:.3} at most)");
            }
            out.push(l);
        }
        if let Some(c) = self.pose_corrections {
            let mut l = format!(
                "camera poses corrected by {:.3}° and {:.4} RMS ({:.3}°, {:.4} at most)",
                c.rotation_rms_deg, c.translation_rms, c.rotation_max_deg, c.translation_max
            );
            if let (Some(b), Some(a)) = (self.pose_error_before, self.pose_error_after) {
                l += &format!(
                    "; error against the true cameras {:.3}° -> {:.3}° RMS ({:.3}° at most), \
                     centres {:.4} -> {:.4} RMS",
                    b.rotation_rms_deg,
                    a.rotation_rms_deg,
                    a.rotation_max_deg,
                    b.translation_rms,
                    a.translation_rms
                );
            }
            if let (Some(b), Some(a)) = (self.reprojection_before_px, self.reprojection_after_px) {
                l += &format!(", object reprojected {b:.3} -> {a:.3} px on average");
            }
            out.push(l);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_against_the_truth() {
        let mut r = CalibrationReport {
            flash_offset: Some([0.03, -0.05, 0.0]),
            exposure_stops: Some(vec![0.0, 0.1, -0.2]),
            ..CalibrationReport::default()
        };
        r.compare(&CaptureTruth {
            light_offset: [0.04, -0.05, 0.0],
            cone_exponent: 0.0,
            ambient: 0.02,
            light_intensity: Some(20.0),
            exposure_stops: vec![0.0, 0.12, -0.25],
            written_cameras: Vec::new(),
            true_cameras: None,
        });
        let rel = r.flash_offset_relative_error.unwrap();
        assert!((rel - 0.01 / 0.04f64.hypot(0.05)).abs() < 1e-12, "{rel}");
        assert!((r.exposure_max_error.unwrap() - 0.05).abs() < 1e-12);
        let rms = ((0.02f64.powi(2) + 0.05f64.powi(2)) / 3.0).sqrt();
        assert!((r.exposure_rms_error.unwrap() - rms).abs() < 1e-12);
        // Signed errors 0, -0.02, +0.05: common +0.01, then -0.01, -0.03, +0.04.
        assert!((r.exposure_common_error.unwrap() - 0.01).abs() < 1e-12);
        assert!((r.exposure_max_error_relative.unwrap() - 0.04).abs() < 1e-12);
        let rel_rms = ((0.01f64.powi(2) + 0.03f64.powi(2) + 0.04f64.powi(2)) / 3.0).sqrt();
        assert!((r.exposure_rms_error_relative.unwrap() - rel_rms).abs() < 1e-12);
        // Parts not learned get no truth.
        assert!(r.ambient_truth.is_none() && r.flash_cone_truth.is_none());
        let lines = r.lines();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(lines[0].contains("error 15.6%"), "{}", lines[0]);
    }

    /// The ambient radiance is compared with the truth at the run's scale: a run whose light
    /// came out k times the true one has albedos k times too dark and an ambient k times too
    /// bright, and that is no error.
    #[test]
    fn ambient_error_at_the_runs_light_scale() {
        let truth = |light_intensity| CaptureTruth {
            light_offset: [0.0; 3],
            cone_exponent: 0.0,
            ambient: 0.04,
            light_intensity,
            exposure_stops: Vec::new(),
            written_cameras: Vec::new(),
            true_cameras: None,
        };
        // Light 2.5x the truth: the truth is 0.1 at the run's scale; A's mean is 0.11.
        let mut r = CalibrationReport {
            ambient: Some([0.09, 0.11, 0.13]),
            light_intensity: Some(50.0),
            ..CalibrationReport::default()
        };
        r.compare(&truth(Some(20.0)));
        assert_eq!(r.ambient_truth, Some(0.04));
        assert_eq!(r.light_intensity_truth, Some(20.0));
        assert!((r.ambient_truth_scaled.unwrap() - 0.1).abs() < 1e-12);
        assert!((r.ambient_relative_error.unwrap() - 0.1).abs() < 1e-9);
        let line = &r.lines()[0];
        assert!(
            line.contains("0.1000 at the run's scale") && line.contains("error 10.0%"),
            "{line}"
        );
        // Without the true light there is no scale to compare at.
        let mut r = CalibrationReport {
            ambient: Some([0.09, 0.11, 0.13]),
            light_intensity: Some(50.0),
            ..CalibrationReport::default()
        };
        r.compare(&truth(None));
        assert_eq!(r.ambient_truth, Some(0.04));
        assert!(r.ambient_truth_scaled.is_none() && r.ambient_relative_error.is_none());
    }

    /// A correction that undoes a camera's error leaves none; none leaves the error.
    #[test]
    fn pose_errors_before_and_after_the_corrections() {
        use iron_core::{DMat3, DVec3};
        let cam = |from| Camera::look_at(from, DVec3::ZERO, DVec3::Z, 30.0, 32, 32);
        let truth = vec![
            cam(DVec3::new(0.0, -3.0, 1.0)),
            cam(DVec3::new(2.0, 2.0, 0.5)),
        ];
        let axis = DVec3::new(0.3, -0.5, 0.8).normalize();
        let (angle, shift) = (0.2f64.to_radians(), DVec3::new(0.003, 0.0, -0.004));
        let turn = DMat3::from_axis_angle(axis, angle);
        let written: Vec<Camera> = truth
            .iter()
            .map(|c| c.with_pose_change(turn, shift))
            .collect();
        let cams = written.clone();
        let undo = PoseCorrection {
            rotation: -axis * angle,
            translation: -shift,
        };
        let mut r = CalibrationReport::default();
        r.compare_poses(
            &[undo, PoseCorrection::default()],
            &CaptureTruth {
                light_offset: [0.0; 3],
                cone_exponent: 0.0,
                ambient: 0.0,
                light_intensity: None,
                exposure_stops: vec![0.0, 0.0],
                written_cameras: cams,
                true_cameras: Some(truth.clone()),
            },
        );
        let (b, a) = (r.pose_error_before.unwrap(), r.pose_error_after.unwrap());
        assert!((b.rotation_max_deg - 0.2).abs() < 1e-9, "{b:?}");
        assert!((b.translation_max - 0.005).abs() < 1e-12, "{b:?}");
        // Camera 0 is exact, camera 1 keeps its error: the RMS is that of one error in two.
        let half = 0.5f64.sqrt();
        assert!((a.rotation_rms_deg - 0.2 * half).abs() < 1e-6, "{a:?}");
        assert!((a.translation_rms - 0.005 * half).abs() < 1e-9, "{a:?}");
        // Camera 0 reprojects exactly now, camera 1 as before.
        let px: Vec<f64> = written
            .iter()
            .zip(&truth)
            .map(|(w, t)| reprojection_px(w, t))
            .collect();
        let (pb, pa) = (
            r.reprojection_before_px.unwrap(),
            r.reprojection_after_px.unwrap(),
        );
        assert!(
            px[0] > 0.05 && (pb - (px[0] + px[1]) / 2.0).abs() < 1e-9,
            "{pb} {px:?}"
        );
        assert!((pa - px[1] / 2.0).abs() < 1e-6 * px[1], "{pa} {px:?}");
    }
}
