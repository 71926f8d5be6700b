//! What a training stage reads of a dataset: the training cameras, their photos in an
//! [`ImageStore`] (compact, bounded memory) and a validation view decoded when asked for.
//!
//! [`TrainingViews::open`] validates exactly what [`super::IronDataset::load`] and `iron check`
//! validate (layout, cameras, every photo's size and values, every mask, the light file), so
//! that check and train accept the same datasets; it keeps each training photo, decoded once,
//! in the store, and of the test split nothing but the files: a validation view is decoded when
//! a stage asks for it. Masks are read only to check them: training never uses them (IRON
//! trains on the photos alone).

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow, ensure};

use super::store::{ImageStore, StoreOptions, StoreSource, check_photos};
use super::validate::{NoFlash, ViewFiles, check_cameras, dataset_layout, scan_split};
use super::{IronDataset, View, load_view, read_light};
use crate::camera::Camera;

/// Where the validation views come from.
#[derive(Debug)]
enum Validation {
    /// Files, decoded one at a time when asked for.
    Files(Vec<ViewFiles>),
    /// Views already in memory.
    Views(Vec<View>),
}

/// The training split of a dataset as the stages read it (module docs).
#[derive(Debug)]
pub struct TrainingViews {
    /// The dataset folder (for messages).
    pub root: PathBuf,
    /// The cam_dict keys of the training views, in natural order.
    pub keys: Vec<String>,
    /// Their cameras.
    pub cameras: Vec<Camera>,
    /// Their photos, linear RGB, in the same order.
    pub store: ImageStore,
    /// Non-fatal findings of the loading, for the caller to print.
    pub warnings: Vec<String>,
    /// Whether the photos are differences of flash and no-flash photos (`image_noflash/`).
    pub noflash_subtracted: bool,
    validation: Validation,
}

impl TrainingViews {
    /// Opens a dataset folder (a scene root or a split folder, as [`IronDataset::load`]) and
    /// decodes its training photos into a store made with `options`. The validation views are
    /// those of the test split, or of the training split when there is none. `noflash` says
    /// what becomes of no-flash photos (`image_noflash/`) in both.
    pub fn open(root: &Path, options: &StoreOptions, noflash: NoFlash) -> Result<Self> {
        let layout = dataset_layout(root)?;
        let mut warnings = layout.warnings;
        let mut splits = Vec::with_capacity(layout.splits.len());
        for (_, dir) in &layout.splits {
            let files = scan_split(dir)?.with_noflash(noflash);
            check_cameras(&files)?;
            warnings.extend(files.warnings.iter().cloned());
            splits.push(files.views);
        }
        if let Some(light) = &layout.light {
            read_light(light)?;
        }
        let mut splits = splits.into_iter();
        let train = splits.next().unwrap_or_default();
        ensure!(
            !train.is_empty(),
            "the dataset {} has no training views",
            root.display()
        );
        let sources: Vec<StoreSource> = train.iter().map(StoreSource::of_view).collect();
        let store = ImageStore::from_files(&sources, options)?;
        let noflash_subtracted = sources.iter().any(|s| s.noflash.is_some());
        let validation = match splits.next() {
            Some(test) if !test.is_empty() => {
                check_photos(&test)?;
                test
            }
            _ => train.clone(),
        };
        Ok(Self {
            root: root.to_path_buf(),
            keys: train.iter().map(|v| v.key.clone()).collect(),
            cameras: train.into_iter().map(|v| v.camera).collect(),
            store,
            warnings,
            noflash_subtracted,
            validation: Validation::Files(validation),
        })
    }

    /// The training views of a dataset already in memory (tests, benchmarks on generated
    /// data): the photos are copied into a store as they are (f32).
    pub fn from_dataset(dataset: &IronDataset, options: &StoreOptions) -> Result<Self> {
        let views = &dataset.train.views;
        ensure!(
            !views.is_empty(),
            "the dataset {} has no training views",
            dataset.root.display()
        );
        let store = ImageStore::from_images(views.iter().map(|v| &v.image), options)
            .map_err(|e| anyhow!("{}: training image {e:#}", dataset.root.display()))?;
        let validation = match &dataset.test {
            Some(t) if !t.is_empty() => t.views.clone(),
            _ => views.clone(),
        };
        Ok(Self {
            root: dataset.root.clone(),
            keys: views.iter().map(|v| v.name.clone()).collect(),
            cameras: views.iter().map(|v| v.camera.clone()).collect(),
            store,
            warnings: dataset.warnings.clone(),
            noflash_subtracted: false,
            validation: Validation::Views(validation),
        })
    }

    /// Number of training views.
    pub fn len(&self) -> usize {
        self.cameras.len()
    }

    /// Whether there are none (never, for a store made by the constructors).
    pub fn is_empty(&self) -> bool {
        self.cameras.is_empty()
    }

    /// Number of validation views.
    pub fn validation_len(&self) -> usize {
        match &self.validation {
            Validation::Files(v) => v.len(),
            Validation::Views(v) => v.len(),
        }
    }

    /// Validation view `index` (of the test split, or of the training split without one),
    /// decoded now. `key` names the config key for the error.
    pub fn validation_view(&self, index: usize, key: &str) -> Result<View> {
        let n = self.validation_len();
        let missing = || anyhow!("{key} = {index}, but the validation split has {n} views");
        match &self.validation {
            Validation::Files(v) => load_view(v.get(index).ok_or_else(missing)?),
            Validation::Views(v) => v.get(index).cloned().ok_or_else(missing),
        }
    }
}
