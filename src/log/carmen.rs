//! CARMEN text logs: one message per line, whitespace-separated fields, the message type first.
//!
//! Used messages:
//! - `FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp`
//!   (and `RLASER`, same layout): `x y theta` is the laser's pose. FLASER stores no field of view;
//!   the CARMEN/GMapping convention is a 180° fan counter-clockwise from −90°, with a step of
//!   π/(n−1) for odd n (181, 361: both ends included) and π/n for even n (180, 360: 1° or 0.5°).
//! - `ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r1..rn
//!   n_remissions [remissions] laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
//!   forward_safety_dist side_safety_dist turn_axis ipc_timestamp hostname logger_timestamp`
//!   (and `ROBOTLASER2`, same layout): the beam geometry and the maximum range are in the message.
//! - `ODOM x y theta tv rv accel ipc_timestamp hostname logger_timestamp`: checked and counted.
//!
//! `PARAM`, `NEFF`, `#` comments and blank lines are counted and skipped, as are messages of any
//! other type (an upper-case word such as `SYNC` or `TRUEPOS`). A line whose first field is not such
//! a word is malformed; if no CARMEN message came before it, the file is not a CARMEN log at all
//! (e.g. DP-SLAM's `Odometry`/`Laser` lines) and reading stops even in lenient mode.
//!
//! Parsing is allocation-free per field: `split_ascii_whitespace` and `str::parse` on a reused
//! line buffer; the only allocation per scan is its range vector.

use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::str::SplitAsciiWhitespace;

use flate2::read::MultiGzDecoder;

use super::{MAX_BEAMS, ReadOptions, ReadStats};
use crate::error::{Error, Location, Result};
use crate::scan::{Pose2, Scan, wrap_angle};

/// Longest line accepted; longer ones mean a binary file (a 100000-beam scan needs about 1 MB).
const MAX_LINE_BYTES: usize = 16 << 20;

/// Fields after the ranges of a FLASER line: 6 pose values, ipc_timestamp, hostname, logger_timestamp.
const FLASER_TAIL: usize = 9;
/// Fields of a ROBOTLASER1 line before the beam count.
const ROBOTLASER_HEAD: usize = 7;
/// Fields of a ROBOTLASER1 line after the remissions.
const ROBOTLASER_TAIL: usize = 14;
/// Fields of an ODOM line after its name.
const ODOM_FIELDS: usize = 9;

/// A line-oriented byte source that knows how to describe its read errors.
pub(crate) trait LineSource: BufRead {
    /// Turn an error of reading the line after `line` into the error to report.
    fn read_failure(&self, e: io::Error, path: &Path, line: u64) -> Error;
}

impl LineSource for BufReader<File> {
    fn read_failure(&self, e: io::Error, path: &Path, _line: u64) -> Error {
        Error::io(path, e)
    }
}

/// A file reader that counts the bytes it delivered, to place errors of a compressed stream.
pub(crate) struct CountingReader<R> {
    inner: R,
    count: u64,
    failed: bool,
}

impl<R: Read> Read for CountingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.inner.read(buf) {
            Ok(n) => {
                self.count += n as u64;
                Ok(n)
            }
            Err(e) => {
                if e.kind() != io::ErrorKind::Interrupted {
                    self.failed = true;
                }
                Err(e)
            }
        }
    }
}

/// The decompressed text of a gzip file (all members of a multi-member file, like `zcat`).
pub(crate) type GzSource = BufReader<MultiGzDecoder<CountingReader<File>>>;

/// Wrap a gzip file (positioned at its start) for line reading.
pub(crate) fn gz_source(file: File) -> GzSource {
    BufReader::with_capacity(
        64 << 10,
        MultiGzDecoder::new(CountingReader {
            inner: file,
            count: 0,
            failed: false,
        }),
    )
}

impl LineSource for GzSource {
    fn read_failure(&self, e: io::Error, path: &Path, line: u64) -> Error {
        let counter = self.get_ref().get_ref();
        if counter.failed {
            return Error::io(path, e);
        }
        let message = if e.kind() == io::ErrorKind::UnexpectedEof {
            format!(
                "truncated gzip stream: the compressed data ends after line {line} (incomplete download or copy?)"
            )
        } else {
            format!("corrupt gzip data after line {line}: {e}")
        };
        Error::parse(path, Location::Offset(counter.count), message)
    }
}

/// In-memory text (tests, fuzzing).
impl LineSource for &[u8] {
    fn read_failure(&self, e: io::Error, path: &Path, _line: u64) -> Error {
        Error::io(path, e)
    }
}

/// Streams the scans of a CARMEN text log.
pub(crate) struct CarmenReader<R> {
    src: R,
    path: PathBuf,
    lenient: bool,
    buf: Vec<u8>,
    line: u64,
    done: bool,
    /// Whether some line so far started with a CARMEN message name (the file is a CARMEN log).
    seen_message: bool,
    stats: ReadStats,
}

impl<R: LineSource> CarmenReader<R> {
    /// A reader of `src`, the content of `path`; `format` goes to [`ReadStats::format`].
    pub(crate) fn new(src: R, path: &Path, opts: &ReadOptions, format: &str) -> Self {
        CarmenReader {
            src,
            path: path.to_path_buf(),
            lenient: opts.lenient,
            buf: Vec::with_capacity(8 << 10),
            line: 0,
            done: false,
            seen_message: false,
            stats: ReadStats::new(format),
        }
    }

    /// Counts so far.
    pub(crate) fn stats(&self) -> &ReadStats {
        &self.stats
    }
}

impl<R: LineSource> Iterator for CarmenReader<R> {
    type Item = Result<Scan>;

    fn next(&mut self) -> Option<Result<Scan>> {
        while !self.done {
            self.buf.clear();
            let read = (&mut self.src)
                .take(MAX_LINE_BYTES as u64 + 1)
                .read_until(b'\n', &mut self.buf);
            let fault = match read {
                Ok(0) => {
                    self.done = true;
                    return None;
                }
                Ok(_) => {
                    self.line += 1;
                    self.stats.lines += 1;
                    if self.buf.len() > MAX_LINE_BYTES {
                        Fault::fatal(format!(
                            "line is longer than {} MiB: this is not a text log",
                            MAX_LINE_BYTES >> 20
                        ))
                    } else {
                        match parse_line(
                            &self.buf,
                            self.line,
                            &mut self.stats,
                            &mut self.seen_message,
                        ) {
                            Ok(Some(scan)) => {
                                self.stats.scans += 1;
                                return Some(Ok(scan));
                            }
                            Ok(None) => continue,
                            Err(f) => f,
                        }
                    }
                }
                Err(e) => {
                    // A failure of the stream itself (I/O, truncated or corrupt gzip): nothing after it is readable.
                    self.done = true;
                    let error = self.src.read_failure(e, &self.path, self.line);
                    if self.lenient && matches!(error, Error::Parse { .. }) {
                        self.stats.note_bad(&error);
                        return None;
                    }
                    return Some(Err(error));
                }
            };
            let error = Error::parse(&self.path, Location::Line(self.line), fault.message);
            if self.lenient && !fault.fatal {
                self.stats.note_bad(&error);
            } else {
                self.done = true;
                return Some(Err(error));
            }
        }
        None
    }
}

/// Why a line was rejected; `fatal` errors end reading even in lenient mode.
#[derive(Debug)]
struct Fault {
    message: String,
    fatal: bool,
}

impl Fault {
    fn fatal(message: String) -> Self {
        Fault {
            message,
            fatal: true,
        }
    }
}

impl From<String> for Fault {
    fn from(message: String) -> Self {
        Fault {
            message,
            fatal: false,
        }
    }
}

/// Parse one line (with its `\n`); `Some` for a scan, `None` for any other valid line.
fn parse_line(
    bytes: &[u8],
    line: u64,
    stats: &mut ReadStats,
    seen_message: &mut bool,
) -> Result<Option<Scan>, Fault> {
    // A carriage return inside the line (not the `\r\n` end): the file separates its lines by CR
    // alone (classic Mac), and read by `\n` it is one line — a leading comment would swallow it all.
    let body = bytes.strip_suffix(b"\n").unwrap_or(bytes);
    let body = body.strip_suffix(b"\r").unwrap_or(body);
    if body.contains(&b'\r') {
        return Err(Fault::fatal(
            "the line holds a carriage return: the file separates lines by CR alone; convert its \
             line endings to LF (e.g. `tr '\\r' '\\n'`)"
                .to_string(),
        ));
    }
    // Comments are free text (possibly not UTF-8 in old logs): skip them unread.
    if bytes.trim_ascii_start().first() == Some(&b'#') {
        stats.comments += 1;
        return Ok(None);
    }
    // Binary junk is fatal before the first message: then the file is not a text log at all.
    let not_text = |what: String| Fault {
        message: format!("{what}: binary data, not a text log"),
        fatal: !*seen_message,
    };
    let text = match std::str::from_utf8(bytes) {
        Ok(t) => t,
        Err(e) => {
            return Err(not_text(format!(
                "invalid UTF-8 at byte {} of the line",
                e.valid_up_to() + 1
            )));
        }
    };
    if let Some(i) = text.find('\0') {
        return Err(not_text(format!("NUL byte at byte {} of the line", i + 1)));
    }
    let mut fields = text.split_ascii_whitespace();
    let Some(name) = fields.next() else {
        return Ok(None); // blank line
    };
    if !is_message_name(name) {
        return Err(if *seen_message {
            Fault::from(format!(
                "malformed line: its first field {} is not a CARMEN message name (an upper-case word such as FLASER or ODOM)",
                quote(name)
            ))
        } else {
            Fault::fatal(format!(
                "not a CARMEN log: the first field {} is not a CARMEN message name (CARMEN lines start with an upper-case \
                 word such as FLASER, ROBOTLASER1 or ODOM, or # for a comment)",
                quote(name)
            ))
        });
    }
    *seen_message = true;
    match name {
        "FLASER" | "RLASER" => parse_flaser(name, fields, line)
            .map(Some)
            .map_err(Fault::from),
        "ROBOTLASER1" | "ROBOTLASER2" => parse_robotlaser(name, fields, line)
            .map(Some)
            .map_err(Fault::from),
        "ODOM" => {
            parse_odom(fields)?;
            stats.odom += 1;
            Ok(None)
        }
        "PARAM" => {
            stats.params += 1;
            Ok(None)
        }
        "NEFF" => {
            stats.neff += 1;
            Ok(None)
        }
        other => {
            stats.note_unknown(other);
            Ok(None)
        }
    }
}

/// A CARMEN message name: an upper-case letter, then upper-case letters, digits or `_`.
fn is_message_name(s: &str) -> bool {
    let b = s.as_bytes();
    b.first().is_some_and(u8::is_ascii_uppercase)
        && b.iter()
            .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == b'_')
}

/// A token for an error message: quoted, and cut if it is long.
fn quote(tok: &str) -> String {
    const MAX: usize = 40;
    match tok.char_indices().nth(MAX) {
        Some((cut, _)) => format!("'{}…'", &tok[..cut]),
        None => format!("'{tok}'"),
    }
}

/// The next field as a number of type `T`; `what` names it for the error message.
fn number<T: std::str::FromStr>(f: &mut SplitAsciiWhitespace<'_>, what: &str) -> Result<T, String> {
    let tok = f.next().ok_or_else(|| format!("{what} is missing"))?;
    tok.parse()
        .map_err(|_| format!("{what}: {} is not a number", quote(tok)))
}

/// The next field as a finite number.
fn finite(f: &mut SplitAsciiWhitespace<'_>, what: &str) -> Result<f64, String> {
    let v: f64 = number(f, what)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{what} is {v}: it must be finite"))
    }
}

/// The next three fields as a finite pose; `what` is e.g. "pose" or "laser pose".
fn pose(f: &mut SplitAsciiWhitespace<'_>, what: &str) -> Result<Pose2, String> {
    let mut xyz = [0.0f64; 3];
    for (v, axis) in xyz.iter_mut().zip(["x", "y", "theta"]) {
        let tok = f
            .next()
            .ok_or_else(|| format!("{what} {axis} is missing"))?;
        *v = tok
            .parse()
            .map_err(|_| format!("{what} {axis}: {} is not a number", quote(tok)))?;
        if !v.is_finite() {
            return Err(format!("{what} {axis} is {v}: poses must be finite"));
        }
    }
    Ok(Pose2::new(xyz[0], xyz[1], normal_angle(xyz[2])))
}

/// Wrap a heading into (−π, π], leaving headings already there bit-for-bit as logged.
fn normal_angle(a: f64) -> f64 {
    if a > -std::f64::consts::PI && a <= std::f64::consts::PI {
        a
    } else {
        wrap_angle(a)
    }
}

/// The next field as a count (of beams or remissions), bounded by [`MAX_BEAMS`].
fn count(f: &mut SplitAsciiWhitespace<'_>, kind: &str, what: &str) -> Result<usize, String> {
    let tok = f
        .next()
        .ok_or_else(|| format!("{kind} has no {what} count"))?;
    let n: usize = tok.parse().map_err(|_| {
        format!(
            "{kind} {what} count {} is not a non-negative whole number",
            quote(tok)
        )
    })?;
    if n > MAX_BEAMS {
        return Err(format!(
            "{kind} declares {n} {what}, more than the {MAX_BEAMS} a scan may have (corrupt line?)"
        ));
    }
    Ok(n)
}

/// The next `n` fields as ranges: finite and ≥ 0.
fn ranges(f: &mut SplitAsciiWhitespace<'_>, n: usize) -> Result<Vec<f32>, String> {
    let mut out = Vec::with_capacity(n);
    for i in 1..=n {
        let tok = f.next().ok_or_else(|| format!("range {i} is missing"))?;
        let r: f32 = tok
            .parse()
            .map_err(|_| format!("range {i}: {} is not a number", quote(tok)))?;
        if !(r.is_finite() && r >= 0.0) {
            return Err(format!("range {i} is {r}: ranges must be finite and >= 0"));
        }
        out.push(r);
    }
    Ok(out)
}

/// Skip the next field (a hostname), which must exist.
fn skip(f: &mut SplitAsciiWhitespace<'_>, what: &str) -> Result<(), String> {
    f.next()
        .map(drop)
        .ok_or_else(|| format!("{what} is missing"))
}

/// Beam step of a FLASER scan of `n` beams (see the module docs).
pub(crate) fn flaser_step(n: usize) -> f64 {
    let pi = std::f64::consts::PI;
    match n {
        0 | 1 => 0.0,
        n if n % 2 == 1 => pi / (n - 1) as f64,
        n => pi / n as f64,
    }
}

/// `FLASER`/`RLASER` fields after the name.
fn parse_flaser(kind: &str, f: SplitAsciiWhitespace<'_>, line: u64) -> Result<Scan, String> {
    let total = f.clone().count();
    let mut f = f;
    let n = count(&mut f, kind, "beams")?;
    let need = n + FLASER_TAIL;
    let have = total - 1;
    if have != need {
        return Err(format!(
            "{kind} says {n} beams but the line has {have} fields after the beam count, not {need} \
             ({n} ranges, x y theta, odom x y theta, ipc_timestamp, hostname, logger_timestamp)"
        ));
    }
    let ranges = ranges(&mut f, n)?;
    let sensor_pose = pose(&mut f, "pose")?;
    pose(&mut f, "odometry pose")?;
    let timestamp = finite(&mut f, "ipc_timestamp")?;
    skip(&mut f, "hostname")?;
    finite(&mut f, "logger_timestamp")?;
    Ok(Scan {
        source_line: line,
        timestamp,
        sensor_pose,
        pose_cov: None,
        angle_start: -std::f64::consts::FRAC_PI_2,
        angle_step: flaser_step(n),
        sensor_max: None,
        ranges,
    })
}

/// `ROBOTLASER1`/`ROBOTLASER2` fields after the name.
fn parse_robotlaser(kind: &str, f: SplitAsciiWhitespace<'_>, line: u64) -> Result<Scan, String> {
    let total = f.clone().count();
    if total < ROBOTLASER_HEAD + 2 {
        return Err(format!(
            "{kind} has only {total} fields; it needs at least {}",
            ROBOTLASER_HEAD + 2 + ROBOTLASER_TAIL
        ));
    }
    let mut f = f;
    number::<f64>(&mut f, "laser_type")?;
    let angle_start = finite(&mut f, "start_angle")?;
    finite(&mut f, "fov")?;
    let angle_step = finite(&mut f, "angular_res")?;
    // CARMEN writes the angular resolution positive (beams counter-clockwise from start_angle).
    if !(angle_step > 0.0 && angle_step <= std::f64::consts::PI) {
        return Err(format!(
            "angular_res is {angle_step} rad: it must be > 0 and at most π"
        ));
    }
    let max_range = finite(&mut f, "max_range")?;
    if max_range <= 0.0 || max_range > f64::from(f32::MAX) {
        return Err(format!("max_range is {max_range}: it must be > 0"));
    }
    number::<f64>(&mut f, "accuracy")?;
    number::<f64>(&mut f, "remission_mode")?;
    let n = count(&mut f, kind, "beams")?;
    // Where the remission count should be; a short line has none there.
    let after_ranges = ROBOTLASER_HEAD + 1 + n;
    if total <= after_ranges {
        return Err(format!(
            "{kind} says {n} beams but the line has only {} fields after the beam count (needs {n} ranges, \
             n_remissions and {ROBOTLASER_TAIL} more)",
            total - ROBOTLASER_HEAD - 1
        ));
    }
    let m_tok = f.clone().nth(n).unwrap_or("");
    let m: usize = match m_tok.parse() {
        Ok(m) if m <= MAX_BEAMS => m,
        _ => {
            return Err(format!(
                "{kind} says {n} beams, so field {} should be the remission count, but it is {} \
                 (wrong beam count?)",
                after_ranges + 2,
                quote(m_tok)
            ));
        }
    };
    let need = after_ranges + 1 + m + ROBOTLASER_TAIL;
    if total != need {
        return Err(format!(
            "{kind} says {n} beams and {m} remissions, so it needs {need} fields after the message name, \
             but the line has {total}"
        ));
    }
    let ranges = ranges(&mut f, n)?;
    count(&mut f, kind, "remissions")?;
    for i in 1..=m {
        let tok = f
            .next()
            .ok_or_else(|| format!("remission {i} is missing"))?;
        tok.parse::<f32>()
            .map_err(|_| format!("remission {i}: {} is not a number", quote(tok)))?;
    }
    let sensor_pose = pose(&mut f, "laser pose")?;
    pose(&mut f, "robot pose")?;
    for what in [
        "tv",
        "rv",
        "forward_safety_dist",
        "side_safety_dist",
        "turn_axis",
    ] {
        number::<f64>(&mut f, what)?;
    }
    let timestamp = finite(&mut f, "ipc_timestamp")?;
    skip(&mut f, "hostname")?;
    finite(&mut f, "logger_timestamp")?;
    Ok(Scan {
        source_line: line,
        timestamp,
        sensor_pose,
        pose_cov: None,
        angle_start,
        angle_step,
        // Checked above to be positive and within f32 range.
        sensor_max: Some(max_range as f32),
        ranges,
    })
}

/// `ODOM` fields after the name: checked, not kept.
fn parse_odom(f: SplitAsciiWhitespace<'_>) -> Result<(), String> {
    let total = f.clone().count();
    if total != ODOM_FIELDS {
        return Err(format!(
            "ODOM needs {ODOM_FIELDS} fields (x y theta tv rv accel ipc_timestamp hostname logger_timestamp) \
             but the line has {total}"
        ));
    }
    let mut f = f;
    pose(&mut f, "pose")?;
    for what in ["tv", "rv", "accel"] {
        number::<f64>(&mut f, what)?;
    }
    finite(&mut f, "ipc_timestamp")?;
    skip(&mut f, "hostname")?;
    finite(&mut f, "logger_timestamp")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Parse one line as line 7.
    fn one(line: &str) -> Result<Option<Scan>, Fault> {
        let mut stats = ReadStats::default();
        parse_line(line.as_bytes(), 7, &mut stats, &mut true)
    }

    fn flaser(n: usize) -> String {
        let ranges: Vec<String> = (0..n).map(|i| format!("{}", i % 50 + 1)).collect();
        format!(
            "FLASER {n} {} 1.5 -2.5 0.75 9 9 9 123.25 pippo 7.5\n",
            ranges.join(" ")
        )
    }

    fn err(line: &str) -> String {
        one(line).unwrap_err().message
    }

    #[test]
    fn flaser_angle_convention() {
        for (n, step_deg, last_deg) in [
            (180, 1.0f64, 89.0f64),
            (181, 1.0, 90.0),
            (360, 0.5, 89.5),
            (361, 0.5, 90.0),
            (19, 10.0, 90.0),
        ] {
            let s = one(&flaser(n)).unwrap().unwrap();
            assert_eq!(s.ranges.len(), n);
            assert_eq!(s.angle_start, -PI / 2.0);
            assert!(
                (s.angle_step - step_deg.to_radians()).abs() < 1e-12,
                "n={n}: step {}",
                s.angle_step
            );
            let last = s.angle_start + s.angle_step * (n - 1) as f64;
            assert!(
                (last - last_deg.to_radians()).abs() < 1e-9,
                "n={n}: last beam at {}",
                last.to_degrees()
            );
            // Beam angles are relative to the heading: beam 0 of a scan facing +y points along +x.
            let facing_y = Scan {
                sensor_pose: Pose2::new(0.0, 0.0, PI / 2.0),
                ..s.clone()
            };
            assert!(facing_y.beam_angle(0).abs() < 1e-12);
        }
    }

    #[test]
    fn flaser_fields() {
        let s = one(&flaser(3)).unwrap().unwrap();
        assert_eq!(s.source_line, 7);
        assert_eq!(
            s.sensor_pose,
            Pose2::new(1.5, -2.5, 0.75),
            "x y theta, not the odometry triplet"
        );
        assert_eq!(s.timestamp, 123.25, "ipc_timestamp");
        assert_eq!(s.ranges, vec![1.0, 2.0, 3.0]);
        assert_eq!(s.sensor_max, None);
        assert_eq!(s.pose_cov, None);
        // RLASER: same layout.
        let r = one(&flaser(3).replacen("FLASER", "RLASER", 1))
            .unwrap()
            .unwrap();
        assert_eq!(r, s);
        // A heading outside (−π, π] is wrapped.
        let w = one("FLASER 1 2 0 0 7 0 0 0 1 h 1").unwrap().unwrap();
        assert!((w.sensor_pose.theta - (7.0 - 2.0 * PI)).abs() < 1e-12);
    }

    #[test]
    fn cr_only_line_endings_are_an_error_not_one_comment() {
        let e = err("# written on a Mac\rFLASER 2 1 2 0 0 0 0 0 0 1 h 1\r");
        assert!(e.contains("carriage return") && e.contains("LF"), "{e}");
        // CRLF ends are fine.
        assert!(one("FLASER 2 1 2 0 0 0 0 0 0 1 h 1\r\n").unwrap().is_some());
    }

    #[test]
    fn robotlaser1_fields() {
        let line = "ROBOTLASER1 0 -1.5 3.0 0.75 80.0 0.01 0 5 1 2 3 81.91 0 2 11 12 \
                    1.5 2.5 0.25 1.4 2.4 0.2 0 0 0 0 0 1134864642.914187 b21 0.43\n";
        let s = one(line).unwrap().unwrap();
        assert_eq!(s.angle_start, -1.5);
        assert_eq!(s.angle_step, 0.75);
        assert_eq!(s.sensor_max, Some(80.0));
        assert_eq!(s.ranges, vec![1.0, 2.0, 3.0, 81.91, 0.0]);
        assert_eq!(
            s.sensor_pose,
            Pose2::new(1.5, 2.5, 0.25),
            "laser pose, not robot pose"
        );
        assert_eq!(s.timestamp, 1134864642.914187);
        assert_eq!(s.source_line, 7);

        let no_rem = line.replace(" 0 2 11 12 ", " 0 0 ");
        assert_eq!(one(&no_rem).unwrap().unwrap().ranges.len(), 5);
        assert!(err(&line.replace(" 0 2 11 12 ", " 0 3 11 12 ")).contains("3 remissions"));
        assert!(err(&line.replace(" 0.01 0 5 ", " 0.01 0 6 ")).contains("6 beams"));
        assert!(err(&line.replace(" 80.0 ", " -1 ")).contains("max_range"));
        for res in [" 0 ", " -0.75 ", " 4 "] {
            let bad = line.replacen(" 0.75 ", res, 1);
            assert!(err(&bad).contains("angular_res"), "{res}: {}", err(&bad));
        }
        assert!(err(&line.replace(" 1.4 2.4 ", " nan 2.4 ")).contains("robot pose x is NaN"));
    }

    #[test]
    fn errors_name_the_problem() {
        assert!(err("FLASER 3 1 2 3 0 0 0 0 0 0 1 h").contains("says 3 beams"));
        assert!(
            err("FLASER 3 1 2.x 3 0 0 0 0 0 0 1 h 1").contains("range 2: '2.x' is not a number")
        );
        assert!(
            err("FLASER 3 1 2 -1.5 0 0 0 0 0 0 1 h 1")
                .contains("range 3 is -1.5: ranges must be finite and >= 0")
        );
        assert!(err("FLASER 3 1 nan 1 0 0 0 0 0 0 1 h 1").contains("range 2 is NaN"));
        assert!(err("FLASER 3 1 inf 1 0 0 0 0 0 0 1 h 1").contains("range 2 is inf"));
        assert!(err("FLASER 1 1 0 inf 0 0 0 0 1 h 1").contains("pose y is inf"));
        assert!(err("FLASER 200000 1 2").contains("200000 beams"));
        assert!(err("FLASER -3 1 2").contains("not a non-negative whole number"));
        assert!(err("ODOM 1 2 3 0 0 0 1 h").contains("ODOM needs 9 fields"));
        assert!(err("ODOM 1 2 x 0 0 0 1 h 1").contains("theta: 'x'"));
        assert!(err("flaser 1 2").contains("not a CARMEN message name"));
    }

    #[test]
    fn other_lines_are_counted() {
        let mut stats = ReadStats::default();
        let mut seen = false;
        let text = "# c\n\n  \nPARAM a b\nNEFF 3\nODOM 1 2 3 0 0 0 1 h 1\nSYNC 1\nTRUEPOS 1 2\nSYNC\n#PARAM x\n";
        for l in text.split_inclusive('\n') {
            assert!(
                parse_line(l.as_bytes(), 1, &mut stats, &mut seen)
                    .unwrap()
                    .is_none(),
                "{l}"
            );
        }
        assert_eq!(
            (stats.comments, stats.params, stats.neff, stats.odom),
            (2, 1, 1, 1)
        );
        assert_eq!(stats.unknown.get("SYNC"), Some(&2));
        assert_eq!(stats.unknown.get("TRUEPOS"), Some(&1));
    }

    #[test]
    fn first_line_decides_whether_it_is_carmen() {
        let mut stats = ReadStats::default();
        let e = parse_line(b"Odometry -2.4 4.8 2.5\n", 1, &mut stats, &mut false).unwrap_err();
        assert!(e.fatal && e.message.contains("not a CARMEN log"), "{e:?}");
        let e = parse_line(b"212387282 14710 29221\n", 1, &mut stats, &mut false).unwrap_err();
        assert!(e.fatal, "digits are no message name");
        let e = parse_line(b"Odometry -2.4 4.8 2.5\n", 9, &mut stats, &mut true).unwrap_err();
        assert!(!e.fatal && e.message.contains("malformed line"), "{e:?}");
        let e = parse_line(b"FLASER \xff\n", 9, &mut stats, &mut true).unwrap_err();
        assert!(
            !e.fatal && e.message.contains("invalid UTF-8 at byte 8"),
            "{e:?}"
        );
        let e = parse_line(b"\xff\xfe", 1, &mut stats, &mut false).unwrap_err();
        assert!(e.fatal, "{e:?}");
        // Comments may hold anything.
        assert!(
            parse_line(b"# \xe9t\xe9 \0\n", 1, &mut stats, &mut false)
                .unwrap()
                .is_none()
        );
    }

    fn read_all(text: &[u8], lenient: bool) -> (Vec<Result<Scan>>, ReadStats) {
        let mut r = CarmenReader::new(
            text,
            Path::new("mem.log"),
            &ReadOptions::new(lenient),
            "carmen",
        );
        let items: Vec<_> = (&mut r).collect();
        (items, r.stats().clone())
    }

    #[test]
    fn strict_stops_lenient_skips() {
        let good = flaser(2);
        let text = format!("{good}FLASER 2 1 x 0 0 0 0 0 0 1 h 1\n{good}FLASER 2 1\r\n{good}");
        let (items, stats) = read_all(text.as_bytes(), false);
        assert_eq!(items.len(), 2);
        assert!(items[0].is_ok());
        let e = items[1].as_ref().unwrap_err().to_string();
        assert!(e.starts_with("mem.log: line 2: range 2: 'x'"), "{e}");

        let (items, stats2) = read_all(text.as_bytes(), true);
        let lines: Vec<u64> = items
            .iter()
            .map(|s| s.as_ref().unwrap().source_line)
            .collect();
        assert_eq!(lines, vec![1, 3, 5]);
        assert_eq!(stats2.bad_records_skipped, 2);
        assert_eq!(stats2.scans, 3);
        assert!(
            stats2.bad_record_examples[1].contains("line 4"),
            "{:?}",
            stats2.bad_record_examples
        );
        assert_eq!(stats.scans, 1);
    }

    #[test]
    fn never_panics_on_damaged_lines() {
        // Every truncation and a byte substitution at every position of valid lines: errors, no panic.
        let lines = [
            flaser(5),
            "ROBOTLASER1 0 -1.5 3.0 0.75 80.0 0.01 0 2 1 2 1 7 1 2 0.25 1 2 0.2 0 0 0 0 0 5 b21 0.43\n".to_owned(),
            "ODOM 1 2 3 0 0 0 1 h 1\n".to_owned(),
        ];
        for line in &lines {
            let b = line.as_bytes();
            for cut in 0..b.len() {
                let _ = read_all(&b[..cut], false);
                for junk in [b'\0', b' ', b'-', b'9', b'x', 0xff] {
                    let mut m = b.to_vec();
                    m[cut] = junk;
                    let _ = read_all(&m, true);
                }
            }
        }
    }
}
