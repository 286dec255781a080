//! The one record every reader produces and every method consumes: a range scan with its pose.

/// A planar pose: position in metres, heading in radians (counter-clockwise, world frame).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    /// x in metres.
    pub x: f64,
    /// y in metres.
    pub y: f64,
    /// Heading in radians.
    pub theta: f64,
}

impl Pose2 {
    /// A pose from its parts.
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Pose2 { x, y, theta }
    }
    /// `self ⊕ rel`: the pose `rel` (given in the frame of `self`) in the world frame.
    pub fn compose(&self, rel: &Pose2) -> Pose2 {
        let (s, c) = self.theta.sin_cos();
        Pose2 {
            x: self.x + c * rel.x - s * rel.y,
            y: self.y + s * rel.x + c * rel.y,
            theta: wrap_angle(self.theta + rel.theta),
        }
    }
}

/// Wrap an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut w = a.rem_euclid(tau);
    if w > std::f64::consts::PI {
        w -= tau;
    }
    w
}

/// One range scan: where the sensor was and what each beam measured.
///
/// Ranges are kept as the log stored them; which of them are "no return" is decided by the evidence
/// stage from [`Scan::sensor_max`] and the user's `--max-range` (see `evidence::BeamModel`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Scan {
    /// Position in the source: 1-based line of a text log, record index of a `.fmlog`.
    pub source_line: u64,
    /// Timestamp in seconds (as logged; some logs have useless timestamps, so order is by line).
    pub timestamp: f64,
    /// Pose of the sensor in the world frame (robot pose ⊕ sensor offset, already composed).
    pub sensor_pose: Pose2,
    /// Optional 3×3 row-major covariance of the pose (x, y, θ), for mapping under pose uncertainty.
    pub pose_cov: Option<[f64; 9]>,
    /// Angle of beam 0 relative to the sensor heading, radians.
    pub angle_start: f64,
    /// Angle between consecutive beams, radians (counter-clockwise positive).
    pub angle_step: f64,
    /// The sensor's own maximum range if the log states one (ROBOTLASER1); readings at or above it
    /// are "no hit".
    pub sensor_max: Option<f32>,
    /// Ranges in metres, beam `i` at `angle_start + i·angle_step`. Finite and ≥ 0 (readers reject others).
    pub ranges: Vec<f32>,
}

impl Scan {
    /// World-frame angle of beam `i`.
    pub fn beam_angle(&self, i: usize) -> f64 {
        self.sensor_pose.theta + self.angle_start + self.angle_step * i as f64
    }
}
