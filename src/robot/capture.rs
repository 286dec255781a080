//! Serial capture of the robot's frames into an `.fmlog`, and reading them back.
//!
//! [`capture`] reads the raw byte stream as it arrives (a serial port opened with a read timeout:
//! `TimedOut`, `WouldBlock` and `Interrupted` mean "no data yet"), runs it through the
//! [`FrameParser`] (resynchronisation rule and counters: see [`super::parser`]) and appends each
//! valid frame at once as one [`KIND_ROBOT_FRAME`] record, `f64 host time | frame bytes` (the frame
//! as received, SYNC through CRC). The host time is in seconds since the capture started, taken
//! when the read that completed the frame returned. Duplicated frames (same SEQ as the previous
//! one) are not written; damaged bytes never are.
//!
//! Crash safety: the output is written in place, but the header goes first and every record is
//! one `write_all` followed by a flush ([`FmlogWriter`]), so at every moment the file is a valid
//! fmlog prefix, and a crash loses at most the frame being written. [`read_frames`] of a file
//! cut by a crash reports the truncated last record (naming its byte offset).
//!
//! A capture ends, returning `Ok` with everything written kept and the file synced:
//! - when `stop` is set (the CLI sets it on Ctrl-C);
//! - when [`CaptureOptions::duration`] has elapsed (checked at least every read timeout);
//! - on disconnect: end of stream, or any other read error (e.g. `EIO`/`EPIPE` of a serial
//!   adapter unplugged or a pseudo-terminal whose other side closed). The report then says
//!   `disconnected: true` and why.
//!
//! Only a failure to write the output is an error. At the end the parser is
//! [finished](FrameParser::finish): bytes of an incomplete frame count as skipped.
//!
//! While running, a status line on the progress bar (frames/s, CRC failures, lost frames,
//! skipped bytes) is updated about four times a second.

use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::frame::Frame;
use super::parser::{FrameParser, ParsedFrame, ParserStats, SeqStep, seq_step};
use crate::error::{Error, Location, Result};
use crate::log::ReadOptions;
use crate::log::fmlog::{FmlogReader, FmlogWriter, KIND_ROBOT_FRAME};

/// How often the status line is refreshed.
const STATUS_EVERY: Duration = Duration::from_millis(250);
/// Bytes asked for per read.
const READ_CHUNK: usize = 4096;

/// How to capture.
#[derive(Debug, Clone, Copy, Default)]
pub struct CaptureOptions {
    /// Stop after this long (`None`: until stopped or disconnected).
    pub duration: Option<Duration>,
}

/// Why a capture ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CaptureEnd {
    /// `stop` was set (Ctrl-C).
    Stopped,
    /// `--duration` elapsed.
    Duration,
    /// End of stream or a read error.
    Disconnected,
}

/// What a capture did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CaptureReport {
    /// The output file.
    pub output: PathBuf,
    /// Frames written (valid, duplicates excluded: `parser.frames_ok`).
    pub frames_written: u64,
    /// Seconds from the start to the end of the capture.
    pub seconds: f64,
    /// The source disconnected (end of stream or a read error).
    pub disconnected: bool,
    /// The read error or "end of stream", when disconnected.
    pub disconnect_reason: Option<String>,
    /// Why the capture ended.
    pub ended_by: CaptureEnd,
    /// The parser's counters.
    pub parser: ParserStats,
}

impl CaptureReport {
    /// One human-readable line.
    pub fn summary(&self) -> String {
        let p = &self.parser;
        let end = match (self.ended_by, &self.disconnect_reason) {
            (CaptureEnd::Disconnected, Some(r)) => format!("disconnected ({r})"),
            (CaptureEnd::Disconnected, None) => "disconnected".to_owned(),
            (CaptureEnd::Duration, _) => "duration reached".to_owned(),
            (CaptureEnd::Stopped, _) => "stopped".to_owned(),
        };
        format!(
            "captured {} frames to {} in {:.1} s: {} CRC failures, {} bad lengths, {} lost, \
             {} duplicates, {} bytes skipped, {} SEQ restarts; {end}",
            self.frames_written,
            self.output.display(),
            self.seconds,
            p.crc_failures,
            p.bad_length,
            p.lost_frames,
            p.duplicates,
            p.bytes_skipped,
            p.seq_restarts,
        )
    }
}

/// Capture frames from `src` into the new fmlog `out` (created or truncated) until `stop`, the
/// duration or a disconnect (module docs). Errors: creating or writing `out`.
pub fn capture(
    src: &mut dyn Read,
    out: &Path,
    opts: &CaptureOptions,
    stop: &AtomicBool,
    progress: &ProgressBar,
) -> Result<CaptureReport> {
    let mut writer = FmlogWriter::create(out)?;
    let t0 = Instant::now();
    let mut parser = FrameParser::new();
    let mut frames: Vec<ParsedFrame> = Vec::new();
    let mut buf = vec![0u8; READ_CHUNK];
    let mut written = 0u64;
    let mut status_at = t0;
    let mut status_frames = 0u64;
    let mut disconnect_reason = None;
    let ended_by = loop {
        if stop.load(Ordering::Relaxed) {
            break CaptureEnd::Stopped;
        }
        if opts.duration.is_some_and(|d| t0.elapsed() >= d) {
            break CaptureEnd::Duration;
        }
        match src.read(&mut buf) {
            Ok(0) => {
                disconnect_reason = Some("end of stream".to_owned());
                break CaptureEnd::Disconnected;
            }
            Ok(n) => {
                let host_time_s = t0.elapsed().as_secs_f64();
                parser.push(&buf[..n], &mut frames);
                for f in frames.drain(..) {
                    writer.append_robot_frame(host_time_s, &f.raw)?;
                    written += 1;
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut
                        | io::ErrorKind::WouldBlock
                        | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                disconnect_reason = Some(e.to_string());
                break CaptureEnd::Disconnected;
            }
        }
        let now = Instant::now();
        if now - status_at >= STATUS_EVERY {
            let rate = (written - status_frames) as f64 / (now - status_at).as_secs_f64();
            progress.set_message(status_line(written, rate, parser.stats()));
            status_at = now;
            status_frames = written;
        }
    };
    let host_time_s = t0.elapsed().as_secs_f64();
    parser.finish(&mut frames);
    for f in frames.drain(..) {
        writer.append_robot_frame(host_time_s, &f.raw)?;
        written += 1;
    }
    writer.finish()?;
    Ok(CaptureReport {
        output: out.to_path_buf(),
        frames_written: written,
        seconds: t0.elapsed().as_secs_f64(),
        disconnected: ended_by == CaptureEnd::Disconnected,
        disconnect_reason,
        ended_by,
        parser: *parser.stats(),
    })
}

fn status_line(written: u64, rate: f64, s: &ParserStats) -> String {
    format!(
        "{written} frames ({rate:.1}/s), {} CRC failures, {} lost, {} bytes skipped",
        s.crc_failures, s.lost_frames, s.bytes_skipped
    )
}

/// One frame read back from a capture.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CapturedFrame {
    /// Seconds since the capture started, when the frame arrived.
    pub host_time_s: f64,
    /// The decoded frame.
    pub frame: Frame,
}

/// Counts of [`read_frames`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FrameLogStats {
    /// Records in the file.
    pub records: u64,
    /// Robot frame records (= frames returned).
    pub frames: u64,
    /// Records of other kinds (skipped).
    pub other_records: u64,
    /// Sum of the SEQ gaps between consecutive frames (as [`ParserStats::lost_frames`]).
    pub lost_frames: u64,
    /// Consecutive frames with the same SEQ.
    pub duplicates: u64,
    /// Backward SEQ jumps.
    pub seq_restarts: u64,
}

/// Read every robot frame of an `.fmlog` (records of other kinds are counted and skipped).
/// Errors name the file: a truncated or corrupt record its byte offset, an undecodable frame
/// inside a record the record's index and offset.
pub fn read_frames(path: &Path) -> Result<(Vec<CapturedFrame>, FrameLogStats)> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = FmlogReader::open(BufReader::new(file), path, &ReadOptions::default())?;
    let mut frames = Vec::new();
    let mut stats = FrameLogStats::default();
    let mut last_seq = None;
    while let Some(head) = reader.next_record() {
        let head = head?;
        stats.records += 1;
        if head.kind != KIND_ROBOT_FRAME {
            stats.other_records += 1;
            continue;
        }
        let bad = |m: String| {
            Error::parse(
                path,
                Location::Offset(head.offset),
                format!(
                    "bad robot frame record {} at byte offset {}: {m}",
                    head.index, head.offset
                ),
            )
        };
        let payload = reader.payload();
        let (time, raw) = payload.split_first_chunk::<8>().ok_or_else(|| {
            bad(format!(
                "payload of {} bytes, shorter than its 8-byte host time",
                payload.len()
            ))
        })?;
        let host_time_s = f64::from_le_bytes(*time);
        if !host_time_s.is_finite() {
            return Err(bad(format!("host time {host_time_s} is not finite")));
        }
        let frame =
            Frame::decode(raw).map_err(|e| bad(format!("the frame does not decode: {e}")))?;
        match last_seq.map(|prev| seq_step(prev, frame.seq)) {
            Some(SeqStep::Duplicate) => stats.duplicates += 1,
            Some(SeqStep::Forward { lost }) => stats.lost_frames += u64::from(lost),
            Some(SeqStep::Backward) => stats.seq_restarts += 1,
            None => {}
        }
        last_seq = Some(frame.seq);
        stats.frames += 1;
        frames.push(CapturedFrame { host_time_s, frame });
    }
    Ok((frames, stats))
}

/// `fieldmap capture`: open the serial port, capture until Ctrl-C, `duration_s` or a disconnect,
/// then print [`CaptureReport::summary`] and the report as one JSON line on stdout (nothing else is
/// printed; the live status line goes to stderr unless `quiet`).
pub fn run_capture_cli(
    port: &str,
    baud: u32,
    out: &Path,
    duration_s: Option<f64>,
    quiet: bool,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let duration = match duration_s {
        None => None,
        Some(s) => Some(
            Duration::try_from_secs_f64(s)
                .ok()
                .filter(|d| !d.is_zero())
                .ok_or_else(|| {
                    anyhow::anyhow!("--duration must be a positive number of seconds, got {s}")
                })?,
        ),
    };
    if baud == 0 {
        anyhow::bail!("--baud must be positive (the robot's radio runs at 115200 or 57600)");
    }
    // The port is opened (and put in raw mode) before the output is created.
    let mut serial = serialport::new(port, baud)
        .timeout(Duration::from_millis(100))
        .open()
        .map_err(|e| {
            anyhow::anyhow!(
                "cannot open serial port {port}: {e}. Check the path (e.g. ls /dev/ttyUSB* \
                 /dev/ttyACM*), that no other program (a terminal, another capture) holds the \
                 port, and that you may use it (Linux: sudo usermod -aG dialout $USER, then log \
                 in again)"
            )
        })?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = Arc::clone(&stop);
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let progress = if quiet {
        ProgressBar::hidden()
    } else {
        let pb = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
        pb.set_style(
            ProgressStyle::with_template("{spinner} capture {elapsed} {msg}")
                .expect("static template"),
        );
        pb.set_message("waiting for data");
        pb.enable_steady_tick(STATUS_EVERY);
        pb
    };
    let report = capture(
        &mut serial,
        out,
        &CaptureOptions { duration },
        &stop,
        &progress,
    )
    .with_context(|| format!("capturing {port} to {}", out.display()))?;
    progress.finish_and_clear();
    println!("{}", report.summary());
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::frame::{FRAME_BYTES, kind};
    use super::*;
    use std::collections::VecDeque;

    /// What a scripted source does on each read.
    enum Step {
        Data(Vec<u8>),
        Timeout,
        Fail(io::ErrorKind),
    }

    /// A source playing a script, then failing with EIO; before each read it checks that the
    /// output on disk is a valid fmlog holding every frame written so far.
    struct Script {
        steps: VecDeque<Step>,
        out: PathBuf,
        frames_on_disk: Vec<usize>,
    }

    impl Read for Script {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            let (frames, _) = read_frames(&self.out).expect("always a valid fmlog prefix");
            self.frames_on_disk.push(frames.len());
            match self.steps.pop_front() {
                Some(Step::Data(d)) => {
                    assert!(d.len() <= buf.len());
                    buf[..d.len()].copy_from_slice(&d);
                    Ok(d.len())
                }
                Some(Step::Timeout) => Err(io::ErrorKind::TimedOut.into()),
                Some(Step::Fail(k)) => Err(k.into()),
                None => Err(io::Error::from_raw_os_error(5)),
            }
        }
    }

    fn frame(seq: u16) -> Frame {
        Frame {
            kind: kind::SENSOR,
            seq,
            t_ms: 20 * u32::from(seq),
            ir: [1000 + seq, 2000],
            line: -300,
            motor: [4000, 4100],
            nsamp: 4,
            flags: 0,
        }
    }

    #[test]
    fn capture_writes_each_frame_and_survives_a_disconnect() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run.fmlog");
        let f: Vec<Frame> = (10..16).map(frame).collect();
        let mut corrupt = frame(99).encode();
        corrupt[7] ^= 0x40;
        let e = |i: usize| f[i].encode().to_vec();
        let steps = vec![
            Step::Timeout,
            Step::Data([vec![0x01, 0xAA, 0x55, 0xFF], e(0)].concat()),
            Step::Fail(io::ErrorKind::WouldBlock),
            Step::Data(e(1)[..5].to_vec()),
            Step::Fail(io::ErrorKind::Interrupted),
            Step::Data([&e(1)[5..], &e(1)[..]].concat()), // the rest, then a duplicate
            Step::Data([corrupt.to_vec(), e(2)].concat()),
            Step::Data([e(4), e(5)[..3].to_vec()].concat()), // SEQ 13 lost; 15 cut off
        ];
        let mut src = Script {
            steps: steps.into(),
            out: out.clone(),
            frames_on_disk: Vec::new(),
        };
        let stop = AtomicBool::new(false);
        let pb = ProgressBar::hidden();
        let r = capture(&mut src, &out, &CaptureOptions::default(), &stop, &pb).unwrap();
        assert!(r.disconnected);
        assert_eq!(r.ended_by, CaptureEnd::Disconnected);
        assert!(
            r.disconnect_reason
                .as_deref()
                .unwrap()
                .contains("os error 5")
        );
        assert_eq!(r.frames_written, 4);
        let p = r.parser;
        assert_eq!(
            (p.frames_ok, p.duplicates, p.crc_failures, p.bad_length),
            (4, 1, 1, 1)
        );
        assert_eq!(p.lost_frames, 1);
        assert_eq!(p.bytes_skipped, 4 + FRAME_BYTES as u64 + 3);
        assert_eq!(src.frames_on_disk, [0, 0, 1, 1, 1, 1, 2, 3, 4]);
        let (back, stats) = read_frames(&out).unwrap();
        let got: Vec<Frame> = back.iter().map(|c| c.frame).collect();
        assert_eq!(got, [f[0], f[1], f[2], f[4]]);
        assert!(
            back.windows(2)
                .all(|w| w[0].host_time_s <= w[1].host_time_s)
        );
        assert_eq!(
            stats,
            FrameLogStats {
                records: 4,
                frames: 4,
                lost_frames: 1,
                ..Default::default()
            }
        );
        let s = r.summary();
        assert!(
            s.contains("captured 4 frames") && s.contains("1 CRC failures"),
            "{s}"
        );
    }

    #[test]
    fn capture_ends_on_stop_duration_and_end_of_stream() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("d.fmlog");
        let pb = ProgressBar::hidden();
        /// Never any data; each read takes the port's timeout.
        struct Silent;
        impl Read for Silent {
            fn read(&mut self, _: &mut [u8]) -> io::Result<usize> {
                std::thread::sleep(Duration::from_millis(20));
                Err(io::ErrorKind::TimedOut.into())
            }
        }
        let opts = CaptureOptions {
            duration: Some(Duration::from_millis(150)),
        };
        let r = capture(&mut Silent, &out, &opts, &AtomicBool::new(false), &pb).unwrap();
        assert_eq!(r.ended_by, CaptureEnd::Duration);
        assert!(!r.disconnected && r.seconds >= 0.15 && r.seconds < 5.0);
        assert_eq!(read_frames(&out).unwrap().0.len(), 0);

        let r = capture(&mut Silent, &out, &opts, &AtomicBool::new(true), &pb).unwrap();
        assert_eq!((r.ended_by, r.frames_written), (CaptureEnd::Stopped, 0));

        let bytes: Vec<u8> = (0..3).flat_map(|s| frame(s).encode()).collect();
        let r = capture(
            &mut bytes.as_slice(),
            &out,
            &CaptureOptions::default(),
            &AtomicBool::new(false),
            &pb,
        )
        .unwrap();
        assert_eq!(r.disconnect_reason.as_deref(), Some("end of stream"));
        assert_eq!(r.frames_written, 3);
        assert_eq!(read_frames(&out).unwrap().0.len(), 3);
    }

    #[test]
    fn read_frames_reports_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.fmlog");
        let mut w = FmlogWriter::create(&path).unwrap();
        w.append_robot_frame(0.5, &frame(1).encode()).unwrap();
        w.append_record(crate::log::fmlog::KIND_POSE, b"").unwrap();
        w.append_robot_frame(0.75, &frame(1).encode()).unwrap();
        w.append_robot_frame(1.0, &frame(3).encode()).unwrap();
        w.finish().unwrap();
        let (frames, stats) = read_frames(&path).unwrap();
        assert_eq!(frames.len(), 3);
        assert_eq!(
            frames[0],
            CapturedFrame {
                host_time_s: 0.5,
                frame: frame(1)
            }
        );
        assert_eq!(
            stats,
            FrameLogStats {
                records: 4,
                frames: 3,
                other_records: 1,
                lost_frames: 1,
                duplicates: 1,
                seq_restarts: 0,
            }
        );
        let bytes = std::fs::read(&path).unwrap();
        let record = 4 + 1 + 8 + FRAME_BYTES + 4;
        let last = bytes.len() - record;
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let e = read_frames(&path).unwrap_err().to_string();
        assert!(
            e.contains(&format!(
                "r.fmlog: byte offset {last}: truncated record at byte offset {last}"
            )),
            "{e}"
        );
        let mut flipped = bytes.clone();
        flipped[last + 20] ^= 1;
        std::fs::write(&path, &flipped).unwrap();
        let e = read_frames(&path).unwrap_err().to_string();
        assert!(e.contains("CRC mismatch in record 4"), "{e}");

        // A record whose CRC is right but whose frame is not.
        let mut w = FmlogWriter::create(&path).unwrap();
        w.append_robot_frame(0.5, &frame(1).encode()).unwrap();
        let mut bad = frame(2).encode();
        bad[10] ^= 1;
        w.append_robot_frame(0.6, &bad).unwrap();
        w.append_robot_frame(0.6, &[]).unwrap();
        w.finish().unwrap();
        let at = 16 + record;
        let e = read_frames(&path).unwrap_err().to_string();
        assert!(
            e.contains(&format!(
                "byte offset {at}: bad robot frame record 2 at byte offset {at}: the frame does not decode: CRC"
            )),
            "{e}"
        );
        std::fs::write(&path, b"not a log").unwrap();
        assert!(
            read_frames(&path)
                .unwrap_err()
                .to_string()
                .contains("bad magic")
        );
        let e = read_frames(&dir.path().join("missing.fmlog")).unwrap_err();
        assert!(e.to_string().contains("missing.fmlog"));
    }
}
