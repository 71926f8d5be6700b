//! What a run learned about the capture (docs/method.md §9) and, for a capture simulated by
//! `iron synth`, how far that is from the truth (`DATA/train/capture_truth.json`): the flash
//! offset and falloff, the ambient light and the exposure of each training image. `iron eval`
//! writes it to `metrics.json` (`calibration`) and prints it; `iron report` shows it.

use std::path::Path;

use anyhow::{Context, Result};
use iron_core::dataset::read_cam_dict;
use iron_core::synth::CaptureEffects;
use iron_core::synth::generate::CAPTURE_TRUTH;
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
    /// BRDF and occlusion, so `A` is expected a little below it).
    pub ambient_truth: Option<f64>,
    /// Learned exposure of each training image in stops, the first 0.
    pub exposure_stops: Option<Vec<f64>>,
    /// The true exposures relative to the first image's, in stops.
    pub exposure_truth_stops: Option<Vec<f64>>,
    /// Largest |learned − true| exposure, stops.
    pub exposure_max_error: Option<f64>,
    /// Root-mean-square exposure error, stops.
    pub exposure_rms_error: Option<f64>,
}

/// The true capture of `DATA/train/capture_truth.json`.
struct CaptureTruth {
    light_offset: [f64; 3],
    cone_exponent: f64,
    ambient: f64,
    /// Stops of each training image (cam_dict order) relative to the first.
    exposure_stops: Vec<f64>,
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
    Ok(Some(CaptureTruth {
        light_offset: [f(&o[0]), f(&o[1]), f(&o[2])],
        cone_exponent,
        ambient: f(&c["ambient"]),
        exposure_stops: gains.iter().map(|g| (g / first).log2()).collect(),
    }))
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
        }
        r.exposure_stops = run.exposure_stops.clone();
        if r == Self::default() {
            return Ok(None);
        }
        if let Some(t) = read_truth(data)? {
            r.compare(&t);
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
        if self.ambient.is_some() {
            self.ambient_truth = Some(t.ambient);
        }
        if let Some(e) = &self.exposure_stops
            && e.len() == t.exposure_stops.len()
        {
            let err: Vec<f64> = e
                .iter()
                .zip(&t.exposure_stops)
                .map(|(a, b)| (a - b).abs())
                .collect();
            self.exposure_max_error = err.iter().copied().reduce(f64::max);
            self.exposure_rms_error =
                Some((err.iter().map(|x| x * x).sum::<f64>() / err.len().max(1) as f64).sqrt());
            self.exposure_truth_stops = Some(t.exposure_stops.clone());
        }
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
            exposure_stops: vec![0.0, 0.12, -0.25],
        });
        let rel = r.flash_offset_relative_error.unwrap();
        assert!((rel - 0.01 / 0.04f64.hypot(0.05)).abs() < 1e-12, "{rel}");
        assert!((r.exposure_max_error.unwrap() - 0.05).abs() < 1e-12);
        let rms = ((0.02f64.powi(2) + 0.05f64.powi(2)) / 3.0).sqrt();
        assert!((r.exposure_rms_error.unwrap() - rms).abs() < 1e-12);
        // Parts not learned get no truth.
        assert!(r.ambient_truth.is_none() && r.flash_cone_truth.is_none());
        let lines = r.lines();
        assert_eq!(lines.len(), 2, "{lines:?}");
        assert!(lines[0].contains("error 15.6%"), "{}", lines[0]);
    }
}
