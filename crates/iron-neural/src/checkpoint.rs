//! Training checkpoints: `ckpt_<iter>.safetensors` files holding the model's weights, the
//! optimizer's state and small string metadata, written atomically.
//!
//! # File layout
//! One [safetensors](https://huggingface.co/docs/safetensors) file (readable by any
//! safetensors reader, e.g. Python's `safetensors.torch.load_file`):
//! - tensors `model/<name>`: the model's named parameters (f32 or f64, bit exact);
//! - tensors `optim/<name>`: the optimizer state, e.g. [`crate::optim::Adam::export_state`]'s
//!   `m/…`, `v/…`, `step/…` (so `optim/m/sdf.lin0.v`);
//! - header metadata (a string → string map): `iron.format` = [`CHECKPOINT_FORMAT`],
//!   `iron.iteration` = the number of completed iterations, plus the trainer's own entries
//!   (sampler state as JSON, the resolved config text or its hash, …). Keys starting with
//!   `iron.` are reserved.
//!
//! # Atomicity
//! [`write_atomic`] writes a temporary file in the destination folder, fsyncs it, renames it
//! over the destination and fsyncs the folder, so a crash or Ctrl-C leaves either the old file
//! or the complete new one, never a torn file, and no temporary file survives an error. A
//! process killed in the middle of a write (`kill -9`, a power cut) leaves its temporary file
//! `.<name>.tmp-<pid>-<n>` behind; [`remove_orphaned_temp_files`] removes those of processes
//! that are gone (the engine calls it when a stage starts in a folder).
//!
//! # Names and iterations
//! `ckpt_<iter>.safetensors` with `<iter>` in decimal without padding;
//! [`latest_checkpoint`] compares the numbers, not the names.
//!
//! # Checkpoints that do not load
//! A checkpoint file can still be damaged after it was written (a full disk, a copy cut short,
//! a hand edit). Everything that continues from or reads a run's newest checkpoint goes through
//! [`latest_valid_checkpoint`]: the newest file that [`Checkpoint::load`] accepts, with the
//! newer ones that it refused and why, for the caller to report (the training engine, which
//! resumes from the valid one, renames the refused ones `….damaged`). [`Checkpoint::save_in_dir`]'s
//! retention never deletes the checkpoint it has just written, nor counts files of higher
//! iterations above it ([`prune_checkpoints_up_to`]).

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result, anyhow, bail, ensure};
use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor, Var};
use safetensors::{Dtype, SafeTensors, View};
use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::optim::Adam;

/// Value of the `iron.format` metadata entry of the files this module writes.
pub const CHECKPOINT_FORMAT: &str = "iron-checkpoint-1";
/// Metadata key of the format tag.
pub const META_FORMAT: &str = "iron.format";
/// Metadata key of the iteration count.
pub const META_ITERATION: &str = "iron.iteration";
/// Prefix of the model's tensors inside the file.
pub const MODEL_PREFIX: &str = "model/";
/// Prefix of the optimizer's tensors inside the file.
pub const OPTIM_PREFIX: &str = "optim/";

/// A checkpoint in memory: what [`Checkpoint::save`] writes and [`Checkpoint::load`] reads.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// Completed training iterations: resuming continues with iteration `iteration`.
    pub iteration: u64,
    /// The model's tensors by parameter name (without the `model/` prefix).
    pub model: BTreeMap<String, Tensor>,
    /// The optimizer's state tensors by name (without the `optim/` prefix).
    pub optimizer: BTreeMap<String, Tensor>,
    /// The trainer's metadata (keys must not start with `iron.`).
    pub metadata: BTreeMap<String, String>,
    /// Where it was loaded from, for error messages (`None` when built in memory).
    pub source: Option<PathBuf>,
}

impl Checkpoint {
    /// An empty checkpoint at `iteration`.
    pub fn new(iteration: u64) -> Self {
        Self {
            iteration,
            model: BTreeMap::new(),
            optimizer: BTreeMap::new(),
            metadata: BTreeMap::new(),
            source: None,
        }
    }

    /// A checkpoint holding copies of the named parameters' current values (copies, because
    /// the optimizer updates variables in place). Fails on duplicate names.
    pub fn from_model(iteration: u64, vars: &[(String, Var)]) -> Result<Self> {
        let mut ck = Self::new(iteration);
        for (name, var) in vars {
            let t = var
                .as_tensor()
                .detach()
                .copy()
                .with_context(|| format!("checkpoint: copying parameter `{name}`"))?;
            ensure!(
                ck.model.insert(name.clone(), t).is_none(),
                "checkpoint: parameter `{name}` appears twice"
            );
        }
        Ok(ck)
    }

    /// Adds the optimizer's exported state (replacing any previous optimizer tensors).
    pub fn with_optimizer(mut self, adam: &Adam) -> Result<Self> {
        self.optimizer = adam.export_state()?.into_iter().collect();
        Ok(self)
    }

    /// Sets a metadata entry. Fails for reserved keys (`iron.…`).
    pub fn set_meta(&mut self, key: &str, value: impl Into<String>) -> Result<()> {
        ensure!(
            !key.starts_with("iron."),
            "checkpoint metadata key `{key}` is reserved (keys starting with `iron.`)"
        );
        self.metadata.insert(key.to_owned(), value.into());
        Ok(())
    }

    /// Sets a metadata entry to the JSON encoding of `value` (e.g. a sampler state).
    pub fn set_meta_json<T: Serialize>(&mut self, key: &str, value: &T) -> Result<()> {
        let text = serde_json::to_string(value)
            .with_context(|| format!("checkpoint metadata `{key}`: encoding JSON"))?;
        self.set_meta(key, text)
    }

    /// A metadata entry.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// A metadata entry decoded from JSON; fails, naming the file and the key, when it is
    /// missing or does not decode as `T`.
    pub fn meta_json<T: DeserializeOwned>(&self, key: &str) -> Result<T> {
        let text = self.meta(key).ok_or_else(|| {
            anyhow!(
                "{}: no metadata entry `{key}` (entries: {})",
                self.origin(),
                self.metadata.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })?;
        serde_json::from_str(text)
            .with_context(|| format!("{}: metadata entry `{key}` is not valid", self.origin()))
    }

    fn origin(&self) -> String {
        match &self.source {
            Some(p) => format!("checkpoint {}", p.display()),
            None => "checkpoint (in memory)".to_owned(),
        }
    }

    /// The safetensors encoding of the checkpoint.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut tensors = Vec::with_capacity(self.model.len() + self.optimizer.len());
        for (prefix, map) in [(MODEL_PREFIX, &self.model), (OPTIM_PREFIX, &self.optimizer)] {
            for (name, t) in map {
                let raw = RawTensor::from_tensor(t)
                    .with_context(|| format!("checkpoint: encoding tensor `{prefix}{name}`"))?;
                tensors.push((format!("{prefix}{name}"), raw));
            }
        }
        let mut meta: HashMap<String, String> = HashMap::new();
        for (k, v) in &self.metadata {
            ensure!(
                !k.starts_with("iron."),
                "checkpoint metadata key `{k}` is reserved (keys starting with `iron.`)"
            );
            meta.insert(k.clone(), v.clone());
        }
        meta.insert(META_FORMAT.into(), CHECKPOINT_FORMAT.into());
        meta.insert(META_ITERATION.into(), self.iteration.to_string());
        safetensors::serialize(tensors, Some(meta))
            .map_err(|e| anyhow!("checkpoint: serializing: {e}"))
    }

    /// Decodes a checkpoint from its bytes onto `device`; `origin` names the source in errors.
    /// Checks the format tag, the iteration entry and that every tensor has a `model/` or
    /// `optim/` name.
    pub fn from_bytes(bytes: &[u8], device: &Device, origin: &Path) -> Result<Self> {
        let file = origin.display();
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            anyhow!(
                "checkpoint {file} is not a complete safetensors file (truncated or corrupt? {} bytes): {e}",
                bytes.len()
            )
        })?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| anyhow!("checkpoint {file}: reading the header: {e}"))?;
        let mut metadata: BTreeMap<String, String> = header
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        match metadata.remove(META_FORMAT) {
            Some(f) if f == CHECKPOINT_FORMAT => {}
            Some(f) => bail!(
                "checkpoint {file} has format `{f}`, this program reads `{CHECKPOINT_FORMAT}`"
            ),
            None => bail!(
                "{file} is a safetensors file but not an iron checkpoint (no `{META_FORMAT}` metadata)"
            ),
        }
        let iteration = metadata
            .remove(META_ITERATION)
            .ok_or_else(|| anyhow!("checkpoint {file}: no `{META_ITERATION}` metadata"))?;
        let iteration: u64 = iteration.parse().map_err(|_| {
            anyhow!("checkpoint {file}: `{META_ITERATION}` is `{iteration}`, not an integer")
        })?;
        let mut ck = Self::new(iteration);
        ck.metadata = metadata;
        ck.source = Some(origin.to_path_buf());
        for (name, view) in st.tensors() {
            // safetensors checks that the data fits the shape, but a tensor with a zero
            // dimension passes whatever the others are; candle's strides multiply them all
            // (an arithmetic overflow).
            let dims = view.shape();
            if dims
                .iter()
                .filter(|&&d| d != 0)
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .is_none()
            {
                bail!(
                    "checkpoint {file}: tensor `{name}` has shape {dims:?}, whose dimensions \
                     multiply past the largest possible size (corrupt header)"
                );
            }
            let t = view
                .load(device)
                .with_context(|| format!("checkpoint {file}: decoding tensor `{name}`"))?;
            if let Some(n) = name.strip_prefix(MODEL_PREFIX) {
                ck.model.insert(n.to_owned(), t);
            } else if let Some(n) = name.strip_prefix(OPTIM_PREFIX) {
                ck.optimizer.insert(n.to_owned(), t);
            } else {
                bail!(
                    "checkpoint {file}: tensor `{name}` is neither `{MODEL_PREFIX}…` nor `{OPTIM_PREFIX}…`"
                );
            }
        }
        Ok(ck)
    }

    /// Writes the checkpoint to `path` atomically ([`write_atomic`]).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self
            .to_bytes()
            .with_context(|| format!("writing checkpoint {}", path.display()))?;
        write_atomic(path, &bytes)
    }

    /// Writes the checkpoint to `dir/ckpt_<iteration>.safetensors` (creating `dir`), then, with
    /// `keep = Some(k)`, deletes all but the `k` highest-iteration checkpoints of `dir` up to
    /// this one ([`prune_checkpoints_up_to`]: this one is always kept, and files of higher
    /// iterations, which only a run resumed past unreadable checkpoints leaves there, are left
    /// for it to overwrite). Returns the written path.
    pub fn save_in_dir(&self, dir: impl AsRef<Path>, keep: Option<usize>) -> Result<PathBuf> {
        let dir = dir.as_ref();
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = checkpoint_path(dir, self.iteration);
        self.save(&path)?;
        if let Some(k) = keep {
            prune_checkpoints_up_to(dir, self.iteration, k.max(1))?;
        }
        Ok(path)
    }

    /// Reads a checkpoint file onto `device` (see [`Checkpoint::from_bytes`] for the checks).
    pub fn load(path: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
        Self::from_bytes(&bytes, device, path)
    }

    /// Copies the model tensors into `vars`. Strict: the checkpoint must hold exactly these
    /// names, each with the variable's shape and dtype; nothing is written unless all match.
    pub fn restore_model(&self, vars: &[(String, Var)]) -> Result<()> {
        self.restore_model_except(vars, &[])
    }

    /// The model tensor `name` (a parameter name, without the checkpoint's prefix), if any.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.model.get(name)
    }

    /// Like [`Checkpoint::restore_model`], but the checkpoint may also hold the tensors named in
    /// `extra`, which are left alone (a stage-2 checkpoint's exposure gains, which belong to the
    /// trainer, when only the model is loaded).
    pub fn restore_model_except(&self, vars: &[(String, Var)], extra: &[&str]) -> Result<()> {
        let mut ignored = self.restore_model_partial(vars)?;
        ignored.retain(|n| !extra.contains(&n.as_str()));
        ensure!(
            ignored.is_empty(),
            "{}: tensors not in the model: {} (the model has: {})",
            self.origin(),
            ignored.join(", "),
            vars.iter()
                .map(|(n, _)| n.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        Ok(())
    }

    /// Like [`Checkpoint::restore_model`] but the checkpoint may hold more tensors than `vars`
    /// (stage 2 takes the SDF and colour networks of a stage-1 checkpoint and drops the
    /// background); returns the names it ignored. Every variable must still be present with
    /// its shape and dtype; nothing is written unless all match.
    pub fn restore_model_partial(&self, vars: &[(String, Var)]) -> Result<Vec<String>> {
        for (name, var) in vars {
            let t = self.model.get(name).ok_or_else(|| {
                anyhow!(
                    "{}: no tensor `{MODEL_PREFIX}{name}` for model parameter `{name}`",
                    self.origin()
                )
            })?;
            ensure!(
                t.dims() == var.dims() && t.dtype() == var.dtype(),
                "{}: tensor `{MODEL_PREFIX}{name}` is {:?} {:?}, the model expects {:?} {:?}",
                self.origin(),
                t.dtype(),
                t.dims(),
                var.dtype(),
                var.dims()
            );
        }
        for (name, var) in vars {
            let t = self.model[name].to_device(var.device())?;
            var.set(&t)
                .with_context(|| format!("{}: restoring `{name}`", self.origin()))?;
        }
        let wanted: std::collections::HashSet<&str> =
            vars.iter().map(|(n, _)| n.as_str()).collect();
        Ok(self
            .model
            .keys()
            .filter(|k| !wanted.contains(k.as_str()))
            .cloned()
            .collect())
    }

    /// Imports the optimizer tensors into `adam` ([`Adam::import_state`] validates them).
    pub fn restore_optimizer(&self, adam: &mut Adam) -> Result<()> {
        adam.import_state(self.optimizer.clone())
            .with_context(|| format!("{}: restoring the optimizer state", self.origin()))
    }
}

/// A tensor's bytes on the CPU, as safetensors wants them (little endian, row major).
struct RawTensor {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl RawTensor {
    fn from_tensor(t: &Tensor) -> Result<Self> {
        let shape = t.dims().to_vec();
        let flat = t.flatten_all()?.to_device(&Device::Cpu)?;
        fn bytes<T: candle_core::WithDType, const N: usize>(
            flat: &Tensor,
            le: impl Fn(T) -> [u8; N],
        ) -> Result<Vec<u8>> {
            Ok(flat.to_vec1::<T>()?.into_iter().flat_map(le).collect())
        }
        let (dtype, data) = match t.dtype() {
            DType::F32 => (Dtype::F32, bytes(&flat, f32::to_le_bytes)?),
            DType::F64 => (Dtype::F64, bytes(&flat, f64::to_le_bytes)?),
            DType::I64 => (Dtype::I64, bytes(&flat, i64::to_le_bytes)?),
            DType::I32 => (Dtype::I32, bytes(&flat, i32::to_le_bytes)?),
            DType::U32 => (Dtype::U32, bytes(&flat, u32::to_le_bytes)?),
            DType::U8 => (Dtype::U8, bytes(&flat, |v: u8| [v])?),
            other => bail!("dtype {other:?} is not supported in checkpoints"),
        };
        Ok(Self { dtype, shape, data })
    }
}

impl View for RawTensor {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// `dir/ckpt_<iteration>.safetensors`.
pub fn checkpoint_path(dir: impl AsRef<Path>, iteration: u64) -> PathBuf {
    dir.as_ref().join(format!("ckpt_{iteration}.safetensors"))
}

/// The iteration of a checkpoint file name `ckpt_<digits>.safetensors`, else `None`.
pub fn parse_checkpoint_name(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("ckpt_")?.strip_suffix(".safetensors")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The checkpoints in `dir` as `(iteration, path)`, by increasing iteration; empty when `dir`
/// does not exist. Other files (and temporary files) are ignored.
pub fn list_checkpoints(dir: impl AsRef<Path>) -> Result<Vec<(u64, PathBuf)>> {
    let dir = dir.as_ref();
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("listing {}", dir.display())),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
        let name = entry.file_name();
        if let Some(it) = name.to_str().and_then(parse_checkpoint_name) {
            out.push((it, entry.path()));
        }
    }
    out.sort();
    Ok(out)
}

/// The highest-iteration checkpoint in `dir`, if any.
pub fn latest_checkpoint(dir: impl AsRef<Path>) -> Result<Option<(u64, PathBuf)>> {
    Ok(list_checkpoints(dir)?.pop())
}

/// Deletes all but the `keep` highest-iteration checkpoints of `dir`; returns the deleted
/// paths. `keep = 0` deletes them all.
pub fn prune_checkpoints(dir: impl AsRef<Path>, keep: usize) -> Result<Vec<PathBuf>> {
    prune_checkpoints_up_to(dir, u64::MAX, keep)
}

/// Deletes all but the `keep` highest-iteration checkpoints of `dir` among those of iteration
/// at most `newest`; checkpoints above `newest` are left alone. Returns the deleted paths.
///
/// The retention of a training run: `newest` is the checkpoint just written, so it is always
/// kept (with `keep ≥ 1`) even when files of higher iterations are there, which happens only
/// when those did not load and the run resumed from an older one ([`latest_valid_checkpoint`]);
/// counting them would delete the run's only loadable checkpoints.
pub fn prune_checkpoints_up_to(
    dir: impl AsRef<Path>,
    newest: u64,
    keep: usize,
) -> Result<Vec<PathBuf>> {
    let list: Vec<_> = list_checkpoints(dir)?
        .into_iter()
        .filter(|(it, _)| *it <= newest)
        .collect();
    let n = list.len().saturating_sub(keep);
    let mut removed = Vec::with_capacity(n);
    for (_, path) in list.into_iter().take(n) {
        fs::remove_file(&path).with_context(|| format!("deleting {}", path.display()))?;
        removed.push(path);
    }
    Ok(removed)
}

/// A checkpoint file that [`Checkpoint::load`] refused.
#[derive(Clone, Debug)]
pub struct InvalidCheckpoint {
    /// The iteration its name claims.
    pub iteration: u64,
    /// The file.
    pub path: PathBuf,
    /// Why it does not load (the error of [`Checkpoint::load`], which names the file).
    pub reason: String,
}

/// The newest checkpoint of a folder that loads ([`latest_valid_checkpoint`]).
#[derive(Clone, Debug)]
pub struct ValidCheckpoint {
    /// Its iteration.
    pub iteration: u64,
    /// The file.
    pub path: PathBuf,
    /// The checkpoint, loaded.
    pub checkpoint: Checkpoint,
}

/// What [`latest_valid_checkpoint`] found in a folder.
#[derive(Clone, Debug, Default)]
pub struct CheckpointSearch {
    /// The newest checkpoint that loads, if any.
    pub valid: Option<ValidCheckpoint>,
    /// The newer checkpoints that do not load, newest first (all of them when `valid` is
    /// `None`).
    pub skipped: Vec<InvalidCheckpoint>,
}

impl CheckpointSearch {
    /// One warning per skipped file: which file, why it does not load, and what is used
    /// instead.
    pub fn warnings(&self) -> Vec<String> {
        let instead = match &self.valid {
            Some(v) => format!(
                "using the newest checkpoint that loads, {} (iteration {})",
                v.path.display(),
                v.iteration
            ),
            None => "no checkpoint of that folder loads".to_owned(),
        };
        self.skipped
            .iter()
            .map(|s| format!("skipping a damaged checkpoint: {}; {instead}", s.reason))
            .collect()
    }

    /// The skipped files and why, on one line (for errors when no checkpoint loads).
    pub fn skipped_summary(&self) -> String {
        self.skipped
            .iter()
            .map(|s| s.reason.clone())
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// The iteration and path of the checkpoint found.
    pub fn found(&self) -> Option<(u64, &Path)> {
        self.valid.as_ref().map(|v| (v.iteration, v.path.as_path()))
    }
}

/// The newest checkpoint of `dir` that loads onto `device` ([`Checkpoint::load`]: a complete
/// safetensors file with iron's metadata), and the newer ones that do not (damaged files are
/// reported, not fatal: an older valid checkpoint is used). Empty when `dir` holds no
/// checkpoint or does not exist. Fails only when `dir` cannot be listed.
pub fn latest_valid_checkpoint(dir: impl AsRef<Path>, device: &Device) -> Result<CheckpointSearch> {
    let mut search = CheckpointSearch::default();
    for (iteration, path) in list_checkpoints(dir)?.into_iter().rev() {
        match Checkpoint::load(&path, device) {
            Ok(checkpoint) => {
                search.valid = Some(ValidCheckpoint {
                    iteration,
                    path,
                    checkpoint,
                });
                break;
            }
            Err(e) => search.skipped.push(InvalidCheckpoint {
                iteration,
                path,
                reason: format!("{e:#}"),
            }),
        }
    }
    Ok(search)
}

/// Writes `bytes` to `path` atomically: a temporary file `.<name>.tmp-<pid>-<n>` in the same
/// folder, fsync, rename over `path`, fsync of the folder. On error the temporary file is
/// removed and `path` is unchanged (a process killed during the write leaves it behind:
/// [`remove_orphaned_temp_files`]).
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let path = path.as_ref();
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow!("{}: not a file path", path.display()))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp-{}-{n}", std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        fs::rename(&tmp, path)?;
        // Make the rename itself durable (not possible on every platform: best effort).
        if let Ok(d) = File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("writing {}", path.display()));
    }
    Ok(())
}

/// The process id in the name of a temporary file of [`write_atomic`],
/// `.<name>.tmp-<pid>-<n>` (`<name>` not empty, `<pid>` and `<n>` decimal), else `None`.
pub fn temp_file_pid(file_name: &str) -> Option<u32> {
    let rest = file_name.strip_prefix('.')?;
    let (head, n) = rest.rsplit_once('-')?;
    let (name, pid) = head.rsplit_once(".tmp-")?;
    let decimal = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if name.is_empty() || !decimal(pid) || !decimal(n) {
        return None;
    }
    pid.parse().ok()
}

/// How old a temporary file must be to count as orphaned where the system cannot say whether
/// its process runs (no `/proc`): no write of iron takes this long.
pub const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(3600);

/// Removes the temporary files that [`write_atomic`] left in `dir` (not in its subfolders) when
/// its process was killed during a write; returns the removed paths. A file counts as orphaned
/// when its name has [`write_atomic`]'s pattern ([`temp_file_pid`]), its process id is not this
/// process's, and that process is gone: on systems with `/proc` (Linux) when `/proc/<pid>` does
/// not exist, elsewhere when the file was last modified more than [`ORPHAN_AGE`] ago. A live
/// writer's file is never touched (a process id reused since only delays the removal to a later
/// start). Nothing else is removed; a missing `dir` is not an error.
pub fn remove_orphaned_temp_files(dir: impl AsRef<Path>) -> Result<Vec<PathBuf>> {
    let dir = dir.as_ref();
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("listing {}", dir.display())),
    };
    let own = std::process::id();
    let proc_fs = Path::new("/proc/self").exists();
    let mut removed = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
        let Some(pid) = entry.file_name().to_str().and_then(temp_file_pid) else {
            continue;
        };
        let Ok(meta) = entry.metadata() else { continue };
        if pid == own || !meta.is_file() {
            continue;
        }
        let gone = if proc_fs {
            !Path::new(&format!("/proc/{pid}")).exists()
        } else {
            meta.modified()
                .ok()
                .and_then(|m| m.elapsed().ok())
                .is_some_and(|age| age > ORPHAN_AGE)
        };
        if gone {
            let path = entry.path();
            fs::remove_file(&path).with_context(|| {
                format!("removing the orphaned temporary file {}", path.display())
            })?;
            removed.push(path);
        }
    }
    removed.sort();
    Ok(removed)
}
