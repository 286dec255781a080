//! Atomic file replacement: every output of fieldmap is written to a temporary file next to its
//! target, flushed and fsynced, then renamed over the target.
//!
//! Why: a batch run can be killed or fail half-way (disk full, a bad layer, Ctrl-C). A reader — a
//! later pipeline stage, map_server, a person — must then see either the previous complete file or
//! the new complete file, never a truncated one. `rename` within one directory is atomic on POSIX
//! file systems, which is why the temporary file lives in the target's own directory.

use std::ffi::OsString;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Error, Result};

/// Buffer size of the writer handed to the closure: large enough that the encoders' many small
/// writes turn into few system calls.
const BUFFER_BYTES: usize = 1 << 20;

/// Distinguishes the temporary files of concurrent writes within one process.
static SEQUENCE: AtomicU64 = AtomicU64::new(0);

/// Removes the temporary file when dropped, unless disarmed after a successful rename. Dropping on
/// an error return *and* on a panic in the caller's closure both clean up.
struct TempGuard {
    path: PathBuf,
    armed: bool,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if self.armed {
            // Best effort: the file may never have been created.
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// The temporary sibling of `path`: `.<file>.tmp-<pid>-<n>` in the same directory.
fn temp_path(path: &Path) -> Result<(PathBuf, PathBuf)> {
    let name = path.file_name().ok_or_else(|| {
        Error::Param(format!(
            "{}: output path does not name a file",
            path.display()
        ))
    })?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut tmp = OsString::from(".");
    tmp.push(name);
    tmp.push(format!(
        ".tmp-{}-{}",
        std::process::id(),
        SEQUENCE.fetch_add(1, Ordering::Relaxed)
    ));
    Ok((dir.join(tmp), dir))
}

/// A file being written atomically: bytes go to a buffered temporary sibling of the target, and
/// [`AtomicFile::commit`] flushes, fsyncs and renames it over the target. Dropped without a commit
/// (an error, a panic, a cancelled stream) it removes the temporary file and leaves the target alone.
/// For outputs written piece by piece over a long run (the row bands of [`crate::banded`]).
pub struct AtomicFile {
    target: PathBuf,
    dir: PathBuf,
    guard: TempGuard,
    writer: BufWriter<File>,
}

impl AtomicFile {
    /// Start writing `path`.
    pub fn create(path: &Path) -> Result<Self> {
        let (tmp, dir) = temp_path(path)?;
        let guard = TempGuard {
            path: tmp,
            armed: true,
        };
        let file = File::create(&guard.path).map_err(|e| Error::io(path, e))?;
        Ok(AtomicFile {
            target: path.to_path_buf(),
            dir,
            guard,
            writer: BufWriter::with_capacity(BUFFER_BYTES, file),
        })
    }

    /// The target path (for error messages).
    pub fn path(&self) -> &Path {
        &self.target
    }

    /// The buffered writer of the temporary file.
    pub fn writer(&mut self) -> &mut BufWriter<File> {
        &mut self.writer
    }

    /// Flush, fsync and rename over the target.
    pub fn commit(self) -> Result<()> {
        let AtomicFile {
            target,
            dir,
            mut guard,
            writer,
        } = self;
        let file = writer
            .into_inner()
            .map_err(|e| Error::io(&target, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&target, e))?;
        drop(file);
        std::fs::rename(&guard.path, &target).map_err(|e| Error::io(&target, e))?;
        guard.armed = false;
        // Make the rename itself durable. Best effort: not every platform can open a directory.
        if let Ok(d) = File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

/// Write `path` atomically: `write` fills a buffered temporary file `.<file>.tmp-<pid>-<n>` in the
/// same directory, which is then flushed, fsynced and renamed over `path` (an [`AtomicFile`]).
///
/// On any error (from `write`, the flush, the fsync or the rename), and on a panic in `write`, the
/// temporary file is removed, so a failed run leaves neither a half-written target nor litter; an
/// existing target is left untouched. I/O errors name `path` (the target), not the temporary file.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<()> {
    let mut file = AtomicFile::create(path)?;
    write(file.writer())?;
    file.commit()
}

/// Write `bytes` to `path` atomically (see [`write_atomic`]).
pub fn write_atomic_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn replaces_target_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic_bytes(&p, b"first").unwrap();
        write_atomic_bytes(&p, b"second").unwrap();
        assert_eq!(
            std::fs::read(&p).unwrap(),
            b"second",
            "second write replaces the first"
        );
        assert_eq!(
            names(dir.path()),
            vec!["a.txt".to_string()],
            "only the target remains"
        );
    }

    #[test]
    fn failed_write_keeps_old_target_and_removes_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic_bytes(&p, b"old").unwrap();
        let r = write_atomic(&p, |w| {
            w.write_all(b"half").unwrap();
            Err(Error::Param("boom".into()))
        });
        assert!(
            matches!(r, Err(Error::Param(_))),
            "the closure's error is returned: {r:?}"
        );
        assert_eq!(
            std::fs::read(&p).unwrap(),
            b"old",
            "old content survives a failed write"
        );
        assert_eq!(
            names(dir.path()),
            vec!["a.txt".to_string()],
            "no temp file left"
        );
    }

    #[test]
    fn panicking_writer_removes_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.bin");
        let r = std::panic::catch_unwind(|| {
            let _ = write_atomic(&p, |w| {
                w.write_all(b"x").unwrap();
                panic!("writer bug");
            });
        });
        assert!(r.is_err(), "the panic propagates");
        assert!(
            names(dir.path()).is_empty(),
            "neither target nor temp file exist"
        );
    }

    #[test]
    fn missing_directory_names_the_target() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no/such/dir/x.png");
        let e = write_atomic_bytes(&p, b"x").unwrap_err();
        assert!(
            e.to_string().contains("x.png"),
            "error names the target: {e}"
        );
    }

    #[test]
    fn bare_file_name_uses_current_directory() {
        let (tmp, dir) = temp_path(Path::new("map.exr")).unwrap();
        assert_eq!(dir, PathBuf::from("."));
        assert!(
            tmp.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(".map.exr.tmp-"),
            "{tmp:?}"
        );
        assert!(
            temp_path(Path::new("/")).is_err(),
            "a root path names no file"
        );
    }
}
