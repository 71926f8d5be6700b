//! Synthetic flash-photo datasets with ground truth: built-in scenes, camera layouts and the
//! dataset generator behind `iron synth`.

pub mod cameras;
pub mod capture;
pub mod generate;
pub mod scenes;

pub use cameras::{CameraRig, Layout};
pub use capture::CaptureEffects;
pub use scenes::{SyntheticScene, builtin_scenes, scene_by_name};

pub use generate::{GroundTruth, SynthSettings, scene_mesh, write_camera_split, write_dataset};
