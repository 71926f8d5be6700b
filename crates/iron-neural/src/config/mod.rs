//! Configuration documents and `--set key.path=value` overrides, for any serde config type; the
//! run's own config ([`run`]: [`RunConfig`], `RUN/config.toml`, and the built-in presets).
//!
//! A config document is a TOML table that spells out **every** key of the config (so that every
//! number of docs/method.md is visible and overridable). A run's config is built by
//!
//! 1. loading the base document (the `paper` preset) and laying a preset over it
//!    ([`Preset::overlay`]: a preset names only the keys it changes; [`Preset::parse`] for text
//!    embedded with `include_str!`, [`Preset::from_file`] for `--preset FILE.toml`),
//! 2. applying the command line's overrides in order ([`Preset::apply_overrides`]): each
//!    `key.path=value` must name a key that exists in the preset (else the error names the key
//!    and lists the valid keys at that level), and its value must have the preset value's type
//!    (an integer is accepted where the preset has a float);
//! 3. deserializing into the config type ([`Preset::deserialize`]); config structs should use
//!    `#[serde(deny_unknown_fields)]` so that a typo in a preset file fails too. Errors quote
//!    the offending key with its full dotted path;
//! 4. writing the resolved config to `RUN/config.toml` ([`write_config`]), which
//!    [`read_config`] (or [`Preset::from_file`], to override it again) loads back to an equal
//!    value.
//!
//! # Override values
//! The text after the first `=` is parsed as a TOML value: `5e-4`, `100000`, `true`,
//! `"text"`, `[64, 64]`, `{ kind = "constant" }`. Text that is not a TOML value and does not
//! start with a quote or bracket is taken as a string (`--set train.device=cpu`), and where the
//! preset holds a string an unquoted value is always taken literally (`--set name=123`).
//! A table may be replaced as a whole by an inline table (to switch an enum variant); its
//! contents are then checked by the deserialization only.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, anyhow, bail, ensure};
use serde::Serialize;
use serde::de::DeserializeOwned;
use toml::{Table, Value};

use crate::checkpoint::write_atomic;

pub mod bounds;
pub mod run;

pub use run::{PRESET_NAMES, RunConfig};

/// A preset (or any config document) as a TOML table, with a name for error messages.
#[derive(Clone, Debug, PartialEq)]
pub struct Preset {
    /// Where it came from: a preset name (`"cpu"`) or a file path.
    pub name: String,
    /// The document.
    pub table: Table,
}

impl Preset {
    /// Parses preset text; `name` names it in errors.
    pub fn parse(name: &str, text: &str) -> Result<Self> {
        let table: Table = text
            .parse()
            .map_err(|e| anyhow!("preset `{name}` is not valid TOML: {e}"))?;
        Ok(Self {
            name: name.to_owned(),
            table,
        })
    }

    /// Reads and parses a preset file (e.g. `--preset FILE.toml` or a run's `config.toml`).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        Self::parse(&path.display().to_string(), &text)
    }

    /// The value at a dotted key path, if present.
    pub fn get(&self, key: &str) -> Option<&Value> {
        let mut parts = key.split('.');
        let mut v = self.table.get(parts.next()?)?;
        for p in parts {
            v = v.as_table()?.get(p)?;
        }
        Some(v)
    }

    /// Lays `top` over this document: every leaf of `top` replaces the value at the same path,
    /// tables merge key by key. A key of `top` that this document lacks is an error naming it
    /// (presets cannot invent keys). A table whose `kind` differs (an enum variant, e.g. another
    /// learning-rate schedule) is replaced as a whole.
    pub fn overlay(&mut self, top: &Self) -> Result<()> {
        fn merge(base: &mut Table, top: &Table, path: &str, name: &str) -> Result<()> {
            for (k, v) in top {
                let here = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                let Some(slot) = base.get_mut(k) else {
                    let level = if path.is_empty() {
                        "the top level".to_owned()
                    } else {
                        format!("`{path}`")
                    };
                    bail!(
                        "{name}: unknown key `{here}`: {level} has no `{k}` (valid keys there: {})",
                        base.keys().cloned().collect::<Vec<_>>().join(", ")
                    );
                };
                match (slot, v) {
                    (Value::Table(b), Value::Table(t))
                        if t.get("kind").is_none() || b.get("kind") == t.get("kind") =>
                    {
                        merge(b, t, &here, name)?;
                    }
                    (slot, v) => *slot = v.clone(),
                }
            }
            Ok(())
        }
        merge(&mut self.table, &top.table, "", &top.name)?;
        self.name = format!("{} over {}", top.name, self.name);
        Ok(())
    }

    /// Every leaf key (non-table value) as a dotted path, sorted.
    pub fn leaf_keys(&self) -> Vec<String> {
        fn walk(t: &Table, prefix: &str, out: &mut Vec<String>) {
            for (k, v) in t {
                let path = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                match v {
                    Value::Table(sub) => walk(sub, &path, out),
                    _ => out.push(path),
                }
            }
        }
        let mut out = Vec::new();
        walk(&self.table, "", &mut out);
        out
    }

    /// Applies one override `key.path=value` (module documentation for the rules).
    pub fn apply_override(&mut self, spec: &str) -> Result<()> {
        let (key, raw) = spec
            .split_once('=')
            .ok_or_else(|| anyhow!("--set `{spec}`: expected key.path=value"))?;
        let key = key.trim();
        let raw = raw.trim();
        let parts: Vec<&str> = key.split('.').collect();
        ensure!(
            !key.is_empty() && parts.iter().all(|p| !p.is_empty()),
            "--set `{spec}`: empty key or key segment"
        );
        set_path(&mut self.table, &parts, 0, raw).map_err(|e| match e {
            PathError::Unknown { depth, valid } => {
                let here = parts[..depth].join(".");
                let level = if here.is_empty() {
                    "the top level".to_owned()
                } else {
                    format!("`{here}`")
                };
                // A key that exists one level down (a stage's key without its `stage1.`).
                let hint = self
                    .table
                    .iter()
                    .filter(|(_, v)| depth == 0 && v.get(parts[0]).is_some())
                    .map(|(k, _)| format!("; did you mean `{k}.{key}`?"))
                    .next()
                    .unwrap_or_default();
                anyhow!(
                    "--set `{spec}`: unknown key `{key}` (config `{}`): {level} has no `{}` (valid keys there: {}){hint}",
                    self.name,
                    parts[depth],
                    valid.join(", ")
                )
            }
            PathError::NotTable { depth, kind } => anyhow!(
                "--set `{spec}`: `{}` is {kind}, not a table, so `{key}` does not exist",
                parts[..=depth].join(".")
            ),
            PathError::Value(e) => anyhow!("--set `{spec}`: key `{key}`: {e}"),
        })
    }

    /// Applies overrides in order (later ones win).
    pub fn apply_overrides<S: AsRef<str>>(&mut self, specs: &[S]) -> Result<()> {
        for s in specs {
            self.apply_override(s.as_ref())?;
        }
        Ok(())
    }

    /// Deserializes the document into `T`. Errors name the preset and quote the offending
    /// key with its full dotted path (unknown fields, missing fields, wrong types).
    pub fn deserialize<T: DeserializeOwned>(&self) -> Result<T> {
        let text = dotted_document(&self.table);
        toml::from_str(&text).map_err(|e| anyhow!("config `{}` is not valid: {e}", self.name))
    }
}

/// Loads `base`, applies `overrides` and deserializes: the whole of steps 1-3 of the module
/// documentation.
pub fn resolve<T: DeserializeOwned, S: AsRef<str>>(mut base: Preset, overrides: &[S]) -> Result<T> {
    base.apply_overrides(overrides)?;
    base.deserialize()
}

/// The TOML text of a resolved config (what [`write_config`] writes).
pub fn config_to_string<T: Serialize>(config: &T) -> Result<String> {
    toml::to_string(config).map_err(|e| anyhow!("serializing the config to TOML: {e}"))
}

/// Writes the fully resolved config to `path` (e.g. `RUN/config.toml`), atomically.
pub fn write_config<T: Serialize>(config: &T, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    let text = config_to_string(config).with_context(|| format!("writing {}", path.display()))?;
    write_atomic(path, text.as_bytes())
}

/// Reads a config written by [`write_config`] (or any complete config file).
pub fn read_config<T: DeserializeOwned>(path: impl AsRef<Path>) -> Result<T> {
    Preset::from_file(path)?.deserialize()
}

/// Why [`set_path`] failed (turned into a message by [`Preset::apply_override`]).
enum PathError {
    /// `parts[depth]` is not a key of its table, whose keys are `valid`.
    Unknown { depth: usize, valid: Vec<String> },
    /// `parts[..=depth]` holds a non-table value (`kind`) but more segments follow.
    NotTable { depth: usize, kind: &'static str },
    /// The value does not fit the preset's value.
    Value(anyhow::Error),
}

/// Replaces the value at `parts[depth..]` below `table` by `raw`, converted and type-checked.
fn set_path(table: &mut Table, parts: &[&str], depth: usize, raw: &str) -> Result<(), PathError> {
    let unknown = |t: &Table| PathError::Unknown {
        depth,
        valid: t.keys().cloned().collect(),
    };
    if !table.contains_key(parts[depth]) {
        return Err(unknown(table));
    }
    let Some(slot) = table.get_mut(parts[depth]) else {
        return Err(PathError::Unknown {
            depth,
            valid: Vec::new(),
        });
    };
    if depth + 1 == parts.len() {
        *slot = converted(slot, raw).map_err(PathError::Value)?;
        return Ok(());
    }
    match slot {
        Value::Table(sub) => set_path(sub, parts, depth + 1, raw),
        other => Err(PathError::NotTable {
            depth,
            kind: describe(other),
        }),
    }
}

/// The new value for `old` from the override text `raw`, type-checked against `old`.
fn converted(old: &Value, raw: &str) -> Result<Value> {
    let quoted = raw.starts_with(['"', '\'', '[', '{']);
    if old.is_str() && !quoted {
        return Ok(Value::String(raw.to_owned()));
    }
    let new = match raw.parse::<Value>() {
        Ok(v) => v,
        Err(e) if quoted => bail!("`{raw}` is not a TOML value: {e}"),
        Err(_) => Value::String(raw.to_owned()),
    };
    Ok(match (old, new) {
        (Value::Float(_), Value::Integer(i)) => Value::Float(i as f64),
        (Value::String(_), n @ Value::String(_))
        | (Value::Integer(_), n @ Value::Integer(_))
        | (Value::Float(_), n @ Value::Float(_))
        | (Value::Boolean(_), n @ Value::Boolean(_))
        | (Value::Datetime(_), n @ Value::Datetime(_))
        | (Value::Array(_), n @ Value::Array(_))
        | (Value::Table(_), n @ Value::Table(_)) => n,
        (old, new) => bail!(
            "expected {} like the preset's `{old}`, got {} `{new}`",
            describe(old),
            describe(&new)
        ),
    })
}

fn describe(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a float",
        Value::Boolean(_) => "a boolean",
        Value::Datetime(_) => "a date-time",
        Value::Array(_) => "an array",
        Value::Table(_) => "a table",
    }
}

/// The table as a TOML document with one `full.dotted.key = value` line per leaf, so that
/// the deserializer's error snippets show the complete path of the offending key.
fn dotted_document(table: &Table) -> String {
    fn key_text(k: &str) -> String {
        let bare = !k.is_empty()
            && k.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if bare {
            k.to_owned()
        } else {
            Value::String(k.to_owned()).to_string()
        }
    }
    fn walk(t: &Table, prefix: &str, out: &mut String) {
        for (k, v) in t {
            let path = if prefix.is_empty() {
                key_text(k)
            } else {
                format!("{prefix}.{}", key_text(k))
            };
            match v {
                Value::Table(sub) if !sub.is_empty() => walk(sub, &path, out),
                _ => {
                    let _ = writeln!(out, "{path} = {v}");
                }
            }
        }
    }
    let mut out = String::new();
    walk(table, "", &mut out);
    out
}
