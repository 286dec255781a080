//! `fieldmap capture` through a real pseudo-terminal pair, as it runs against the robot's radio:
//! valid frames, seeded garbage with stray sync bytes, frames split over several writes, duplicates,
//! corrupted frames, a SEQ gap and the u16 wrap, then the other end closes mid-capture.

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fieldmap::robot::capture::read_frames;
use fieldmap::robot::frame::{FRAME_BYTES, Frame, SYNC0, SYNC1, kind};
use fieldmap::robot::parser::FrameParser;
use serialport::{SerialPort, TTYPort};

/// Bytes of one robot frame record in the fmlog: length, kind, host time, frame, CRC.
const RECORD_BYTES: u64 = 4 + 1 + 8 + FRAME_BYTES as u64 + 4;

/// The project's SplitMix64 (kernels_ref::rng) with the draws these tests use.
struct Rng(kernels_ref::rng::SplitMix64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    fn below(&mut self, n: u64) -> usize {
        (self.next() % n) as usize
    }
}

/// A random frame whose bytes hold no 0xAA after the sync, so that the only false syncs in the
/// stream are the ones the test puts there and the expected counters are exact.
fn frame(rng: &mut Rng, seq: u16) -> Frame {
    loop {
        let f = Frame {
            kind: if rng.below(8) == 0 {
                kind::EVENT
            } else {
                kind::SENSOR
            },
            seq,
            t_ms: 20 * u32::from(seq) + 7,
            ir: [rng.next() as u16, rng.next() as u16],
            line: rng.next() as i16,
            motor: [rng.next() as i16, rng.next() as i16],
            nsamp: 4,
            flags: rng.next() as u8 & 0x0f,
        };
        if !f.encode()[1..].contains(&SYNC0) {
            return f;
        }
    }
}

/// Random bytes without 0xAA.
fn garbage(rng: &mut Rng, n: usize) -> Vec<u8> {
    (0..n)
        .map(|_| match rng.next() as u8 {
            SYNC0 => 0x00,
            b => b,
        })
        .collect()
}

/// What the test sends and what the capture must then report.
#[derive(Default)]
struct Plan {
    /// One `write` to the master each, with a short sleep after it.
    writes: Vec<Vec<u8>>,
    /// The valid frames, once each, in order.
    frames: Vec<Frame>,
    crc_failures: u64,
    bad_length: u64,
    duplicates: u64,
    lost: u64,
}

impl Plan {
    fn send(&mut self, bytes: Vec<u8>) {
        self.writes.push(bytes);
    }
    fn valid(&mut self, f: Frame) {
        self.send(f.encode().to_vec());
        self.frames.push(f);
    }
}

fn plan(rng: &mut Rng) -> Plan {
    let mut p = Plan::default();
    let mut seq: u16 = 65_520;
    let mut next = |rng: &mut Rng| {
        let f = frame(rng, seq);
        seq = seq.wrapping_add(1);
        f
    };
    p.send(garbage(rng, 50));
    for i in 0..60 {
        match i % 12 {
            // A frame in several writes, with pauses: the capture reads the pieces separately.
            2 => {
                let f = next(rng);
                let b = f.encode();
                for piece in [&b[..1], &b[1..3], &b[3..17], &b[17..]] {
                    p.send(piece.to_vec());
                }
                p.frames.push(f);
            }
            // Garbage with stray sync pairs whose length bytes are out of range, a lone 0xAA,
            // and an 0xAA right before a frame.
            4 => {
                let mut g = garbage(rng, 20);
                g.extend_from_slice(&[SYNC0, SYNC1, 0xFF]);
                g.extend(garbage(rng, 7));
                g.extend_from_slice(&[SYNC0, SYNC1, 5, SYNC0, 0x00]);
                g.extend(garbage(rng, 9));
                g.push(SYNC0);
                p.bad_length += 2;
                p.send(g);
                let f = next(rng);
                p.valid(f);
            }
            // A false candidate with a valid length that swallows the start of a real frame:
            // one CRC failure, then the real frame is found one byte after the false sync.
            5 => {
                let f = next(rng);
                let mut b = vec![SYNC0, SYNC1, 18];
                b.extend(garbage(rng, 10));
                b.extend_from_slice(&f.encode());
                p.crc_failures += 1;
                p.send(b);
                p.frames.push(f);
            }
            // A duplicate, back to back in one write.
            6 => {
                let f = next(rng);
                p.send([f.encode(), f.encode()].concat());
                p.frames.push(f);
                p.duplicates += 1;
            }
            // A corrupted frame (one payload byte flipped), never resent: a CRC failure and a
            // lost frame.
            8 => {
                let mut b = next(rng).encode();
                let at = 4 + rng.below(18);
                b[at] ^= if b[at] ^ 0x10 == SYNC0 { 0x20 } else { 0x10 };
                p.send(b.to_vec());
                p.crc_failures += 1;
                p.lost += 1;
            }
            // A SEQ gap of 5.
            10 => {
                for _ in 0..5 {
                    next(rng);
                }
                p.lost += 5;
                let f = next(rng);
                p.valid(f);
            }
            // A duplicate in a separate write.
            11 => {
                let f = next(rng);
                p.valid(f);
                p.send(f.encode().to_vec());
                p.duplicates += 1;
            }
            _ => {
                let f = next(rng);
                p.valid(f);
                if rng.below(2) == 0 {
                    let n = 1 + rng.below(30);
                    p.send(garbage(rng, n));
                }
            }
        }
    }
    // The stream ends with a valid frame, so once it is on disk every byte has been parsed.
    let f = next(rng);
    p.valid(f);
    p
}

fn wait_until(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let t = Instant::now();
    while t.elapsed() < limit {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    done()
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

/// Kill the capture and fail with what it printed.
fn fail(child: &mut Child, why: &str) -> ! {
    let _ = child.kill();
    let _ = child.wait();
    let mut err = String::new();
    if let Some(e) = child.stderr.as_mut() {
        let _ = e.read_to_string(&mut err);
    }
    panic!("{why}; capture stderr:\n{err}");
}

#[test]
fn capture_over_a_pty_keeps_every_valid_frame_once_and_survives_a_disconnect() {
    let mut rng = Rng(kernels_ref::rng::SplitMix64::new(2024));
    let plan = plan(&mut rng);
    let stream: Vec<u8> = plan.writes.concat();

    // pair()'s descriptors are inherited by children: a capture holding the master itself would
    // never see the disconnect. Keep close-on-exec copies only, closing the originals before the
    // spawn.
    let (mut master, slave) = {
        let (master, slave) = TTYPort::pair().expect("open a pseudo-terminal pair");
        (
            master.try_clone_native().expect("dup the master"),
            slave.try_clone_native().expect("dup the slave"),
        )
    };
    let slave_path = slave.name().expect("the slave side has a path");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run.fmlog");
    let mut child = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .args(["capture", "--port", &slave_path, "--out"])
        .arg(&out)
        .args(["--duration", "30", "--quiet"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run fieldmap capture");

    // The capture opens the port (raw mode) before it creates the output: once the header is
    // there, what the master writes reaches it unchanged.
    if !wait_until(Duration::from_secs(10), || file_len(&out) >= 16) {
        fail(
            &mut child,
            "the capture did not create its output within 10 s",
        );
    }
    drop(slave);
    for w in &plan.writes {
        master.write_all(w).expect("write to the pty master");
        std::thread::sleep(Duration::from_millis(2));
    }
    let want_len = 16 + RECORD_BYTES * plan.frames.len() as u64;
    if !wait_until(Duration::from_secs(10), || file_len(&out) >= want_len) {
        fail(
            &mut child,
            &format!("{} of {want_len} bytes captured", file_len(&out)),
        );
    }
    // The robot's end goes away mid-capture (long before --duration).
    drop(master);
    let t = Instant::now();
    let status = loop {
        match child.try_wait().expect("wait for the capture") {
            Some(s) => break s,
            None if t.elapsed() > Duration::from_secs(20) => {
                fail(&mut child, "no exit within 20 s of the disconnect")
            }
            None => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let mut stdout = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert!(
        status.success(),
        "{status}\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    assert!(
        stderr.is_empty(),
        "--quiet prints nothing on stderr: {stderr}"
    );

    // Every valid frame exactly once, in order.
    let (frames, stats) = read_frames(&out).unwrap();
    let got: Vec<Frame> = frames.iter().map(|c| c.frame).collect();
    assert_eq!(got.len(), plan.frames.len());
    assert_eq!(got, plan.frames);
    assert!(
        frames
            .windows(2)
            .all(|w| w[0].host_time_s <= w[1].host_time_s)
    );
    assert!(frames[0].host_time_s >= 0.0 && frames.last().unwrap().host_time_s < 30.0);
    assert_eq!((stats.lost_frames, stats.duplicates), (plan.lost, 0));
    assert!(
        got.windows(2).any(|w| w[0].seq == 65_535 && w[1].seq == 0),
        "the stream crosses the SEQ wrap"
    );

    // Stdout: the summary line, then the report as one JSON line.
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    let n = plan.frames.len();
    assert!(
        lines[0].starts_with(&format!("captured {n} frames to ")),
        "{stdout}"
    );
    assert!(lines[0].contains("; disconnected ("), "{stdout}");
    let r: serde_json::Value = serde_json::from_str(lines[1]).expect("a JSON report");
    assert_eq!(r["disconnected"], true, "{r}");
    assert_eq!(r["ended_by"], "disconnected", "{r}");
    assert_eq!(r["frames_written"], n as u64, "{r}");
    let p = &r["parser"];
    assert_eq!(p["frames_ok"], n as u64, "{r}");
    assert_eq!(p["crc_failures"], plan.crc_failures, "{r}");
    assert_eq!(p["bad_length"], plan.bad_length, "{r}");
    assert_eq!(p["duplicates"], plan.duplicates, "{r}");
    assert_eq!(p["lost_frames"], plan.lost, "{r}");
    assert_eq!(p["seq_restarts"], 0, "{r}");
    assert_eq!(p["bytes_in"], stream.len() as u64, "{r}");
    let frame_bytes = (n as u64 + plan.duplicates) * FRAME_BYTES as u64;
    assert_eq!(p["bytes_skipped"], stream.len() as u64 - frame_bytes, "{r}");
    // The same counters as parsing the whole stream in one piece.
    let mut parser = FrameParser::new();
    let mut whole = Vec::new();
    parser.push(&stream, &mut whole);
    parser.finish(&mut whole);
    assert_eq!(
        *p,
        serde_json::to_value(parser.stats()).unwrap(),
        "pieces and whole agree"
    );
    assert!(
        plan.crc_failures >= 8 && plan.duplicates >= 8 && plan.bad_length >= 8,
        "the plan exercises every path"
    );
}

#[test]
fn capture_names_a_port_it_cannot_open() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .args(["capture", "--port", "/dev/nonexistent-robot-port", "--out"])
        .arg(dir.path().join("x.fmlog"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("cannot open serial port /dev/nonexistent-robot-port") && e.contains("dialout"),
        "{e}"
    );
    assert!(
        !dir.path().join("x.fmlog").exists(),
        "nothing written when the port cannot be opened"
    );
}
