//! Simulated dynamic scene: the static scene of [`crate::sim`] plus objects that appear and
//! disappear, each cell a two-state Markov chain, with the true transition rates beside the scans.
//!
//! Why: the HMM method (docs/methods.md §F) models every cell as a Markov chain over free (0) and
//! occupied (1) with per-step transition probabilities `p01 = P(free → occupied)` and
//! `p10 = P(occupied → free)`. To judge its estimates we need a log whose cells really follow such
//! chains, with the rates known. This simulator gives one: the same trajectory, sensor and log format
//! as [`simulate_static`](super::simulate_static), but a few objects switch between present and
//! absent from lap to lap.
//!
//! # Time step
//!
//! One step of the chains is `laps_per_step` laps of the trajectory (default one lap:
//! [`scans_per_lap`] = 384 scans at the default 0.1 m pose step on the thesis scene, i.e.
//! [`lap_seconds`] = 38.4 s at [`SCAN_PERIOD`] = 0.1 s; [`scans_per_step`] is what to map with).
//! Objects keep their state during a step, so every cell is seen in a consistent state within one
//! step. Step 0's states are drawn from each chain's stationary distribution,
//! `P(occupied) = p01 / (p01 + p10)`, and one transition is applied at each step boundary.
//!
//! # Variety
//!
//! `sim.layout` picks the thesis scene (the objects below) or a layout drawn from the seed
//! ([`random_scene`]) with 6–10 boxes of 1–3 cells a side placed beside its path
//! ([`random_objects`](super::movers::random_objects)); `rates` fixes every object's rates (slow
//! 0.05, fast 0.3) or keeps them mixed; `people` walk straight tracks to and fro through free space
//! at 1 m/s ([`Walker`]): they are in the scans but not in the map's truth, whose cells they cross
//! stay static free (the `transient` truth layer marks them), because a person passing is not a
//! change of the map.
//!
//! # The objects ([`dynamic_objects`])
//!
//! ```text
//! y=6.2 ██████ ┃ ████████ D ███████████ ┃ ███     D door_middle: fills the middle room's door gap
//! y=6.0 █      ┃                        ┃   █       (x 4.7–5.7, y 6.0–6.2)
//!       █      ┃   F                    ┃   █     F box_fast 0.4 × 0.4 m (x 3.0–3.4, y 5.2–5.6),
//! y=4.5 █      ┌────────────────────────┐   █       between the loop's north side and the wall
//!       █      │  ▪     ▪         S     │   █     S box_slow 0.4 × 0.4 m (x 6.8–7.2, y 2.8–3.2),
//! y=1.7 █      └────────────────────────┘   █       inside the loop
//!       █          ▬▬         ▪             █     ▬ furniture 0.8 × 0.3 m (x 3.5–4.3, y 0.2–0.5),
//! y=0.2 ████████████████████████████████████      against the hall's south wall
//! ```
//!
//! Every object is at least [`MIN_CLEARANCE`](super::MIN_CLEARANCE) from every pose (the robot never drives into one, so a
//! closed middle door is harmless: the trajectory never passes it) and within 1.6 m of the path, so the
//! sensor sees it on every lap. Only the door touches a static wall's line, and it fills what is free
//! space in the static scene.
//!
//! # Truth
//!
//! [`dynamic_truth`] gives per cell the true `p01`, `p10` and a class ([`class`]); object cells carry
//! their object's rates, every other cell 0 (a static cell never changes). The per-object rates
//! actually realised by the simulated history (transition counts over the laps) are kept beside
//! them: with 100 laps they differ noticeably from the nominal rates, and an estimator can do no better
//! than the history it saw.

use std::path::Path;

use kernels_ref::rng::SplitMix64;

use super::movers::{Rates, Walker, random_objects, random_walkers};
pub use super::objects::{CellRange, DynamicObject};
use super::{
    Layout, MAX_READINGS, SCAN_PERIOD, SimConfig, StaticScene, UNVISITED_ROOM, random_scene,
    static_scene, static_trajectory, trajectory_along, write_truth,
};
use crate::error::{Error, Location, Result};
use crate::grid::{GridGeometry, LayerSet};
use crate::output::{read_exr, write_exr, write_json};
use crate::scan::Pose2;
use crate::scan::Scan;

/// Cell classes of the dynamic truth, shared with the HMM method's `class` output layer.
pub mod class {
    /// No evidence (method output only: every truth cell has a class).
    pub const UNOBSERVED: u8 = 0;
    /// Free in every step.
    pub const STATIC_FREE: u8 = 1;
    /// Occupied in every step (walls, static boxes).
    pub const STATIC_OCCUPIED: u8 = 2;
    /// Switches between free and occupied.
    pub const DYNAMIC: u8 = 3;
}

/// XOR-ed into the seed for the object-state stream, so the beam noise (seeded with the seed itself)
/// and the object histories are independent and each deterministic for a seed.
pub const STATE_SEED_XOR: u64 = 0x5eed_d00d;

/// Stem of the dynamic truth files.
const DYNAMIC_STEM: &str = "truth_dynamic";

fn object(name: &str, kind: &str, cells: [u32; 4], p01: f64, p10: f64) -> DynamicObject {
    let [c0, c1, k0, k1] = cells;
    DynamicObject {
        name: name.to_string(),
        kind: kind.to_string(),
        cells: CellRange { c0, c1, k0, k1 },
        p01,
        p10,
    }
}

/// The dynamic objects placed on [`static_scene`] (see the module docs for the layout).
///
/// Rates are per step (lap): the door opens and closes often, `box_fast` comes and goes quickly,
/// `box_slow` and the furniture change rarely (expected stays of 1/p10 ≈ 6.7 and 20 laps).
pub fn dynamic_objects() -> Vec<DynamicObject> {
    vec![
        // The middle room's door gap, x ∈ [4.7, 5.7], y ∈ [6.0, 6.2]: the robot never passes it.
        object("door_middle", "door", [47, 57, 60, 62], 0.3, 0.3),
        // 0.4 × 0.4 m at (3.2, 5.4): 0.7 m north of the loop, 0.4 m short of the hall's north wall.
        object("box_fast", "box", [30, 34, 52, 56], 0.25, 0.5),
        // 0.4 × 0.4 m at (7.0, 3.0): inside the loop, 1.1 m from its east and south sides.
        object("box_slow", "box", [68, 72, 28, 32], 0.08, 0.15),
        // 0.8 × 0.3 m against the hall's south wall at x ∈ [3.5, 4.3]: 1.2 m south of the loop.
        object("furniture", "furniture", [35, 43, 2, 5], 0.05, 0.05),
    ]
}

/// Parameters of the dynamic simulation.
///
/// `sim` is the static simulator's configuration (sensor, beam model, pose step, seed, layout);
/// `sim.laps` is the number of laps. One Markov step of the objects is `laps_per_step` laps, so
/// there are `laps / laps_per_step` steps (at least 2, so that there is at least one transition).
/// The default is [`SimConfig::default`] (the thesis scene) with 100 laps, one lap a step, the
/// hand-set rates and nobody walking.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicConfig {
    /// Sensor, trajectory, layout and beam model; `sim.laps` is the number of laps.
    pub sim: SimConfig,
    /// The objects' rates.
    #[serde(default)]
    pub rates: Rates,
    /// Laps per Markov step: objects keep their state this many laps.
    #[serde(default = "one")]
    pub laps_per_step: usize,
    /// People walking tracks through the scene: transient obstacles, static free in the truth.
    #[serde(default)]
    pub people: usize,
    /// Side range in cells of a random layout's boxes (the thesis scene's objects are fixed).
    #[serde(default = "default_sides")]
    pub object_sides: (u32, u32),
}

fn one() -> usize {
    1
}

fn default_sides() -> (u32, u32) {
    (1, 3)
}

/// Most people a simulation may have.
pub const MAX_PEOPLE: usize = 32;

impl Default for DynamicConfig {
    fn default() -> Self {
        DynamicConfig {
            sim: SimConfig {
                laps: 100,
                ..SimConfig::default()
            },
            rates: Rates::Mixed,
            laps_per_step: 1,
            people: 0,
            object_sides: default_sides(),
        }
    }
}

impl DynamicConfig {
    /// Number of laps.
    pub fn laps(&self) -> usize {
        self.sim.laps
    }

    /// Number of Markov steps, `laps / laps_per_step` (a last partial step counts).
    pub fn steps(&self) -> usize {
        self.sim.laps.div_ceil(self.laps_per_step.max(1))
    }

    /// Seed of the object-state stream: `sim.seed ^ STATE_SEED_XOR`.
    pub fn state_seed(&self) -> u64 {
        self.sim.seed ^ STATE_SEED_XOR
    }

    /// Check every parameter; [`Error::Param`] names the first bad one.
    pub fn validate(&self) -> Result<()> {
        self.sim.validate()?;
        if self.laps_per_step == 0 {
            return Err(Error::Param("laps per step must be at least 1".into()));
        }
        if self.steps() < 2 {
            return Err(Error::Param(format!(
                "a dynamic simulation needs at least 2 steps (the rates need a transition): {} \
                 laps at {} laps a step make {}",
                self.sim.laps,
                self.laps_per_step,
                self.steps()
            )));
        }
        if self.people > MAX_PEOPLE {
            return Err(Error::Param(format!(
                "at most {MAX_PEOPLE} people, got {}",
                self.people
            )));
        }
        let (lo, hi) = self.object_sides;
        if !(1..=8).contains(&lo) || !(lo..=8).contains(&hi) {
            return Err(Error::Param(format!(
                "object sides must satisfy 1 ≤ min ≤ max ≤ 8 cells, got {lo},{hi}"
            )));
        }
        Ok(())
    }
}

/// The scene of `cfg` before anything moves: the static truth, one lap of poses, the sensor range
/// and the rooms never entered.
struct Layout0 {
    base: StaticScene,
    lap: Vec<Pose2>,
    z_max: f64,
    unvisited: Vec<[f64; 4]>,
}

fn layout_of(cfg: &DynamicConfig) -> Result<Layout0> {
    let sim = &cfg.sim;
    Ok(match sim.layout {
        Layout::Thesis => Layout0 {
            base: static_scene(),
            lap: static_trajectory(sim.pose_step, 1, u64::MAX)?,
            z_max: sim.z_max,
            unvisited: vec![UNVISITED_ROOM],
        },
        Layout::Random => {
            let l = random_scene(sim.seed)?;
            Layout0 {
                lap: trajectory_along(&l.waypoints, sim.pose_step, 1, u64::MAX)?,
                base: l.scene,
                z_max: l.z_max,
                unvisited: l.unvisited_rooms,
            }
        }
    })
}

/// The objects of `cfg`'s scene: [`dynamic_objects`] on the thesis scene (their rates replaced by
/// a fixed [`Rates`] setting), [`random_objects`] on a random layout.
fn objects_of(cfg: &DynamicConfig, l: &Layout0) -> Vec<DynamicObject> {
    match cfg.sim.layout {
        Layout::Thesis => {
            let mut objs = dynamic_objects();
            if let Some((p01, p10)) = cfg.rates.fixed() {
                for o in &mut objs {
                    (o.p01, o.p10) = (p01, p10);
                }
            }
            objs
        }
        Layout::Random => random_objects(
            &l.base,
            &l.lap,
            &l.unvisited,
            cfg.object_sides,
            cfg.rates,
            cfg.sim.seed,
        ),
    }
}

/// Scans per lap at `cfg`'s pose step and layout: 384 for the thesis scene at the default 0.1 m.
/// 0 if the configuration is invalid (which [`simulate_dynamic`] reports as an error).
pub fn scans_per_lap(cfg: &DynamicConfig) -> u64 {
    layout_of(cfg).map_or(0, |l| l.lap.len() as u64)
}

/// Scans per Markov step: `scans_per_lap · laps_per_step` (the `--step Nscans` to map with).
pub fn scans_per_step(cfg: &DynamicConfig) -> u64 {
    scans_per_lap(cfg) * cfg.laps_per_step as u64
}

/// Duration of one lap in seconds: `scans_per_lap · SCAN_PERIOD`, 38.4 s for the thesis scene.
pub fn lap_seconds(cfg: &DynamicConfig) -> f64 {
    scans_per_lap(cfg) as f64 * SCAN_PERIOD
}

/// The dynamic scene: the static base, the objects and their state in every lap.
#[derive(Debug, Clone, PartialEq)]
pub struct DynamicScene {
    /// The static scene (walls and static boxes); the door gap is free in it.
    pub base: StaticScene,
    /// The dynamic objects.
    pub objects: Vec<DynamicObject>,
    /// `states[step][object]`: is the object present in that step?
    pub states: Vec<Vec<bool>>,
    /// The people walking through the scene.
    pub walkers: Vec<Walker>,
    /// Cells a person covered in at least one scan ([`simulate_dynamic`] fills it; all `false`
    /// without people). Static free in the truth: a person passing is not a change of the map.
    pub transient: Vec<bool>,
}

impl DynamicScene {
    /// The true occupancy of the map in `step`: the static occupancy OR-ed with the objects present
    /// then (people not included). `None` past the last step.
    pub fn occupancy(&self, step: usize) -> Option<Vec<bool>> {
        let states = self.states.get(step)?;
        let g = &self.base.geometry;
        let mut occ = self.base.occupied.clone();
        for (o, _) in self.objects.iter().zip(states).filter(|(_, s)| **s) {
            for (c, k) in o.cells.cells() {
                if c < g.width && k < g.height {
                    occ[g.index(c, k)] = true;
                }
            }
        }
        Some(occ)
    }

    /// The state history of object `j` over the steps.
    pub fn history(&self, j: usize) -> Vec<bool> {
        self.states
            .iter()
            .filter_map(|s| s.get(j).copied())
            .collect()
    }
}

/// Draw the state histories of `objects` over `laps` steps from the stream seeded with
/// `state_seed`: `result[lap][object]`. Lap 0 from the stationary distribution, then one transition
/// per lap; one uniform per object and lap, in object order.
///
/// Errors: [`Error::Param`] for rates outside `[0, 1]` or both 0.
pub fn simulate_object_states(
    objects: &[DynamicObject],
    laps: usize,
    state_seed: u64,
) -> Result<Vec<Vec<bool>>> {
    for o in objects {
        o.check()?;
    }
    let mut rng = SplitMix64::new(state_seed);
    let mut states: Vec<Vec<bool>> = Vec::with_capacity(laps);
    for lap in 0..laps {
        let row = objects
            .iter()
            .enumerate()
            .map(|(j, o)| {
                let u = rng.uniform();
                match lap.checked_sub(1).map(|prev| states[prev][j]) {
                    None => u < o.stationary_occupied(),
                    Some(false) => u < o.p01,
                    Some(true) => u >= o.p10,
                }
            })
            .collect();
        states.push(row);
    }
    Ok(states)
}

/// Simulate the dynamic scene: the object histories and one scan per trajectory pose, each ray-cast
/// against its step's occupancy ([`DynamicScene::occupancy`]) plus the people where they are at
/// the scan's time.
///
/// Scans are laid out as in [`simulate_static`](super::simulate_static) — timestamps
/// `j · SCAN_PERIOD`, `source_line` `j + 1`, the same beam model and rounding — so step `t` is
/// scans `t · scans_per_step .. (t + 1) · scans_per_step`. On a random layout the scene, its sensor
/// range and its objects come from the seed. Independent streams, each derived from `sim.seed`:
/// beam noise, object states ([`DynamicConfig::state_seed`]), object placement and people's tracks;
/// the same configuration gives bit-identical scans and histories.
///
/// Errors: [`Error::Param`] for a configuration [`DynamicConfig::validate`] rejects, or one that
/// would produce more than [`MAX_READINGS`] readings.
pub fn simulate_dynamic(cfg: &DynamicConfig) -> Result<(DynamicScene, Vec<Scan>)> {
    cfg.validate()?;
    let layout = layout_of(cfg)?;
    let sim = SimConfig {
        z_max: layout.z_max,
        ..cfg.sim.clone()
    };
    let per_lap = layout.lap.len();
    let max_poses = MAX_READINGS / sim.beams as u64;
    if (per_lap as u64).saturating_mul(sim.laps as u64) > max_poses {
        return Err(Error::Param(format!(
            "{} laps of {per_lap} poses make more than {max_poses} scans of {} beams; use fewer laps \
             or a longer pose step",
            sim.laps, sim.beams
        )));
    }
    let objects = objects_of(cfg, &layout);
    let walkers = random_walkers(
        &layout.base,
        &objects,
        &layout.unvisited,
        cfg.people,
        sim.seed,
    );
    let states = simulate_object_states(&objects, cfg.steps(), cfg.state_seed())?;
    let n = layout.base.geometry.len();
    let mut scene = DynamicScene {
        base: layout.base,
        objects,
        states,
        walkers,
        transient: vec![false; n],
    };
    let g = scene.base.geometry;
    let per_step = per_lap * cfg.laps_per_step;
    let mut rng = SplitMix64::new(sim.seed);
    let mut scans = Vec::with_capacity(per_lap * sim.laps);
    let (mut step_occ, mut occ) = (Vec::new(), Vec::new());
    let mut marked: Vec<usize> = Vec::new();
    for j in 0..per_lap * sim.laps {
        if j % per_step == 0 {
            step_occ = scene.occupancy(j / per_step).ok_or_else(|| {
                Error::Param(format!(
                    "internal: no object states for step {}",
                    j / per_step
                ))
            })?;
            occ.clone_from(&step_occ);
        }
        let pose = layout.lap[j % per_lap];
        let t = j as f64 * SCAN_PERIOD;
        for w in &scene.walkers {
            for (c, k) in w.cells(&scene.base, t, pose.x, pose.y) {
                let i = g.index(c, k);
                occ[i] = true;
                scene.transient[i] = true;
                marked.push(i);
            }
        }
        scans.push(super::scan_at(&sim, &mut rng, j, pose, &g, &occ));
        for i in marked.drain(..) {
            occ[i] = step_occ[i];
        }
    }
    Ok((scene, scans))
}

/// Transition counts and the rates they imply, from one object's simulated history.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EmpiricalRates {
    /// Steps that started absent (laps `0..laps−1` in which the object was absent).
    pub from_free: u64,
    /// Of those, steps that ended present.
    pub free_to_occupied: u64,
    /// Steps that started present.
    pub from_occupied: u64,
    /// Of those, steps that ended absent.
    pub occupied_to_free: u64,
    /// `free_to_occupied / from_free`; `None` if the object was never absent before the last lap.
    pub p01: Option<f64>,
    /// `occupied_to_free / from_occupied`; `None` if never present before the last lap.
    pub p10: Option<f64>,
    /// Fraction of laps in which the object was present.
    pub occupied_fraction: f64,
}

impl EmpiricalRates {
    /// Count the transitions of a state history (`true` = present).
    pub fn of(history: &[bool]) -> Self {
        let (mut from_free, mut f2o, mut from_occ, mut o2f) = (0u64, 0u64, 0u64, 0u64);
        for w in history.windows(2) {
            match (w[0], w[1]) {
                (false, next) => {
                    from_free += 1;
                    f2o += next as u64;
                }
                (true, next) => {
                    from_occ += 1;
                    o2f += !next as u64;
                }
            }
        }
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        let present = history.iter().filter(|&&s| s).count();
        EmpiricalRates {
            from_free,
            free_to_occupied: f2o,
            from_occupied: from_occ,
            occupied_to_free: o2f,
            p01: ratio(f2o, from_free),
            p10: ratio(o2f, from_occ),
            occupied_fraction: if history.is_empty() {
                0.0
            } else {
                present as f64 / history.len() as f64
            },
        }
    }
}

/// The truth of one object: what it is, its nominal rates and what its history realised.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectTruth {
    /// Object name.
    pub name: String,
    /// Object kind.
    pub kind: String,
    /// Cells it fills when present.
    pub cells: CellRange,
    /// World bounds `[min_x, min_y, max_x, max_y]`, metres.
    pub bounds_m: [f64; 4],
    /// Nominal P(absent → present) per step.
    pub p01: f64,
    /// Nominal P(present → absent) per step.
    pub p10: f64,
    /// Stationary probability of being present.
    pub stationary_occupied: f64,
    /// The rates realised by the simulated history.
    pub empirical: EmpiricalRates,
    /// The history, one character per lap: `1` present, `0` absent.
    pub states: String,
}

/// Per-cell truth of the dynamic scene (index `k·width + c`, row 0 south).
#[derive(Debug, Clone, PartialEq)]
pub struct DynamicTruth {
    /// The grid.
    pub geometry: GridGeometry,
    /// True P(free → occupied) per step: the object's rate in object cells, else 0.
    pub p01: Vec<f32>,
    /// True P(occupied → free) per step: the object's rate in object cells, else 0.
    pub p10: Vec<f32>,
    /// [`class`] code per cell: `DYNAMIC` in object cells, `STATIC_OCCUPIED` in walls and static
    /// boxes, `STATIC_FREE` elsewhere (never `UNOBSERVED`: that is for estimates).
    pub class: Vec<u8>,
    /// Per-object truth, in the order of [`DynamicScene::objects`].
    pub objects: Vec<ObjectTruth>,
    /// Cells a walking person covered at some time ([`DynamicScene::transient`]); their class is
    /// `STATIC_FREE`.
    pub transient: Vec<bool>,
}

/// The per-cell and per-object truth of `scene`. Object cells take precedence over the static
/// scene (the door fills a gap that is free there).
pub fn dynamic_truth(scene: &DynamicScene) -> DynamicTruth {
    let g = scene.base.geometry;
    let n = g.len();
    let mut p01 = vec![0.0f32; n];
    let mut p10 = vec![0.0f32; n];
    let mut class: Vec<u8> = scene
        .base
        .occupied
        .iter()
        .map(|&o| {
            if o {
                class::STATIC_OCCUPIED
            } else {
                class::STATIC_FREE
            }
        })
        .collect();
    let mut objects = Vec::with_capacity(scene.objects.len());
    for (j, o) in scene.objects.iter().enumerate() {
        for (c, k) in o.cells.cells() {
            if c < g.width && k < g.height {
                let i = g.index(c, k);
                p01[i] = o.p01 as f32;
                p10[i] = o.p10 as f32;
                class[i] = class::DYNAMIC;
            }
        }
        let history = scene.history(j);
        objects.push(ObjectTruth {
            name: o.name.clone(),
            kind: o.kind.clone(),
            cells: o.cells,
            bounds_m: o.cells.bounds(&g),
            p01: o.p01,
            p10: o.p10,
            stationary_occupied: o.stationary_occupied(),
            empirical: EmpiricalRates::of(&history),
            states: history.iter().map(|&s| if s { '1' } else { '0' }).collect(),
        });
    }
    DynamicTruth {
        geometry: g,
        p01,
        p10,
        class,
        objects,
        transient: if scene.transient.len() == n {
            scene.transient.clone()
        } else {
            vec![false; n]
        },
    }
}

/// The contents of `truth_dynamic.json`.
#[derive(serde::Serialize)]
struct TruthJson<'a> {
    /// What one Markov step is.
    step: &'static str,
    step_seconds: f64,
    scans_per_step: u64,
    scan_period_seconds: f64,
    laps: usize,
    laps_per_step: usize,
    steps: usize,
    layout: Layout,
    rates: Rates,
    seed: u64,
    state_seed: u64,
    classes: ClassCodes,
    objects: &'a [ObjectTruth],
    people: &'a [Walker],
    transient_cells: usize,
}

#[derive(serde::Serialize)]
struct ClassCodes {
    unobserved: u8,
    static_free: u8,
    static_occupied: u8,
    dynamic: u8,
}

/// Write the truth of `scene` (simulated with `cfg`) into `dir` (created if missing):
///
/// * the static truth `truth.{pgm,yaml,exr}` of `scene.base` ([`write_truth`]: walls and static
///   boxes; objects are absent there);
/// * `truth_dynamic.exr` with layers `p01`, `p10`, `class` (the [`class`] code as f32), `inside`
///   and `transient` (1 where a person walked);
/// * `truth_dynamic.json`: the step (`step_seconds`, `scans_per_step`), laps, seeds, class codes and
///   per object its name, kind, cells, bounds, nominal and empirical rates and its state history as
///   a string of `0`/`1` per lap.
///
/// Every file is written atomically. Errors: [`Error::Param`] if `scene`'s histories do not have
/// `cfg.sim.laps` laps; [`Error::Io`] naming the file.
pub fn write_dynamic_truth(dir: &Path, scene: &DynamicScene, cfg: &DynamicConfig) -> Result<()> {
    if scene.states.len() != cfg.steps()
        || scene.states.iter().any(|s| s.len() != scene.objects.len())
    {
        return Err(Error::Param(format!(
            "the scene has {} steps of states for {} objects, the configuration {} steps",
            scene.states.len(),
            scene.objects.len(),
            cfg.steps()
        )));
    }
    write_truth(dir, &scene.base)?;
    let truth = dynamic_truth(scene);
    let g = truth.geometry;
    let mut set = LayerSet::new(g);
    set.push("p01", truth.p01.clone());
    set.push("p10", truth.p10.clone());
    set.push("class", truth.class.iter().map(|&c| c as f32).collect());
    set.push(
        "inside",
        scene
            .base
            .inside
            .iter()
            .map(|&v| if v { 1.0 } else { 0.0 })
            .collect(),
    );
    set.push(
        "transient",
        truth
            .transient
            .iter()
            .map(|&v| if v { 1.0 } else { 0.0 })
            .collect(),
    );
    write_exr(&dir.join(format!("{DYNAMIC_STEM}.exr")), &set)?;
    let json = TruthJson {
        step: "laps_per_step laps of the trajectory",
        step_seconds: scans_per_step(cfg) as f64 * SCAN_PERIOD,
        scans_per_step: scans_per_step(cfg),
        scan_period_seconds: SCAN_PERIOD,
        laps: cfg.sim.laps,
        laps_per_step: cfg.laps_per_step,
        steps: cfg.steps(),
        layout: cfg.sim.layout,
        rates: cfg.rates,
        seed: cfg.sim.seed,
        state_seed: cfg.state_seed(),
        classes: ClassCodes {
            unobserved: class::UNOBSERVED,
            static_free: class::STATIC_FREE,
            static_occupied: class::STATIC_OCCUPIED,
            dynamic: class::DYNAMIC,
        },
        objects: &truth.objects,
        people: &scene.walkers,
        transient_cells: truth.transient.iter().filter(|&&t| t).count(),
    };
    write_json(&dir.join(format!("{DYNAMIC_STEM}.json")), &json)
}

/// Read `dir/truth_dynamic.exr` back: a layer set with (at least) layers `p01`, `p10`, `class` and
/// `inside` (`transient` in truths written since people walk; older ones have none).
///
/// Errors: those of [`read_exr`], and [`Error::Parse`] naming the file if a layer is
/// missing.
pub fn read_dynamic_truth(dir: &Path) -> Result<LayerSet> {
    let path = dir.join(format!("{DYNAMIC_STEM}.exr"));
    let set = read_exr(&path)?;
    for name in ["p01", "p10", "class", "inside"] {
        if set.get(name).is_none() {
            return Err(Error::parse(
                &path,
                Location::File,
                format!("a dynamic truth image needs a layer `{name}`"),
            ));
        }
    }
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{MIN_CLEARANCE, millimetres, ray_cast};

    /// A beam model without noise: every reading is the ray-cast range to the millimetre.
    fn noise_free(sim: SimConfig) -> SimConfig {
        SimConfig {
            w_hit: 1.0,
            w_short: 0.0,
            w_max: 0.0,
            w_rand: 0.0,
            sigma_hit: 0.0,
            ..sim
        }
    }

    /// A small, quick configuration: `laps` laps of 5 beams.
    fn small(laps: usize, seed: u64) -> DynamicConfig {
        DynamicConfig {
            sim: SimConfig {
                seed,
                beams: 5,
                laps,
                ..SimConfig::default()
            },
            ..DynamicConfig::default()
        }
    }

    #[test]
    fn lap_length_and_defaults() {
        let cfg = DynamicConfig::default();
        assert_eq!(cfg.laps(), 100, "100 laps by default");
        assert_eq!(scans_per_lap(&cfg), 384, "384 scans a lap");
        assert!(
            (lap_seconds(&cfg) - 38.4).abs() < 1e-9,
            "{}",
            lap_seconds(&cfg)
        );
        let (scene, scans) = simulate_dynamic(&small(3, 1)).unwrap();
        assert_eq!(scans.len(), 3 * 384, "three laps");
        assert_eq!(scene.states.len(), 3, "one state row per lap");
        assert!(
            (scans[384].timestamp - 38.4).abs() < 1e-9,
            "lap 1 starts at 38.4 s: {}",
            scans[384].timestamp
        );
        assert_eq!(scans[384].sensor_pose, scans[0].sensor_pose, "laps repeat");
    }

    #[test]
    fn simulation_is_deterministic_for_a_seed() {
        let cfg = small(4, 11);
        let (sa, a) = simulate_dynamic(&cfg).unwrap();
        let (sb, b) = simulate_dynamic(&cfg).unwrap();
        assert_eq!(sa, sb, "same seed, same histories");
        assert_eq!(a, b, "same seed, same scans");
        assert_eq!(
            sa.states,
            simulate_object_states(&dynamic_objects(), 4, 11 ^ STATE_SEED_XOR).unwrap(),
            "histories come from their own stream"
        );
        let (_, c) = simulate_dynamic(&small(4, 12)).unwrap();
        let differing = a
            .iter()
            .zip(&c)
            .filter(|(x, y)| x.ranges != y.ranges)
            .count();
        assert!(differing > a.len() / 2, "another seed changes most scans");
        // Histories over many laps differ between seeds.
        let objs = dynamic_objects();
        assert_ne!(
            simulate_object_states(&objs, 200, 1).unwrap(),
            simulate_object_states(&objs, 200, 2).unwrap()
        );
    }

    #[test]
    fn objects_keep_clear_of_the_path_and_the_walls() {
        let base = static_scene();
        let g = base.geometry;
        let objs = dynamic_objects();
        let mut names: Vec<&str> = objs.iter().map(|o| o.name.as_str()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), objs.len(), "names are unique");
        let mut union = base.occupied.clone();
        let mut owner = vec![usize::MAX; g.len()];
        for (j, o) in objs.iter().enumerate() {
            assert!(!o.cells.is_empty(), "{} has cells", o.name);
            assert!(
                ["door", "box", "furniture"].contains(&o.kind.as_str()),
                "{}: kind {}",
                o.name,
                o.kind
            );
            for (c, k) in o.cells.cells() {
                assert!(c < g.width && k < g.height, "{} inside the grid", o.name);
                let i = g.index(c, k);
                assert!(base.inside[i], "{}: cell ({c}, {k}) inside E", o.name);
                assert!(
                    !base.occupied[i],
                    "{}: cell ({c}, {k}) overlaps a static obstacle",
                    o.name
                );
                assert_eq!(owner[i], usize::MAX, "{}: objects overlap", o.name);
                owner[i] = j;
                union[i] = true;
            }
        }
        // The door fills the gap exactly: walls on both sides, in line with them.
        let door = objs.iter().find(|o| o.kind == "door").unwrap();
        let d = door.cells;
        for k in d.k0..d.k1 {
            assert!(
                base.occupied[g.index(d.c0 - 1, k)] && base.occupied[g.index(d.c1, k)],
                "the door closes a gap between two walls (row {k})"
            );
        }
        // Every object (and everything else) stays MIN_CLEARANCE from every pose, even with all
        // present; a fine step covers the corners.
        let all = StaticScene {
            occupied: union,
            ..base.clone()
        };
        for step in [0.1, 0.013] {
            let poses = static_trajectory(step, 1, u64::MAX).unwrap();
            for p in &poses {
                let c = all.clearance(p.x, p.y, 1.0);
                assert!(
                    c >= MIN_CLEARANCE - 1e-9,
                    "pose ({}, {}) is {c:.3} m from an obstacle",
                    p.x,
                    p.y
                );
            }
            for o in &objs {
                let nearest = poses
                    .iter()
                    .map(|p| o.cells.distance(&g, p.x, p.y))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    nearest >= MIN_CLEARANCE - 1e-9,
                    "{} is {nearest:.3} m from the path",
                    o.name
                );
                assert!(
                    nearest <= 1.6,
                    "{} is {nearest:.3} m from the path: too far to be seen well",
                    o.name
                );
            }
        }
    }

    #[test]
    fn every_object_is_seen_often() {
        // With all objects present, count the beams of one default lap whose true range the object
        // shortens: every object must cut many beams, i.e. be observed on every lap.
        let cfg = SimConfig::default();
        let base = static_scene();
        let g = base.geometry;
        let poses = static_trajectory(cfg.pose_step, 1, u64::MAX).unwrap();
        let (a0, da) = cfg.beam_angles();
        for o in dynamic_objects() {
            let mut occ = base.occupied.clone();
            for (c, k) in o.cells.cells() {
                occ[g.index(c, k)] = true;
            }
            let mut cut = 0;
            for p in &poses {
                for i in 0..cfg.beams {
                    let a = p.theta + a0 + da * i as f64;
                    let without = ray_cast(&g, &base.occupied, p.x, p.y, a, cfg.z_max);
                    let with = ray_cast(&g, &occ, p.x, p.y, a, cfg.z_max);
                    cut += (with < without - 1e-9) as usize;
                }
            }
            assert!(cut >= 50, "{}: only {cut} beams a lap see it", o.name);
        }
    }

    #[test]
    fn empirical_rates_match_the_chains() {
        let objs = dynamic_objects();
        let laps = 2000;
        let states = simulate_object_states(&objs, laps, 99).unwrap();
        assert_eq!(states.len(), laps);
        for (j, o) in objs.iter().enumerate() {
            let h: Vec<bool> = states.iter().map(|s| s[j]).collect();
            let e = EmpiricalRates::of(&h);
            assert_eq!(e.from_free + e.from_occupied, laps as u64 - 1, "steps");
            for (what, p, got, n) in [
                ("p01", o.p01, e.p01.unwrap(), e.from_free),
                ("p10", o.p10, e.p10.unwrap(), e.from_occupied),
            ] {
                let se = (p * (1.0 - p) / n as f64).sqrt();
                assert!(
                    (got - p).abs() < 4.0 * se,
                    "{}: empirical {what} {got:.4} vs {p} (n = {n}, se {se:.4})",
                    o.name
                );
            }
            // The occupied fraction is near the stationary probability (correlated samples: a
            // loose bound).
            let pi = o.stationary_occupied();
            assert!(
                (e.occupied_fraction - pi).abs() < 0.08,
                "{}: present {:.3} of the laps, stationary {pi:.3}",
                o.name,
                e.occupied_fraction
            );
        }
        // Lap 0 follows the stationary distribution: over many seeds, box_fast (1/3) starts present
        // about a third of the time.
        let fast = objs.iter().position(|o| o.name == "box_fast").unwrap();
        let starts = (0..3000u64)
            .filter(|&s| simulate_object_states(&objs, 1, s).unwrap()[0][fast])
            .count();
        let f = starts as f64 / 3000.0;
        assert!(
            (f - 1.0 / 3.0).abs() < 0.03,
            "box_fast starts present {f:.3}"
        );
    }

    #[test]
    fn empirical_rates_count_transitions() {
        let e = EmpiricalRates::of(&[false, true, true, false, false, true]);
        assert_eq!(
            (
                e.from_free,
                e.free_to_occupied,
                e.from_occupied,
                e.occupied_to_free
            ),
            (3, 2, 2, 1)
        );
        assert_eq!((e.p01, e.p10), (Some(2.0 / 3.0), Some(0.5)));
        assert_eq!(e.occupied_fraction, 0.5);
        let never = EmpiricalRates::of(&[true, true]);
        assert_eq!((never.p01, never.p10), (None, Some(0.0)), "never free");
    }

    #[test]
    fn scans_see_the_objects_of_their_lap() {
        // A noise-free beam model: every reading is z* to the millimetre, so each scan must match a
        // ray cast against its own lap's occupancy.
        let cfg = DynamicConfig {
            sim: noise_free(SimConfig {
                seed: 4,
                beams: 7,
                laps: 8,
                ..SimConfig::default()
            }),
            ..DynamicConfig::default()
        };
        let (scene, scans) = simulate_dynamic(&cfg).unwrap();
        let per_lap = scans_per_lap(&cfg) as usize;
        let g = scene.base.geometry;
        let fast = scene
            .objects
            .iter()
            .position(|o| o.name == "box_fast")
            .unwrap();
        let history = scene.history(fast);
        assert!(
            history.contains(&true) && history.contains(&false),
            "seed 4 must show box_fast both present and absent in 8 laps: {history:?}"
        );
        let (mut shorter, mut checked) = (0, 0);
        for lap in 0..cfg.laps() {
            let occ = scene.occupancy(lap).unwrap();
            for s in &scans[lap * per_lap..(lap + 1) * per_lap] {
                for (i, &z) in s.ranges.iter().enumerate() {
                    let p = s.sensor_pose;
                    let z_star = ray_cast(&g, &occ, p.x, p.y, s.beam_angle(i), 3.0);
                    assert_eq!(
                        z,
                        millimetres(z_star, 3.0),
                        "lap {lap} scan {}",
                        s.source_line
                    );
                    checked += 1;
                    let z_static =
                        ray_cast(&g, &scene.base.occupied, p.x, p.y, s.beam_angle(i), 3.0);
                    shorter += (z_star < z_static - 1e-9) as usize;
                }
            }
        }
        assert_eq!(checked, scans.len() * 7);
        assert!(shorter > 0, "some beams hit a present object");
        // Present box_fast: a beam from the loop's north side straight at it reads its face.
        let present = history.iter().position(|&s| s).unwrap();
        let absent = history.iter().position(|&s| !s).unwrap();
        let (x, y, north) = (3.2, 4.5, std::f64::consts::FRAC_PI_2);
        let hit = ray_cast(&g, &scene.occupancy(present).unwrap(), x, y, north, 3.0);
        let miss = ray_cast(&g, &scene.occupancy(absent).unwrap(), x, y, north, 3.0);
        assert!(
            (hit - 0.7).abs() < 1e-9,
            "box_fast's south face at 0.7 m: {hit}"
        );
        assert!(
            (miss - 1.5).abs() < 1e-9,
            "the hall's north wall at 1.5 m: {miss}"
        );
    }

    #[test]
    fn random_layouts_with_people_and_long_steps() {
        // Noise-free beams again: each scan must be the ray cast against its step's occupancy plus
        // the people where they are then, and objects hold their state for both laps of a step.
        let cfg = DynamicConfig {
            sim: noise_free(SimConfig {
                seed: 3,
                layout: Layout::Random,
                beams: 9,
                laps: 6,
                ..SimConfig::default()
            }),
            rates: Rates::Fast,
            laps_per_step: 2,
            people: 2,
            ..DynamicConfig::default()
        };
        let (scene, scans) = simulate_dynamic(&cfg).unwrap();
        assert_eq!(cfg.steps(), 3);
        assert_eq!(scene.states.len(), 3, "one state row per step");
        assert!(scene.objects.len() >= 4, "{} objects", scene.objects.len());
        assert!(scene.objects.iter().all(|o| (o.p01, o.p10) == (0.3, 0.3)));
        assert_eq!(scene.walkers.len(), 2);
        let layout = random_scene(3).unwrap();
        assert_eq!(scene.base, layout.scene, "the seed's layout");
        let per_step = scans_per_step(&cfg) as usize;
        assert_eq!(per_step, 2 * scans_per_lap(&cfg) as usize);
        assert_eq!(scans.len(), 3 * per_step);
        let g = scene.base.geometry;
        let z_max = layout.z_max;
        let mut transient = vec![false; g.len()];
        let mut blocked_by_people = 0;
        for (j, s) in scans.iter().enumerate() {
            let mut occ = scene.occupancy(j / per_step).unwrap();
            let without = occ.clone();
            let p = s.sensor_pose;
            for w in &scene.walkers {
                for (c, k) in w.cells(&scene.base, s.timestamp, p.x, p.y) {
                    occ[g.index(c, k)] = true;
                    transient[g.index(c, k)] = true;
                }
            }
            for (i, &z) in s.ranges.iter().enumerate() {
                let z_star = ray_cast(&g, &occ, p.x, p.y, s.beam_angle(i), z_max);
                assert_eq!(
                    z,
                    millimetres(z_star, z_max as f32),
                    "scan {}",
                    s.source_line
                );
                let z_map = ray_cast(&g, &without, p.x, p.y, s.beam_angle(i), z_max);
                blocked_by_people += (z_star < z_map - 1e-9) as usize;
            }
        }
        assert!(blocked_by_people > 0, "people are seen");
        assert_eq!(
            transient, scene.transient,
            "the transient cells are those people covered"
        );
        let t = dynamic_truth(&scene);
        for (i, &tr) in t.transient.iter().enumerate() {
            if tr {
                assert!(!scene.base.occupied[i]);
                assert_ne!(t.class[i], class::STATIC_OCCUPIED);
            }
        }
    }

    #[test]
    fn truth_classes_and_rates() {
        let (scene, _) = simulate_dynamic(&small(5, 2)).unwrap();
        let t = dynamic_truth(&scene);
        let g = t.geometry;
        let n = g.len();
        assert_eq!((t.p01.len(), t.p10.len(), t.class.len()), (n, n, n));
        let object_cells: usize = scene.objects.iter().map(|o| o.cells.len()).sum();
        let dynamic = t.class.iter().filter(|&&c| c == class::DYNAMIC).count();
        assert_eq!(dynamic, object_cells, "one dynamic cell per object cell");
        for i in 0..n {
            let want = if t.class[i] == class::DYNAMIC {
                continue;
            } else if scene.base.occupied[i] {
                class::STATIC_OCCUPIED
            } else {
                class::STATIC_FREE
            };
            assert_eq!(t.class[i], want, "class of cell {i}");
            assert_eq!(
                (t.p01[i], t.p10[i]),
                (0.0, 0.0),
                "static cell {i} never changes"
            );
        }
        for o in &scene.objects {
            let (c, k) = (o.cells.c0, o.cells.k0);
            let i = g.index(c, k);
            assert_eq!(
                (t.p01[i], t.p10[i]),
                (o.p01 as f32, o.p10 as f32),
                "{}",
                o.name
            );
        }
        assert!(t.p01.iter().chain(&t.p10).all(|v| v.is_finite()), "no NaN");
        assert_eq!(t.objects.len(), scene.objects.len());
        assert!(t.objects.iter().all(|o| o.states.len() == 5));
    }

    #[test]
    fn truth_files_round_trip() {
        let cfg = small(6, 3);
        let (scene, _) = simulate_dynamic(&cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("dyn");
        write_dynamic_truth(&out, &scene, &cfg).unwrap();
        let t = dynamic_truth(&scene);
        let set = read_dynamic_truth(&out).unwrap();
        assert_eq!(set.geometry, scene.base.geometry, "geometry");
        assert_eq!(set.get("p01").unwrap(), t.p01.as_slice());
        assert_eq!(set.get("p10").unwrap(), t.p10.as_slice());
        let cls: Vec<u8> = set.get("class").unwrap().iter().map(|&v| v as u8).collect();
        assert_eq!(cls, t.class);
        let ins = set.get("inside").unwrap();
        assert!(
            ins.iter()
                .zip(&scene.base.inside)
                .all(|(a, b)| (*a == 1.0) == *b)
        );
        // The static truth is there too.
        let stat = super::super::read_truth(&out).unwrap();
        assert_eq!(
            stat.get("occupancy").unwrap().len(),
            scene.base.geometry.len()
        );
        let text = std::fs::read_to_string(out.join("truth_dynamic.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["laps"], 6);
        assert_eq!(v["scans_per_step"], 384);
        assert!((v["step_seconds"].as_f64().unwrap() - 38.4).abs() < 1e-9);
        assert_eq!(v["classes"]["dynamic"], 3);
        let objs = v["objects"].as_array().unwrap();
        assert_eq!(objs.len(), scene.objects.len());
        for (j, o) in objs.iter().enumerate() {
            let h: String = scene
                .history(j)
                .iter()
                .map(|&s| if s { '1' } else { '0' })
                .collect();
            assert_eq!(o["states"].as_str().unwrap(), h, "history of {}", o["name"]);
            assert_eq!(o["cells"]["c0"], scene.objects[j].cells.c0);
            assert!(o["empirical"]["occupied_fraction"].is_f64());
        }
        assert!(
            std::fs::read_dir(&out).unwrap().all(|e| !e
                .unwrap()
                .file_name()
                .to_string_lossy()
                .contains(".tmp")),
            "no temporary files left"
        );
        assert!(
            matches!(read_dynamic_truth(dir.path()), Err(Error::Io { .. })),
            "no truth_dynamic.exr there"
        );
        assert!(
            matches!(
                write_dynamic_truth(&out, &scene, &small(7, 3)),
                Err(Error::Param(_))
            ),
            "laps must match"
        );
    }

    #[test]
    fn bad_configs_are_errors() {
        for (what, cfg) in [
            ("one lap", small(1, 1)),
            ("zero laps", small(0, 1)),
            ("too many readings", small(1 << 40, 1)),
            (
                "bad beam model",
                DynamicConfig {
                    sim: SimConfig {
                        w_hit: 0.5,
                        ..small(3, 1).sim
                    },
                    ..DynamicConfig::default()
                },
            ),
            (
                "zero laps per step",
                DynamicConfig {
                    laps_per_step: 0,
                    ..small(4, 1)
                },
            ),
            (
                "one step of two laps",
                DynamicConfig {
                    laps_per_step: 2,
                    ..small(2, 1)
                },
            ),
            (
                "too many people",
                DynamicConfig {
                    people: MAX_PEOPLE + 1,
                    ..small(3, 1)
                },
            ),
            (
                "objects of no cells",
                DynamicConfig {
                    object_sides: (0, 2),
                    ..small(3, 1)
                },
            ),
        ] {
            assert!(
                matches!(simulate_dynamic(&cfg), Err(Error::Param(_))),
                "{what} must be a parameter error"
            );
        }
        let mut objs = dynamic_objects();
        objs[0].p01 = 0.0;
        objs[0].p10 = 0.0;
        assert!(matches!(
            simulate_object_states(&objs, 3, 1),
            Err(Error::Param(_))
        ));
        objs[0].p01 = f64::NAN;
        assert!(matches!(
            simulate_object_states(&objs, 3, 1),
            Err(Error::Param(_))
        ));
    }
}
