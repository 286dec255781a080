//! `.fmlog`: fieldmap's native binary log, append-only and crash-safe.
//!
//! Why a binary format: parsing text is the slowest part of reading a big log, and a recorder
//! (e.g. a serial capture) needs a format where a crash loses at most the record being written.
//!
//! Layout (all integers and floats little-endian):
//!
//! ```text
//! header   16 bytes: magic b"FMLOG\0" | u16 version (= 1) | u16 flags (= 0) | 6 reserved bytes (0)
//! record   u32 len | u8 kind | payload (len bytes) | u32 crc32
//! ```
//!
//! The CRC (IEEE CRC-32, as in gzip and PNG) covers the length field, the kind and the payload, so
//! a damaged length is caught too. A record is written with one `write_all` and flushed, so a crash
//! while writing leaves at most one truncated record at the end, which the reader reports (or, in
//! lenient mode, drops). Lengths above [`MAX_RECORD_LEN`] are corruption.
//!
//! Record kinds: [`KIND_SCAN`] = 1; 2 ([`KIND_ROBOT_FRAME`]: `f64 host time | frame bytes`, the
//! raw robot frames of a serial capture, read back by `crate::robot::capture::read_frames`);
//! 3 ([`KIND_POSE`]) is reserved. The scan reader skips (and counts) kinds it does not use, so a
//! version-1 reader can read files that carry later kinds.
//!
//! Scan payload (kind 1):
//!
//! ```text
//! f64 timestamp | f64 x | f64 y | f64 theta | f64 angle_start | f64 angle_step
//! u8 fields: bit 0 = pose covariance follows, bit 1 = sensor max follows (other bits 0)
//! [9 × f64 pose_cov, row-major] | [f32 sensor_max] | u32 n | n × f32 ranges
//! ```
//!
//! A scan's [`Scan::source_line`] is not stored: reading sets it to the 1-based index of the record
//! in the file, which is what an error about that scan should point to.

use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use super::{ReadOptions, ReadStats, check_scan, read_full};
use crate::error::{Error, Location, Result};
use crate::scan::{Pose2, Scan};

/// The first 6 bytes of every fmlog file.
pub const MAGIC: [u8; 6] = *b"FMLOG\0";
/// The format version this build writes and reads.
pub const VERSION: u16 = 1;
/// Bytes of the file header.
pub const HEADER_LEN: usize = 16;
/// Largest payload a record may declare (64 MiB); more means a corrupt length field.
pub const MAX_RECORD_LEN: u32 = 64 << 20;
/// Record kind: one [`Scan`].
pub const KIND_SCAN: u8 = 1;
/// Record kind: a raw robot frame of a serial capture (`f64 host time | frame bytes`).
pub const KIND_ROBOT_FRAME: u8 = 2;
/// Record kind (reserved): a pose.
pub const KIND_POSE: u8 = 3;

/// Bytes of a record around its payload: length, kind, CRC.
const FRAMING: u64 = 4 + 1 + 4;
const HAS_COV: u8 = 1;
const HAS_MAX: u8 = 2;

/// The 16-byte header of a version-1 file.
fn header() -> [u8; HEADER_LEN] {
    let mut h = [0u8; HEADER_LEN];
    h[..6].copy_from_slice(&MAGIC);
    h[6..8].copy_from_slice(&VERSION.to_le_bytes());
    h
}

/// Writes an `.fmlog`, one whole record per call. Created by [`FmlogWriter::create`].
pub struct FmlogWriter {
    file: File,
    path: PathBuf,
    record: Vec<u8>,
}

impl FmlogWriter {
    /// Create (or truncate) `path` and write the header.
    pub fn create(path: &Path) -> Result<FmlogWriter> {
        let io = |e| Error::io(path, e);
        let mut file = File::create(path).map_err(io)?;
        file.write_all(&header()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(FmlogWriter {
            file,
            path: path.to_path_buf(),
            record: Vec::new(),
        })
    }

    /// Append one scan as one record. The scan must satisfy what readers guarantee (finite pose
    /// and angles, ranges finite and ≥ 0, at most [`super::MAX_BEAMS`] beams), else
    /// [`Error::Param`] and nothing is written.
    pub fn append_scan(&mut self, scan: &Scan) -> Result<()> {
        check_scan(scan).map_err(|m| {
            Error::Param(format!(
                "cannot write scan {} to fmlog: {m}",
                scan.source_line
            ))
        })?;
        let mut p = Vec::with_capacity(64 + 4 * scan.ranges.len());
        let pose = &scan.sensor_pose;
        for v in [
            scan.timestamp,
            pose.x,
            pose.y,
            pose.theta,
            scan.angle_start,
            scan.angle_step,
        ] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        let mut fields = 0;
        if scan.pose_cov.is_some() {
            fields |= HAS_COV;
        }
        if scan.sensor_max.is_some() {
            fields |= HAS_MAX;
        }
        p.push(fields);
        for c in scan.pose_cov.iter().flatten() {
            p.extend_from_slice(&c.to_le_bytes());
        }
        if let Some(m) = scan.sensor_max {
            p.extend_from_slice(&m.to_le_bytes());
        }
        // check_scan bounds the beam count far below u32::MAX.
        p.extend_from_slice(&(scan.ranges.len() as u32).to_le_bytes());
        for r in &scan.ranges {
            p.extend_from_slice(&r.to_le_bytes());
        }
        self.append_record(KIND_SCAN, &p)
    }

    /// Append one raw robot frame of a serial capture ([`KIND_ROBOT_FRAME`]): payload
    /// `f64 host_time_s | frame bytes` (the frame as received, sync through CRC; see
    /// `crate::robot::frame`). Flushed before returning, so a crash loses at most this frame.
    pub fn append_robot_frame(&mut self, host_time_s: f64, frame: &[u8]) -> Result<()> {
        let mut p = Vec::with_capacity(8 + frame.len());
        p.extend_from_slice(&host_time_s.to_le_bytes());
        p.extend_from_slice(frame);
        self.append_record(KIND_ROBOT_FRAME, &p)
    }

    /// Append one record of any kind: framing, CRC, a single `write_all`, flush.
    pub(crate) fn append_record(&mut self, kind: u8, payload: &[u8]) -> Result<()> {
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|l| *l <= MAX_RECORD_LEN)
            .ok_or_else(|| {
                Error::Param(format!(
                    "fmlog record of {} bytes is over the 64 MiB limit",
                    payload.len()
                ))
            })?;
        self.record.clear();
        self.record.extend_from_slice(&len.to_le_bytes());
        self.record.push(kind);
        self.record.extend_from_slice(payload);
        let crc = crc32fast::hash(&self.record);
        self.record.extend_from_slice(&crc.to_le_bytes());
        let io = |e| Error::io(&self.path, e);
        self.file.write_all(&self.record).map_err(io)?;
        self.file.flush().map_err(io)
    }

    /// Finish the file: flush it to stable storage.
    pub fn finish(self) -> Result<()> {
        self.file.sync_all().map_err(|e| Error::io(&self.path, e))
    }
}

/// Streams the records of an fmlog, yielding its scans.
pub(crate) struct FmlogReader<R> {
    src: R,
    path: PathBuf,
    lenient: bool,
    /// Byte offset of the next record.
    offset: u64,
    /// Records read so far (the 1-based index of the last one).
    index: u64,
    done: bool,
    record: Vec<u8>,
    stats: ReadStats,
}

impl<R: Read> FmlogReader<R> {
    /// Read and check the header of `src`, the content of `path`.
    pub(crate) fn open(mut src: R, path: &Path, opts: &ReadOptions) -> Result<Self> {
        let at0 = |m: String| Error::parse(path, Location::Offset(0), m);
        let mut h = [0u8; HEADER_LEN];
        let got = read_full(&mut src, &mut h).map_err(|e| Error::io(path, e))?;
        if got < MAGIC.len() || h[..MAGIC.len()] != MAGIC {
            return Err(at0(format!(
                "bad magic: not an fmlog file (it should start with \"FMLOG\\0\", it starts with {:?})",
                String::from_utf8_lossy(&h[..got.min(MAGIC.len())])
            )));
        }
        if got < HEADER_LEN {
            return Err(at0(format!(
                "truncated fmlog header: {got} of {HEADER_LEN} bytes"
            )));
        }
        let version = u16::from_le_bytes([h[6], h[7]]);
        if version != VERSION {
            return Err(at0(format!(
                "unsupported fmlog version {version} (this build reads version {VERSION})"
            )));
        }
        let flags = u16::from_le_bytes([h[8], h[9]]);
        if flags != 0 {
            return Err(at0(format!(
                "unsupported fmlog header flags 0x{flags:04x} (this build knows none)"
            )));
        }
        if h[10..].iter().any(|b| *b != 0) {
            return Err(at0(
                "reserved fmlog header bytes 10..16 are not zero: corrupt header".to_owned(),
            ));
        }
        Ok(FmlogReader {
            src,
            path: path.to_path_buf(),
            lenient: opts.lenient,
            offset: HEADER_LEN as u64,
            index: 0,
            done: false,
            record: Vec::new(),
            stats: ReadStats::new("fmlog"),
        })
    }

    /// Counts so far.
    pub(crate) fn stats(&self) -> &ReadStats {
        &self.stats
    }

    fn error(&self, offset: u64, message: String) -> Error {
        Error::parse(&self.path, Location::Offset(offset), message)
    }

    /// End reading with `e`: in lenient mode a bad tail is counted and reading just stops.
    fn fail(&mut self, e: Error) -> Option<Result<Scan>> {
        self.done = true;
        if self.lenient && matches!(e, Error::Parse { .. }) {
            self.stats.note_bad(&e);
            None
        } else {
            Some(Err(e))
        }
    }
}

/// Where a record read by [`FmlogReader::next_record`] is, and its kind; its payload is
/// [`FmlogReader::payload`] until the next read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RecordHead {
    /// Record kind.
    pub kind: u8,
    /// Byte offset of the record in the file.
    pub offset: u64,
    /// 1-based index of the record in the file.
    pub index: u64,
}

impl<R: Read> FmlogReader<R> {
    /// Read the next record into `self.record` (its payload, the CRC removed). `Ok(None)`: the
    /// clean end of the file. `Err`: reading cannot go on (I/O error, truncated record, corrupt
    /// length). `Ok(Some((head, Err(m))))`: a whole record whose CRC does not match (`m` says so;
    /// the records after it can still be read).
    fn read_record(&mut self) -> Result<Option<(RecordHead, Result<(), String>)>> {
        let start = self.offset;
        let truncated = |r: &Self| {
            r.error(
                start,
                format!(
                    "truncated record at byte offset {start} (a crash while writing loses at most this record; \
                     --lenient reads the records before it)"
                ),
            )
        };
        let mut framing = [0u8; 5];
        let got = read_full(&mut self.src, &mut framing).map_err(|e| Error::io(&self.path, e))?;
        if got == 0 {
            return Ok(None);
        }
        if got < framing.len() {
            return Err(truncated(self));
        }
        let [l0, l1, l2, l3, kind] = framing;
        let len = u32::from_le_bytes([l0, l1, l2, l3]);
        if len > MAX_RECORD_LEN {
            return Err(self.error(
                start,
                format!("record at byte offset {start} declares {len} bytes, over the 64 MiB limit: corrupt file"),
            ));
        }
        // Read payload and CRC; `take` grows the buffer only as far as the file really goes.
        self.record.clear();
        let want = u64::from(len) + 4;
        (&mut self.src)
            .take(want)
            .read_to_end(&mut self.record)
            .map_err(|e| Error::io(&self.path, e))?;
        if (self.record.len() as u64) < want {
            return Err(truncated(self));
        }
        self.offset += FRAMING + u64::from(len);
        self.index += 1;
        self.stats.lines += 1;
        let (payload, crc) = self.record.split_at(len as usize);
        let stored = u32::from_le_bytes(crc.try_into().unwrap_or_default());
        let mut hasher = crc32fast::Hasher::new();
        hasher.update(&framing);
        hasher.update(payload);
        let computed = hasher.finalize();
        let check = if stored != computed {
            Err(format!(
                "CRC mismatch in record {} at byte offset {start} (stored 0x{stored:08x}, computed 0x{computed:08x}): \
                 the file is corrupt",
                self.index
            ))
        } else {
            Ok(())
        };
        self.record.truncate(len as usize);
        let head = RecordHead {
            kind,
            offset: start,
            index: self.index,
        };
        Ok(Some((head, check)))
    }

    /// The payload of the record last returned by [`next_record`](Self::next_record).
    pub(crate) fn payload(&self) -> &[u8] {
        &self.record
    }

    /// The next record of any kind (its payload is [`payload`](Self::payload)), always strictly:
    /// a truncated or corrupt record is an error naming the file and its byte offset, after which
    /// this returns `None`, as it does at the end of the file.
    pub(crate) fn next_record(&mut self) -> Option<Result<RecordHead>> {
        if self.done {
            return None;
        }
        let r = match self.read_record() {
            Ok(None) => None,
            Ok(Some((head, Ok(())))) => return Some(Ok(head)),
            Ok(Some((head, Err(m)))) => Some(Err(self.error(head.offset, m))),
            Err(e) => Some(Err(e)),
        };
        self.done = true;
        r
    }
}

impl<R: Read> Iterator for FmlogReader<R> {
    type Item = Result<Scan>;

    fn next(&mut self) -> Option<Result<Scan>> {
        while !self.done {
            let (head, check) = match self.read_record() {
                Ok(Some(r)) => r,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => return self.fail(e),
            };
            let start = head.offset;
            let decoded = match check {
                Err(m) => Err(m),
                Ok(()) if head.kind == KIND_SCAN => decode_scan(&self.record, head.index)
                    .and_then(|s| check_scan(&s).map(|()| s))
                    .map_err(|m| {
                        format!("bad scan record {} at byte offset {start}: {m}", head.index)
                    }),
                Ok(()) => {
                    self.stats
                        .note_unknown(&format!("fmlog record kind {}", head.kind));
                    continue;
                }
            };
            match decoded {
                Ok(scan) => {
                    self.stats.scans += 1;
                    return Some(Ok(scan));
                }
                Err(m) => {
                    let e = self.error(start, m);
                    if self.lenient {
                        self.stats.note_bad(&e);
                    } else {
                        self.done = true;
                        return Some(Err(e));
                    }
                }
            }
        }
        None
    }
}

/// Reads little-endian values off the front of a byte slice.
struct Cursor<'a>(&'a [u8]);

impl Cursor<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let (head, rest) = self.0.split_first_chunk::<N>().ok_or("payload too short")?;
        self.0 = rest;
        Ok(*head)
    }
    fn f64(&mut self) -> Result<f64, String> {
        self.take().map(f64::from_le_bytes)
    }
    fn f32(&mut self) -> Result<f32, String> {
        self.take().map(f32::from_le_bytes)
    }
    fn u32(&mut self) -> Result<u32, String> {
        self.take().map(u32::from_le_bytes)
    }
    fn u8(&mut self) -> Result<u8, String> {
        self.take::<1>().map(|[b]| b)
    }
}

/// Decode a scan payload (layout in the module docs).
fn decode_scan(payload: &[u8], index: u64) -> Result<Scan, String> {
    let mut c = Cursor(payload);
    let timestamp = c.f64()?;
    let sensor_pose = Pose2::new(c.f64()?, c.f64()?, c.f64()?);
    let angle_start = c.f64()?;
    let angle_step = c.f64()?;
    let fields = c.u8()?;
    if fields & !(HAS_COV | HAS_MAX) != 0 {
        return Err(format!("unknown field bits 0x{fields:02x}"));
    }
    let pose_cov = if fields & HAS_COV != 0 {
        let mut cov = [0.0; 9];
        for v in &mut cov {
            *v = c.f64()?;
        }
        Some(cov)
    } else {
        None
    };
    let sensor_max = if fields & HAS_MAX != 0 {
        Some(c.f32()?)
    } else {
        None
    };
    let n = c.u32()? as usize;
    if c.0.len() != n.saturating_mul(4) {
        return Err(format!(
            "{n} beams need {} bytes of ranges, the record has {}",
            n.saturating_mul(4),
            c.0.len()
        ));
    }
    let ranges =
        c.0.chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
    Ok(Scan {
        source_line: index,
        timestamp,
        sensor_pose,
        pose_cov,
        angle_start,
        angle_step,
        sensor_max,
        ranges,
    })
}

/// Write `payload` as a record of `kind` straight to a writer (tests build odd files with it).
#[cfg(test)]
fn raw_record(kind: u8, payload: &[u8]) -> Vec<u8> {
    let mut r = (payload.len() as u32).to_le_bytes().to_vec();
    r.push(kind);
    r.extend_from_slice(payload);
    let crc = crc32fast::hash(&r);
    r.extend_from_slice(&crc.to_le_bytes());
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The project's SplitMix64 (kernels_ref::rng) with the draws these tests use.
    struct Rng(kernels_ref::rng::SplitMix64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0.next_u64()
        }
        /// Uniform in [lo, hi).
        fn f64(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn random_scan(rng: &mut Rng, i: u64) -> Scan {
        let n = (rng.next() % 400) as usize;
        Scan {
            source_line: i + 1,
            timestamp: rng.f64(-1e9, 1e9),
            sensor_pose: Pose2::new(rng.f64(-1e4, 1e4), rng.f64(-1e4, 1e4), rng.f64(-3.0, 3.0)),
            // A covariance L·Lᵀ (symmetric positive semi-definite, as the reader requires).
            pose_cov: rng.next().is_multiple_of(2).then(|| {
                let l: [f64; 6] = std::array::from_fn(|_| rng.f64(-1.0, 1.0));
                let lm = [[l[0], 0.0, 0.0], [l[1], l[2], 0.0], [l[3], l[4], l[5]]];
                std::array::from_fn(|k| {
                    let (i, j) = (k / 3, k % 3);
                    (0..3).map(|m| lm[i][m] * lm[j][m]).sum()
                })
            }),
            angle_start: rng.f64(-3.0, 0.0),
            // Non-zero, either sense, the fan at most a full turn.
            angle_step: {
                let m = std::f64::consts::TAU / n.max(2) as f64;
                let v = rng.f64(0.01 * m, m);
                if rng.next().is_multiple_of(2) { v } else { -v }
            },
            sensor_max: rng
                .next()
                .is_multiple_of(2)
                .then(|| rng.f64(0.1, 100.0) as f32),
            ranges: (0..n)
                .map(|k| match k % 7 {
                    0 => 0.0,
                    1 => -0.0,
                    2 => f32::MAX,
                    _ => rng.f64(0.0, 90.0) as f32,
                })
                .collect(),
        }
    }

    /// Bit-for-bit equality (PartialEq would equate 0.0 and -0.0).
    fn same_bits(a: &Scan, b: &Scan) -> bool {
        let p = |s: &Scan| {
            let q = &s.sensor_pose;
            [s.timestamp, q.x, q.y, q.theta, s.angle_start, s.angle_step].map(f64::to_bits)
        };
        a.source_line == b.source_line
            && p(a) == p(b)
            && a.pose_cov.map(|c| c.map(f64::to_bits)) == b.pose_cov.map(|c| c.map(f64::to_bits))
            && a.sensor_max.map(f32::to_bits) == b.sensor_max.map(f32::to_bits)
            && a.ranges
                .iter()
                .map(|r| r.to_bits())
                .eq(b.ranges.iter().map(|r| r.to_bits()))
    }

    fn write_scans(path: &Path, scans: &[Scan]) {
        let mut w = FmlogWriter::create(path).unwrap();
        for s in scans {
            w.append_scan(s).unwrap();
        }
        w.finish().unwrap();
    }

    fn read_bytes(bytes: &[u8], lenient: bool) -> (Result<Vec<Scan>>, ReadStats) {
        let mut r = match FmlogReader::open(bytes, Path::new("t.fmlog"), &ReadOptions::new(lenient))
        {
            Ok(r) => r,
            Err(e) => return (Err(e), ReadStats::default()),
        };
        let scans = (&mut r).collect::<Result<Vec<_>>>();
        assert!(r.next().is_none(), "the iterator ends after an error");
        (scans, r.stats().clone())
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(42));
        let scans: Vec<Scan> = (0..60).map(|i| random_scan(&mut rng, i)).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.fmlog");
        write_scans(&path, &scans);
        let mut reader = super::super::open_scans(&path, &ReadOptions::default()).unwrap();
        let back: Vec<Scan> = (&mut reader).map(|s| s.unwrap()).collect();
        assert_eq!(back.len(), scans.len());
        for (a, b) in scans.iter().zip(&back) {
            assert!(same_bits(a, b), "{a:?}\n!=\n{b:?}");
        }
        assert_eq!(reader.stats().scans, 60);
        assert_eq!(reader.stats().format, "fmlog");
    }

    #[test]
    fn truncating_the_last_record_anywhere_is_reported() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(7));
        let scans: Vec<Scan> = (0..3).map(|i| random_scan(&mut rng, i)).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.fmlog");
        write_scans(&path, &scans);
        let bytes = std::fs::read(&path).unwrap();
        let last_start =
            HEADER_LEN + 2 * FRAMING as usize + payload_len(&scans[0]) + payload_len(&scans[1]);
        assert_eq!(
            bytes.len(),
            last_start + FRAMING as usize + payload_len(&scans[2])
        );
        for cut in last_start..bytes.len() {
            let (strict, _) = read_bytes(&bytes[..cut], false);
            let (lenient, stats) = read_bytes(&bytes[..cut], true);
            let lenient = lenient.unwrap();
            assert_eq!(lenient.len(), 2);
            assert!(same_bits(&lenient[1], &scans[1]));
            if cut == last_start {
                assert_eq!(
                    strict.unwrap().len(),
                    2,
                    "a cut at a record boundary is a valid file"
                );
                assert_eq!(stats.bad_records_skipped, 0);
            } else {
                let e = strict.unwrap_err().to_string();
                assert!(
                    e.contains(&format!("truncated record at byte offset {last_start}")),
                    "cut {cut}: {e}"
                );
                assert_eq!(stats.bad_records_skipped, 1);
            }
        }
    }

    fn payload_len(s: &Scan) -> usize {
        6 * 8
            + 1
            + if s.pose_cov.is_some() { 72 } else { 0 }
            + if s.sensor_max.is_some() { 4 } else { 0 }
            + 4
            + 4 * s.ranges.len()
    }

    #[test]
    fn every_flipped_byte_is_an_error() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(3));
        let scans: Vec<Scan> = (0..2).map(|i| random_scan(&mut rng, i)).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.fmlog");
        write_scans(&path, &scans);
        let bytes = std::fs::read(&path).unwrap();
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x10;
            let (strict, _) = read_bytes(&b, false);
            let (lenient, _) = read_bytes(&b, true);
            assert!(strict.is_err(), "flipping byte {i} went unnoticed");
            if i >= HEADER_LEN {
                assert!(lenient.unwrap().len() < 2);
            }
        }
        let mut b = bytes.clone();
        let crc_at = HEADER_LEN + FRAMING as usize - 4 + payload_len(&scans[0]);
        b[crc_at] ^= 1;
        let e = read_bytes(&b, false).0.unwrap_err().to_string();
        assert!(
            e.contains("t.fmlog: byte offset 16: CRC mismatch in record 1"),
            "{e}"
        );
        // Lenient: the damaged record is skipped, the next one read.
        let (ok, stats) = read_bytes(&b, true);
        assert!(same_bits(
            &ok.unwrap()[0],
            &Scan {
                source_line: 2,
                ..scans[1].clone()
            }
        ));
        assert_eq!(stats.bad_records_skipped, 1);
    }

    #[test]
    fn header_checks() {
        let err = |b: &[u8]| read_bytes(b, true).0.unwrap_err().to_string();
        assert!(err(b"FMLOX\0\x01\0").contains("byte offset 0: bad magic"));
        assert!(err(b"").contains("bad magic"));
        assert!(err(b"FMLOG\0\x01\0").contains("truncated fmlog header"));
        let mut h = header();
        h[6] = 2;
        assert!(err(&h).contains("byte offset 0: unsupported fmlog version 2"));
        let mut h = header();
        h[8] = 1;
        assert!(err(&h).contains("flags"));
        let (ok, _) = read_bytes(&header(), false);
        assert!(ok.unwrap().is_empty(), "a header alone is an empty log");
    }

    #[test]
    fn unknown_kinds_are_skipped_and_bad_payloads_reported() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(9));
        let scan = random_scan(&mut rng, 0);
        let mut buf = Vec::new();
        let mut w = FmlogWriter {
            file: tempfile::tempfile().unwrap(),
            path: PathBuf::from("x"),
            record: Vec::new(),
        };
        w.append_scan(&scan).unwrap();
        let scan_record = w.record.clone();
        buf.extend_from_slice(&header());
        buf.extend(raw_record(KIND_ROBOT_FRAME, b"\x01\x02"));
        buf.extend_from_slice(&scan_record);
        buf.extend(raw_record(KIND_POSE, b""));
        let (ok, stats) = read_bytes(&buf, false);
        let ok = ok.unwrap();
        assert_eq!(ok.len(), 1);
        assert_eq!(ok[0].source_line, 2, "the record index counts every record");
        assert_eq!(stats.unknown.get("fmlog record kind 2"), Some(&1));
        assert_eq!(stats.unknown.get("fmlog record kind 3"), Some(&1));

        let mut bad = header().to_vec();
        bad.extend(raw_record(KIND_SCAN, &[0; 10]));
        assert!(
            read_bytes(&bad, false)
                .0
                .unwrap_err()
                .to_string()
                .contains("payload too short")
        );
        let mut nan = scan.clone();
        nan.ranges = vec![1.0];
        w.append_scan(&nan).unwrap();
        let mut rec = w.record.clone();
        let at = rec.len() - 8;
        rec[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        let body = rec[5..rec.len() - 4].to_vec();
        let mut bad = header().to_vec();
        bad.extend(raw_record(KIND_SCAN, &body));
        let e = read_bytes(&bad, false).0.unwrap_err().to_string();
        assert!(e.contains("range 1 is NaN"), "{e}");

        let mut huge = header().to_vec();
        huge.extend_from_slice(&(MAX_RECORD_LEN + 1).to_le_bytes());
        huge.push(1);
        assert!(
            read_bytes(&huge, false)
                .0
                .unwrap_err()
                .to_string()
                .contains("64 MiB")
        );
    }

    #[test]
    fn writer_refuses_invalid_scans() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(5));
        let mut s = random_scan(&mut rng, 0);
        s.ranges = vec![1.0, f32::INFINITY];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.fmlog");
        let mut w = FmlogWriter::create(&path).unwrap();
        let e = w.append_scan(&s).unwrap_err().to_string();
        assert!(e.contains("range 2 is inf"), "{e}");
        w.finish().unwrap();
        assert_eq!(
            std::fs::metadata(&path).unwrap().len(),
            HEADER_LEN as u64,
            "nothing written"
        );
    }
}
