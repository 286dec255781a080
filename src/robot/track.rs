//! The known world of the robot experiments (docs/methods.md I.4, J.3; the thesis's Figs. 6.6
//! "Track and its size" and 6.9 "Coordinates of the track"): the black line the robot follows, the
//! cross marks on it, the walls the IR sensors see, the robot's nominal parameters, the IR mounts
//! and curve, and the grid of maps made there. Stored as TOML (`version = 1`).
//!
//! # The line
//!
//! A start pose `(x, y, heading)` and a closed chain of pieces, each starting where the previous
//! one ends: `Straight { length }` and `Arc { radius, angle }` (angle signed, left turns
//! positive). Arc length `s` runs from 0 at the start pose to [`Line::length`] back at it. A track
//! whose chain does not end within 1 mm and 0.01 rad of its start is refused.
//!
//! # The builtin arena ([`Track::builtin`])
//!
//! ```text
//!  y=0.6   ┌───────────────────────█B█────────┐        line: a stadium 1.2 m × 0.8 m, run
//!         /        ___________________        \       counter-clockwise: straights of 0.4 m
//!  y=0.25 │      /    █C█              \      │       at y = ±0.4 (x ∈ [−0.2, 0.2]) and
//!         │     │ ┌──────────────────┐  │     │       semicircles of radius 0.4 m about
//!         │     │ │   island         │  │    █D      (±0.2, 0); start (−0.2, −0.4), heading 0
//!         │     │ └──────────────────┘  │     │       (east); 0.8 + 0.8π ≈ 3.313 m a lap.
//!  y=−0.25│      \______x_____________/       │       x: cross marks at s = 0.2 (bottom
//!          \                                  /       straight) and s = 0.6 + 0.4π (top).
//!  y=−0.6   └────────█A█──────────────────────┘
//!         x=−0.8                             x=0.8
//! ```
//!
//! * Outer wall: an octagon, the rectangle `[−0.8, 0.8] × [−0.6, 0.6]` with its corners cut by
//!   45° chamfers from `(±0.45, ±0.6)` to `(±0.8, ±0.25)`: 0.2 m outside the straights and the
//!   arcs' apexes, about 0.2 m outside the arcs' 45° points.
//! * Island: the rectangle `[−0.35, 0.35] × [−0.2, 0.2]`, 0.2 m inside the straights and 0.25 m
//!   inside the arcs' apexes.
//! * Boxes on the walls: A `[−0.10, 0.00] × [−0.60, −0.52]` (south wall), B `[0.10, 0.25] × [0.50,
//!   0.60]` (north wall), C `[−0.15, −0.05] × [0.20, 0.26]` (on the island's north side), D
//!   `[0.72, 0.80] × [−0.10, 0.05]` (east wall). Every wall face the sensors look at lies
//!   0.1–0.25 m from the line, inside the 0.04–0.30 m range of a GP2Y0A41-type sensor.
//! * Grid: 0.01 m cells over `[−0.9, −0.7, 0.9, 0.7]`.

use std::path::Path;

use super::ir::IrCurve;
use crate::error::{Error, Location, Result};
use crate::grid::GridGeometry;

/// The only file version this build reads and writes.
pub const TRACK_VERSION: u32 = 1;

/// Largest distance (m) between the end and the start of the line for it to count as closed.
pub const CLOSE_TOL_POS: f64 = 1e-3;

/// Largest heading difference (rad) between the end and the start of the line.
pub const CLOSE_TOL_HEADING: f64 = 0.01;

/// The known world: line, marks, walls, robot, IR sensors, map grid.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Track {
    /// File version, [`TRACK_VERSION`].
    pub version: u32,
    /// The black line the robot follows.
    pub line: Line,
    /// Arc lengths (m, in `[0, line length)`) of the cross marks on the line (I.4.3).
    #[serde(default)]
    pub marks: Vec<f64>,
    /// Wall segments `[x0, y0, x1, y1]` (m): what the IR sensors see.
    #[serde(default)]
    pub walls: Vec<[f64; 4]>,
    /// Nominal robot parameters.
    #[serde(default)]
    pub robot: RobotParams,
    /// The IR sensors.
    #[serde(default)]
    pub ir: IrConfig,
    /// The grid of maps of this arena.
    #[serde(default)]
    pub grid: GridSpec,
}

/// The line: a start pose and a closed chain of pieces.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Line {
    /// Start pose `[x, y, heading]` (m, m, rad): arc length 0.
    pub start: [f64; 3],
    /// The pieces, in driving order.
    pub pieces: Vec<Piece>,
}

/// One piece of the line. TOML: `{ kind = "straight", length = 0.4 }`,
/// `{ kind = "arc", radius = 0.4, angle = 3.14159 }`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Piece {
    /// A straight segment of `length` metres.
    Straight {
        /// Metres, > 0.
        length: f64,
    },
    /// A circular arc of `radius` metres turning by `angle` radians (left positive).
    Arc {
        /// Metres, > 0.
        radius: f64,
        /// Radians, non-zero, `|angle| ≤ 2π`.
        angle: f64,
    },
}

impl Piece {
    /// Arc length of the piece (m).
    pub fn length(&self) -> f64 {
        match *self {
            Piece::Straight { length } => length,
            Piece::Arc { radius, angle } => radius * angle.abs(),
        }
    }

    /// The pose `u` metres along the piece from its start pose `p`.
    fn pose_at(&self, p: [f64; 3], u: f64) -> [f64; 3] {
        let [x, y, h] = p;
        match *self {
            Piece::Straight { .. } => [x + u * h.cos(), y + u * h.sin(), h],
            Piece::Arc { radius, angle } => {
                let sg = angle.signum();
                let (cx, cy) = arc_centre(p, radius, sg);
                let hu = h + sg * u / radius;
                [
                    cx + sg * radius * hu.sin(),
                    cy - sg * radius * hu.cos(),
                    wrap(hu),
                ]
            }
        }
    }

    /// The point of the piece (start pose `p`) closest to `q`: `(u, point, heading)`.
    fn closest(&self, p: [f64; 3], q: [f64; 2]) -> (f64, [f64; 2], f64) {
        let len = self.length();
        match *self {
            Piece::Straight { .. } => {
                let (c, s) = (p[2].cos(), p[2].sin());
                let u = ((q[0] - p[0]) * c + (q[1] - p[1]) * s).clamp(0.0, len);
                (u, [p[0] + u * c, p[1] + u * s], wrap(p[2]))
            }
            Piece::Arc { radius, angle } => {
                let sg = angle.signum();
                let (cx, cy) = arc_centre(p, radius, sg);
                let end = self.pose_at(p, len);
                let d2 = |a: [f64; 3]| (a[0] - q[0]).powi(2) + (a[1] - q[1]).powi(2);
                let mut best = if d2(p) <= d2(end) {
                    (0.0, p)
                } else {
                    (len, end)
                };
                let (dx, dy) = (q[0] - cx, q[1] - cy);
                if dx.hypot(dy) > 1e-12 {
                    // The radial direction at heading h(u) is h(u) − sg·π/2, so the foot of `q`
                    // has heading β + sg·π/2 and lies Δ = sg·(h(u) − h) radians along.
                    let beta = dy.atan2(dx);
                    let delta = (sg * (beta + sg * std::f64::consts::FRAC_PI_2 - p[2]))
                        .rem_euclid(std::f64::consts::TAU);
                    if delta <= angle.abs() {
                        let u = radius * delta;
                        let a = self.pose_at(p, u);
                        if d2(a) < d2(best.1) {
                            best = (u, a);
                        }
                    }
                }
                (best.0, [best.1[0], best.1[1]], best.1[2])
            }
        }
    }
}

/// Centre of an arc of `radius` starting at pose `p`, turning to side `sg` (+1 left, −1 right).
fn arc_centre(p: [f64; 3], radius: f64, sg: f64) -> (f64, f64) {
    (
        p[0] - sg * radius * p[2].sin(),
        p[1] + sg * radius * p[2].cos(),
    )
}

/// Angle wrapped to `(−π, π]`.
fn wrap(a: f64) -> f64 {
    super::ukf::wrap_angle(a)
}

/// The closest point of the line to a query point ([`Line::closest`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closest {
    /// The point of the line (m).
    pub point: [f64; 2],
    /// Its arc length (m, in `[0, length)`).
    pub s: f64,
    /// The line's heading there (rad, direction of travel).
    pub heading: f64,
    /// Signed lateral offset of the query point from the line (m): `(p − point)·(−sin ψ, cos ψ)`
    /// with ψ = `heading`, positive when the point lies left of the direction of travel.
    pub offset: f64,
}

impl Line {
    /// Total arc length (m).
    pub fn length(&self) -> f64 {
        self.pieces.iter().map(Piece::length).sum()
    }

    /// Start pose of each piece and the end pose of the last.
    fn piece_starts(&self) -> Vec<[f64; 3]> {
        let mut out = Vec::with_capacity(self.pieces.len() + 1);
        let mut p = self.start;
        out.push(p);
        for piece in &self.pieces {
            p = piece.pose_at(p, piece.length());
            out.push(p);
        }
        out
    }

    /// The pose `[x, y, heading]` at arc length `s` (taken modulo the length).
    pub fn pose_at(&self, s: f64) -> [f64; 3] {
        let total = self.length();
        let mut s = if total > 0.0 {
            s.rem_euclid(total)
        } else {
            0.0
        };
        let mut p = self.start;
        for piece in &self.pieces {
            let len = piece.length();
            if s <= len {
                return piece.pose_at(p, s);
            }
            s -= len;
            p = piece.pose_at(p, len);
        }
        p
    }

    /// The point of the line closest to `p` (exact for segments and arcs).
    pub fn closest(&self, p: [f64; 2]) -> Closest {
        let total = self.length();
        let mut start = self.start;
        let mut s0 = 0.0;
        let mut best: Option<(f64, f64, [f64; 2], f64)> = None;
        for piece in &self.pieces {
            let (u, q, h) = piece.closest(start, p);
            let d2 = (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
            if best.is_none_or(|b| d2 < b.0) {
                best = Some((d2, s0 + u, q, h));
            }
            s0 += piece.length();
            start = piece.pose_at(start, piece.length());
        }
        let (_, s, point, heading) = best.unwrap_or((0.0, 0.0, [start[0], start[1]], start[2]));
        let s = if total > 0.0 && s >= total {
            s - total
        } else {
            s
        };
        let offset = (p[0] - point[0]) * -heading.sin() + (p[1] - point[1]) * heading.cos();
        Closest {
            point,
            s,
            heading,
            offset,
        }
    }

    /// Why the line is unusable, if it is: no pieces, bad numbers, or not closed.
    pub fn check(&self) -> std::result::Result<(), String> {
        if !self.start.iter().all(|v| v.is_finite()) {
            return Err(format!("line start {:?} must be finite", self.start));
        }
        if self.pieces.is_empty() {
            return Err("the line has no pieces".into());
        }
        for (i, p) in self.pieces.iter().enumerate() {
            match *p {
                Piece::Straight { length } => {
                    if !(length.is_finite() && length > 0.0) {
                        return Err(format!("piece {i}: straight length {length} must be > 0"));
                    }
                }
                Piece::Arc { radius, angle } => {
                    if !(radius.is_finite() && radius > 0.0) {
                        return Err(format!("piece {i}: arc radius {radius} must be > 0"));
                    }
                    if !(angle.is_finite()
                        && angle != 0.0
                        && angle.abs() <= std::f64::consts::TAU + 1e-9)
                    {
                        return Err(format!(
                            "piece {i}: arc angle {angle} must be non-zero and at most 2π in size"
                        ));
                    }
                }
            }
        }
        let end = *self.piece_starts().last().expect("start pushed");
        let gap = (end[0] - self.start[0]).hypot(end[1] - self.start[1]);
        let turn = wrap(end[2] - self.start[2]).abs();
        if gap > CLOSE_TOL_POS || turn > CLOSE_TOL_HEADING {
            return Err(format!(
                "the line does not close: it ends at ({:.4}, {:.4}, heading {:.4} rad), \
                 {:.1} mm and {:.4} rad away from its start ({:.4}, {:.4}, heading {:.4} rad); \
                 the tolerance is {} mm and {} rad",
                end[0],
                end[1],
                end[2],
                gap * 1e3,
                turn,
                self.start[0],
                self.start[1],
                self.start[2],
                CLOSE_TOL_POS * 1e3,
                CLOSE_TOL_HEADING
            ));
        }
        Ok(())
    }
}

/// Nominal robot parameters (what the localiser assumes; the simulator's true ones differ).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotParams {
    /// Distance between the wheels' contact centres (m).
    pub wheel_base: f64,
    /// Left wheel speed per unit motor command (m/s).
    pub k_l: f64,
    /// Right wheel speed per unit motor command (m/s).
    pub k_r: f64,
    /// Distance of the line-sensor array centre ahead of the axle (m).
    pub d_s: f64,
    /// Half-width of the line-sensor array (m): `line_position·w_half` is the lateral offset of the
    /// line from the array centre, positive to the left.
    pub w_half: f64,
    /// Frame period (s).
    pub frame_period: f64,
}

impl Default for RobotParams {
    fn default() -> Self {
        RobotParams {
            wheel_base: 0.0935,
            k_l: 0.8,
            k_r: 0.8,
            d_s: 0.03,
            w_half: 0.02,
            frame_period: 0.02,
        }
    }
}

/// Pose of an IR sensor in the robot frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IrMount {
    /// Forward (m).
    pub x: f64,
    /// Left (m).
    pub y: f64,
    /// Direction of the beam relative to the heading (rad, left positive).
    pub phi: f64,
}

impl IrMount {
    /// The sensor's position and beam direction in the world for the robot at `x = (x, y, θ)`:
    /// the one composition the simulator and the localiser share.
    pub fn world_pose(&self, x: &[f64; 3]) -> ([f64; 2], f64) {
        let (c, s) = (x[2].cos(), x[2].sin());
        (
            [
                x[0] + self.x * c - self.y * s,
                x[1] + self.x * s + self.y * c,
            ],
            x[2] + self.phi,
        )
    }
}

/// The two IR sensors: mounts (IR0, IR1) and the calibration curve.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IrConfig {
    /// IR0 and IR1. Default: IR0 at `(0, 0.03)` looking left (+π/2), IR1 at `(0, −0.03)` looking
    /// right (−π/2).
    #[serde(default = "default_mounts")]
    pub mounts: [IrMount; 2],
    /// The voltage–distance curve and noise (default [`IrCurve::gp2y0a41`]).
    #[serde(default = "IrCurve::gp2y0a41")]
    pub curve: IrCurve,
}

fn default_mounts() -> [IrMount; 2] {
    [
        IrMount {
            x: 0.0,
            y: 0.03,
            phi: std::f64::consts::FRAC_PI_2,
        },
        IrMount {
            x: 0.0,
            y: -0.03,
            phi: -std::f64::consts::FRAC_PI_2,
        },
    ]
}

impl Default for IrConfig {
    fn default() -> Self {
        IrConfig {
            mounts: default_mounts(),
            curve: IrCurve::gp2y0a41(),
        }
    }
}

/// The grid of maps of the arena.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridSpec {
    /// Cell side (m).
    pub resolution: f64,
    /// `[min_x, min_y, max_x, max_y]` (m); the grid is `GridGeometry::covering` these, the same
    /// as `map static --bounds … --resolution …` makes.
    pub bounds: [f64; 4],
    /// Thickness of a rasterised wall in the truth (m; default one cell): cells whose centre lies
    /// within half of it of a wall segment are occupied.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wall_thickness: Option<f64>,
}

impl Default for GridSpec {
    fn default() -> Self {
        GridSpec {
            resolution: 0.01,
            bounds: [-0.9, -0.7, 0.9, 0.7],
            wall_thickness: None,
        }
    }
}

impl GridSpec {
    /// The grid geometry.
    pub fn geometry(&self) -> Result<GridGeometry> {
        let [x0, y0, x1, y1] = self.bounds;
        GridGeometry::covering(x0, y0, x1, y1, self.resolution)
    }
}

/// Distance from `p` to segment `w = [x0, y0, x1, y1]`.
fn segment_distance(p: [f64; 2], w: &[f64; 4]) -> f64 {
    let (dx, dy) = (w[2] - w[0], w[3] - w[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - w[0]) * dx + (p[1] - w[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - w[0] - t * dx).hypot(p[1] - w[1] - t * dy)
}

/// The walls of an axis-aligned box `[x0, x1] × [y0, y1]`.
fn box_walls(x0: f64, y0: f64, x1: f64, y1: f64) -> [[f64; 4]; 4] {
    [
        [x0, y0, x1, y0],
        [x1, y0, x1, y1],
        [x1, y1, x0, y1],
        [x0, y1, x0, y0],
    ]
}

/// A closed polygon's walls.
fn polygon_walls(v: &[[f64; 2]]) -> Vec<[f64; 4]> {
    (0..v.len())
        .map(|i| {
            let (a, b) = (v[i], v[(i + 1) % v.len()]);
            [a[0], a[1], b[0], b[1]]
        })
        .collect()
}

impl Track {
    /// The builtin arena (see the module docs for its geometry).
    pub fn builtin() -> Track {
        use std::f64::consts::PI;
        let line = Line {
            start: [-0.2, -0.4, 0.0],
            pieces: vec![
                Piece::Straight { length: 0.4 },
                Piece::Arc {
                    radius: 0.4,
                    angle: PI,
                },
                Piece::Straight { length: 0.4 },
                Piece::Arc {
                    radius: 0.4,
                    angle: PI,
                },
            ],
        };
        let mut walls = polygon_walls(&[
            [-0.45, -0.6],
            [0.45, -0.6],
            [0.8, -0.25],
            [0.8, 0.25],
            [0.45, 0.6],
            [-0.45, 0.6],
            [-0.8, 0.25],
            [-0.8, -0.25],
        ]);
        walls.extend(box_walls(-0.35, -0.2, 0.35, 0.2));
        walls.extend(box_walls(-0.10, -0.60, 0.00, -0.52));
        walls.extend(box_walls(0.10, 0.50, 0.25, 0.60));
        walls.extend(box_walls(-0.15, 0.20, -0.05, 0.26));
        walls.extend(box_walls(0.72, -0.10, 0.80, 0.05));
        Track {
            version: TRACK_VERSION,
            marks: vec![0.2, 0.6 + 0.4 * PI],
            line,
            walls,
            robot: RobotParams::default(),
            ir: IrConfig::default(),
            grid: GridSpec::default(),
        }
    }

    /// Why the track is unusable, if it is.
    pub fn check(&self) -> std::result::Result<(), String> {
        if self.version != TRACK_VERSION {
            return Err(format!(
                "track version {} is not supported (this build reads version {TRACK_VERSION})",
                self.version
            ));
        }
        self.line.check()?;
        let total = self.line.length();
        for (i, m) in self.marks.iter().enumerate() {
            if !(m.is_finite() && *m >= 0.0 && *m < total) {
                return Err(format!(
                    "mark {i} at s = {m} m lies outside the line's [0, {total:.4}) m"
                ));
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            if !w.iter().all(|v| v.is_finite()) {
                return Err(format!("wall {i} {w:?} must be finite"));
            }
        }
        let r = &self.robot;
        for (name, v) in [
            ("robot.wheel_base", r.wheel_base),
            ("robot.k_l", r.k_l),
            ("robot.k_r", r.k_r),
            ("robot.w_half", r.w_half),
            ("robot.frame_period", r.frame_period),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v} must be > 0"));
            }
        }
        if !r.d_s.is_finite() {
            return Err(format!("robot.d_s = {} must be finite", r.d_s));
        }
        for (i, m) in self.ir.mounts.iter().enumerate() {
            if ![m.x, m.y, m.phi].iter().all(|v| v.is_finite()) {
                return Err(format!("ir.mounts[{i}] {m:?} must be finite"));
            }
        }
        self.ir
            .curve
            .validate()
            .map_err(|e| format!("ir.curve: {e}"))?;
        if let Some(t) = self.grid.wall_thickness
            && !(t.is_finite() && t > 0.0)
        {
            return Err(format!("grid.wall_thickness = {t} must be > 0"));
        }
        self.grid.geometry().map_err(|e| format!("grid: {e}"))?;
        Ok(())
    }

    /// Parse TOML text; `path` names the source in errors (TOML errors give the line).
    pub fn from_toml(text: &str, path: &Path) -> Result<Track> {
        let track: Track = toml::from_str(text).map_err(|e| {
            let location = e
                .span()
                .map(|s| {
                    Location::Line(1 + text[..s.start.min(text.len())].matches('\n').count() as u64)
                })
                .unwrap_or(Location::File);
            Error::parse(path, location, e.message().to_string())
        })?;
        track
            .check()
            .map_err(|m| Error::parse(path, Location::File, m))?;
        Ok(track)
    }

    /// Read and validate a track file. Errors name the file (and the line of a TOML error).
    pub fn load(path: &Path) -> Result<Track> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_toml(&text, path)
    }

    /// The TOML text of the track.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self)
            .map_err(|e| Error::Param(format!("cannot write the track as TOML: {e}")))
    }

    /// Write the track as TOML, atomically (temporary file and rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = self.to_toml()?;
        crate::output::write_atomic_bytes(path, text.as_bytes())
    }

    /// The nearest wall hit by the ray from `origin` along `angle`, if within `max` metres: its
    /// distance (m).
    pub fn ray_cast(&self, origin: [f64; 2], angle: f64, max: f64) -> Option<f64> {
        let (dx, dy) = (angle.cos(), angle.sin());
        let mut best: Option<f64> = None;
        for w in &self.walls {
            let (ex, ey) = (w[2] - w[0], w[3] - w[1]);
            let den = dx * ey - dy * ex;
            if den.abs() < 1e-15 {
                continue; // parallel
            }
            let (ox, oy) = (w[0] - origin[0], w[1] - origin[1]);
            let t = (ox * ey - oy * ex) / den;
            let u = (ox * dy - oy * dx) / den;
            if t >= 0.0
                && t <= max
                && (-1e-12..=1.0 + 1e-12).contains(&u)
                && best.is_none_or(|b| t < b)
            {
                best = Some(t);
            }
        }
        best
    }

    /// The truth of the arena on its grid: `(geometry, occupied, inside)`, index `k·width + c`.
    ///
    /// * `occupied`: cells whose centre lies within half the wall thickness (default one cell, so
    ///   half a cell) of a wall segment.
    /// * `inside` (the evaluation region `E`): the free cells reachable from the line's start
    ///   (4-connected flood fill through free cells) and the occupied cells touching them
    ///   (8-neighbours): the space the robot drives in and the wall surfaces around it, not the
    ///   interior of the island or the boxes.
    pub fn truth_grid(&self) -> Result<(GridGeometry, Vec<bool>, Vec<bool>)> {
        let g = self.grid.geometry()?;
        let r = g.resolution;
        let half = 0.5 * self.grid.wall_thickness.unwrap_or(r) * (1.0 + 1e-9);
        let mut occupied = vec![false; g.len()];
        for w in &self.walls {
            let (xa, xb) = (w[0].min(w[2]) - half, w[0].max(w[2]) + half);
            let (ya, yb) = (w[1].min(w[3]) - half, w[1].max(w[3]) + half);
            let c0 = (((xa - g.origin_x) / r).floor().max(0.0)) as u32;
            let k0 = (((ya - g.origin_y) / r).floor().max(0.0)) as u32;
            let c1 = (((xb - g.origin_x) / r).ceil()).clamp(0.0, g.width as f64 - 1.0) as u32;
            let k1 = (((yb - g.origin_y) / r).ceil()).clamp(0.0, g.height as f64 - 1.0) as u32;
            for k in k0..=k1 {
                for c in c0..=c1 {
                    let (x, y) = g.cell_center(c, k);
                    if segment_distance([x, y], w) <= half {
                        occupied[g.index(c, k)] = true;
                    }
                }
            }
        }
        let mut inside = vec![false; g.len()];
        let start = self.line.start;
        if let Some((c, k)) = g.cell_of(start[0], start[1])
            && !occupied[g.index(c, k)]
        {
            let mut reach = vec![false; g.len()];
            let mut stack = vec![(c, k)];
            reach[g.index(c, k)] = true;
            while let Some((c, k)) = stack.pop() {
                let n = [
                    (c.wrapping_sub(1), k),
                    (c + 1, k),
                    (c, k.wrapping_sub(1)),
                    (c, k + 1),
                ];
                for (nc, nk) in n {
                    if nc < g.width && nk < g.height {
                        let i = g.index(nc, nk);
                        if !occupied[i] && !reach[i] {
                            reach[i] = true;
                            stack.push((nc, nk));
                        }
                    }
                }
            }
            for k in 0..g.height {
                for c in 0..g.width {
                    let i = g.index(c, k);
                    if reach[i] {
                        inside[i] = true;
                        continue;
                    }
                    if occupied[i] {
                        'n: for dk in -1i64..=1 {
                            for dc in -1i64..=1 {
                                let (nc, nk) = (c as i64 + dc, k as i64 + dk);
                                if nc >= 0
                                    && nk >= 0
                                    && nc < g.width as i64
                                    && nk < g.height as i64
                                    && reach[g.index(nc as u32, nk as u32)]
                                {
                                    inside[i] = true;
                                    break 'n;
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok((g, occupied, inside))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn builtin_closes_and_is_valid() {
        let t = Track::builtin();
        t.check().unwrap();
        let l = t.line.length();
        assert!((l - (0.8 + 0.8 * PI)).abs() < 1e-12, "length {l}");
        let end = t.line.pose_at(l - 1e-12);
        assert!((end[0] - t.line.start[0]).abs() < 1e-9 && (end[1] - t.line.start[1]).abs() < 1e-9);
        // The top of the stadium, halfway round.
        let top = t.line.pose_at(0.4 + 0.4 * PI + 0.2);
        assert!(
            (top[0] - 0.0).abs() < 1e-12 && (top[1] - 0.4).abs() < 1e-12,
            "{top:?}"
        );
        assert!((wrap(top[2] - PI)).abs() < 1e-12, "{top:?}");
        // The east apex.
        let apex = t.line.pose_at(0.4 + 0.2 * PI);
        assert!(
            (apex[0] - 0.6).abs() < 1e-12 && apex[1].abs() < 1e-12,
            "{apex:?}"
        );
        assert!((apex[2] - PI / 2.0).abs() < 1e-12);
    }

    /// Brute force over dense samples of the line: the closest sample.
    fn brute(line: &Line, p: [f64; 2]) -> (f64, f64) {
        let total = line.length();
        let n = 200_000;
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..n {
            let s = total * i as f64 / n as f64;
            let q = line.pose_at(s);
            let d = (q[0] - p[0]).hypot(q[1] - p[1]);
            if d < best.0 {
                best = (d, s);
            }
        }
        best
    }

    #[test]
    fn closest_matches_brute_force_on_segments_and_arcs() {
        use kernels_ref::rng::SplitMix64;
        // The builtin (left arcs) and a clockwise stadium of right arcs with a bump (left π/4,
        // right π/2, left π/4) in its first straight.
        let bump = 4.0 * 0.1 * (PI / 4.0).sin();
        let cw = Line {
            start: [0.0, 0.0, 0.0],
            pieces: vec![
                Piece::Straight { length: 0.1 },
                Piece::Arc {
                    radius: 0.1,
                    angle: PI / 4.0,
                },
                Piece::Arc {
                    radius: 0.1,
                    angle: -PI / 2.0,
                },
                Piece::Arc {
                    radius: 0.1,
                    angle: PI / 4.0,
                },
                Piece::Straight { length: 0.4 - bump },
                Piece::Arc {
                    radius: 0.25,
                    angle: -PI,
                },
                Piece::Straight { length: 0.5 },
                Piece::Arc {
                    radius: 0.25,
                    angle: -PI,
                },
            ],
        };
        cw.check().unwrap();
        let mut rng = SplitMix64::new(3);
        for line in [Track::builtin().line, cw] {
            let total = line.length();
            for _ in 0..60 {
                let s = rng.range(0.0, total);
                let q = line.pose_at(s);
                let off = rng.range(-0.15, 0.15);
                let p = [q[0] - off * q[2].sin(), q[1] + off * q[2].cos()];
                let c = line.closest(p);
                let (bd, _) = brute(&line, p);
                let d = (c.point[0] - p[0]).hypot(c.point[1] - p[1]);
                assert!(d <= bd + 1e-9, "closest {d} vs brute {bd} at {p:?}");
                assert!((d - bd).abs() < 1e-4, "closest {d} vs brute {bd} at {p:?}");
                // The reported s reproduces the point, and |offset| is the distance.
                let back = line.pose_at(c.s);
                assert!((back[0] - c.point[0]).hypot(back[1] - c.point[1]) < 1e-9);
                assert!((wrap(back[2] - c.heading)).abs() < 1e-9);
                assert!(
                    (c.offset.abs() - d).abs() < 1e-9,
                    "offset {} vs {d}",
                    c.offset
                );
            }
        }
        // A point displaced to the left of the line has a positive offset.
        let line = Track::builtin().line;
        let c = line.closest([0.0, -0.38]);
        assert!(
            (c.offset - 0.02).abs() < 1e-12 && (c.s - 0.2).abs() < 1e-12,
            "{c:?}"
        );
        let c = line.closest([0.65, 0.0]);
        assert!(
            (c.offset + 0.05).abs() < 1e-12,
            "outside the east arc is right: {c:?}"
        );
    }

    #[test]
    fn ray_cast_hand_case() {
        let mut t = Track::builtin();
        t.walls = vec![[1.0, -1.0, 1.0, 1.0], [2.0, -1.0, 2.0, 1.0]];
        assert_eq!(t.ray_cast([0.0, 0.0], 0.0, 5.0), Some(1.0));
        assert_eq!(t.ray_cast([0.0, 0.0], 0.0, 0.9), None, "beyond max");
        assert_eq!(t.ray_cast([0.0, 0.0], PI, 5.0), None, "behind");
        let d = t.ray_cast([0.0, 0.0], PI / 4.0, 5.0).unwrap();
        assert!((d - 2f64.sqrt()).abs() < 1e-12, "{d}");
        assert_eq!(
            t.ray_cast([0.0, 0.0], 1.2, 5.0),
            None,
            "passes above the wall's end"
        );
        assert_eq!(t.ray_cast([1.5, 0.0], 0.0, 5.0), Some(0.5));
        // The builtin: from the start pose, the right sensor sees the south wall 0.2 m away.
        let b = Track::builtin();
        let d = b.ray_cast([-0.2, -0.43], -PI / 2.0, 0.4).unwrap();
        assert!((d - 0.17).abs() < 1e-12, "{d}");
        let d = b.ray_cast([-0.2, -0.37], PI / 2.0, 0.4).unwrap();
        assert!((d - 0.17).abs() < 1e-12, "{d}");
    }

    #[test]
    fn toml_round_trip() {
        let t = Track::builtin();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("track.toml");
        t.save(&p).unwrap();
        let back = Track::load(&p).unwrap();
        assert_eq!(back, t);
        // A minimal file takes the defaults.
        let text = "version = 1\n[line]\nstart = [0.0, 0.0, 0.0]\npieces = [\n  { kind = \"arc\", radius = 0.5, angle = 6.283185307179586 },\n]\n";
        let m = Track::from_toml(text, Path::new("m.toml")).unwrap();
        assert_eq!(m.robot, RobotParams::default());
        assert_eq!(m.ir, IrConfig::default());
        assert!(m.walls.is_empty() && m.marks.is_empty());
    }

    #[test]
    fn bad_tracks_are_errors_naming_the_problem() {
        let text = "version = 1\n[line]\nstart = [0.0, 0.0, 0.0]\npieces = [\n  { kind = \"straight\", length = 1.0 },\n  { kind = \"arc\", radius = 0.5, angle = 3.14159 },\n  { kind = \"straight\", length = 0.9 },\n  { kind = \"arc\", radius = 0.5, angle = 3.14159 },\n]\n";
        let e = Track::from_toml(text, Path::new("open.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("open.toml") && e.contains("does not close"),
            "{e}"
        );
        assert!(e.contains("100.0 mm"), "says how far: {e}");
        let e = Track::from_toml("version = 1\nbogus = 3\n", Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml") && e.contains("line 2"), "{e}");
        let e = Track::from_toml(
            "version = 1\n[line]\nstart = [0.0, 0.0, 0.0]\npieces = [ { kind = \"straight\", length = 1.0, width = 2.0 } ]\n",
            Path::new("y.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("y.toml") && e.contains("width"), "{e}");
        let mut t = Track::builtin();
        t.version = 2;
        assert!(t.check().unwrap_err().contains("version 2"));
        let e = Track::load(Path::new("/no/such/track.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/no/such/track.toml"), "{e}");
    }

    #[test]
    fn truth_grid_marks_walls_and_the_driving_space() {
        let t = Track::builtin();
        let (g, occ, inside) = t.truth_grid().unwrap();
        assert_eq!(occ.len(), g.len());
        let at = |v: &Vec<bool>, x: f64, y: f64| {
            let (c, k) = g.cell_of(x, y).unwrap();
            v[g.index(c, k)]
        };
        assert!(at(&occ, 0.3, -0.6) && at(&inside, 0.3, -0.6), "south wall");
        assert!(at(&occ, -0.3, -0.2), "island south face");
        assert!(
            !at(&occ, 0.0, -0.4) && at(&inside, 0.0, -0.4),
            "the line is free and inside"
        );
        assert!(
            !at(&inside, 0.0, 0.0),
            "the island's interior is not evaluated"
        );
        assert!(!at(&inside, 0.85, 0.65), "outside the outer wall");
        assert!(!at(&inside, -0.05, -0.56), "inside box A");
        // The line never runs within 5 cm of a wall.
        for i in 0..2000 {
            let q = t.line.pose_at(t.line.length() * i as f64 / 2000.0);
            for w in &t.walls {
                assert!(segment_distance([q[0], q[1]], w) > 0.09, "{q:?} near {w:?}");
            }
        }
    }
}
