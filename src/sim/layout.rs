//! Random static layouts (`simulate static --layout random --seed N`): a corridor between rows of
//! rooms, with boxes, a closed trajectory and a sensor range, all drawn from the seed.
//!
//! Why: the thesis scene is one map, so a claim about a mapping method checked on it may hold for
//! that map only. These layouts are of the same kind (rooms off a hall, a few never entered, boxes,
//! walls on whole 0.1 m cells so the truth is exact) but differ in size, room count, door positions,
//! furniture and range, so the same claim can be checked across many scenes.

use kernels_ref::rng::SplitMix64;

use super::scene::{CellRect, MIN_CLEARANCE, OUTER, RESOLUTION, StaticScene, rect, scene_of_cells};
use crate::error::{Error, Result};

/// XOR-ed into the seed for the layout stream, so the layout and the beam noise (seeded with the
/// seed itself) are independent: changing how a scene is drawn does not reshuffle the noise.
pub const LAYOUT_SEED_XOR: u64 = 0x1a40_07ed;

/// Grid width in cells (12–18 m).
const WIDTH: (u32, u32) = (120, 180);
/// Grid height in cells (10–14 m).
const HEIGHT: (u32, u32) = (100, 140);
/// Interior wall thickness in cells (0.2 m), as in the thesis scene.
const WALL: u32 = 2;
/// Corridor width in cells (1.6–2.4 m).
const CORRIDOR: (u32, u32) = (16, 24);
/// Least depth of a row of rooms in cells (3 m).
const MIN_ROW_DEPTH: u32 = 30;
/// Room width in cells (2.5–5 m).
const ROOM_WIDTH: (u32, u32) = (25, 50);
/// Door width in cells (0.8–1.2 m): even the narrowest leaves 0.4 m each side of a path through its
/// middle, above [`MIN_CLEARANCE`].
const DOOR_WIDTH: (u32, u32) = (8, 12);
/// Least distance in cells from a door to its room's side walls (0.3 m).
const DOOR_MARGIN: u32 = 3;
/// Box side in cells (0.3–0.8 m).
const BOX_SIDE: (u32, u32) = (3, 8);
/// Least gap in cells between a box and a wall or another box (0.2 m), so every box is a separate
/// obstacle whose faces the sensor can see.
const BOX_GAP: u32 = 2;
/// Least distance (metres) from a box to the trajectory: a margin over [`MIN_CLEARANCE`].
const BOX_PATH_GAP: f64 = 0.35;
/// How far (metres) in front of and behind a door no box may stand, so doors stay passable and the
/// unvisited rooms stay visible through theirs.
const DOOR_KEEP_OUT: f64 = 0.6;
/// Distance (metres) of a room's loop from its walls.
const LOOP_INSET: f64 = 0.6;
/// Offset (metres) of each lane from the corridor's centre line: the two lanes are 0.4 m apart.
const LANE_OFFSET: f64 = 0.2;
/// Distance (metres) of the corridor lanes' ends from the outer walls.
const END_GAP: f64 = 1.0;
/// The sensor ranges a layout draws from (metres, whole millimetres as [`super::SimConfig`] needs).
const Z_MAX_CHOICES: [f64; 5] = [3.0, 3.5, 4.0, 4.5, 5.0];
/// Draws of a box before it is skipped.
const BOX_ATTEMPTS: usize = 50;
/// Whole layouts drawn before giving up; the checks fail only for a construction bug, so the first
/// draw is expected to pass.
const LAYOUT_ATTEMPTS: usize = 16;
/// Step (metres) at which the generator checks the trajectory's clearance: a tenth of a cell.
const CHECK_STEP: f64 = 0.01;

/// A random static layout ([`random_scene`]): the truth, the closed trajectory through it and the
/// sensor range it is meant to be simulated with.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomScene {
    /// The ground truth, with `E` every cell inside the outer walls (as in the thesis scene).
    pub scene: StaticScene,
    /// Corners of the closed trajectory (metres), visited in order and back to the first; sample it
    /// with [`super::trajectory_along`]. Every point of it is at least [`MIN_CLEARANCE`] from any
    /// occupied cell.
    pub waypoints: Vec<(f64, f64)>,
    /// Sensor range (metres) drawn for this layout, one of 3.0, 3.5, 4.0, 4.5, 5.0.
    pub z_max: f64,
    /// `[min_x, min_y, max_x, max_y]` (metres) of the interiors of the rooms the trajectory never
    /// enters: two, or one when there are fewer than four rooms. They are seen only through their
    /// doors from the corridor, so parts of them stay unobserved — space left for prediction.
    pub unvisited_rooms: Vec<[f64; 4]>,
    /// Number of rooms, the corridor not counted.
    pub rooms: usize,
}

/// A room: its interior cells and its door in the wall to the corridor.
#[derive(Debug, Clone, Copy)]
struct Room {
    /// Interior cells (inside its walls).
    cells: CellRect,
    /// Door columns `d0..d1`.
    door: (u32, u32),
    /// Whether the room lies north of the corridor (its door is in its south wall).
    north: bool,
}

impl Room {
    /// Rows `k0..k1` of the wall between the room and the corridor (the one with the door).
    fn door_rows(&self) -> (u32, u32) {
        if self.north {
            (self.cells.k0 - WALL, self.cells.k0)
        } else {
            (self.cells.k1, self.cells.k1 + WALL)
        }
    }

    /// x (metres) of the door's middle, where the trajectory passes through it.
    fn door_x(&self) -> f64 {
        (self.door.0 + self.door.1) as f64 * 0.5 * RESOLUTION
    }

    /// The interior in metres, `[min_x, min_y, max_x, max_y]`.
    fn interior(&self) -> [f64; 4] {
        metres(self.cells)
    }
}

/// Cell rectangle in metres, `[min_x, min_y, max_x, max_y]` (origin (0, 0)).
fn metres(r: CellRect) -> [f64; 4] {
    [
        r.c0 as f64 * RESOLUTION,
        r.k0 as f64 * RESOLUTION,
        r.c1 as f64 * RESOLUTION,
        r.k1 as f64 * RESOLUTION,
    ]
}

/// Uniform integer in `lo..=hi`.
fn int(rng: &mut SplitMix64, lo: u32, hi: u32) -> u32 {
    debug_assert!(lo <= hi, "empty range {lo}..={hi}");
    let n = (hi - lo + 1) as f64;
    lo + ((rng.uniform() * n) as u32).min(hi - lo)
}

/// Can a run of `len` cells be split into rooms of [`ROOM_WIDTH`] with [`WALL`]s between them?
fn splittable(len: u32) -> bool {
    (ROOM_WIDTH.0..=ROOM_WIDTH.1).contains(&len) || len >= 2 * ROOM_WIDTH.0 + WALL
}

/// Split columns `c0..c1` into rooms of random width, walls of [`WALL`] cells between them; every
/// choice keeps the rest splittable, so the split always succeeds for a splittable length.
fn split_row(rng: &mut SplitMix64, c0: u32, c1: u32) -> Vec<(u32, u32)> {
    let mut out = Vec::new();
    let mut start = c0;
    while start < c1 {
        let rest = c1 - start;
        let choices: Vec<u32> = (ROOM_WIDTH.0..=ROOM_WIDTH.1.min(rest))
            .filter(|&w| w == rest || (rest >= w + WALL && splittable(rest - w - WALL)))
            .collect();
        // Only an unsplittable row width (never, for the grid widths drawn) leaves no choice.
        let Some(&w) = choices.get(int(rng, 0, choices.len().max(1) as u32 - 1) as usize) else {
            out.push((start, c1));
            break;
        };
        out.push((start, start + w));
        start += w + WALL;
    }
    out
}

/// Distance (metres) between two axis-aligned rectangles `[min_x, min_y, max_x, max_y]`.
fn rect_distance(a: [f64; 4], b: [f64; 4]) -> f64 {
    let dx = (b[0] - a[2]).max(a[0] - b[2]).max(0.0);
    let dy = (b[1] - a[3]).max(a[1] - b[3]).max(0.0);
    dx.hypot(dy)
}

/// Distance (metres) from a rectangle to the closed polyline, measured to each segment's bounding
/// box: exact for the axis-parallel segments the generator draws, and never more than the true
/// distance otherwise, so a box that passes keeps at least that distance.
fn polyline_distance(r: [f64; 4], waypoints: &[(f64, f64)]) -> f64 {
    (0..waypoints.len())
        .map(|i| {
            let (a, b) = (waypoints[i], waypoints[(i + 1) % waypoints.len()]);
            rect_distance(r, [a.0.min(b.0), a.1.min(b.1), a.0.max(b.0), a.1.max(b.1)])
        })
        .fold(f64::INFINITY, f64::min)
}

/// Do two cell rectangles share a cell?
fn overlaps(a: CellRect, b: CellRect) -> bool {
    a.c0 < b.c1 && b.c0 < a.c1 && a.k0 < b.k1 && b.k0 < a.k1
}

/// Append `p` unless it repeats the last point (a zero-length segment has no heading).
fn push(points: &mut Vec<(f64, f64)>, p: (f64, f64)) {
    if points
        .last()
        .is_none_or(|q| (q.0 - p.0).abs() > 1e-9 || (q.1 - p.1).abs() > 1e-9)
    {
        points.push(p);
    }
}

/// The excursion into `room` from the lane at height `lane`: through the middle of the door, once
/// round a loop [`LOOP_INSET`] inside the room's walls, back to the door and out. A room too small
/// for a loop is entered to its middle and left the same way.
fn excursion(points: &mut Vec<(f64, f64)>, room: &Room, lane: f64) {
    let [x0, y0, x1, y1] = room.interior();
    let xd = room.door_x();
    push(points, (xd, lane));
    let (lx0, lx1, ly0, ly1) = (
        x0 + LOOP_INSET,
        x1 - LOOP_INSET,
        y0 + LOOP_INSET,
        y1 - LOOP_INSET,
    );
    if lx1 - lx0 < 2.0 * RESOLUTION || ly1 - ly0 < 2.0 * RESOLUTION || !(lx0..=lx1).contains(&xd) {
        push(points, (xd, (y0 + y1) / 2.0));
    } else {
        // Enter on the loop's side nearest the door, go round, and leave from where we came in.
        let (near, far) = if room.north { (ly0, ly1) } else { (ly1, ly0) };
        for p in [
            (xd, near),
            (lx1, near),
            (lx1, far),
            (lx0, far),
            (lx0, near),
            (xd, near),
        ] {
            push(points, p);
        }
    }
    push(points, (xd, lane));
}

/// A random static layout for `seed` (see the module docs): deterministic, the same seed gives the
/// same scene, trajectory and range.
///
/// * Grid 12–18 × 10–14 m of 0.1 m cells, origin (0, 0); outer and interior walls 0.2 m thick; `E`
///   every cell inside the outer walls.
/// * A corridor 1.6–2.4 m wide across the whole grid, with a row of rooms at least 3 m deep on each
///   side (on one side only if the height leaves no room for two). Each row is split into rooms
///   2.5–5 m wide, each with one door 0.8–1.2 m wide into the corridor, at least 0.3 m from the
///   room's side walls.
/// * The trajectory runs east along the corridor's centre minus 0.2 m from 1 m off the west wall to
///   1 m off the east wall (or further, to reach a door near an end) and back west 0.4 m further
///   north, closing the loop. Passing the door of a room it visits, it goes through the middle of
///   the door, once round a loop 0.6 m inside the room's walls, and back out. Southern rooms are
///   visited on the way east, northern ones on the way back.
/// * Two rooms (one if there are fewer than four) are never entered.
/// * Boxes of 0.3–0.8 m a side: 0–3 a room and 0–2 in the corridor along its walls, each at least
///   0.2 m from walls and other boxes, 0.35 m from the trajectory and clear of the doorways; a box
///   that cannot be placed within a bounded number of draws is skipped.
/// * Sensor range 3.0, 3.5, 4.0, 4.5 or 5.0 m.
///
/// The generator checks that every point of the trajectory is at least [`MIN_CLEARANCE`] from any
/// occupied cell and outside the unvisited rooms, and draws the whole layout again from the same
/// stream if not.
///
/// Errors: [`Error::Param`] if no layout passes those checks within a bounded number of draws (a
/// bug, not an expected outcome).
pub fn random_scene(seed: u64) -> Result<RandomScene> {
    let mut rng = SplitMix64::new(seed ^ LAYOUT_SEED_XOR);
    for _ in 0..LAYOUT_ATTEMPTS {
        let layout = draw(&mut rng);
        if valid(&layout) {
            return Ok(layout);
        }
    }
    Err(Error::Param(format!(
        "no random layout for seed {seed} keeps the trajectory {MIN_CLEARANCE} m from obstacles \
         after {LAYOUT_ATTEMPTS} draws"
    )))
}

/// Does every point of the trajectory keep [`MIN_CLEARANCE`] and stay out of the unvisited rooms?
fn valid(layout: &RandomScene) -> bool {
    let w = &layout.waypoints;
    (0..w.len()).all(|i| {
        let (a, b) = (w[i], w[(i + 1) % w.len()]);
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        let n = (len / CHECK_STEP).ceil().max(1.0) as usize;
        (0..=n).all(|j| {
            let t = j as f64 / n as f64;
            let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            layout.scene.clearance(x, y, 2.0 * MIN_CLEARANCE) >= MIN_CLEARANCE
                && !layout
                    .unvisited_rooms
                    .iter()
                    .any(|r| x > r[0] && x < r[2] && y > r[1] && y < r[3])
        })
    })
}

/// Draw one layout from `rng` (unchecked; see [`random_scene`]).
fn draw(rng: &mut SplitMix64) -> RandomScene {
    let width = int(rng, WIDTH.0, WIDTH.1);
    let height = int(rng, HEIGHT.0, HEIGHT.1);
    let corridor = int(rng, CORRIDOR.0, CORRIDOR.1);

    // Corridor rows k_c..k_c + corridor, with a wall and a row of rooms on each side if they fit.
    let lo = OUTER + MIN_ROW_DEPTH + WALL;
    let hi = (height - OUTER).saturating_sub(MIN_ROW_DEPTH + WALL + corridor);
    let (k_c, mut rows) = if lo <= hi {
        let k_c = int(rng, lo, hi);
        (
            k_c,
            vec![
                (OUTER, k_c - WALL, false),
                (k_c + corridor + WALL, height - OUTER, true),
            ],
        )
    } else {
        // Rooms on the north side only; the outer wall is the corridor's south wall.
        (OUTER, vec![(OUTER + corridor + WALL, height - OUTER, true)])
    };
    rows.retain(|&(k0, k1, _)| k1 >= k0 + MIN_ROW_DEPTH);

    let mut rooms = Vec::new();
    let mut solid = Vec::new();
    for &(k0, k1, north) in &rows {
        let spans = split_row(rng, OUTER, width - OUTER);
        let wall_rows = if north {
            (k0 - WALL, k0)
        } else {
            (k1, k1 + WALL)
        };
        let mut wall_from = OUTER;
        for (i, &(c0, c1)) in spans.iter().enumerate() {
            let dw =
                int(rng, DOOR_WIDTH.0, DOOR_WIDTH.1).min((c1 - c0).saturating_sub(2 * DOOR_MARGIN));
            let d0 = int(rng, c0 + DOOR_MARGIN, c1 - DOOR_MARGIN - dw);
            rooms.push(Room {
                cells: rect(c0, c1, k0, k1),
                door: (d0, d0 + dw),
                north,
            });
            // The corridor wall up to this door; the rest after the last door is added below.
            solid.push(rect(wall_from, d0, wall_rows.0, wall_rows.1));
            wall_from = d0 + dw;
            if i + 1 < spans.len() {
                solid.push(rect(c1, spans[i + 1].0, k0, k1));
            }
        }
        solid.push(rect(wall_from, width - OUTER, wall_rows.0, wall_rows.1));
    }

    // The rooms never entered.
    let n_unvisited = if rooms.len() >= 4 { 2 } else { 1 }.min(rooms.len());
    let mut unvisited = Vec::new();
    while unvisited.len() < n_unvisited {
        let i = int(rng, 0, rooms.len() as u32 - 1) as usize;
        if !unvisited.contains(&i) {
            unvisited.push(i);
        }
    }
    unvisited.sort_unstable();

    // The trajectory: east along the southern lane, west along the northern one.
    let y_c = (k_c as f64 + corridor as f64 / 2.0) * RESOLUTION;
    let (south_lane, north_lane) = (y_c - LANE_OFFSET, y_c + LANE_OFFSET);
    let visited = |north: bool| {
        let mut v: Vec<&Room> = (0..rooms.len())
            .filter(|i| !unvisited.contains(i) && rooms[*i].north == north)
            .map(|i| &rooms[i])
            .collect();
        v.sort_by(|a, b| a.door_x().total_cmp(&b.door_x()));
        v
    };
    let (south, mut north) = (visited(false), visited(true));
    north.reverse();
    let doors = || south.iter().chain(&north).map(|r| r.door_x());
    let x_w = doors().fold(OUTER as f64 * RESOLUTION + END_GAP, f64::min);
    let x_e = doors().fold((width - OUTER) as f64 * RESOLUTION - END_GAP, f64::max);
    let mut waypoints = Vec::new();
    push(&mut waypoints, (x_w, south_lane));
    for room in &south {
        excursion(&mut waypoints, room, south_lane);
    }
    push(&mut waypoints, (x_e, south_lane));
    push(&mut waypoints, (x_e, north_lane));
    for room in &north {
        excursion(&mut waypoints, room, north_lane);
    }
    push(&mut waypoints, (x_w, north_lane));

    // Boxes, by rejection against the walls, the doorways, each other and the trajectory.
    let keep_out: Vec<[f64; 4]> = rooms
        .iter()
        .map(|r| {
            let (k0, k1) = r.door_rows();
            let [x0, y0, x1, y1] = metres(rect(r.door.0, r.door.1, k0, k1));
            [
                x0 - BOX_GAP as f64 * RESOLUTION,
                y0 - DOOR_KEEP_OUT,
                x1 + BOX_GAP as f64 * RESOLUTION,
                y1 + DOOR_KEEP_OUT,
            ]
        })
        .collect();
    let mut boxes: Vec<CellRect> = Vec::new();
    let mut place = |rng: &mut SplitMix64,
                     candidate: &dyn Fn(&mut SplitMix64) -> Option<CellRect>| {
        for _ in 0..BOX_ATTEMPTS {
            let Some(b) = candidate(rng) else { continue };
            let grown = rect(
                b.c0.saturating_sub(BOX_GAP),
                b.c1 + BOX_GAP,
                b.k0.saturating_sub(BOX_GAP),
                b.k1 + BOX_GAP,
            );
            let m = metres(b);
            if boxes.iter().all(|&o| !overlaps(grown, o))
                && keep_out.iter().all(|&k| rect_distance(m, k) > 0.0)
                && polyline_distance(m, &waypoints) >= BOX_PATH_GAP
            {
                boxes.push(b);
                return;
            }
        }
    };
    for room in &rooms {
        let r = room.cells;
        for _ in 0..int(rng, 0, 3) {
            place(rng, &|rng| {
                let (bw, bh) = (
                    int(rng, BOX_SIDE.0, BOX_SIDE.1),
                    int(rng, BOX_SIDE.0, BOX_SIDE.1),
                );
                let (c_hi, k_hi) = (
                    (r.c1 - BOX_GAP).checked_sub(bw)?,
                    (r.k1 - BOX_GAP).checked_sub(bh)?,
                );
                if c_hi < r.c0 + BOX_GAP || k_hi < r.k0 + BOX_GAP {
                    return None;
                }
                let (c0, k0) = (
                    int(rng, r.c0 + BOX_GAP, c_hi),
                    int(rng, r.k0 + BOX_GAP, k_hi),
                );
                Some(rect(c0, c0 + bw, k0, k0 + bh))
            });
        }
    }
    for _ in 0..int(rng, 0, 2) {
        place(rng, &|rng| {
            let (bw, bh) = (
                int(rng, BOX_SIDE.0, BOX_SIDE.1),
                int(rng, BOX_SIDE.0, BOX_SIDE.1),
            );
            // Along the south or the north wall of the corridor, 0.2 m off it.
            let k0 = if rng.uniform() < 0.5 {
                k_c + BOX_GAP
            } else {
                (k_c + corridor - BOX_GAP).checked_sub(bh)?
            };
            let c0 = int(rng, OUTER + BOX_GAP, width - OUTER - BOX_GAP - bw);
            Some(rect(c0, c0 + bw, k0, k0 + bh))
        });
    }
    solid.extend_from_slice(&boxes);

    RandomScene {
        scene: scene_of_cells(width, height, &solid),
        waypoints,
        z_max: Z_MAX_CHOICES[int(rng, 0, Z_MAX_CHOICES.len() as u32 - 1) as usize],
        unvisited_rooms: unvisited.iter().map(|&i| rooms[i].interior()).collect(),
        rooms: rooms.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{Layout, SimConfig, simulate_static, trajectory_along};

    /// Is `(x, y)` strictly inside the rectangle `[min_x, min_y, max_x, max_y]`?
    fn within(r: &[f64; 4], x: f64, y: f64) -> bool {
        x > r[0] && x < r[2] && y > r[1] && y < r[3]
    }

    #[test]
    fn layouts_are_deterministic_and_varied() {
        let mut sizes = std::collections::BTreeSet::new();
        let mut walls = Vec::new();
        for seed in 1..=10 {
            let a = random_scene(seed).unwrap();
            assert_eq!(
                a,
                random_scene(seed).unwrap(),
                "seed {seed}: same seed, same layout"
            );
            let g = a.scene.geometry;
            assert!(
                (WIDTH.0..=WIDTH.1).contains(&g.width) && (HEIGHT.0..=HEIGHT.1).contains(&g.height),
                "seed {seed}: grid {} × {}",
                g.width,
                g.height
            );
            assert_eq!(
                (g.origin_x, g.origin_y, g.resolution),
                (0.0, 0.0, RESOLUTION)
            );
            assert!(
                Z_MAX_CHOICES.contains(&a.z_max),
                "seed {seed}: z_max {}",
                a.z_max
            );
            assert!(a.rooms >= 4, "seed {seed}: {} rooms", a.rooms);
            assert_eq!(
                a.unvisited_rooms.len(),
                2,
                "seed {seed}: two rooms never entered"
            );
            sizes.insert((g.width, g.height));
            if !walls.contains(&a.scene.occupied) {
                walls.push(a.scene.occupied);
            }
        }
        assert!(
            sizes.len() >= 8,
            "only {} grid sizes over 10 seeds",
            sizes.len()
        );
        assert_eq!(walls.len(), 10, "every seed its own scene");
    }

    #[test]
    fn layout_names_and_trajectory_errors() {
        assert_eq!(
            SimConfig::default().layout,
            Layout::Thesis,
            "the thesis scene by default"
        );
        assert_eq!(
            serde_json::to_string(&Layout::Random).unwrap(),
            "\"random\""
        );
        assert_eq!(
            serde_json::from_str::<Layout>("\"thesis\"").unwrap(),
            Layout::Thesis
        );
        for (what, w) in [
            ("one waypoint", vec![(1.0, 1.0)]),
            (
                "repeated waypoint",
                vec![(1.0, 1.0), (1.0, 1.0), (2.0, 1.0)],
            ),
            (
                "closing onto itself",
                vec![(1.0, 1.0), (2.0, 1.0), (1.0, 1.0)],
            ),
            ("not finite", vec![(1.0, 1.0), (f64::NAN, 1.0)]),
        ] {
            assert!(
                matches!(trajectory_along(&w, 0.1, 1, u64::MAX), Err(Error::Param(_))),
                "{what} must be a parameter error"
            );
        }
    }

    #[test]
    fn simulated_random_layouts_leave_space_to_predict() {
        use crate::sim::tests::incidences;
        let (mut lo, mut hi) = (1.0f64, 0.0f64);
        let (mut rlo, mut rhi) = (1.0f64, 0.0f64);
        for seed in 1..=10 {
            let cfg = SimConfig {
                seed,
                layout: Layout::Random,
                ..SimConfig::default()
            };
            let (scene, scans) = simulate_static(&cfg).unwrap();
            let (scene_b, scans_b) = simulate_static(&cfg).unwrap();
            assert!(
                scene == scene_b && scans == scans_b,
                "seed {seed}: deterministic"
            );
            let layout = random_scene(seed).unwrap();
            assert_eq!(scene, layout.scene, "seed {seed}: the layout's scene");
            assert_eq!(
                scans[0].sensor_max,
                Some(layout.z_max as f32),
                "seed {seed}: the layout's range"
            );
            let g = scene.geometry;
            let n = incidences(&scene, &scans, false);
            for r in &layout.unvisited_rooms {
                let (mut cells, mut seen) = (0, 0);
                for k in 0..g.height {
                    for c in 0..g.width {
                        let (x, y) = g.cell_center(c, k);
                        if within(r, x, y) {
                            cells += 1;
                            seen += (n[g.index(c, k)] > 0) as usize;
                        }
                    }
                }
                let f = seen as f64 / cells as f64;
                (rlo, rhi) = (rlo.min(f), rhi.max(f));
                assert!(
                    seen > 0 && seen < cells,
                    "seed {seed}: {seen} of {cells} cells of unvisited room {r:?} observed"
                );
            }
            let occupied = (0..g.len()).filter(|&i| scene.inside[i] && scene.occupied[i]);
            let (total, seen) = occupied.fold((0usize, 0usize), |(t, s), i| {
                (t + 1, s + (n[i] > 0) as usize)
            });
            let frac = seen as f64 / total as f64;
            (lo, hi) = (lo.min(frac), hi.max(frac));
            assert!(
                (0.2..=0.95).contains(&frac),
                "seed {seed}: {seen} of {total} occupied cells of E observed ({frac:.2})"
            );
        }
        eprintln!(
            "observed fraction of occupied cells of E: {lo:.3}..{hi:.3}; unvisited rooms {rlo:.3}..{rhi:.3}"
        );
    }
}
