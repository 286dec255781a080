//! A streaming parser of robot frames ([`super::frame`]) out of a raw serial byte stream.
//!
//! Bytes arrive in arbitrary pieces (a serial read returns whatever is there, down to one byte);
//! [`FrameParser::push`] takes each piece and appends every complete valid frame to `out`, so a
//! frame split across any number of `push` calls is found exactly as if it had come in one piece.
//!
//! State machine (docs/methods.md I.7), run over a small buffer of the bytes not yet accounted for
//! (at most one frame, 70 bytes, is ever kept between calls):
//!
//! ```text
//! HUNT_AA  drop bytes until 0xAA
//! HUNT_55  next byte 0x55, else drop the 0xAA and hunt again from the byte after it
//! LEN      18 ≤ LEN ≤ 64, else count `bad_length` and hunt again one byte after the 0xAA
//! BODY     wait for the rest of the frame: TYPE, LEN payload bytes, 2 CRC bytes
//! CRC      CRC-16 matches → a frame; else count `crc_failures` and hunt again ONE BYTE after
//!          the false 0xAA, so a real frame that starts inside the rejected bytes is still found
//! ```
//!
//! Resynchronisation rule: a rejected candidate never consumes more than its first byte; every byte
//! after its 0xAA is hunted through again. A real frame is therefore lost only when its own bytes
//! are damaged (or when it is still incomplete at [`FrameParser::finish`]).
//!
//! Counters ([`ParserStats`]):
//! - `frames_ok`: valid frames emitted (duplicates not included);
//! - `crc_failures`: candidates with sync and a valid length whose CRC did not match;
//! - `bad_length`: candidates `0xAA 0x55 LEN` with LEN outside 18..=64;
//! - `bytes_skipped`: bytes that are not part of any valid frame (garbage, false syncs, damaged
//!   frames; at [`FrameParser::finish`], an incomplete tail). `bytes_in` = bytes of valid frames
//!   (emitted and duplicate) + `bytes_skipped` + [`FrameParser::pending`];
//! - `lost_frames`: the sum of the SEQ gaps between consecutive valid frames, modulo 2¹⁶
//!   (65535 → 0 is no gap); a jump backwards (a gap of 2¹⁵ or more, e.g. the robot restarted) is
//!   counted in `seq_restarts` instead, not as lost frames;
//! - `duplicates`: a valid frame with the same SEQ as the previous valid frame (a retransmission
//!   or a doubled radio packet): counted and NOT emitted.
//!
//! SEQ tracking is over all frame types together (sensor and event frames share the robot's
//! counter).

use super::frame::{Frame, LEN_V1, MAX_LEN, SYNC0, SYNC1};

/// Bytes of the longest frame the parser accepts (LEN = [`MAX_LEN`]).
pub const MAX_FRAME_BYTES: usize = 4 + MAX_LEN as usize + 2;

/// One valid frame out of the stream.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsedFrame {
    /// The decoded version-1 fields.
    pub frame: Frame,
    /// The frame as received, SYNC through CRC (24 bytes for version 1, more for a later version
    /// with a larger LEN).
    pub raw: Vec<u8>,
}

/// What the parser has seen (see the module docs for each counter's meaning).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ParserStats {
    /// Bytes pushed.
    pub bytes_in: u64,
    /// Valid frames emitted.
    pub frames_ok: u64,
    /// Candidates with a valid length whose CRC failed.
    pub crc_failures: u64,
    /// Candidates whose LEN was outside 18..=64.
    pub bad_length: u64,
    /// Bytes not part of any valid frame.
    pub bytes_skipped: u64,
    /// Sum of the SEQ gaps (frames the robot sent that never arrived intact).
    pub lost_frames: u64,
    /// Valid frames repeating the previous valid frame's SEQ (not emitted).
    pub duplicates: u64,
    /// Backward SEQ jumps (a gap ≥ 2¹⁵): the robot restarted or frames came out of order.
    pub seq_restarts: u64,
}

/// The streaming frame parser. Feed it with [`push`](Self::push); call
/// [`finish`](Self::finish) at the end of the stream.
#[derive(Debug, Default)]
pub struct FrameParser {
    /// Bytes received but not yet accounted for: a candidate frame still incomplete.
    buf: Vec<u8>,
    /// SEQ of the previous valid frame.
    last_seq: Option<u16>,
    stats: ParserStats,
}

impl FrameParser {
    /// A parser at the start of a stream.
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters so far.
    pub fn stats(&self) -> &ParserStats {
        &self.stats
    }

    /// Bytes held back because they may start a frame that is not complete yet.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Take the next piece of the stream; append every valid frame it completes to `out`.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<ParsedFrame>) {
        self.stats.bytes_in += bytes.len() as u64;
        self.buf.extend_from_slice(bytes);
        self.scan(false, out);
    }

    /// End of the stream: no more bytes will come, so a candidate still incomplete is rejected
    /// (its first byte skipped) and the bytes after it hunted through; a real frame inside such a
    /// tail is still found. Afterwards nothing is pending.
    pub fn finish(&mut self, out: &mut Vec<ParsedFrame>) {
        self.scan(true, out);
        debug_assert!(self.buf.is_empty());
    }

    /// Run the state machine over the buffer. `eof`: no more bytes will come.
    fn scan(&mut self, eof: bool, out: &mut Vec<ParsedFrame>) {
        let buf = std::mem::take(&mut self.buf);
        let mut pos = 0;
        while pos < buf.len() {
            // HUNT_AA
            let Some(i) = buf[pos..].iter().position(|&b| b == SYNC0) else {
                self.stats.bytes_skipped += (buf.len() - pos) as u64;
                pos = buf.len();
                break;
            };
            self.stats.bytes_skipped += i as u64;
            pos += i;
            let rest = &buf[pos..];
            // What a candidate needs and does not have yet: wait, or at the end reject it.
            let need = |n: usize| rest.len() < n;
            // HUNT_55
            if need(2) {
                if eof {
                    self.reject_one(&mut pos);
                    continue;
                }
                break;
            }
            if rest[1] != SYNC1 {
                self.reject_one(&mut pos);
                continue;
            }
            // LEN
            if need(3) {
                if eof {
                    self.reject_one(&mut pos);
                    continue;
                }
                break;
            }
            let len = rest[2];
            if !(LEN_V1..=MAX_LEN).contains(&len) {
                self.stats.bad_length += 1;
                self.reject_one(&mut pos);
                continue;
            }
            // BODY
            let total = 4 + len as usize + 2;
            if need(total) {
                if eof {
                    self.reject_one(&mut pos);
                    continue;
                }
                break;
            }
            // CRC (the length is in range, so a CRC mismatch is the only possible error)
            let raw = &rest[..total];
            match Frame::decode(raw) {
                Ok(frame) => {
                    self.accept(frame, raw, out);
                    pos += total;
                }
                Err(_) => {
                    self.stats.crc_failures += 1;
                    self.reject_one(&mut pos);
                }
            }
        }
        let mut buf = buf;
        buf.drain(..pos);
        self.buf = buf;
    }

    /// Drop the first byte of a rejected candidate; the hunt restarts at the byte after it.
    fn reject_one(&mut self, pos: &mut usize) {
        self.stats.bytes_skipped += 1;
        *pos += 1;
    }

    /// A valid frame: track SEQ, emit unless it repeats the previous one.
    fn accept(&mut self, frame: Frame, raw: &[u8], out: &mut Vec<ParsedFrame>) {
        match self.last_seq.map(|prev| seq_step(prev, frame.seq)) {
            Some(SeqStep::Duplicate) => {
                self.stats.duplicates += 1;
                return;
            }
            Some(SeqStep::Forward { lost }) => self.stats.lost_frames += u64::from(lost),
            Some(SeqStep::Backward) => self.stats.seq_restarts += 1,
            None => {}
        }
        self.last_seq = Some(frame.seq);
        self.stats.frames_ok += 1;
        out.push(ParsedFrame {
            frame,
            raw: raw.to_vec(),
        });
    }
}

/// How a SEQ follows the previous one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SeqStep {
    /// The same SEQ again.
    Duplicate,
    /// Forward (modulo 2¹⁶), `lost` SEQs skipped (0: the next one).
    Forward {
        /// SEQs between the two.
        lost: u16,
    },
    /// Backward: a forward gap of 2¹⁵ or more.
    Backward,
}

/// How `seq` follows `prev` (u16, wrapping: 65535 → 0 is the next one).
pub(crate) fn seq_step(prev: u16, seq: u16) -> SeqStep {
    let gap = seq.wrapping_sub(prev).wrapping_sub(1);
    if seq == prev {
        SeqStep::Duplicate
    } else if gap >= 0x8000 {
        SeqStep::Backward
    } else {
        SeqStep::Forward { lost: gap }
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame::{FRAME_BYTES, crc16, kind};
    use super::*;

    /// The project's SplitMix64 (kernels_ref::rng) with the draws these tests use.
    struct Rng(kernels_ref::rng::SplitMix64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0.next_u64()
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
        fn byte(&mut self) -> u8 {
            self.next() as u8
        }
    }

    fn frame(rng: &mut Rng, seq: u16) -> Frame {
        Frame {
            kind: if rng.below(10) == 0 {
                kind::EVENT
            } else {
                kind::SENSOR
            },
            seq,
            t_ms: 20 * u32::from(seq) + rng.below(3) as u32,
            ir: [rng.next() as u16, rng.next() as u16],
            line: rng.next() as i16,
            motor: [rng.next() as i16, rng.next() as i16],
            nsamp: rng.byte(),
            flags: rng.byte() & 0x0f,
        }
    }

    /// Garbage with stray sync pairs (some followed by in-range lengths, some not).
    fn garbage(rng: &mut Rng, n: usize) -> Vec<u8> {
        let mut g = Vec::with_capacity(n + 3);
        while g.len() < n {
            match rng.below(12) {
                0 => g.extend_from_slice(&[SYNC0, SYNC1]),
                1 => g.extend_from_slice(&[SYNC0, SYNC1, 18 + rng.below(47) as u8]),
                2 => g.push(SYNC0),
                _ => g.push(rng.byte()),
            }
        }
        g
    }

    fn parse_all(chunks: &[&[u8]]) -> (Vec<ParsedFrame>, ParserStats) {
        let mut p = FrameParser::new();
        let mut out = Vec::new();
        for c in chunks {
            p.push(c, &mut out);
        }
        p.finish(&mut out);
        (out, *p.stats())
    }

    fn frames_of(out: &[ParsedFrame]) -> Vec<Frame> {
        out.iter().map(|p| p.frame).collect()
    }

    /// Bytes in = bytes of valid frames (emitted or duplicate) + skipped (nothing pending after
    /// `finish`).
    fn check_accounting(stream_len: usize, out: &[ParsedFrame], s: &ParserStats) {
        assert_eq!(s.bytes_in, stream_len as u64);
        let frame_bytes: u64 = out.iter().map(|p| p.raw.len() as u64).sum();
        assert_eq!(
            s.bytes_in,
            frame_bytes + s.duplicates * FRAME_BYTES as u64 + s.bytes_skipped
        );
        assert_eq!(s.frames_ok, out.len() as u64);
    }

    #[test]
    fn clean_stream_and_one_byte_pushes() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(1));
        let frames: Vec<Frame> = (0..50).map(|s| frame(&mut rng, s)).collect();
        let stream: Vec<u8> = frames.iter().flat_map(|f| f.encode()).collect();
        let (out, s) = parse_all(&[&stream]);
        assert_eq!(frames_of(&out), frames);
        assert!(out.iter().zip(&frames).all(|(p, f)| p.raw == f.encode()));
        assert_eq!(
            s,
            ParserStats {
                bytes_in: stream.len() as u64,
                frames_ok: 50,
                ..ParserStats::default()
            }
        );
        let bytes: Vec<&[u8]> = stream.chunks(1).collect();
        assert_eq!(parse_all(&bytes), (out, s));
    }

    #[test]
    fn frames_are_found_in_seeded_garbage_at_every_split() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(42));
        let frames: Vec<Frame> = (0..40).map(|s| frame(&mut rng, s)).collect();
        let mut stream = garbage(&mut rng, 30);
        for f in &frames {
            stream.extend_from_slice(&f.encode());
            let n = rng.below(40) as usize;
            stream.extend(garbage(&mut rng, n));
        }
        let (whole, s) = parse_all(&[&stream]);
        assert_eq!(frames_of(&whole), frames, "every frame found, nothing else");
        check_accounting(stream.len(), &whole, &s);
        assert!(s.crc_failures > 0 && s.bad_length > 0, "{s:?}");
        assert_eq!((s.lost_frames, s.duplicates, s.seq_restarts), (0, 0, 0));
        // Split at every offset: identical frames and counters.
        for k in 0..=stream.len() {
            assert_eq!(
                parse_all(&[&stream[..k], &stream[k..]]),
                (whole.clone(), s),
                "split at {k}"
            );
        }
        // Byte by byte, and random chunk sizes.
        let bytes: Vec<&[u8]> = stream.chunks(1).collect();
        assert_eq!(parse_all(&bytes), (whole.clone(), s));
        for _ in 0..20 {
            let mut chunks = Vec::new();
            let mut at = 0;
            while at < stream.len() {
                let n = (1 + rng.below(80) as usize).min(stream.len() - at);
                chunks.push(&stream[at..at + n]);
                at += n;
            }
            assert_eq!(parse_all(&chunks), (whole.clone(), s));
        }
    }

    #[test]
    fn a_frame_inside_a_false_candidate_is_found() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(5));
        let f = frame(&mut rng, 7);
        // A false sync with LEN 64 whose 70 bytes swallow a whole real frame.
        let mut stream = vec![SYNC0, SYNC1, MAX_LEN, 0x01, 0x02];
        stream.extend_from_slice(&f.encode());
        stream.extend_from_slice(&[0x11; 60]);
        let (out, s) = parse_all(&[&stream]);
        assert_eq!(frames_of(&out), vec![f]);
        assert_eq!((s.crc_failures, s.bad_length), (1, 0));
        check_accounting(stream.len(), &out, &s);
        // The stream ends before the false candidate is complete: found at finish().
        let short = &stream[..5 + FRAME_BYTES + 3];
        let mut p = FrameParser::new();
        let mut out = Vec::new();
        p.push(short, &mut out);
        assert!(out.is_empty(), "still waiting for the 70-byte candidate");
        assert_eq!(p.pending(), short.len());
        p.finish(&mut out);
        assert_eq!(frames_of(&out), vec![f]);
        assert_eq!(p.pending(), 0);
        check_accounting(short.len(), &out, p.stats());
        // A real frame cut off at the end is skipped, not emitted.
        let (out, s) = parse_all(&[&f.encode()[..FRAME_BYTES - 1]]);
        assert!(out.is_empty());
        assert_eq!(s.bytes_skipped, FRAME_BYTES as u64 - 1);
    }

    #[test]
    fn corrupted_frames_are_rejected_and_their_neighbours_kept() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(9));
        let (a, b, c) = (frame(&mut rng, 1), frame(&mut rng, 2), frame(&mut rng, 3));
        for i in 0..FRAME_BYTES {
            for flip in [0x01u8, 0x10, 0x80, 0xff] {
                let mut bad = b.encode();
                bad[i] ^= flip;
                let stream: Vec<u8> = [a.encode().as_slice(), &bad, &c.encode()].concat();
                let (out, s) = parse_all(&[&stream]);
                assert_eq!(frames_of(&out), vec![a, c], "byte {i} ^ {flip:#x}");
                assert_eq!(s.lost_frames, 1, "byte {i}");
                check_accounting(stream.len(), &out, &s);
                match i {
                    0 | 1 => assert_eq!(s.crc_failures + s.bad_length, 0, "byte {i}"),
                    2 if !(LEN_V1..=MAX_LEN).contains(&bad[2]) => {
                        assert_eq!((s.bad_length, s.crc_failures), (1, 0))
                    }
                    _ => assert!(s.crc_failures >= 1, "byte {i} ^ {flip:#x}: {s:?}"),
                }
                // Split inside the damaged frame: the same result.
                let k = FRAME_BYTES + i;
                assert_eq!(parse_all(&[&stream[..k], &stream[k..]]), (out, s));
            }
        }
    }

    #[test]
    fn duplicates_gaps_wrap_and_restarts() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(11));
        let seqs = [65533u16, 65534, 65534, 65535, 0, 0, 0, 1, 4, 5, 9, 3, 4];
        let frames: Vec<Frame> = seqs.iter().map(|&s| frame(&mut rng, s)).collect();
        let mut stream = Vec::new();
        for f in &frames {
            stream.extend_from_slice(&f.encode());
            stream.extend(garbage(&mut rng, 5));
        }
        let (out, s) = parse_all(&[&stream]);
        let got: Vec<u16> = out.iter().map(|p| p.frame.seq).collect();
        assert_eq!(got, [65533, 65534, 65535, 0, 1, 4, 5, 9, 3, 4]);
        assert_eq!(s.duplicates, 3);
        assert_eq!(s.lost_frames, 2 + 3, "1→4 loses 2, 5→9 loses 3");
        assert_eq!(s.seq_restarts, 1, "9→3 goes backwards");
        check_accounting(stream.len(), &out, &s);
        // A duplicate is the same SEQ as the previous frame even when its content differs, and
        // the first copy is the one kept.
        let f = frame(&mut rng, 100);
        let g = Frame { t_ms: 1, ..f };
        let (out, s) = parse_all(&[&f.encode(), &g.encode()]);
        assert_eq!(frames_of(&out), vec![f]);
        assert_eq!(s.duplicates, 1);
        // 65535 → 2 across the wrap loses 0, 1.
        let (_, s) = parse_all(&[
            &frame(&mut rng, 65535).encode(),
            &frame(&mut rng, 2).encode(),
        ]);
        assert_eq!((s.lost_frames, s.seq_restarts), (2, 0));
    }

    #[test]
    fn bad_lengths_and_longer_frames() {
        let mut rng = Rng(kernels_ref::rng::SplitMix64::new(13));
        let f = frame(&mut rng, 1);
        let mut stream = vec![
            SYNC0,
            SYNC1,
            LEN_V1 - 1,
            SYNC0,
            SYNC1,
            MAX_LEN + 1,
            SYNC0,
            0x00,
        ];
        stream.extend_from_slice(&f.encode());
        // A later version: LEN 22, four more payload bytes, CRC over all of them.
        let mut long = f.encode()[..22].to_vec();
        long[2] = 22;
        long[4..6].copy_from_slice(&2u16.to_le_bytes());
        long.extend_from_slice(&[1, 2, 3, 4]);
        let crc = crc16(&long[2..]);
        long.extend_from_slice(&crc.to_le_bytes());
        stream.extend_from_slice(&long);
        let (out, s) = parse_all(&[&stream]);
        assert_eq!(s.bad_length, 2);
        assert_eq!(s.crc_failures, 0);
        assert_eq!(out.len(), 2);
        assert_eq!(out[1].raw, long);
        assert_eq!(out[1].frame, Frame { seq: 2, ..f });
        assert_eq!(s.bytes_skipped, 8);
        check_accounting(stream.len(), &out, &s);
    }
}
