//! `RUN/metrics.jsonl`: one JSON object per logged training step.
//!
//! Each line is a [`MetricsRecord`], e.g.
//!
//! ```json
//! {"stage":1,"iteration":500,"loss":{"total":0.081,"color":0.074,"eikonal":0.07},"psnr":21.3,"lr":0.00005,"seconds":312.4}
//! ```
//!
//! Lines are written whole with one `write` call each and flushed, so a crash loses at most
//! the line being written. Both stages log to the same file; `(stage, iteration)` orders the
//! lines. On `--resume` from a checkpoint at `(stage, iteration)`, [`MetricsLog::resume`]
//! drops every line after that point (the steps that will be trained again) and a torn last
//! line, so the file reads as if the run had never been interrupted.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// One logged step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Training stage (1 or 2).
    pub stage: u32,
    /// Completed iterations of that stage when the metrics were taken.
    pub iteration: u64,
    /// Loss terms by name (`"total"`, `"color"`, `"eikonal"`, …), unweighted or weighted as
    /// the trainer documents.
    #[serde(deserialize_with = "nan_map")]
    pub loss: BTreeMap<String, f64>,
    /// PSNR of the batch in dB (gamma space), when computed.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "nan_opt"
    )]
    pub psnr: Option<f64>,
    /// Learning rate (after the schedule) of the step; the first group's when there are several.
    #[serde(deserialize_with = "nan_f64")]
    pub lr: f64,
    /// Wall-clock seconds of training so far (the trainer carries it across resumes).
    #[serde(deserialize_with = "nan_f64")]
    pub seconds: f64,
    /// Anything else (e.g. `inv_s`, per-group learning rates), flattened into the object.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

// JSON has no NaN: serde_json writes non-finite numbers as `null`; read `null` back as NaN.
fn nan_f64<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn nan_opt<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    Ok(Some(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN)))
}

fn nan_map<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    let m = BTreeMap::<String, Option<f64>>::deserialize(d)?;
    Ok(m.into_iter()
        .map(|(k, v)| (k, v.unwrap_or(f64::NAN)))
        .collect())
}

impl MetricsRecord {
    /// A record with no loss terms, no PSNR and no extras.
    pub fn new(stage: u32, iteration: u64, lr: f64, seconds: f64) -> Self {
        Self {
            stage,
            iteration,
            loss: BTreeMap::new(),
            psnr: None,
            lr,
            seconds,
            extra: BTreeMap::new(),
        }
    }

    /// Adds a loss term (builder style).
    pub fn with_loss(mut self, name: &str, value: f64) -> Self {
        self.loss.insert(name.to_owned(), value);
        self
    }

    /// Sets the PSNR (builder style).
    pub fn with_psnr(mut self, psnr: f64) -> Self {
        self.psnr = Some(psnr);
        self
    }
}

/// The appending metrics file.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    file: File,
}

/// The position of a line: `(stage, iteration)`, read from a JSON object line.
#[derive(Deserialize)]
struct Position {
    stage: u32,
    iteration: u64,
}

impl MetricsLog {
    /// Starts a new file at `path` (truncating any previous one), creating its folder.
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self { path, file })
    }

    /// Reopens the file to continue a run resumed after `iteration` completed iterations of
    /// `stage`: keeps the lines of earlier stages and those of `stage` with
    /// `iteration ≤ iteration`, drops the rest (and an unterminated last line), then appends.
    /// A missing file is created. Fails, naming the line, on a complete line that is not a
    /// metrics object.
    pub fn resume(path: impl AsRef<Path>, stage: u32, iteration: u64) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let text = match std::fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Self::create(&path),
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let mut keep = 0usize; // bytes to keep
        let mut start = 0usize;
        let mut line_no = 0usize;
        while let Some(nl) = text[start..].iter().position(|&b| b == b'\n') {
            line_no += 1;
            let line = &text[start..start + nl];
            let end = start + nl + 1;
            start = end;
            if line.iter().all(u8::is_ascii_whitespace) {
                keep = end;
                continue;
            }
            let pos: Position = match serde_json::from_slice(line) {
                Ok(p) => p,
                Err(e) => bail!(
                    "{} line {line_no} is not a metrics record ({e}); move the file away to start a fresh log",
                    path.display()
                ),
            };
            if (pos.stage, pos.iteration) > (stage, iteration) {
                break;
            }
            keep = end;
        }
        let file = OpenOptions::new()
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        file.set_len(keep as u64)
            .with_context(|| format!("truncating {}", path.display()))?;
        drop(file);
        let file = OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(Self { path, file })
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record as a JSON line and flushes it. Non-finite numbers are written as
    /// `null` (JSON has no NaN) and read back as NaN.
    pub fn log(&mut self, record: &MetricsRecord) -> Result<()> {
        let mut line = serde_json::to_vec(record).context("encoding a metrics record")?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|()| self.file.flush())
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Reads every record of a metrics file (e.g. for reports and tests).
pub fn read_metrics(path: impl AsRef<Path>) -> Result<Vec<MetricsRecord>> {
    let path = path.as_ref();
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not a metrics record", path.display(), i + 1))
        })
        .collect()
}
