//! What moves in a dynamic simulation besides the thesis scene's hand-placed objects: boxes drawn
//! from the seed beside the path of a random layout, rate settings, and people walking tracks.
//!
//! Why: a detector checked on one scene with four objects may only have learnt that scene. These
//! draws give scenes of the same kind (free-standing boxes of 1–3 cells near the path, seen every
//! lap) but with different positions, sizes and rates, and people: transient obstacles that cross
//! free space within a step and must not be mistaken for cells that change state.

use kernels_ref::rng::SplitMix64;

use super::objects::{CellRange, DynamicObject};
use super::scene::{MIN_CLEARANCE, StaticScene};
use crate::scan::Pose2;

/// XOR-ed into the seed for the stream that places a random layout's objects.
pub const OBJECT_SEED_XOR: u64 = 0x0b1e_c75e;
/// XOR-ed into the seed for the people's tracks.
pub const WALKER_SEED_XOR: u64 = 0x9e09_1e5a;

/// The transition rates of the objects.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Rates {
    /// The thesis scene's own rates per object (0.05–0.5); on a random layout each object draws
    /// `p01` and `p10` log-uniformly from `[0.05, 0.3]`.
    #[default]
    Mixed,
    /// Every object `p01 = p10 = 0.05` per step (a stay lasts 20 steps on average).
    Slow,
    /// Every object `p01 = p10 = 0.3` per step.
    Fast,
}

impl Rates {
    /// `(p01, p10)` for every object, or `None` for [`Rates::Mixed`] (per object).
    pub fn fixed(self) -> Option<(f64, f64)> {
        match self {
            Rates::Mixed => None,
            Rates::Slow => Some((0.05, 0.05)),
            Rates::Fast => Some((0.3, 0.3)),
        }
    }
}

/// Range of [`Rates::Mixed`] draws on a random layout.
const MIXED_RATES: (f64, f64) = (0.05, 0.3);
/// Objects a random layout tries to place.
const OBJECTS: (u32, u32) = (6, 10);
/// Distance (metres) from a trajectory pose to the centre of an object drawn beside it: close
/// enough for every sensor range the layouts draw (≥ 3 m) to see it every lap.
const OBJECT_OFFSET: (f64, f64) = (0.55, 1.5);
/// Least gap in cells between an object and a wall, a static box or another object, so that each is
/// a separate obstacle whose faces the sensor sees (an object against a wall has a face nobody sees).
const OBJECT_GAP: u32 = 2;
/// Least distance (metres) from the trajectory to an object: the robot never drives into one.
const OBJECT_PATH_GAP: f64 = MIN_CLEARANCE + 0.1;
/// Draws per object before it is skipped.
const OBJECT_ATTEMPTS: usize = 200;

/// Draw uniformly from `lo..=hi`.
fn int(rng: &mut SplitMix64, lo: u32, hi: u32) -> u32 {
    lo + ((rng.uniform() * (hi - lo + 1) as f64) as u32).min(hi - lo)
}

/// Boxes for a random layout: 6–10 draws, each a rectangle of `sides.0..=sides.1` cells a side,
/// centred 0.55–1.5 m to the left or right of a random pose of `lap`, kept only if it lies inside
/// the scene on free cells, at least [`OBJECT_GAP`] cells from every occupied cell and other
/// object, [`OBJECT_PATH_GAP`] from every pose, and outside `unvisited` rooms. Rates from `rates`
/// (see [`Rates::Mixed`]). Deterministic for `seed`.
pub fn random_objects(
    scene: &StaticScene,
    lap: &[Pose2],
    unvisited: &[[f64; 4]],
    sides: (u32, u32),
    rates: Rates,
    seed: u64,
) -> Vec<DynamicObject> {
    let g = scene.geometry;
    let mut rng = SplitMix64::new(seed ^ OBJECT_SEED_XOR);
    let count = int(&mut rng, OBJECTS.0, OBJECTS.1);
    let mut objects: Vec<DynamicObject> = Vec::new();
    // Cells taken by objects placed so far, grown by the gap (so the next keeps its distance).
    let mut blocked = vec![false; g.len()];
    for n in 0..count {
        for _ in 0..OBJECT_ATTEMPTS {
            let pose = lap[(rng.uniform() * lap.len() as f64) as usize % lap.len()];
            let side = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
            let d = rng.range(OBJECT_OFFSET.0, OBJECT_OFFSET.1);
            let (cx, cy) = (
                pose.x - side * d * pose.theta.sin(),
                pose.y + side * d * pose.theta.cos(),
            );
            let (w, h) = (
                int(&mut rng, sides.0, sides.1),
                int(&mut rng, sides.0, sides.1),
            );
            let c0 = ((cx - g.origin_x) / g.resolution - w as f64 / 2.0).round();
            let k0 = ((cy - g.origin_y) / g.resolution - h as f64 / 2.0).round();
            if c0 < OBJECT_GAP as f64 || k0 < OBJECT_GAP as f64 {
                continue;
            }
            let cells = CellRange {
                c0: c0 as u32,
                c1: c0 as u32 + w,
                k0: k0 as u32,
                k1: k0 as u32 + h,
            };
            if cells.c1 + OBJECT_GAP > g.width || cells.k1 + OBJECT_GAP > g.height {
                continue;
            }
            let grown = CellRange {
                c0: cells.c0 - OBJECT_GAP,
                c1: cells.c1 + OBJECT_GAP,
                k0: cells.k0 - OBJECT_GAP,
                k1: cells.k1 + OBJECT_GAP,
            };
            let clear = grown.cells().all(|(c, k)| {
                let i = g.index(c, k);
                !scene.occupied[i] && !blocked[i] && scene.inside[i]
            });
            let [x0, y0, x1, y1] = cells.bounds(&g);
            let in_unvisited = unvisited
                .iter()
                .any(|r| x1 > r[0] && x0 < r[2] && y1 > r[1] && y0 < r[3]);
            if !clear
                || in_unvisited
                || lap
                    .iter()
                    .any(|p| cells.distance(&g, p.x, p.y) < OBJECT_PATH_GAP)
            {
                continue;
            }
            let (p01, p10) = rates.fixed().unwrap_or_else(|| {
                let (lo, hi) = (MIXED_RATES.0.ln(), MIXED_RATES.1.ln());
                (rng.range(lo, hi).exp(), rng.range(lo, hi).exp())
            });
            for (c, k) in grown.cells() {
                blocked[g.index(c, k)] = true;
            }
            objects.push(DynamicObject {
                name: format!("box_{}", n + 1),
                kind: "box".into(),
                cells,
                p01,
                p10,
            });
            break;
        }
    }
    objects
}

/// Radius (metres) of a walking person's footprint: the cells whose centres lie within it.
pub const WALKER_RADIUS: f64 = 0.2;
/// Walking speed, m/s: one cell per scan at the 0.1 s scan period.
pub const WALKER_SPEED: f64 = 1.0;
/// Track length range (metres).
const WALKER_TRACK: (f64, f64) = (2.0, 8.0);
/// A person within this distance (metres) of the sensor has stepped aside: not drawn in that scan
/// (a ray cast from inside an obstacle would see nothing).
const WALKER_SENSOR_GAP: f64 = 0.5;
/// Draws per track before the person is skipped.
const WALKER_ATTEMPTS: usize = 500;
/// Step (metres) at which a track's clearance is checked.
const WALKER_CHECK_STEP: f64 = 0.05;

/// A person walking to and fro along a straight track at [`WALKER_SPEED`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Walker {
    /// One end of the track (metres).
    pub from: (f64, f64),
    /// The other end.
    pub to: (f64, f64),
    /// Distance (metres) walked from `from` at time 0, along the to-and-fro path.
    pub phase: f64,
}

impl Walker {
    /// Where the person is at time `t` (seconds).
    pub fn position(&self, t: f64) -> (f64, f64) {
        let (dx, dy) = (self.to.0 - self.from.0, self.to.1 - self.from.1);
        let len = dx.hypot(dy);
        let mut s = (self.phase + WALKER_SPEED * t).rem_euclid(2.0 * len);
        if s > len {
            s = 2.0 * len - s;
        }
        (self.from.0 + dx * s / len, self.from.1 + dy * s / len)
    }

    /// The cells `(c, k)` of `scene`'s grid covered at time `t`, seen from a sensor at
    /// `(sx, sy)`: none while the person is within [`WALKER_SENSOR_GAP`] of it.
    pub fn cells(&self, scene: &StaticScene, t: f64, sx: f64, sy: f64) -> Vec<(u32, u32)> {
        let (x, y) = self.position(t);
        if (x - sx).hypot(y - sy) < WALKER_SENSOR_GAP {
            return Vec::new();
        }
        let g = &scene.geometry;
        let r = g.resolution;
        let span = (WALKER_RADIUS / r).ceil() as i64 + 1;
        let (fc, fk) = (
            ((x - g.origin_x) / r).floor() as i64,
            ((y - g.origin_y) / r).floor() as i64,
        );
        let mut out = Vec::new();
        for k in fk - span..=fk + span {
            for c in fc - span..=fc + span {
                if c < 0 || k < 0 || c >= g.width as i64 || k >= g.height as i64 {
                    continue;
                }
                let (cx, cy) = (
                    g.origin_x + (c as f64 + 0.5) * r,
                    g.origin_y + (k as f64 + 0.5) * r,
                );
                if (cx - x).hypot(cy - y) <= WALKER_RADIUS {
                    out.push((c as u32, k as u32));
                }
            }
        }
        out
    }
}

/// `count` people, each on a straight track of 2–8 m through free space inside the scene, at least
/// [`WALKER_RADIUS`] + 0.1 m from every wall, static box and object, outside `unvisited` rooms,
/// starting at a random point of it. Deterministic for `seed`; fewer if a track cannot be found.
pub fn random_walkers(
    scene: &StaticScene,
    objects: &[DynamicObject],
    unvisited: &[[f64; 4]],
    count: usize,
    seed: u64,
) -> Vec<Walker> {
    let g = scene.geometry;
    let (mx, my) = g.max_corner();
    let gap = WALKER_RADIUS + 0.1;
    let free = |x: f64, y: f64| {
        scene.clearance(x, y, 2.0 * gap) >= gap
            && objects.iter().all(|o| o.cells.distance(&g, x, y) >= gap)
            && !unvisited
                .iter()
                .any(|r| x > r[0] - gap && x < r[2] + gap && y > r[1] - gap && y < r[3] + gap)
    };
    let mut rng = SplitMix64::new(seed ^ WALKER_SEED_XOR);
    let mut out = Vec::new();
    for _ in 0..count {
        for _ in 0..WALKER_ATTEMPTS {
            let a = (rng.range(g.origin_x, mx), rng.range(g.origin_y, my));
            let b = (rng.range(g.origin_x, mx), rng.range(g.origin_y, my));
            let len = (b.0 - a.0).hypot(b.1 - a.1);
            if !(WALKER_TRACK.0..=WALKER_TRACK.1).contains(&len) {
                continue;
            }
            let n = (len / WALKER_CHECK_STEP).ceil() as usize;
            let clear = (0..=n).all(|j| {
                let t = j as f64 / n as f64;
                free(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
            });
            if clear {
                let phase = rng.range(0.0, 2.0 * len);
                out.push(Walker {
                    from: a,
                    to: b,
                    phase,
                });
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{random_scene, trajectory_along};

    #[test]
    fn random_objects_keep_their_distances() {
        for seed in [1, 2, 3] {
            let layout = random_scene(seed).unwrap();
            let lap = trajectory_along(&layout.waypoints, 0.1, 1, u64::MAX).unwrap();
            let objs = random_objects(
                &layout.scene,
                &lap,
                &layout.unvisited_rooms,
                (1, 3),
                Rates::Mixed,
                seed,
            );
            assert!(objs.len() >= 4, "seed {seed}: only {} objects", objs.len());
            let g = layout.scene.geometry;
            for (a, o) in objs.iter().enumerate() {
                assert!((1..=3).contains(&(o.cells.c1 - o.cells.c0)), "{o:?}");
                assert!((0.05..=0.3).contains(&o.p01) && (0.05..=0.3).contains(&o.p10));
                for p in &lap {
                    assert!(o.cells.distance(&g, p.x, p.y) >= OBJECT_PATH_GAP - 1e-9);
                }
                for (c, k) in o.cells.cells() {
                    assert!(!layout.scene.occupied[g.index(c, k)]);
                }
                for b in &objs[a + 1..] {
                    let [x0, y0, x1, y1] = o.cells.bounds(&g);
                    let [u0, v0, u1, v1] = b.cells.bounds(&g);
                    let gap = (u0 - x1).max(x0 - u1).max(v0 - y1).max(y0 - v1);
                    assert!(gap >= OBJECT_GAP as f64 * 0.1 - 1e-9, "{o:?} {b:?}");
                }
            }
            let fast = random_objects(
                &layout.scene,
                &lap,
                &layout.unvisited_rooms,
                (1, 3),
                Rates::Fast,
                seed,
            );
            assert!(fast.iter().all(|o| o.p01 == 0.3 && o.p10 == 0.3));
        }
    }

    #[test]
    fn walkers_stay_in_free_space_and_walk_to_and_fro() {
        let layout = random_scene(4).unwrap();
        let walkers = random_walkers(&layout.scene, &[], &layout.unvisited_rooms, 3, 4);
        assert_eq!(walkers.len(), 3);
        let w = &walkers[0];
        let len = (w.to.0 - w.from.0).hypot(w.to.1 - w.from.1);
        let period = 2.0 * len / WALKER_SPEED;
        for t in [0.0, 0.3, 1.7, 5.0] {
            let (a, b) = (w.position(t), w.position(t + period));
            assert!(
                (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9,
                "periodic"
            );
            let cells = w.cells(&layout.scene, t, -100.0, -100.0);
            assert!((8..=16).contains(&cells.len()), "{} cells", cells.len());
            let g = layout.scene.geometry;
            assert!(
                cells
                    .iter()
                    .all(|&(c, k)| !layout.scene.occupied[g.index(c, k)])
            );
        }
        let (x, y) = w.position(1.0);
        assert!(
            w.cells(&layout.scene, 1.0, x + 0.1, y).is_empty(),
            "steps aside"
        );
    }
}
