//! A run's outputs appear together: written into a staging folder beside the output folder, then
//! swapped in by one atomic `rename` — so a kill at any moment leaves either the whole previous
//! set or the whole new one, never a new `map.exr` beside an old `report.json`.
//!
//! - [`OutputSet::begin`] removes stale staging folders of runs that died (their process is gone),
//!   and creates `.<name>.fieldmap-staging-<pid>` next to the output folder `<name>`.
//! - The writers write there (each file still atomically, see `atomic.rs`).
//! - [`OutputSet::commit`] carries over the files of the old folder that this run does not write
//!   (e.g. an `eval.json` a script put beside the map; not other runs' outputs, see
//!   [`OUTPUT_NAMES`]) by hard link, then exchanges the two folders with `renameat2(…,
//!   RENAME_EXCHANGE)` (Linux ≥ 3.15; one atomic step), and removes the old set. Where the
//!   exchange is not supported (another OS, a file system without it) it falls back to two renames
//!   (old away, new in): a kill between them leaves the old set complete in its staging-named
//!   folder, which the next run's cleanup removes.
//! - An output folder that holds sub-folders (the demo's, or a user's own folder) is not swapped
//!   as a whole: the files are renamed in one by one, as before, and `commit` says so in its return.
//! - Dropping an uncommitted set (an error) removes the staging folder.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Files a map run may write: an old set's copies of these are never carried into a new set (an
/// `ogm` run replacing an `mrf-predict` one must not keep its `variance.png`).
pub const OUTPUT_NAMES: &[&str] = &[
    "map.exr",
    "probability.png",
    "variance.png",
    "map.pgm",
    "map.yaml",
    "report.json",
    "class.png",
    "p_dynamic.png",
];

/// Staging folder name prefix (after the leading dot and the output folder's name).
const STAGING: &str = ".fieldmap-staging-";

/// How a set was committed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Commit {
    /// The folders were exchanged in one atomic step.
    Exchanged,
    /// The output folder did not exist: the staging folder was renamed to it (atomic).
    Renamed,
    /// No atomic exchange here: old set moved away, new set moved in (two renames).
    TwoRenames,
    /// The output folder has sub-folders: the files were renamed in one by one.
    FileByFile,
}

/// A run's output folder under construction.
#[derive(Debug)]
pub struct OutputSet {
    target: PathBuf,
    staging: PathBuf,
    done: bool,
}

fn staging_of(target: &Path, pid: u32) -> Result<PathBuf> {
    let name = target.file_name().ok_or_else(|| {
        Error::Param(format!(
            "output folder {} has no name (give a folder such as out/map)",
            target.display()
        ))
    })?;
    Ok(parent_of(target).join(format!(".{}{STAGING}{pid}", name.to_string_lossy())))
}

fn parent_of(p: &Path) -> PathBuf {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Is process `pid` alive? (Linux: `/proc/<pid>`; elsewhere assume so, keeping its folder.)
fn alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
}

/// Remove the staging folders of `target` left by runs that died. Returns how many.
pub fn clean_stale(target: &Path) -> usize {
    let Some(name) = target.file_name() else {
        return 0;
    };
    let prefix = format!(".{}{STAGING}", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent_of(target)) else {
        return 0;
    };
    let mut n = 0;
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid != std::process::id() && !alive(pid) && std::fs::remove_dir_all(e.path()).is_ok() {
            n += 1;
        }
    }
    n
}

impl OutputSet {
    /// Start a set for the output folder `target` (created by `commit`, not now).
    pub fn begin(target: &Path) -> Result<Self> {
        let parent = parent_of(target);
        std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
        if target.exists() && !target.is_dir() {
            return Err(Error::Param(format!(
                "--out {} is a file, not a folder",
                target.display()
            )));
        }
        clean_stale(target);
        let staging = staging_of(target, std::process::id())?;
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        std::fs::create_dir(&staging).map_err(|e| Error::io(&staging, e))?;
        Ok(OutputSet {
            target: target.to_path_buf(),
            staging,
            done: false,
        })
    }

    /// Where the writers write.
    pub fn dir(&self) -> &Path {
        &self.staging
    }

    /// Make the staged files the output folder's contents (see the module docs).
    pub fn commit(mut self) -> Result<Commit> {
        let how = self.swap_in()?;
        self.done = true;
        Ok(how)
    }

    fn swap_in(&self) -> Result<Commit> {
        let (target, staging) = (&self.target, &self.staging);
        fn io(p: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
            move |e| Error::io(p, e)
        }
        if !target.exists() {
            std::fs::rename(staging, target).map_err(io(target))?;
            sync_dir(&parent_of(target));
            return Ok(Commit::Renamed);
        }
        let mut carry = Vec::new();
        for e in std::fs::read_dir(target).map_err(io(target))? {
            let e = e.map_err(io(target))?;
            let ty = e.file_type().map_err(io(&e.path()))?;
            if ty.is_dir() {
                // A folder of folders: no whole-folder swap (it would move the user's sub-folders
                // through the staging folder); file by file instead.
                return self.file_by_file();
            }
            let name = e.file_name();
            let ours =
                OUTPUT_NAMES.iter().any(|n| name == *n) || name.to_string_lossy().starts_with('.');
            if !ours && !staging.join(&name).exists() {
                carry.push(name);
            }
        }
        for name in &carry {
            let (from, to) = (target.join(name), staging.join(name));
            std::fs::hard_link(&from, &to)
                .or_else(|_| std::fs::copy(&from, &to).map(|_| ()))
                .map_err(io(&from))?;
        }
        sync_dir(staging);
        if exchange(staging, target).is_ok() {
            sync_dir(&parent_of(target));
            // `staging` now holds the old set.
            let _ = std::fs::remove_dir_all(staging);
            return Ok(Commit::Exchanged);
        }
        // No atomic exchange: move the old set to a staging name (the next run's cleanup removes
        // it if we die now), then the new set in.
        let old = parent_of(target).join(format!(
            ".{}{STAGING}old-{}",
            target
                .file_name()
                .expect("checked at begin")
                .to_string_lossy(),
            std::process::id()
        ));
        std::fs::rename(target, &old).map_err(io(target))?;
        std::fs::rename(staging, target).map_err(io(target))?;
        sync_dir(&parent_of(target));
        let _ = std::fs::remove_dir_all(&old);
        Ok(Commit::TwoRenames)
    }

    fn file_by_file(&self) -> Result<Commit> {
        let mut names: Vec<std::ffi::OsString> = std::fs::read_dir(&self.staging)
            .map_err(|e| Error::io(&self.staging, e))?
            .map(|e| e.map(|e| e.file_name()))
            .collect::<std::io::Result<_>>()
            .map_err(|e| Error::io(&self.staging, e))?;
        // The report last: a reader that finds the new report.json finds the new files with it.
        names.sort_by_key(|n| n == "report.json");
        for name in names {
            let to = self.target.join(&name);
            std::fs::rename(self.staging.join(&name), &to).map_err(|err| Error::io(&to, err))?;
        }
        let _ = std::fs::remove_dir(&self.staging);
        sync_dir(&self.target);
        Ok(Commit::FileByFile)
    }
}

impl Drop for OutputSet {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

/// fsync a directory so the renames in it survive a crash (best effort).
fn sync_dir(dir: &Path) {
    if let Ok(f) = std::fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

/// Exchange two paths atomically (Linux `renameat2(RENAME_EXCHANGE)`).
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let ca = CString::new(a.as_os_str().as_bytes())?;
    let cb = CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both are valid NUL-terminated paths; renameat2 only reads them.
    let r = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_: &Path, _: &Path) -> std::io::Result<()> {
    Err(std::io::Error::new(
        std::io::ErrorKind::Unsupported,
        "no atomic exchange on this OS",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files(dir: &Path) -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read_to_string(e.path()).unwrap_or_default(),
                )
            })
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_set_replaces_the_old_one_whole_and_keeps_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m");
        // First set: into a missing folder.
        let s = OutputSet::begin(&out).unwrap();
        std::fs::write(s.dir().join("map.exr"), "old").unwrap();
        std::fs::write(s.dir().join("variance.png"), "old").unwrap();
        assert_eq!(s.commit().unwrap(), Commit::Renamed);
        std::fs::write(out.join("eval.json"), "mine").unwrap();
        // Second: replaces the outputs, drops the old variance.png, keeps eval.json.
        let s = OutputSet::begin(&out).unwrap();
        std::fs::write(s.dir().join("map.exr"), "new").unwrap();
        assert_eq!(files(&out).len(), 3, "nothing changes before commit");
        assert_eq!(s.commit().unwrap(), Commit::Exchanged);
        assert_eq!(
            files(&out),
            vec![
                ("eval.json".into(), "mine".into()),
                ("map.exr".into(), "new".into())
            ]
        );
        // Only the output folder is left beside it.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        // A failed run (dropped uncommitted) leaves the old set and no staging folder.
        let s = OutputSet::begin(&out).unwrap();
        std::fs::write(s.dir().join("map.exr"), "half").unwrap();
        drop(s);
        assert_eq!(files(&out)[1], ("map.exr".into(), "new".into()));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn stale_staging_of_dead_runs_is_removed_and_folders_of_folders_go_file_by_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("m");
        // A dead run's staging folder (pid 4194304 is above Linux's pid_max limit of 2^22).
        let stale = dir.path().join(".m.fieldmap-staging-4194304");
        std::fs::create_dir(&stale).unwrap();
        std::fs::write(stale.join(".map.exr.tmp-4194304-0"), "x").unwrap();
        std::fs::create_dir_all(out.join("sub")).unwrap();
        let s = OutputSet::begin(&out).unwrap();
        assert!(!stale.exists(), "stale staging removed");
        std::fs::write(s.dir().join("report.json"), "{}").unwrap();
        assert_eq!(s.commit().unwrap(), Commit::FileByFile);
        assert!(out.join("sub").is_dir() && out.join("report.json").is_file());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
