//! The static test scene of docs/methods.md J.1 (ground truth) and the closed-loop trajectory through it.
//!
//! Everything is laid out in whole cells of 0.1 m, so the truth is exact (no rasterisation) and a wall
//! face lies exactly on a cell boundary. See the parent module's docs for a picture.

use crate::error::{Error, Result};
use crate::grid::GridGeometry;
use crate::scan::{Pose2, wrap_angle};

/// Cells per side of the scene.
const SIDE: u32 = 100;
/// Cell side in metres.
pub(super) const RESOLUTION: f64 = 0.1;
/// Thickness of the outer walls in cells.
pub(super) const OUTER: u32 = 2;

/// `[min_x, min_y, max_x, max_y]` (metres) of the room the trajectory never enters: the middle room
/// of the northern row. Only what the sensor sees through its door from the hall is ever observed;
/// its far wall (y = 9.8 m, more than `z_max` = 3 m from any pose) and its box stay unobserved.
pub const UNVISITED_ROOM: [f64; 4] = [3.6, 6.2, 6.8, 9.8];

/// Least distance (metres) from any trajectory pose to the nearest occupied cell, by construction.
pub const MIN_CLEARANCE: f64 = 0.3;

/// A ground-truth occupancy grid with its evaluation region.
#[derive(Debug, Clone, PartialEq)]
pub struct StaticScene {
    /// Cells of 0.1 m, origin (0, 0): 100 × 100 for the thesis scene, 120–180 × 100–140 for the
    /// random layouts ([`super::random_scene`]).
    pub geometry: GridGeometry,
    /// Truth per cell (index `k·width + c`, row 0 south): `true` = occupied (wall or box).
    pub occupied: Vec<bool>,
    /// The evaluation region `E` of docs/methods.md K: every cell inside the outer walls (interior walls
    /// and boxes included).
    pub inside: Vec<bool>,
}

impl StaticScene {
    /// Is the cell containing world point `(x, y)` occupied? Points outside the grid are not.
    pub fn occupied_at(&self, x: f64, y: f64) -> bool {
        self.geometry
            .cell_of(x, y)
            .is_some_and(|(c, k)| self.occupied[self.geometry.index(c, k)])
    }

    /// Distance (metres) from world point `(x, y)` to the nearest occupied cell (0 inside one),
    /// searching up to `radius` metres; `radius` if none is nearer.
    pub fn clearance(&self, x: f64, y: f64, radius: f64) -> f64 {
        let g = &self.geometry;
        let r = g.resolution;
        let span = (radius / r).ceil() + 1.0;
        let (fx, fy) = ((x - g.origin_x) / r, (y - g.origin_y) / r);
        let (c0, c1) = (
            (fx - span).floor().max(0.0),
            (fx + span).ceil().min(g.width as f64 - 1.0),
        );
        let (k0, k1) = (
            (fy - span).floor().max(0.0),
            (fy + span).ceil().min(g.height as f64 - 1.0),
        );
        let mut best = radius;
        if !(c0 <= c1 && k0 <= k1) {
            return best;
        }
        for k in k0 as u32..=k1 as u32 {
            for c in c0 as u32..=c1 as u32 {
                if !self.occupied[g.index(c, k)] {
                    continue;
                }
                let (lx, ly) = (g.origin_x + c as f64 * r, g.origin_y + k as f64 * r);
                let dx = (lx - x).max(0.0).max(x - (lx + r));
                let dy = (ly - y).max(0.0).max(y - (ly + r));
                best = best.min(dx.hypot(dy));
            }
        }
        best
    }
}

/// A rectangle of cells: columns `c0..c1`, rows `k0..k1` (ends exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct CellRect {
    pub(super) c0: u32,
    pub(super) c1: u32,
    pub(super) k0: u32,
    pub(super) k1: u32,
}

pub(super) const fn rect(c0: u32, c1: u32, k0: u32, k1: u32) -> CellRect {
    CellRect { c0, c1, k0, k1 }
}

/// Interior walls, 2 cells (0.2 m) thick, with 1 m door gaps.
const INTERIOR_WALLS: &[CellRect] = &[
    // The wall between the hall (south) and the row of rooms (north), y ∈ [6.0, 6.2], with doors
    // at x ∈ [1.2, 2.2] (west room), [4.7, 5.7] (middle room) and [7.8, 8.8] (east room).
    rect(2, 12, 60, 62),
    rect(22, 47, 60, 62),
    rect(57, 78, 60, 62),
    rect(88, 98, 60, 62),
    // Walls between the northern rooms, x ∈ [3.4, 3.6] and [6.8, 7.0].
    rect(34, 36, 62, 98),
    rect(68, 70, 62, 98),
];

/// Free-standing boxes, 0.3–0.6 m.
const BOXES: &[CellRect] = &[
    rect(47, 53, 28, 34), // hall, 0.6 × 0.6 m at (5.0, 3.1), inside the loop
    rect(28, 32, 28, 32), // hall, 0.4 × 0.4 m at (3.0, 3.0), inside the loop
    rect(63, 66, 6, 11),  // hall, 0.3 × 0.5 m at (6.45, 0.85), between the loop and the south wall
    rect(24, 28, 87, 91), // west room, 0.4 × 0.4 m
    rect(48, 52, 82, 86), // middle (unvisited) room, 0.4 × 0.4 m at (5.0, 8.4): > 3 m from every pose
    rect(88, 92, 91, 95), // east room, 0.4 × 0.4 m
];

/// The static scene of docs/methods.md J.1 (see the module docs of [`crate::sim`] for the layout).
pub fn static_scene() -> StaticScene {
    let solid: Vec<CellRect> = INTERIOR_WALLS.iter().chain(BOXES).copied().collect();
    scene_of_cells(SIDE, SIDE, &solid)
}

/// A `width × height` scene of [`RESOLUTION`] cells at origin (0, 0): outer walls [`OUTER`] cells
/// thick, `E` every cell inside them, and every cell of `solid` occupied. Shared by the thesis scene
/// and the random layouts, so both define `E` and the outer walls the same way.
pub(super) fn scene_of_cells(width: u32, height: u32, solid: &[CellRect]) -> StaticScene {
    let geometry = GridGeometry {
        origin_x: 0.0,
        origin_y: 0.0,
        resolution: RESOLUTION,
        width,
        height,
    };
    let n = geometry.len();
    let mut occupied = vec![false; n];
    let mut inside = vec![false; n];
    for k in 0..height {
        for c in 0..width {
            let i = geometry.index(c, k);
            let interior =
                (OUTER..width - OUTER).contains(&c) && (OUTER..height - OUTER).contains(&k);
            inside[i] = interior;
            occupied[i] = !interior;
        }
    }
    for r in solid {
        for k in r.k0..r.k1.min(height) {
            for c in r.c0..r.c1.min(width) {
                occupied[geometry.index(c, k)] = true;
            }
        }
    }
    StaticScene {
        geometry,
        occupied,
        inside,
    }
}

/// Corners of the closed trajectory (metres), visited in order and back to the first.
///
/// A counter-clockwise rectangle 1.5 m inside the hall's walls, with two excursions: north through
/// the east door around a loop in the east room, and north through the west door around a loop in the
/// west room. The middle room is passed (its door is seen from the hall) but never entered.
const WAYPOINTS: &[(f64, f64)] = &[
    (1.7, 1.7),
    (8.3, 1.7),
    (8.3, 8.5), // up the hall's east side, through the east door
    (9.2, 8.5),
    (9.2, 7.0),
    (8.3, 7.0),
    (8.3, 4.5), // back out of the east room
    (1.7, 4.5), // west along the hall's north side, past the middle door
    (1.7, 8.5), // through the west door
    (0.8, 8.5),
    (0.8, 7.0),
    (1.7, 7.0),
    // and south along the hall's west side back to the start
];

/// Length (metres) of one lap of the thesis trajectory.
pub fn lap_length() -> f64 {
    segments(WAYPOINTS).map(|(_, _, len)| len).sum()
}

/// The segments of the closed polyline through `waypoints`: start, unit direction, length.
fn segments(waypoints: &[(f64, f64)]) -> impl Iterator<Item = ((f64, f64), (f64, f64), f64)> + '_ {
    (0..waypoints.len()).map(|i| {
        let a = waypoints[i];
        let b = waypoints[(i + 1) % waypoints.len()];
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = dx.hypot(dy);
        (a, (dx / len, dy / len), len)
    })
}

/// Round to a whole number of micrometres: what the log's `{:.6}` keeps, so in-memory poses equal
/// the logged ones.
fn micro(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

/// Poses along the thesis trajectory ([`trajectory_along`] the scene's own waypoints).
///
/// Errors: as [`trajectory_along`].
pub fn static_trajectory(pose_step: f64, laps: usize, max_poses: u64) -> Result<Vec<Pose2>> {
    trajectory_along(WAYPOINTS, pose_step, laps, max_poses)
}

/// Poses along the closed polyline through `waypoints` (metres, visited in order and back to the
/// first), one every `pose_step` metres of arc length, `laps` times round, heading along the path
/// (a corner is an instantaneous turn).
///
/// One lap has `round(L / pose_step)` poses when `L / pose_step` is (within 1e-6) a whole number,
/// else `ceil(L / pose_step)`; the last step of a lap, back to the start, is then at most
/// `pose_step`. Positions are rounded to micrometres.
///
/// Errors: [`Error::Param`] if there are fewer than two waypoints, one is not finite or two
/// consecutive ones (the last and the first included) coincide, if `pose_step` is not in
/// `[0.001, L]` m, `laps` is 0, or the total exceeds `max_poses`.
pub fn trajectory_along(
    waypoints: &[(f64, f64)],
    pose_step: f64,
    laps: usize,
    max_poses: u64,
) -> Result<Vec<Pose2>> {
    if waypoints.len() < 2 {
        return Err(Error::Param(format!(
            "a trajectory needs at least 2 waypoints, got {}",
            waypoints.len()
        )));
    }
    if let Some(p) = waypoints
        .iter()
        .find(|(x, y)| !(x.is_finite() && y.is_finite()))
    {
        return Err(Error::Param(format!("waypoint {p:?} is not finite")));
    }
    // A zero-length segment has no heading (its direction would be NaN).
    if let Some((a, _, _)) = segments(waypoints).find(|(_, _, len)| *len <= 0.0) {
        return Err(Error::Param(format!(
            "consecutive waypoints coincide at {a:?}"
        )));
    }
    let total: f64 = segments(waypoints).map(|(_, _, len)| len).sum();
    if !(pose_step.is_finite() && (0.001..=total).contains(&pose_step)) {
        return Err(Error::Param(format!(
            "pose step must be between 0.001 m and {total:.1} m, got {pose_step}"
        )));
    }
    if laps == 0 {
        return Err(Error::Param("laps must be at least 1".into()));
    }
    let q = total / pose_step;
    let per_lap = if (q - q.round()).abs() < 1e-6 {
        q.round()
    } else {
        q.ceil()
    } as u64;
    let n = per_lap.checked_mul(laps as u64).filter(|&n| n <= max_poses).ok_or_else(|| {
        Error::Param(format!("{laps} laps at {pose_step} m make more than {max_poses} poses; use fewer laps or a longer step"))
    })?;
    let segs: Vec<_> = segments(waypoints).collect();
    let mut lap = Vec::with_capacity(per_lap as usize);
    let mut seg = 0;
    let mut seg_start = 0.0;
    for j in 0..per_lap {
        let s = j as f64 * pose_step;
        // Advance to the segment containing s (a pose exactly at a corner takes the new heading).
        while seg + 1 < segs.len() && s >= seg_start + segs[seg].2 - 1e-9 {
            seg_start += segs[seg].2;
            seg += 1;
        }
        let ((ax, ay), (ux, uy), _) = segs[seg];
        let d = (s - seg_start).max(0.0);
        lap.push(Pose2::new(
            micro(ax + d * ux),
            micro(ay + d * uy),
            wrap_angle(uy.atan2(ux)),
        ));
    }
    let mut out = Vec::with_capacity(n as usize);
    for _ in 0..laps {
        out.extend_from_slice(&lap);
    }
    Ok(out)
}
