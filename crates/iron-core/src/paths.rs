//! Where iron may read and write: names read from a file must stay inside their base folder, an
//! output must not overlap an input, and only folders iron made may be replaced.
//!
//! Every command goes through these three checks before it touches the disk:
//! - [`join_inside`]: a name read from a dataset, an import or a camera file (an image name, a
//!   camera key) becomes a path inside its base folder, or an error: no absolute paths, no `..`,
//!   no symbolic link that leads out of the base.
//! - [`ensure_disjoint`]: a command's output folder is neither one of its inputs nor inside or
//!   around one (paths resolved, symbolic links followed), checked before anything is written.
//! - [`prepare_output_folder`]: an output folder is created with a marker file ([`MARKER_FILE`])
//!   that names what iron made there; `--force` replaces only a folder with the same marker, never
//!   a folder iron did not create.

use anyhow::{Context, Result, bail};
use std::fs;
use std::path::{Component, Path, PathBuf};

/// The file that marks a folder as made by iron; its one line names the [`Made`] kind.
pub const MARKER_FILE: &str = ".iron-made";

/// What iron made in a folder it created, as written in its [`MARKER_FILE`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Made {
    /// A dataset (`iron synth`, `iron import`).
    Dataset,
    /// A training run (`iron train`).
    Run,
    /// Renders of a result (`iron render`).
    Renders,
    /// The folder of `iron demo` (its dataset, run, asset and report inside).
    Demo,
}

impl Made {
    /// The word written in the marker file.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Dataset => "dataset",
            Self::Run => "run",
            Self::Renders => "renders",
            Self::Demo => "demo",
        }
    }

    fn parse(word: &str) -> Option<Self> {
        [Self::Dataset, Self::Run, Self::Renders, Self::Demo]
            .into_iter()
            .find(|k| k.name() == word)
    }
}

/// Writes the marker of `kind` into the existing folder `dir`.
pub fn mark_folder(dir: &Path, kind: Made) -> Result<()> {
    let path = dir.join(MARKER_FILE);
    fs::write(
        &path,
        format!(
            "iron {}\n# made by iron; `--force` may replace this folder\n",
            kind.name()
        ),
    )
    .with_context(|| format!("cannot write {}", path.display()))
}

/// The kind of the folder `dir` if iron made it (its marker file names a kind), else `None`.
pub fn made_by_iron(dir: &Path) -> Option<Made> {
    let text = fs::read_to_string(dir.join(MARKER_FILE)).ok()?;
    let word = text.lines().next()?.strip_prefix("iron ")?;
    Made::parse(word.trim())
}

/// Whether `dir` is a folder with nothing in it.
pub fn is_empty_folder(dir: &Path) -> Result<bool> {
    Ok(fs::read_dir(dir)
        .with_context(|| format!("cannot read {}", dir.display()))?
        .next()
        .is_none())
}

/// Makes `dir` ready to receive a new output of `kind`, marked as made by iron:
/// - missing or empty: created and marked;
/// - not empty, without `force`: refused, saying how to replace it when iron made it;
/// - not empty, with `force`: removed and recreated only when its marker says iron made it as
///   the same `kind`; any other folder is refused and left untouched.
pub fn prepare_output_folder(dir: &Path, kind: Made, force: bool) -> Result<()> {
    if dir.exists() {
        if !dir.is_dir() {
            bail!(
                "{} exists and is not a folder: choose a folder path for the output",
                dir.display()
            );
        }
        if !is_empty_folder(dir)? {
            check_replaceable(dir, kind, force)?;
            fs::remove_dir_all(dir).with_context(|| format!("cannot remove {}", dir.display()))?;
        }
    }
    fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    mark_folder(dir, kind)
}

/// Whether the non-empty folder `dir` may be replaced by a new output of `kind`: only with
/// `force`, and only when iron made it as that kind. The error says which of the two is missing.
pub fn check_replaceable(dir: &Path, kind: Made, force: bool) -> Result<()> {
    match made_by_iron(dir) {
        None => bail!(
            "{} is not empty and was not made by iron (it has no {MARKER_FILE} file); iron never \
             replaces a folder it did not create: choose a new or empty folder",
            dir.display()
        ),
        Some(found) if found != kind => bail!(
            "{} holds an iron {} where a {} was asked for; choose another folder",
            dir.display(),
            found.name(),
            kind.name()
        ),
        Some(_) if !force => bail!(
            "{} already holds an iron {}: pass --force to replace it",
            dir.display(),
            kind.name()
        ),
        Some(_) => Ok(()),
    }
}

/// `path` made absolute with symbolic links followed: the longest existing prefix is
/// canonicalized, the rest (which does not exist yet) is appended with `.` dropped and `..`
/// applied lexically.
pub fn resolve(path: &Path) -> Result<PathBuf> {
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir()
            .context("cannot read the current folder")?
            .join(path)
    };
    let mut existing = absolute.as_path();
    let mut rest = Vec::new();
    let base = loop {
        if let Ok(found) = existing.canonicalize() {
            break found;
        }
        match (existing.parent(), existing.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_owned());
                existing = parent;
            }
            // `..` as the last component or the root itself: resolve lexically below.
            _ => break PathBuf::new(),
        }
    };
    let mut out = base;
    for name in rest.iter().rev() {
        for c in Path::new(name).components() {
            match c {
                Component::ParentDir => {
                    out.pop();
                }
                Component::CurDir => {}
                other => out.push(other.as_os_str()),
            }
        }
    }
    Ok(out)
}

/// A path a command reads or writes, with the option or role that named it (for messages).
#[derive(Clone, Copy, Debug)]
pub struct NamedPath<'a> {
    /// How the user named it: `--out`, `--cameras`, `RUN`, …
    pub role: &'a str,
    /// The path as given.
    pub path: &'a Path,
}

impl<'a> NamedPath<'a> {
    /// `path`, named `role` in messages.
    pub fn new(role: &'a str, path: &'a Path) -> Self {
        Self { role, path }
    }
}

/// Refuses an `output` folder that is one of the `inputs`, lies inside one, or contains one
/// (paths resolved with [`resolve`], so `a/../b` and symbolic links count), before anything is
/// written: writing there could overwrite or delete what the command reads.
pub fn ensure_disjoint(output: NamedPath<'_>, inputs: &[NamedPath<'_>]) -> Result<()> {
    let out = resolve(output.path)?;
    for input in inputs {
        let inp = resolve(input.path)?;
        let relation = if out == inp {
            "is"
        } else if out.starts_with(&inp) {
            "is inside"
        } else if inp.starts_with(&out) {
            "contains"
        } else {
            continue;
        };
        bail!(
            "{} {} {relation} the input {} {}: writing there could overwrite or delete what this \
             command reads; choose an output outside it",
            output.role,
            output.path.display(),
            input.role,
            input.path.display()
        );
    }
    Ok(())
}

/// Refuses to overwrite an existing file that iron did not write: `path` may be written when it
/// does not exist, or when `is_ours` recognizes it as an earlier output of the same command.
pub fn ensure_writable_file(
    role: &str,
    path: &Path,
    what: &str,
    is_ours: impl Fn(&Path) -> bool,
) -> Result<()> {
    if !path.exists() {
        return Ok(());
    }
    if path.is_dir() {
        bail!(
            "{role} {} is a folder: give the path of a file to write ({what})",
            path.display()
        );
    }
    if !is_ours(path) {
        bail!(
            "{role} {} already exists and is not {what} written by iron; iron never overwrites a \
             file it did not write: choose another path",
            path.display()
        );
    }
    Ok(())
}

/// `base` joined with `name`, a relative name read from a file (an image name, a camera key),
/// or an error when the name would leave `base`: empty, absolute (or with a drive or root),
/// with a `..` component, or reaching through a symbolic link that points outside `base`.
pub fn join_inside(base: &Path, name: &str) -> Result<PathBuf> {
    check_relative_name(name)?;
    let joined = base.join(name);
    if base.exists() {
        let real_base = base
            .canonicalize()
            .with_context(|| format!("cannot resolve the folder {}", base.display()))?;
        let real = resolve(&joined)?;
        if !real.starts_with(&real_base) {
            bail!(
                "the name {name:?} leads outside {} (through a symbolic link to {}); names must \
                 stay inside their folder",
                base.display(),
                real.display()
            );
        }
    }
    Ok(joined)
}

/// Checks that `name` is a relative path that stays below the folder it is joined to: not
/// empty, no root or drive, no `..` component, no NUL byte.
pub fn check_relative_name(name: &str) -> Result<()> {
    if name.is_empty() {
        bail!("an empty name where a file name was expected");
    }
    if name.contains('\0') {
        bail!("the name {name:?} contains a NUL byte");
    }
    for c in Path::new(name).components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => {
                bail!("the name {name:?} contains `..`; names must stay inside their folder")
            }
            Component::RootDir | Component::Prefix(_) => bail!(
                "the name {name:?} is an absolute path; names must be relative to their folder"
            ),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_that_leave_their_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path();
        for bad in ["", "../x.png", "a/../../x", "/etc/passwd", "a\0b"] {
            assert!(join_inside(base, bad).is_err(), "{bad:?} accepted");
        }
        assert_eq!(join_inside(base, "a/b.png").unwrap(), base.join("a/b.png"));
        assert_eq!(join_inside(base, "0.png").unwrap(), base.join("0.png"));
    }

    #[cfg(unix)]
    #[test]
    fn symbolic_links_out_of_the_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path().join("images");
        let outside = dir.path().join("secret");
        fs::create_dir_all(&base).unwrap();
        fs::create_dir_all(&outside).unwrap();
        fs::write(outside.join("x.png"), b"x").unwrap();
        std::os::unix::fs::symlink(outside.join("x.png"), base.join("link.png")).unwrap();
        std::os::unix::fs::symlink(&outside, base.join("sub")).unwrap();
        assert!(join_inside(&base, "link.png").is_err());
        assert!(join_inside(&base, "sub/x.png").is_err());
        assert!(join_inside(&base, "sub/missing.png").is_err());
        // A link that stays inside is fine.
        fs::write(base.join("real.png"), b"x").unwrap();
        std::os::unix::fs::symlink(base.join("real.png"), base.join("alias.png")).unwrap();
        assert!(join_inside(&base, "alias.png").is_ok());
    }

    #[test]
    fn outputs_overlapping_inputs_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        fs::create_dir_all(data.join("test")).unwrap();
        let input = [NamedPath::new("--cameras", &data)];
        for out in [
            data.clone(),
            data.join("test"),
            data.join("new/deeper"),
            dir.path().to_path_buf(),
            data.join("test/../.."),
        ] {
            let err = ensure_disjoint(NamedPath::new("--out", &out), &input);
            assert!(err.is_err(), "{} accepted", out.display());
        }
        let fine = dir.path().join("renders");
        ensure_disjoint(NamedPath::new("--out", &fine), &input).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn overlap_is_found_through_symbolic_links() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        fs::create_dir_all(&data).unwrap();
        let alias = dir.path().join("alias");
        std::os::unix::fs::symlink(&data, &alias).unwrap();
        let input = [NamedPath::new("DATA", &data)];
        assert!(ensure_disjoint(NamedPath::new("--out", &alias.join("x")), &input).is_err());
    }

    #[test]
    fn force_replaces_only_folders_iron_made_of_the_same_kind() {
        let dir = tempfile::tempdir().unwrap();
        let user = dir.path().join("user");
        fs::create_dir_all(&user).unwrap();
        fs::write(user.join("photo.jpg"), b"precious").unwrap();
        for force in [false, true] {
            let err = prepare_output_folder(&user, Made::Dataset, force).unwrap_err();
            assert!(err.to_string().contains("not made by iron"), "{err}");
        }
        assert_eq!(fs::read(user.join("photo.jpg")).unwrap(), b"precious");

        let ours = dir.path().join("ours");
        prepare_output_folder(&ours, Made::Dataset, false).unwrap();
        assert_eq!(made_by_iron(&ours), Some(Made::Dataset));
        fs::write(ours.join("a.png"), b"old").unwrap();
        let err = prepare_output_folder(&ours, Made::Dataset, false).unwrap_err();
        assert!(err.to_string().contains("--force"), "{err}");
        assert!(prepare_output_folder(&ours, Made::Run, true).is_err());
        prepare_output_folder(&ours, Made::Dataset, true).unwrap();
        assert!(!ours.join("a.png").exists());
        assert_eq!(made_by_iron(&ours), Some(Made::Dataset));

        // An empty folder the user made is used (and marked); a file is refused.
        let empty = dir.path().join("empty");
        fs::create_dir_all(&empty).unwrap();
        prepare_output_folder(&empty, Made::Renders, false).unwrap();
        let file = dir.path().join("file");
        fs::write(&file, b"x").unwrap();
        assert!(prepare_output_folder(&file, Made::Renders, true).is_err());
    }

    #[test]
    fn existing_files_iron_did_not_write_are_not_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let user = dir.path().join("cam_dict_norm.json");
        fs::write(&user, b"{}").unwrap();
        assert!(ensure_writable_file("--out", &user, "a report", |_| false).is_err());
        assert!(ensure_writable_file("--out", &user, "a report", |_| true).is_ok());
        let new = dir.path().join("report.html");
        assert!(ensure_writable_file("--out", &new, "a report", |_| false).is_ok());
        assert!(ensure_writable_file("--out", dir.path(), "a report", |_| true).is_err());
    }
}
