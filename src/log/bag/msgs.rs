//! Decoding the few ROS messages a map needs, from both wire formats, without generated code.
//!
//! - ROS 1 serialisation: little-endian, no padding, strings and variable arrays prefixed by a
//!   `u32` count; `Header` has `seq`, `stamp` as two `u32`.
//! - ROS 2 CDR (XCDR1, what rmw writes into MCAP and `.db3`): a 4-byte encapsulation header (byte 1
//!   is 1 for little-endian, 0 for big-endian) then the fields, each primitive aligned to its size
//!   relative to the end of that header; strings carry their terminating NUL in the count;
//!   `Header` has no `seq`, `stamp` is `i32` seconds + `u32` nanoseconds.
//!
//! Every read is bounds-checked and every count is checked against the bytes left, so a corrupt
//! message is an error (the caller adds the file and message index), never a panic or a huge
//! allocation.

/// Which wire format a message is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wire {
    /// ROS 1 serialisation (`.bag`).
    Ros1,
    /// ROS 2 CDR (MCAP with `cdr` message encoding, `.db3` with `cdr` serialization).
    Cdr,
}

/// A bounds-checked reader over one message.
struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    /// CDR: where alignment is measured from (after the encapsulation header); `None` for ROS 1.
    align_base: Option<usize>,
    big_endian: bool,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Cursor<'a> {
    fn new(data: &'a [u8], wire: Wire) -> R<Self> {
        match wire {
            Wire::Ros1 => Ok(Cursor {
                data,
                pos: 0,
                align_base: None,
                big_endian: false,
            }),
            Wire::Cdr => {
                if data.len() < 4 {
                    return Err(format!(
                        "{} bytes: too short for a CDR encapsulation header",
                        data.len()
                    ));
                }
                let big_endian = match (data[0], data[1]) {
                    (0, 1) => false,
                    (0, 0) => true,
                    (a, b) => {
                        return Err(format!(
                            "CDR encapsulation {a:#04x} {b:#04x} is not plain CDR (XCDR1)"
                        ));
                    }
                };
                Ok(Cursor {
                    data,
                    pos: 4,
                    align_base: Some(4),
                    big_endian,
                })
            }
        }
    }

    fn align(&mut self, n: usize) {
        if let Some(base) = self.align_base {
            let off = self.pos - base;
            self.pos += (n - off % n) % n;
        }
    }

    fn take(&mut self, n: usize, what: &str) -> R<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(format!(
                "message ends inside {what} (needs {n} bytes at byte {} of {})",
                self.pos,
                self.data.len()
            )),
        }
    }

    fn bytes<const N: usize>(&mut self, what: &str) -> R<[u8; N]> {
        self.align(N);
        let mut b: [u8; N] = self.take(N, what)?.try_into().expect("N bytes taken");
        if self.big_endian {
            b.reverse();
        }
        Ok(b)
    }

    fn u32(&mut self, what: &str) -> R<u32> {
        Ok(u32::from_le_bytes(self.bytes::<4>(what)?))
    }
    fn i32(&mut self, what: &str) -> R<i32> {
        Ok(i32::from_le_bytes(self.bytes::<4>(what)?))
    }
    fn f32(&mut self, what: &str) -> R<f32> {
        Ok(f32::from_le_bytes(self.bytes::<4>(what)?))
    }
    fn f64(&mut self, what: &str) -> R<f64> {
        Ok(f64::from_le_bytes(self.bytes::<8>(what)?))
    }

    /// A count of `elem`-byte elements that must fit in what is left.
    fn count(&mut self, what: &str, elem: usize) -> R<usize> {
        let n = self.u32(what)? as usize;
        let left = self.data.len() - self.pos;
        if n.saturating_mul(elem.max(1)) > left {
            return Err(format!(
                "{what} says {n} elements but only {left} bytes are left"
            ));
        }
        Ok(n)
    }

    fn string(&mut self, what: &str) -> R<String> {
        let n = self.count(what, 1)?;
        let mut s = self.take(n, what)?;
        if self.align_base.is_some() {
            // CDR counts the terminating NUL.
            match s.split_last() {
                Some((0, head)) => s = head,
                _ => return Err(format!("{what}: CDR string without its terminating NUL")),
            }
        }
        String::from_utf8(s.to_vec()).map_err(|_| format!("{what} is not UTF-8"))
    }

    fn f32_seq(&mut self, what: &str) -> R<Vec<f32>> {
        let n = self.count(what, 4)?;
        (0..n).map(|_| self.f32(what)).collect()
    }
}

/// A ROS time stamp in nanoseconds since the epoch (negative ROS 2 seconds are refused).
fn stamp_ns(sec: i64, nsec: u32) -> R<i64> {
    if nsec >= 1_000_000_000 {
        return Err(format!("stamp nanoseconds {nsec} are not below 10⁹"));
    }
    sec.checked_mul(1_000_000_000)
        .and_then(|s| s.checked_add(nsec as i64))
        .ok_or_else(|| format!("stamp {sec} s does not fit in 64-bit nanoseconds"))
}

/// `std_msgs/Header`: (stamp in ns, frame_id).
fn header(c: &mut Cursor<'_>) -> R<(i64, String)> {
    let sec = if c.align_base.is_none() {
        c.u32("header.seq")?;
        c.u32("header.stamp.sec")? as i64
    } else {
        c.i32("header.stamp.sec")? as i64
    };
    let nsec = c.u32("header.stamp.nsec")?;
    let frame = c.string("header.frame_id")?;
    Ok((stamp_ns(sec, nsec)?, frame))
}

/// A rigid transform in 3-D: translation and unit quaternion `(x, y, z, w)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Translation, metres.
    pub translation: [f64; 3],
    /// Rotation as a quaternion `(x, y, z, w)`, as the message stored it (normalised on use).
    pub rotation: [f64; 4],
}

impl Transform {
    fn read(c: &mut Cursor<'_>, what: &str) -> R<Self> {
        let mut t = [0.0; 3];
        for v in &mut t {
            *v = c.f64(what)?;
        }
        let mut q = [0.0; 4];
        for v in &mut q {
            *v = c.f64(what)?;
        }
        Ok(Transform {
            translation: t,
            rotation: q,
        })
    }
}

/// `sensor_msgs/LaserScan` (or the first echo of `MultiEchoLaserScan`).
#[derive(Debug, Clone, PartialEq)]
pub struct LaserScan {
    /// Header stamp, ns.
    pub stamp_ns: i64,
    /// Header frame: the laser's.
    pub frame_id: String,
    /// Angle of the first beam, rad.
    pub angle_min: f32,
    /// Angle between beams, rad.
    pub angle_increment: f32,
    /// Shortest valid range, m.
    pub range_min: f32,
    /// Longest valid range, m.
    pub range_max: f32,
    /// Ranges as sent (NaN, ±inf and out-of-band values included; see `reader`).
    pub ranges: Vec<f32>,
}

/// One `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct StampedTransform {
    /// Stamp, ns.
    pub stamp_ns: i64,
    /// Parent frame.
    pub parent: String,
    /// Child frame.
    pub child: String,
    /// Child's pose in the parent frame.
    pub transform: Transform,
}

/// A pose message (`nav_msgs/Odometry`, `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped`).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseMsg {
    /// Stamp, ns.
    pub stamp_ns: i64,
    /// Frame the pose is given in.
    pub frame_id: String,
    /// Frame whose pose it is (`Odometry.child_frame_id`; `None` for the pose messages).
    pub child_frame_id: Option<String>,
    /// The pose.
    pub pose: Transform,
    /// Row-major 6×6 covariance of (x, y, z, roll, pitch, yaw), when the message has one.
    pub covariance: Option<[f64; 36]>,
}

/// The message types the bag reader decodes, by their ROS 1 name (`pkg/Type`; ROS 2's
/// `pkg/msg/Type` is normalised to it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// `sensor_msgs/LaserScan`.
    LaserScan,
    /// `sensor_msgs/MultiEchoLaserScan` (first echo used).
    MultiEchoLaserScan,
    /// `tf2_msgs/TFMessage` or ROS 1's `tf/tfMessage`.
    Tf,
    /// `nav_msgs/Odometry`.
    Odometry,
    /// `geometry_msgs/PoseStamped`.
    PoseStamped,
    /// `geometry_msgs/PoseWithCovarianceStamped`.
    PoseWithCovarianceStamped,
}

impl Kind {
    /// The kind of a type name, ROS 1 (`sensor_msgs/LaserScan`) or ROS 2 (`sensor_msgs/msg/LaserScan`).
    pub fn of(type_name: &str) -> Option<Kind> {
        Some(match normalise_type(type_name).as_str() {
            "sensor_msgs/LaserScan" => Kind::LaserScan,
            "sensor_msgs/MultiEchoLaserScan" => Kind::MultiEchoLaserScan,
            "tf2_msgs/TFMessage" | "tf/tfMessage" => Kind::Tf,
            "nav_msgs/Odometry" => Kind::Odometry,
            "geometry_msgs/PoseStamped" => Kind::PoseStamped,
            "geometry_msgs/PoseWithCovarianceStamped" => Kind::PoseWithCovarianceStamped,
            _ => return None,
        })
    }

    /// Is it a scan type?
    pub fn is_scan(self) -> bool {
        matches!(self, Kind::LaserScan | Kind::MultiEchoLaserScan)
    }

    /// Is it a pose type (`--pose-source odom:` / `pose:`)?
    pub fn is_pose(self) -> bool {
        matches!(
            self,
            Kind::Odometry | Kind::PoseStamped | Kind::PoseWithCovarianceStamped
        )
    }
}

/// `pkg/msg/Type` → `pkg/Type`.
pub fn normalise_type(t: &str) -> String {
    t.replacen("/msg/", "/", 1)
}

/// Decode a `LaserScan` or `MultiEchoLaserScan` (first echo of each beam; a beam with no echo
/// reads as +inf, no return).
pub fn laser_scan(data: &[u8], wire: Wire, kind: Kind) -> R<LaserScan> {
    let mut c = Cursor::new(data, wire)?;
    let (stamp_ns, frame_id) = header(&mut c)?;
    let angle_min = c.f32("angle_min")?;
    c.f32("angle_max")?;
    let angle_increment = c.f32("angle_increment")?;
    c.f32("time_increment")?;
    c.f32("scan_time")?;
    let range_min = c.f32("range_min")?;
    let range_max = c.f32("range_max")?;
    let ranges = if kind == Kind::MultiEchoLaserScan {
        // LaserEcho[]: each a float32[] of echoes.
        let n = c.count("ranges", 4)?;
        let mut r = Vec::with_capacity(n);
        for _ in 0..n {
            let echoes = c.f32_seq("ranges[i].echoes")?;
            r.push(echoes.first().copied().unwrap_or(f32::INFINITY));
        }
        r
    } else {
        c.f32_seq("ranges")?
    };
    Ok(LaserScan {
        stamp_ns,
        frame_id,
        angle_min,
        angle_increment,
        range_min,
        range_max,
        ranges,
    })
}

/// Decode a `TFMessage` (`tf2_msgs` or ROS 1 `tf`: the same layout).
pub fn tf_message(data: &[u8], wire: Wire) -> R<Vec<StampedTransform>> {
    let mut c = Cursor::new(data, wire)?;
    // Each TransformStamped is at least a header (12 B in ROS 1) and 7 f64: 56 B of floats.
    let n = c.count("transforms", 56)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let (stamp_ns, parent) = header(&mut c)?;
        let child = c.string("child_frame_id")?;
        let transform = Transform::read(&mut c, "transform")?;
        out.push(StampedTransform {
            stamp_ns,
            parent,
            child,
            transform,
        });
    }
    Ok(out)
}

/// Decode an `Odometry`, `PoseStamped` or `PoseWithCovarianceStamped`.
pub fn pose_message(data: &[u8], wire: Wire, kind: Kind) -> R<PoseMsg> {
    let mut c = Cursor::new(data, wire)?;
    let (stamp_ns, frame_id) = header(&mut c)?;
    let child_frame_id = match kind {
        Kind::Odometry => Some(c.string("child_frame_id")?),
        _ => None,
    };
    let pose = Transform::read(&mut c, "pose")?;
    let covariance = match kind {
        Kind::PoseStamped => None,
        _ => {
            let mut cov = [0.0; 36];
            for v in &mut cov {
                *v = c.f64("pose.covariance")?;
            }
            Some(cov)
        }
    };
    Ok(PoseMsg {
        stamp_ns,
        frame_id,
        child_frame_id,
        pose,
        covariance,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A message writer for tests, in either wire format.
    pub(crate) struct Writer {
        pub(crate) buf: Vec<u8>,
        wire: Wire,
    }

    impl Writer {
        pub(crate) fn new(wire: Wire) -> Self {
            Writer {
                buf: if wire == Wire::Cdr {
                    vec![0, 1, 0, 0]
                } else {
                    Vec::new()
                },
                wire,
            }
        }
        fn align(&mut self, n: usize) {
            if self.wire == Wire::Cdr {
                while !(self.buf.len() - 4).is_multiple_of(n) {
                    self.buf.push(0);
                }
            }
        }
        pub(crate) fn u32(&mut self, v: u32) -> &mut Self {
            self.align(4);
            self.buf.extend_from_slice(&v.to_le_bytes());
            self
        }
        pub(crate) fn f32(&mut self, v: f32) -> &mut Self {
            self.align(4);
            self.buf.extend_from_slice(&v.to_le_bytes());
            self
        }
        pub(crate) fn f64(&mut self, v: f64) -> &mut Self {
            self.align(8);
            self.buf.extend_from_slice(&v.to_le_bytes());
            self
        }
        pub(crate) fn string(&mut self, s: &str) -> &mut Self {
            let nul = usize::from(self.wire == Wire::Cdr);
            self.u32((s.len() + nul) as u32);
            self.buf.extend_from_slice(s.as_bytes());
            if nul == 1 {
                self.buf.push(0);
            }
            self
        }
        pub(crate) fn header(&mut self, sec: u32, nsec: u32, frame: &str) -> &mut Self {
            if self.wire == Wire::Ros1 {
                self.u32(7);
            }
            self.u32(sec).u32(nsec).string(frame)
        }
        pub(crate) fn transform(&mut self, t: [f64; 3], q: [f64; 4]) -> &mut Self {
            for v in t.into_iter().chain(q) {
                self.f64(v);
            }
            self
        }
        pub(crate) fn laser_scan(
            &mut self,
            sec: u32,
            frame: &str,
            angles: (f32, f32),
            range_max: f32,
            ranges: &[f32],
        ) -> &mut Self {
            self.header(sec, 0, frame)
                .f32(angles.0)
                .f32(angles.0 + angles.1 * (ranges.len() as f32 - 1.0))
                .f32(angles.1)
                .f32(0.0)
                .f32(0.0)
                .f32(0.0)
                .f32(range_max)
                .u32(ranges.len() as u32);
            for &r in ranges {
                self.f32(r);
            }
            self.u32(0)
        }
    }

    #[test]
    fn both_wire_formats_decode_the_same_scan_tf_and_odometry() {
        for wire in [Wire::Ros1, Wire::Cdr] {
            let mut w = Writer::new(wire);
            w.laser_scan(12, "laser", (-1.5, 0.5), 30.0, &[1.0, 2.5, f32::INFINITY]);
            let s = laser_scan(&w.buf, wire, Kind::LaserScan).unwrap();
            assert_eq!(s.stamp_ns, 12_000_000_000, "{wire:?}");
            assert_eq!(
                (s.frame_id.as_str(), s.angle_min, s.angle_increment),
                ("laser", -1.5, 0.5)
            );
            assert_eq!(s.range_max, 30.0);
            assert_eq!(s.ranges, vec![1.0, 2.5, f32::INFINITY]);

            let mut w = Writer::new(wire);
            w.u32(2);
            w.header(3, 5, "map")
                .string("odom")
                .transform([1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0]);
            w.header(3, 5, "odom")
                .string("base_link")
                .transform([0.5, 0.0, 0.0], [0.0, 0.0, 0.1, 0.99]);
            let t = tf_message(&w.buf, wire).unwrap();
            assert_eq!(t.len(), 2);
            assert_eq!(
                (t[1].parent.as_str(), t[1].child.as_str()),
                ("odom", "base_link")
            );
            assert_eq!(t[0].stamp_ns, 3_000_000_005);
            assert_eq!(t[1].transform.rotation, [0.0, 0.0, 0.1, 0.99]);

            let mut w = Writer::new(wire);
            w.header(4, 0, "odom")
                .string("base_link")
                .transform([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0]);
            for i in 0..36 {
                w.f64(i as f64);
            }
            let o = pose_message(&w.buf, wire, Kind::Odometry).unwrap();
            assert_eq!(o.child_frame_id.as_deref(), Some("base_link"));
            assert_eq!(o.pose.translation, [1.0, 2.0, 3.0]);
            assert_eq!(o.covariance.unwrap()[35], 35.0);
        }
    }

    #[test]
    fn corrupt_messages_are_errors_not_panics() {
        for wire in [Wire::Ros1, Wire::Cdr] {
            let mut w = Writer::new(wire);
            w.laser_scan(1, "laser", (-1.0, 0.1), 10.0, &[1.0; 20]);
            let good = w.buf.clone();
            // Every truncation into the fields read is an error (the trailing intensities are
            // not read).
            for n in 0..good.len() - 4 {
                assert!(
                    laser_scan(&good[..n], wire, Kind::LaserScan).is_err(),
                    "{wire:?} cut at {n}"
                );
            }
            // A huge count is refused before allocating.
            let mut bad = good.clone();
            let at = bad.len() - 4 - 20 * 4 - 4; // the ranges count
            bad[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
            let e = laser_scan(&bad, wire, Kind::LaserScan).unwrap_err();
            assert!(e.contains("ranges says 4294967295 elements"), "{e}");
            assert!(tf_message(&[0xff; 3], wire).is_err());
        }
        let e = laser_scan(&[1, 2, 0, 0, 0, 0], Wire::Cdr, Kind::LaserScan).unwrap_err();
        assert!(e.contains("encapsulation"), "{e}");
    }

    #[test]
    fn type_names_of_both_ros_versions() {
        assert_eq!(Kind::of("sensor_msgs/msg/LaserScan"), Some(Kind::LaserScan));
        assert_eq!(Kind::of("sensor_msgs/LaserScan"), Some(Kind::LaserScan));
        assert_eq!(Kind::of("tf/tfMessage"), Some(Kind::Tf));
        assert_eq!(Kind::of("tf2_msgs/msg/TFMessage"), Some(Kind::Tf));
        assert_eq!(Kind::of("std_msgs/msg/String"), None);
    }
}
