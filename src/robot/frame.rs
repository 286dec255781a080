//! The robot's serial frame, version 1 (docs/methods.md I.7; the thesis's Fig. D.2 layout is not
//! recoverable, so this is the project's own robust framing). Little-endian, 24 bytes:
//!
//! ```text
//! offset size field
//!  0     1    SYNC0 = 0xAA
//!  1     1    SYNC1 = 0x55
//!  2     1    LEN   = 18: bytes after TYPE up to (not including) the CRC; ≤ 64
//!  3     1    TYPE  0x01 sensor frame, 0x02 event (mark); 0x81 START, 0x82 STOP, 0x83 CALIBRATE (PC → robot)
//!  4     2    SEQ   u16, wraps; gaps are lost frames
//!  6     4    T_MS  u32, mbed milliseconds since start
//! 10     2    IR0   u16 raw ADC (`AnalogIn::read_u16()` mean)
//! 12     2    IR1   u16 raw ADC
//! 14     2    LINE  i16 `line_position()·10000`; 0x7FFF = line lost
//! 16     2    MOT_L i16 motor command ·10000
//! 18     2    MOT_R i16 motor command ·10000
//! 20     1    NSAMP u8 ADC samples averaged
//! 21     1    FLAGS u8 bit0 line lost, bit1 mark, bit2 battery low, bit3 command ack
//! 22     2    CRC16 CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over bytes 2..21
//! ```
//!
//! Versioning: the version is the pair (LEN, TYPE). A later version adds fields at the end of the
//! payload with a larger LEN; a version-1 reader decodes the first 18 bytes of any sensor frame
//! whose LEN ≥ 18 and whose CRC checks, and keeps the raw bytes.

/// First sync byte.
pub const SYNC0: u8 = 0xAA;
/// Second sync byte.
pub const SYNC1: u8 = 0x55;
/// Payload length (bytes after TYPE, before the CRC) of a version-1 sensor frame.
pub const LEN_V1: u8 = 18;
/// Largest LEN a parser accepts; anything above is a false sync.
pub const MAX_LEN: u8 = 64;
/// Bytes of a version-1 sensor frame.
pub const FRAME_BYTES: usize = 4 + LEN_V1 as usize + 2;
/// `LINE` value meaning "line lost".
pub const LINE_LOST: i16 = 0x7FFF;

/// Frame types.
pub mod kind {
    /// Robot → PC: one sample of the sensors and motor commands.
    pub const SENSOR: u8 = 0x01;
    /// Robot → PC: an event (track mark).
    pub const EVENT: u8 = 0x02;
    /// PC → robot: start.
    pub const START: u8 = 0x81;
    /// PC → robot: stop.
    pub const STOP: u8 = 0x82;
    /// PC → robot: calibrate the line sensors.
    pub const CALIBRATE: u8 = 0x83;
}

/// `FLAGS` bits.
pub mod flag {
    /// The line sensors lost the line.
    pub const LINE_LOST: u8 = 1 << 0;
    /// All reflectance sensors saw black: a track mark.
    pub const MARK: u8 = 1 << 1;
    /// Battery low.
    pub const BATTERY_LOW: u8 = 1 << 2;
    /// The robot acknowledges a command.
    pub const COMMAND_ACK: u8 = 1 << 3;
}

/// One decoded version-1 frame (sensor or event).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Frame {
    /// `TYPE`.
    pub kind: u8,
    /// Sequence number.
    pub seq: u16,
    /// Robot clock, milliseconds.
    pub t_ms: u32,
    /// Raw ADC readings of the two IR sensors.
    pub ir: [u16; 2],
    /// Line position ·10000 ([`LINE_LOST`] when lost).
    pub line: i16,
    /// Motor commands ·10000 (left, right).
    pub motor: [i16; 2],
    /// ADC samples averaged per reading.
    pub nsamp: u8,
    /// `FLAGS`.
    pub flags: u8,
}

impl Frame {
    /// Line position in [−1, 1], `None` when the line is lost.
    pub fn line_position(&self) -> Option<f64> {
        (self.line != LINE_LOST && self.flags & flag::LINE_LOST == 0)
            .then(|| self.line as f64 / 10_000.0)
    }

    /// Motor commands in [−1, 1] (left, right).
    pub fn motor_commands(&self) -> [f64; 2] {
        self.motor.map(|m| m as f64 / 10_000.0)
    }

    /// Robot time in seconds.
    pub fn time_s(&self) -> f64 {
        self.t_ms as f64 / 1000.0
    }

    /// The 24 bytes of the frame, CRC included.
    pub fn encode(&self) -> [u8; FRAME_BYTES] {
        let mut b = [0u8; FRAME_BYTES];
        b[0] = SYNC0;
        b[1] = SYNC1;
        b[2] = LEN_V1;
        b[3] = self.kind;
        b[4..6].copy_from_slice(&self.seq.to_le_bytes());
        b[6..10].copy_from_slice(&self.t_ms.to_le_bytes());
        b[10..12].copy_from_slice(&self.ir[0].to_le_bytes());
        b[12..14].copy_from_slice(&self.ir[1].to_le_bytes());
        b[14..16].copy_from_slice(&self.line.to_le_bytes());
        b[16..18].copy_from_slice(&self.motor[0].to_le_bytes());
        b[18..20].copy_from_slice(&self.motor[1].to_le_bytes());
        b[20] = self.nsamp;
        b[21] = self.flags;
        let crc = crc16(&b[2..22]);
        b[22..24].copy_from_slice(&crc.to_le_bytes());
        b
    }

    /// Decode a complete frame `bytes` (SYNC through CRC). Checks sync, LEN, CRC; decodes the
    /// version-1 fields of a frame with LEN ≥ 18. The error says what is wrong.
    pub fn decode(bytes: &[u8]) -> Result<Frame, FrameError> {
        if bytes.len() < 4 || bytes[0] != SYNC0 || bytes[1] != SYNC1 {
            return Err(FrameError::Sync);
        }
        let len = bytes[2];
        if len > MAX_LEN {
            return Err(FrameError::Length(len));
        }
        let total = 4 + len as usize + 2;
        if bytes.len() != total {
            return Err(FrameError::Truncated {
                have: bytes.len(),
                need: total,
            });
        }
        let want = u16::from_le_bytes([bytes[total - 2], bytes[total - 1]]);
        let got = crc16(&bytes[2..total - 2]);
        if want != got {
            return Err(FrameError::Crc { want, got });
        }
        if len < LEN_V1 {
            return Err(FrameError::Length(len));
        }
        let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
        let i16_at = |o: usize| i16::from_le_bytes([bytes[o], bytes[o + 1]]);
        Ok(Frame {
            kind: bytes[3],
            seq: u16_at(4),
            t_ms: u32::from_le_bytes([bytes[6], bytes[7], bytes[8], bytes[9]]),
            ir: [u16_at(10), u16_at(12)],
            line: i16_at(14),
            motor: [i16_at(16), i16_at(18)],
            nsamp: bytes[20],
            flags: bytes[21],
        })
    }
}

/// Why bytes are not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// Does not start with 0xAA 0x55.
    #[error("no sync bytes 0xAA 0x55")]
    Sync,
    /// LEN above 64, or below the version-1 payload.
    #[error("length byte {0} out of range (18..=64)")]
    Length(u8),
    /// Fewer or more bytes than LEN says.
    #[error("{have} bytes, the length byte says {need}")]
    Truncated {
        /// Bytes given.
        have: usize,
        /// Bytes the frame needs.
        need: usize,
    },
    /// CRC mismatch.
    #[error("CRC 0x{got:04x}, the frame says 0x{want:04x}")]
    Crc {
        /// CRC stored in the frame.
        want: u16,
        /// CRC of the bytes.
        got: u16,
    },
}

/// CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR
/// (check value of "123456789": 0x29B1).
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc16_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn encode_decode_round_trip_and_corruption() {
        let f = Frame {
            kind: kind::SENSOR,
            seq: 65535,
            t_ms: 123_456_789,
            ir: [40_000, 12],
            line: -9_999,
            motor: [5_000, -10_000],
            nsamp: 8,
            flags: flag::MARK,
        };
        let b = f.encode();
        assert_eq!(b.len(), 24);
        assert_eq!(Frame::decode(&b), Ok(f));
        for i in 2..24 {
            let mut c = b;
            c[i] ^= 0x10;
            assert!(Frame::decode(&c).is_err(), "byte {i} flipped");
        }
        assert_eq!(
            Frame::decode(&b[..20]).unwrap_err(),
            FrameError::Truncated { have: 20, need: 24 }
        );
    }
}
