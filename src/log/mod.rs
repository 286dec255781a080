//! Log readers: stream [`Scan`]s out of recorded robot logs, one record at a time.
//!
//! Supported formats, detected by the file's *content* (never by its name):
//! - gzip magic `1f 8b`: a gzip-compressed CARMEN text log (`*.log.gz`), decompressed on the fly;
//! - magic `FMLOG\0`: fieldmap's own append-only binary log (see [`fmlog`]);
//! - anything else: a CARMEN text log (`.log`, `.clf`), parsed line by line (see `carmen.rs`).
//!
//! The one use of the name: a file called `*.fmlog` whose first bytes are not the fmlog magic is
//! reported as a damaged fmlog ("bad magic") instead of being parsed as text.
//!
//! Why streaming: logs can be far larger than the maps made from them, so a reader holds one line
//! (or one record) at a time and never the whole file. Why strict by default: a silently skipped
//! record changes the map, so the first malformed record is an error naming the file and the line
//! (or byte offset). [`ReadOptions::lenient`] skips bad records instead and counts them in
//! [`ReadStats`], for salvaging damaged logs.

pub mod bag;
mod carmen;
pub mod fmlog;
#[doc(hidden)]
pub mod fuzzing;

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::error::{Error, Location, Result};
use crate::scan::Scan;

pub use fmlog::FmlogWriter;

/// The most beams one scan may have; a larger declared count is treated as corruption.
pub const MAX_BEAMS: usize = 100_000;

/// How many error messages [`ReadStats::bad_record_examples`] keeps.
const MAX_BAD_EXAMPLES: usize = 5;

/// How to read a log.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReadOptions {
    /// Skip malformed records (counting them in [`ReadStats`]) instead of stopping at the first one.
    /// Errors that make the rest of the file unreadable (I/O errors, a truncated or corrupt gzip
    /// stream or fmlog tail, a file that is not a log at all) still end reading.
    pub lenient: bool,
    /// Which topics of a ROS bag to read (ignored for other logs).
    #[serde(default)]
    pub bag: bag::BagOptions,
}

impl ReadOptions {
    /// Strict (`lenient` false) or lenient reading, bag defaults.
    pub const fn new(lenient: bool) -> Self {
        ReadOptions {
            lenient,
            bag: bag::BagOptions::DEFAULT,
        }
    }
}

/// What a reader has seen so far (final once the iterator returned `None`).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReadStats {
    /// Lines read (text logs) or records read (fmlog).
    pub lines: u64,
    /// Scans yielded.
    pub scans: u64,
    /// Valid `ODOM` messages (checked, not yielded).
    pub odom: u64,
    /// `PARAM` messages (skipped).
    pub params: u64,
    /// `NEFF` messages (GMapping output, skipped).
    pub neff: u64,
    /// `#` comment lines.
    pub comments: u64,
    /// Messages of other types, by type name, skipped (fmlog: `"fmlog record kind K"`).
    pub unknown: std::collections::BTreeMap<String, u64>,
    /// Malformed records skipped in lenient mode.
    pub bad_records_skipped: u64,
    /// The error messages of the first few skipped records.
    pub bad_record_examples: Vec<String>,
    /// `"carmen"`, `"carmen.gz"`, `"fmlog"`, `"ros1-bag"`, `"mcap"` or `"db3"`.
    pub format: String,
    /// Bags: scans skipped because no pose covers their stamp (before the first transform or
    /// after the last).
    pub scans_without_pose: u64,
    /// Things the reader noticed that a user should hear about (e.g. a bag read in `odom`).
    pub warnings: Vec<String>,
}

impl ReadStats {
    fn new(format: &str) -> Self {
        ReadStats {
            format: format.to_owned(),
            ..ReadStats::default()
        }
    }

    /// Count one skipped bad record, keeping its message if it is among the first few.
    /// What `--lenient` skipped, for the user: the count and the first few records' errors, one
    /// per line; `None` when nothing was skipped.
    pub fn skipped_summary(&self) -> Option<String> {
        (self.bad_records_skipped > 0).then(|| {
            let mut s = format!(
                "--lenient: skipped {} malformed record(s)",
                self.bad_records_skipped
            );
            if !self.bad_record_examples.is_empty() {
                s += if self.bad_record_examples.len() as u64 == self.bad_records_skipped {
                    ":"
                } else {
                    "; the first:"
                };
            }
            for e in &self.bad_record_examples {
                s += "\n  ";
                s += e;
            }
            s
        })
    }

    fn note_bad(&mut self, error: &Error) {
        self.bad_records_skipped += 1;
        if self.bad_record_examples.len() < MAX_BAD_EXAMPLES {
            self.bad_record_examples.push(error.to_string());
        }
    }

    /// Count one message of a type the reader does not use.
    fn note_unknown(&mut self, name: &str) {
        /// Distinct names kept; a file with more is corrupt, and the map must not grow without bound.
        const MAX_NAMES: usize = 1000;
        if let Some(count) = self.unknown.get_mut(name) {
            *count += 1;
        } else if self.unknown.len() < MAX_NAMES {
            self.unknown.insert(name.to_owned(), 1);
        } else {
            *self.unknown.entry("(other)".to_owned()).or_insert(0) += 1;
        }
    }
}

/// An iterator over the scans of a log, in file order. Created by [`open_scans`].
///
/// Strict mode: the first malformed record yields `Err`, and the iterator returns `None` after it.
/// Lenient mode: malformed records are skipped and counted; `Err` is yielded only for errors that
/// end reading (e.g. I/O errors).
pub struct ScanReader {
    inner: Inner,
}

enum Inner {
    Text(carmen::CarmenReader<BufReader<File>>),
    Gz(carmen::CarmenReader<carmen::GzSource>),
    Fmlog(fmlog::FmlogReader<BufReader<File>>),
    Bag(Box<bag::BagScans>),
}

impl ScanReader {
    /// Counts of what has been read so far.
    pub fn stats(&self) -> &ReadStats {
        match &self.inner {
            Inner::Text(r) => r.stats(),
            Inner::Gz(r) => r.stats(),
            Inner::Fmlog(r) => r.stats(),
            Inner::Bag(r) => r.stats(),
        }
    }
}

impl Iterator for ScanReader {
    type Item = Result<Scan>;

    fn next(&mut self) -> Option<Result<Scan>> {
        match &mut self.inner {
            Inner::Text(r) => r.next(),
            Inner::Gz(r) => r.next(),
            Inner::Fmlog(r) => r.next(),
            Inner::Bag(r) => r.next(),
        }
    }
}

impl std::iter::FusedIterator for ScanReader {}

/// Binary formats that are recognisably not logs, for a clearer message than "invalid UTF-8".
const FOREIGN_MAGIC: &[(&[u8], &str)] = &[
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"PK\x03\x04", "a ZIP archive"),
    (b"\x7fELF", "an ELF executable"),
    (b"\xfd7zXZ\x00", "an xz archive"),
    (b"\x28\xb5\x2f\xfd", "a zstd archive"),
    (b"\x76\x2f\x31\x01", "an OpenEXR image"),
];

/// Open a log for streaming its scans; the format is detected from the first bytes.
///
/// Errors here: the file cannot be opened, or its header says it is not a log (a PNG, an fmlog
/// with a bad magic or an unknown version). Everything later is reported by the iterator.
pub fn open_scans(path: &Path, opts: &ReadOptions) -> Result<ScanReader> {
    // A rosbag2 folder stands for its storage file.
    let storage = bag::storage_file(path)?;
    let path = storage.as_path();
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut magic = [0u8; 16];
    let got = read_full(&mut file, &mut magic).map_err(|e| Error::io(path, e))?;
    let magic = &magic[..got];
    file.seek(SeekFrom::Start(0))
        .map_err(|e| Error::io(path, e))?;

    let inner = if let Some(format) = bag::BagFormat::detect(magic) {
        Inner::Bag(Box::new(bag::open_bag(path, format, opts)?))
    } else if magic.starts_with(&[0x1f, 0x8b]) {
        // The header's fixed bytes (RFC 1952): a bad one is reported where it is, not at the end
        // of the file where the decoder gives up.
        if let Some(&cm) = magic.get(2)
            && cm != 8
        {
            return Err(Error::parse(
                path,
                Location::Offset(2),
                format!(
                    "gzip compression method {cm} is not deflate (8): not a gzip file, or a damaged one"
                ),
            ));
        }
        if let Some(&flags) = magic.get(3)
            && flags & 0xe0 != 0
        {
            return Err(Error::parse(
                path,
                Location::Offset(3),
                format!(
                    "gzip header flags {flags:#04x} have reserved bits set: a damaged gzip file"
                ),
            ));
        }
        Inner::Gz(carmen::CarmenReader::new(
            carmen::gz_source(file),
            path,
            opts,
            "carmen.gz",
        ))
    } else if magic.starts_with(&fmlog::MAGIC)
        || path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("fmlog"))
    {
        Inner::Fmlog(fmlog::FmlogReader::open(BufReader::new(file), path, opts)?)
    } else if let Some((_, what)) = FOREIGN_MAGIC.iter().find(|(m, _)| magic.starts_with(m)) {
        return Err(Error::parse(
            path,
            Location::Offset(0),
            format!(
                "this is {what}, not a log (expected a CARMEN text log, a .gz of one, an .fmlog or a ROS bag: .bag, .mcap, .db3)"
            ),
        ));
    } else {
        Inner::Text(carmen::CarmenReader::new(
            BufReader::new(file),
            path,
            opts,
            "carmen",
        ))
    };
    Ok(ScanReader { inner })
}

/// Are `a` and `b` the same existing file (the same path, a link, or another name for it)?
fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    matches!(
        (std::fs::canonicalize(a), std::fs::canonicalize(b)),
        (Ok(x), Ok(y)) if x == y
    )
}

/// Convert any readable log to `.fmlog`, atomically: the scans go to a temporary file beside
/// `output` (`.<name>.tmp-<pid>`), which is renamed to `output` only when all went well. On error
/// the temporary file is removed and `output` is left as it was.
///
/// Returns the statistics of reading `input`. Errors: [`Error::Param`] if `output` is `input`
/// (under any name), before anything is written.
pub fn convert_to_fmlog(input: &Path, output: &Path, opts: &ReadOptions) -> Result<ReadStats> {
    if same_file(input, output) {
        return Err(Error::Param(format!(
            "{} is both the input and the output: the conversion would replace the log it reads; \
             name another output file",
            output.display()
        )));
    }
    let mut reader = open_scans(input, opts)?;
    let name = output.file_name().ok_or_else(|| {
        Error::Param(format!("output path {} has no file name", output.display()))
    })?;
    let dir = match output.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));

    let written = (|| {
        let mut writer = FmlogWriter::create(&tmp)?;
        for scan in &mut reader {
            writer.append_scan(&scan?)?;
        }
        writer.finish()?;
        std::fs::rename(&tmp, output).map_err(|e| Error::io(output, e))
    })();
    match written {
        Ok(()) => Ok(reader.stats().clone()),
        Err(e) => {
            // Best effort: the temp file may not exist (create failed); the first error is the one to report.
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// Widest fan of beams a scan may have: a full turn, with room for rounding.
const MAX_FOV: f64 = std::f64::consts::TAU + 1e-6;

/// Is the 3×3 row-major `cov` a covariance: symmetric (to 1e-9 of its scale) and positive
/// semi-definite (leading principal minors, with the same slack)? A negative variance would make
/// the sigma points of pose-uncertain mapping imaginary.
fn covariance_ok(cov: &[f64; 9]) -> std::result::Result<(), String> {
    let scale = cov
        .iter()
        .fold(0.0f64, |m, c| m.max(c.abs()))
        .max(f64::MIN_POSITIVE);
    let tol = 1e-9 * scale;
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        if (cov[3 * i + j] - cov[3 * j + i]).abs() > tol {
            return Err(format!(
                "pose covariance is not symmetric: entry ({}, {}) is {} but ({}, {}) is {}",
                i + 1,
                j + 1,
                cov[3 * i + j],
                j + 1,
                i + 1,
                cov[3 * j + i]
            ));
        }
    }
    let c = |i: usize, j: usize| cov[3 * i + j];
    let m1 = c(0, 0);
    let m2 = c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0);
    let m3 = c(0, 0) * (c(1, 1) * c(2, 2) - c(1, 2) * c(2, 1))
        - c(0, 1) * (c(1, 0) * c(2, 2) - c(1, 2) * c(2, 0))
        + c(0, 2) * (c(1, 0) * c(2, 1) - c(1, 1) * c(2, 0));
    let diag_ok = (0..3).all(|i| c(i, i) >= -tol);
    if !diag_ok || m1 < -tol || m2 < -tol * scale || m3 < -tol * scale * scale {
        return Err(format!(
            "pose covariance {cov:?} is not positive semi-definite (a variance or a minor is \
             negative)"
        ));
    }
    Ok(())
}

/// Check the invariants every reader guarantees and the fmlog writer requires of a scan.
fn check_scan(scan: &Scan) -> std::result::Result<(), String> {
    let p = &scan.sensor_pose;
    if !(p.x.is_finite() && p.y.is_finite() && p.theta.is_finite()) {
        return Err(format!(
            "sensor pose ({}, {}, {}) is not finite",
            p.x, p.y, p.theta
        ));
    }
    if !scan.timestamp.is_finite() {
        return Err(format!("timestamp {} is not finite", scan.timestamp));
    }
    if !(scan.angle_start.is_finite() && scan.angle_step.is_finite()) {
        return Err(format!(
            "beam angles (start {}, step {}) are not finite",
            scan.angle_start, scan.angle_step
        ));
    }
    // Beams must fan out: a zero step stacks every beam on one ray, and a fan wider than a full
    // turn is no sensor (a clockwise sensor's negative step is fine).
    let n = scan.ranges.len();
    if n >= 2 && (scan.angle_step == 0.0 || scan.angle_step.abs() * (n - 1) as f64 > MAX_FOV) {
        return Err(format!(
            "angle step {} rad over {n} beams: the step must be non-zero and the beams span at \
             most a full turn",
            scan.angle_step
        ));
    }
    if let Some(cov) = &scan.pose_cov {
        if cov.iter().any(|c| !c.is_finite()) {
            return Err("pose covariance is not finite".to_owned());
        }
        covariance_ok(cov)?;
    }
    if let Some(m) = scan.sensor_max
        && !(m.is_finite() && m > 0.0)
    {
        return Err(format!("sensor max range {m} must be finite and > 0"));
    }
    if scan.ranges.len() > MAX_BEAMS {
        return Err(format!(
            "{} beams is more than the {MAX_BEAMS} a scan may have",
            scan.ranges.len()
        ));
    }
    if let Some((i, r)) = scan
        .ranges
        .iter()
        .enumerate()
        .find(|(_, r)| !(r.is_finite() && **r >= 0.0))
    {
        return Err(format!(
            "range {} is {r}: ranges must be finite and >= 0",
            i + 1
        ));
    }
    Ok(())
}

/// Read until `buf` is full or the input ends; returns how many bytes were read.
fn read_full(src: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match src.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const GOOD: &str = "# comment\n\
        PARAM robot_frontlaser_offset 0.0 nohost 0\n\
        FLASER 3 1 2 3 0.5 0.25 0.1 0.5 0.25 0.1 12.5 host 12.5\n\
        ODOM 0.5 0.25 0.1 0 0 0 12.6 host 12.6\n\
        FLASER 2 4 5 1 2 3 1 2 3 13.5 host 13.5\n";

    #[test]
    fn convert_round_trips_and_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let input = write(dir.path(), "in.log", GOOD);
        let out = dir.path().join("out.fmlog");
        let stats = convert_to_fmlog(&input, &out, &ReadOptions::default()).unwrap();
        assert_eq!(
            (stats.scans, stats.odom, stats.params, stats.comments),
            (2, 1, 1, 1)
        );
        assert_eq!(stats.format, "carmen");

        let from_text: Vec<Scan> = open_scans(&input, &ReadOptions::default())
            .unwrap()
            .map(|s| s.unwrap())
            .collect();
        let mut reader = open_scans(&out, &ReadOptions::default()).unwrap();
        let from_bin: Vec<Scan> = (&mut reader).map(|s| s.unwrap()).collect();
        assert_eq!(reader.stats().format, "fmlog");
        assert_eq!(from_bin.len(), 2);
        for (i, (a, b)) in from_text.iter().zip(&from_bin).enumerate() {
            assert_eq!(
                b.source_line,
                i as u64 + 1,
                "fmlog source_line is the 1-based record index"
            );
            assert_eq!(
                Scan {
                    source_line: b.source_line,
                    ..a.clone()
                },
                *b
            );
        }
        // Only the output is left in the directory: no temp file.
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn convert_failure_leaves_no_output() {
        let dir = tempfile::tempdir().unwrap();
        let input = write(
            dir.path(),
            "bad.log",
            &format!("{GOOD}FLASER 3 1 x 3 0 0 0 0 0 0 1 h 1\n"),
        );
        let out = dir.path().join("out.fmlog");
        let err = convert_to_fmlog(&input, &out, &ReadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("bad.log") && err.contains("line 6") && err.contains("'x'"),
            "{err}"
        );
        assert!(!out.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "temp file left behind"
        );

        // Lenient: the bad record is skipped and counted, the output is written.
        let stats = convert_to_fmlog(&input, &out, &ReadOptions::new(true)).unwrap();
        assert_eq!((stats.scans, stats.bad_records_skipped), (2, 1));
        assert!(out.exists());
    }

    #[test]
    fn a_bad_gzip_header_is_reported_where_it_is() {
        let dir = tempfile::tempdir().unwrap();
        for (bytes, at, word) in [
            (&b"\x1f\x8b\xff\x00rest"[..], "byte offset 2", "not deflate"),
            (&b"\x1f\x8b\x08\xe0rest"[..], "byte offset 3", "reserved"),
        ] {
            let p = dir.path().join("x.log.gz");
            std::fs::write(&p, bytes).unwrap();
            let err = open_scans(&p, &ReadOptions::default())
                .err()
                .unwrap()
                .to_string();
            assert!(err.contains(at) && err.contains(word), "{err}");
        }
    }

    #[test]
    fn foreign_binary_is_refused_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.log");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR").unwrap();
        let err = open_scans(&p, &ReadOptions::new(true))
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("x.log") && err.contains("byte offset 0") && err.contains("PNG"),
            "{err}"
        );
    }

    #[test]
    fn check_scan_rejects_bad_values() {
        let good = Scan {
            source_line: 1,
            timestamp: 0.0,
            sensor_pose: crate::scan::Pose2::new(0.0, 0.0, 0.0),
            pose_cov: None,
            angle_start: 0.0,
            angle_step: 0.1,
            sensor_max: Some(10.0),
            ranges: vec![1.0, 0.0],
        };
        assert!(check_scan(&good).is_ok());
        let bad = |f: &dyn Fn(&mut Scan)| {
            let mut s = good.clone();
            f(&mut s);
            check_scan(&s).unwrap_err()
        };
        assert!(bad(&|s| s.ranges[1] = -1.0).contains("range 2 is -1"));
        assert!(bad(&|s| s.ranges[0] = f32::NAN).contains("NaN"));
        assert!(bad(&|s| s.sensor_pose.y = f64::INFINITY).contains("pose"));
        assert!(bad(&|s| s.sensor_max = Some(0.0)).contains("max range"));
        assert!(bad(&|s| s.pose_cov = Some([f64::NAN; 9])).contains("covariance"));
        assert!(bad(&|s| s.angle_step = 0.0).contains("angle step"));
        assert!(bad(&|s| s.angle_step = 7.0).contains("full turn"));
        let cov = |c: [f64; 9]| move |s: &mut Scan| s.pose_cov = Some(c);
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let mut asym = id;
        asym[1] = 0.5;
        assert!(bad(&cov(asym)).contains("not symmetric"));
        let mut neg = id;
        neg[4] = -0.1;
        assert!(bad(&cov(neg)).contains("positive semi-definite"));
        // Symmetric with positive diagonal but indefinite (|ρ| > 1).
        let mut indef = id;
        (indef[1], indef[3]) = (2.0, 2.0);
        assert!(bad(&cov(indef)).contains("positive semi-definite"));
        let mut ok = good.clone();
        ok.angle_step = -0.1; // a clockwise sensor
        ok.pose_cov = Some([0.01, 0.002, 0.0, 0.002, 0.02, 0.0, 0.0, 0.0, 0.001]);
        assert!(check_scan(&ok).is_ok());
    }
}
