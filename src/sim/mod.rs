//! Simulated static test scene with ground truth (docs/methods.md J.1), deterministic for a seed.
//!
//! Why: the thesis evaluates its static methods (classical OGM, MRF filter, MRF and GRF prediction) on
//! a simulated map whose truth is known (Fig. 4.8, Table 4.1). The simulator gives the same kind of
//! data — scans along a closed trajectory, with the ground truth beside them — as an ordinary CARMEN
//! `ROBOTLASER1` log plus `truth.{pgm,yaml,exr}`, so every later stage reads it like a real log.
//!
//! # The scene (our layout; docs/methods.md only fixes its kind)
//!
//! 100 × 100 cells of 0.1 m (10 × 10 m, origin (0, 0)); north is up:
//!
//! ```text
//! y=10 ████████████████████████████████████████
//!      █ west room   █ middle room  █ east room █
//!      █   ▪  ┌──┐   █  (never      █   ▪ ┌──┐ █     ▪ box, ┌┐ trajectory loop
//!      █      └┐ │   █   entered) ▪ █     │ ┌┘ █
//! y=6  ██████ ┃ █████████ door ██████████ ┃ ███
//!      █      ┃                           ┃   █     hall: the main loop, 1.5 m
//!      █      ┌───────────────────────────┐   █     inside its walls
//!      █      │     ▪          ▪          │   █
//!      █      └───────────────────────────┘   █
//!      █                          ▪           █
//! y=0  ████████████████████████████████████████
//! ```
//!
//! * Outer walls 2 cells (0.2 m) thick; interior walls also 0.2 m. The evaluation region `E`
//!   ([`StaticScene::inside`]) is every cell inside the outer walls.
//! * A wall at y ∈ [6.0, 6.2] m separates the hall (south, 9.6 × 5.8 m) from three rooms in the north
//!   (x ∈ [0.2, 3.4], [3.6, 6.8], [7.0, 9.8] m, 3.6 m deep), each with a 1 m door in that wall
//!   (x ∈ [1.2, 2.2], [4.7, 5.7], [7.8, 8.8] m). So: four rooms, the hall being one.
//! * Six boxes of 0.3–0.6 m: three in the hall, one in each northern room.
//! * The trajectory ([`static_trajectory`]) is a counter-clockwise rectangle 1.5 m inside the hall's
//!   walls (x ∈ [1.7, 8.3], y ∈ [1.7, 4.5] m) with excursions through the west and east doors round
//!   small loops in those rooms: 38.4 m a lap, 384 poses at the default 0.1 m step, every pose at
//!   least [`MIN_CLEARANCE`] = 0.3 m from any obstacle. The middle room ([`UNVISITED_ROOM`]) is never
//!   entered: the sensor sees into it through its door from the hall, but its box and the middle of
//!   its north wall lie more than `z_max` = 3 m from every pose, so no beam reaches them, and the
//!   rest of its far half is touched only by the odd random or max-range reading that passes
//!   through a wall (A.2's failure modes): under 2 % of those cells. About a third of the interior
//!   wall and box cells stay unobserved — what the prediction methods are for.
//!
//! # Random layouts ([`Layout::Random`], [`random_scene`])
//!
//! One map can only support claims about that map, so `simulate static --layout random --seed N`
//! draws a scene of the same kind from the seed: 12–18 × 10–14 m, a corridor 1.6–2.4 m wide across
//! it with a row of rooms (2.5–5 m wide, at least 3 m deep, one 0.8–1.2 m door each) on either side,
//! 0–3 boxes a room and 0–2 along the corridor walls. The trajectory ([`trajectory_along`] its
//! waypoints) drives east and back west along two lanes 0.4 m apart in the corridor and, at each
//! door it passes, goes in once round a loop 0.6 m inside the room's walls; two rooms are never
//! entered ([`RandomScene::unvisited_rooms`]) and are seen only through their doors. The sensor
//! range is drawn too (3–5 m in 0.5 m steps) and replaces `z_max`. Walls lie on whole cells, every
//! pose keeps [`MIN_CLEARANCE`], and the layout's random stream (seed ^ [`LAYOUT_SEED_XOR`]) is
//! apart from the beam noise's. Because every other room is toured, more is observed than in the
//! thesis scene: about 80–90 % of the interior wall and box cells (the thesis scene: two thirds).
//!
//! # The sensor (docs/methods.md A.2)
//!
//! `z*` is the exact distance along the ray to the first occupied cell ([`ray_cast`]), capped at
//! `z_max`. A reading is drawn from the four-part mixture: a Gaussian around `z*` truncated to
//! `[0, z_max]` (rejection), an exponential truncated to `[0, z*]` (inverse CDF), the point mass
//! `z_max` (no return) or a uniform on `[0, z_max)`. Choices where A.2 is open:
//!
//! * When nothing lies within range (`z* = z_max`) the "hit" part returns `z_max` — no return — rather
//!   than a Gaussian around `z_max`, which would invent a wall at the range limit in half the beams.
//! * Readings are rounded to whole millimetres (what the log's `{:.3}` keeps) and positions to
//!   micrometres, so the scans returned in memory are exactly those a reader gets back from the log.
//!   `z_max` must therefore be a whole number of millimetres.
//! * The sensor sits at the robot's pose (no mounting offset); scans are 0.1 s apart.

mod dynamic;
mod io;
mod layout;
mod movers;
pub mod objects;
mod raycast;
mod scene;

pub use dynamic::{
    CellRange, DynamicConfig, DynamicObject, DynamicScene, DynamicTruth, EmpiricalRates,
    MAX_PEOPLE, ObjectTruth, STATE_SEED_XOR, class, dynamic_objects, dynamic_truth, lap_seconds,
    read_dynamic_truth, scans_per_lap, scans_per_step, simulate_dynamic, simulate_object_states,
    write_dynamic_truth,
};
pub use io::{read_truth, write_carmen_robotlaser, write_truth};
pub use layout::{LAYOUT_SEED_XOR, RandomScene, random_scene};
pub use movers::{
    OBJECT_SEED_XOR, Rates, WALKER_RADIUS, WALKER_SEED_XOR, WALKER_SPEED, Walker, random_objects,
    random_walkers,
};
pub use raycast::ray_cast;
pub use scene::{
    MIN_CLEARANCE, StaticScene, UNVISITED_ROOM, lap_length, static_scene, static_trajectory,
    trajectory_along,
};

use kernels_ref::rng::SplitMix64;

use crate::error::{Error, Result};
use crate::scan::Scan;

/// Time between consecutive scans, seconds.
pub const SCAN_PERIOD: f64 = 0.1;

/// The most readings (scans × beams) one simulation may produce (1 GiB of ranges).
pub const MAX_READINGS: u64 = 1 << 28;

/// Which scene [`simulate_static`] simulates.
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
pub enum Layout {
    /// The fixed thesis scene ([`static_scene`], [`static_trajectory`]); the seed only drives the
    /// beam noise.
    #[default]
    Thesis,
    /// A layout drawn from the seed ([`random_scene`]), simulated with its own sensor range.
    Random,
}

/// Parameters of the static simulation: sensor, trajectory sampling and the A.2 beam model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimConfig {
    /// Seed of the random generator; the same seed gives the same scans (and, for
    /// [`Layout::Random`], the same scene).
    pub seed: u64,
    /// The scene (default [`Layout::Thesis`]). The dynamic simulator places its objects by hand on
    /// the thesis scene and draws them on a random layout. Absent from older serialised
    /// configurations, which meant the thesis scene.
    #[serde(default)]
    pub layout: Layout,
    /// Beams per scan (default 19). With one beam it points straight ahead.
    pub beams: usize,
    /// Field of view in degrees, first to last beam (default 180).
    pub fov_deg: f64,
    /// Maximum range in metres (default 3.0); a reading of exactly `z_max` is "no return". Ignored for
    /// [`Layout::Random`], which simulates with the range the layout draws ([`RandomScene::z_max`]).
    pub z_max: f64,
    /// Arc length between poses, metres (default 0.1).
    pub pose_step: f64,
    /// Registration error: the logged pose of every scan is its true pose plus an independent
    /// `N(0, σ²)` in x and y, σ in metres (default 0: exact poses). The beams are drawn from the true
    /// pose, so a map from the log sees walls blurred by σ — what SLAM-corrected real logs do at
    /// about a cell.
    #[serde(default)]
    pub pose_noise: f64,
    /// How many times the trajectory is driven (default 1).
    pub laps: usize,
    /// Weight of the Gaussian "hit" part (default 0.90).
    pub w_hit: f64,
    /// Weight of the exponential "short" part (default 0.04).
    pub w_short: f64,
    /// Weight of the "max range" point mass (default 0.02).
    pub w_max: f64,
    /// Weight of the uniform "random" part (default 0.04).
    pub w_rand: f64,
    /// Standard deviation of the hit part, metres (default 0.02).
    pub sigma_hit: f64,
    /// Rate of the short part, 1/m (default 1.0).
    pub lambda_short: f64,
}

impl Default for SimConfig {
    /// The defaults of docs/methods.md A.2 and J.1 (seed 1).
    fn default() -> Self {
        SimConfig {
            seed: 1,
            layout: Layout::Thesis,
            beams: 19,
            fov_deg: 180.0,
            z_max: 3.0,
            pose_step: 0.1,
            pose_noise: 0.0,
            laps: 1,
            w_hit: 0.90,
            w_short: 0.04,
            w_max: 0.02,
            w_rand: 0.04,
            sigma_hit: 0.02,
            lambda_short: 1.0,
        }
    }
}

impl SimConfig {
    /// The "IR-like" preset of J.1: two beams at ±90° (the robot's two side-looking IR sensors),
    /// everything else as [`SimConfig::default`].
    pub fn ir_like() -> Self {
        SimConfig {
            beams: 2,
            fov_deg: 180.0,
            ..SimConfig::default()
        }
    }

    /// Check every parameter; [`Error::Param`] names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::Param(what.to_string()));
        if self.beams == 0 || self.beams > crate::log::MAX_BEAMS {
            return bad(&format!(
                "beams must be between 1 and {}, got {}",
                crate::log::MAX_BEAMS,
                self.beams
            ));
        }
        if !(self.fov_deg.is_finite() && self.fov_deg > 0.0 && self.fov_deg <= 360.0) {
            return bad(&format!(
                "field of view must be in (0, 360] degrees, got {}",
                self.fov_deg
            ));
        }
        if !(self.z_max.is_finite() && self.z_max >= 0.001 && self.z_max <= 1000.0) {
            return bad(&format!(
                "z_max must be between 0.001 and 1000 m, got {}",
                self.z_max
            ));
        }
        if ((self.z_max * 1000.0) - (self.z_max * 1000.0).round()).abs() > 1e-6 {
            return bad(&format!(
                "z_max must be a whole number of millimetres (readings are logged to 1 mm), got {}",
                self.z_max
            ));
        }
        let w = [
            ("w_hit", self.w_hit),
            ("w_short", self.w_short),
            ("w_max", self.w_max),
            ("w_rand", self.w_rand),
        ];
        if let Some((name, v)) = w.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return bad(&format!("{name} must be a finite weight >= 0, got {v}"));
        }
        let sum: f64 = w.iter().map(|(_, v)| v).sum();
        if (sum - 1.0).abs() > 1e-6 {
            return bad(&format!(
                "the beam-model weights must sum to 1, they sum to {sum}"
            ));
        }
        if !(self.sigma_hit.is_finite() && self.sigma_hit >= 0.0) {
            return bad(&format!("sigma_hit must be >= 0 m, got {}", self.sigma_hit));
        }
        if !(self.lambda_short.is_finite() && self.lambda_short > 0.0) {
            return bad(&format!(
                "lambda_short must be > 0 per metre, got {}",
                self.lambda_short
            ));
        }
        if self.laps == 0 {
            return bad("laps must be at least 1");
        }
        if !(self.pose_noise.is_finite() && (0.0..=10.0).contains(&self.pose_noise)) {
            return bad(&format!(
                "pose noise must be between 0 and 10 m, got {}",
                self.pose_noise
            ));
        }
        Ok(())
    }

    /// Beam angles relative to the heading: `(angle_start, angle_step)` in radians.
    fn beam_angles(&self) -> (f64, f64) {
        if self.beams == 1 {
            (0.0, 0.0)
        } else {
            let fov = self.fov_deg.to_radians();
            (-fov / 2.0, fov / (self.beams - 1) as f64)
        }
    }
}

/// Draw one reading from the A.2 mixture for true range `z_star` (see the module docs).
fn sample_range(rng: &mut SplitMix64, cfg: &SimConfig, z_star: f64) -> f64 {
    let z_max = cfg.z_max;
    let u = rng.uniform();
    let (c_hit, c_short, c_max) = (
        cfg.w_hit,
        cfg.w_hit + cfg.w_short,
        cfg.w_hit + cfg.w_short + cfg.w_max,
    );
    if u < c_hit {
        if z_star >= z_max {
            return z_max;
        }
        // Rejection from N(z*, σ²) restricted to [0, z_max]: with z* in [0, z_max) at least about
        // half of the draws are accepted unless σ is large against z_max; the cap only guards that case.
        for _ in 0..256 {
            let z = z_star + cfg.sigma_hit * rng.normal();
            if (0.0..=z_max).contains(&z) {
                return z;
            }
        }
        z_star
    } else if u < c_short {
        if z_star <= 0.0 {
            return 0.0;
        }
        // Inverse CDF of λ e^{−λz} / (1 − e^{−λz*}) on [0, z*].
        let l = cfg.lambda_short;
        let v = rng.uniform();
        (-(1.0 - v * (1.0 - (-l * z_star).exp())).ln() / l).clamp(0.0, z_star)
    } else if u < c_max {
        z_max
    } else {
        rng.range(0.0, z_max)
    }
}

/// A reading rounded to whole millimetres as f32 (at most `z_max`): the value the log keeps.
fn millimetres(z: f64, z_max: f32) -> f32 {
    let mm = (z.clamp(0.0, z_max as f64) * 1000.0).round();
    ((mm as f32) / 1000.0).min(z_max)
}

/// Scan number `j` (0-based) of a simulation, taken at `pose` against `occupied`: readings drawn
/// from the A.2 mixture around the exact ray-cast range, timestamp `j·SCAN_PERIOD`, source line
/// `j + 1` (shared by the static and dynamic simulators).
pub(crate) fn scan_at(
    cfg: &SimConfig,
    rng: &mut SplitMix64,
    j: usize,
    pose: crate::scan::Pose2,
    geometry: &crate::grid::GridGeometry,
    occupied: &[bool],
) -> Scan {
    let (angle_start, angle_step) = cfg.beam_angles();
    let z_max32 = cfg.z_max as f32;
    let mut scan = Scan {
        source_line: j as u64 + 1,
        timestamp: ((j as f64 * SCAN_PERIOD) * 1e6).round() / 1e6,
        sensor_pose: pose,
        pose_cov: None,
        angle_start,
        angle_step,
        sensor_max: Some(z_max32),
        ranges: Vec::with_capacity(cfg.beams),
    };
    for i in 0..cfg.beams {
        let z_star = ray_cast(
            geometry,
            occupied,
            pose.x,
            pose.y,
            scan.beam_angle(i),
            cfg.z_max,
        );
        scan.ranges
            .push(millimetres(sample_range(rng, cfg, z_star), z_max32));
    }
    scan
}

/// Simulate the static scene chosen by `cfg.layout`: the truth and one scan per trajectory pose (see
/// the module docs).
///
/// Scans have `angle_start = −fov/2`, `angle_step = fov/(beams − 1)` (one beam: straight ahead),
/// `sensor_max = Some(z_max)` (readings equal to it are no return), timestamps 0, 0.1, 0.2, … s and
/// `source_line` 1, 2, 3, …. Deterministic: the same configuration gives bit-identical scans.
///
/// For [`Layout::Random`] the scene and trajectory are [`random_scene`]`(cfg.seed)` and `z_max` is
/// the layout's own range, whatever `cfg.z_max` says: the range is part of what the seed varies
/// (call [`random_scene`] for it and the unvisited rooms).
///
/// Errors: [`Error::Param`] for a configuration [`SimConfig::validate`] rejects, or one that would
/// produce more than [`MAX_READINGS`] readings.
pub fn simulate_static(cfg: &SimConfig) -> Result<(StaticScene, Vec<Scan>)> {
    cfg.validate()?;
    let max_poses = MAX_READINGS / cfg.beams as u64;
    let (scene, poses, cfg) = match cfg.layout {
        Layout::Thesis => (
            static_scene(),
            static_trajectory(cfg.pose_step, cfg.laps, max_poses)?,
            cfg.clone(),
        ),
        Layout::Random => {
            let layout = random_scene(cfg.seed)?;
            let poses = trajectory_along(&layout.waypoints, cfg.pose_step, cfg.laps, max_poses)?;
            let cfg = SimConfig {
                z_max: layout.z_max,
                ..cfg.clone()
            };
            (layout.scene, poses, cfg)
        }
    };
    let mut rng = SplitMix64::new(cfg.seed);
    // Registration error: its own stream, so scans are those of the noise-free run but for the
    // poses written with them.
    let mut pose_rng = SplitMix64::new(cfg.seed ^ POSE_NOISE_SEED_XOR);
    let scans = poses
        .into_iter()
        .enumerate()
        .map(|(j, pose)| {
            let mut scan = scan_at(&cfg, &mut rng, j, pose, &scene.geometry, &scene.occupied);
            if cfg.pose_noise > 0.0 {
                let p = &mut scan.sensor_pose;
                p.x = ((p.x + cfg.pose_noise * pose_rng.normal()) * 1e6).round() / 1e6;
                p.y = ((p.y + cfg.pose_noise * pose_rng.normal()) * 1e6).round() / 1e6;
            }
            scan
        })
        .collect();
    Ok((scene, scans))
}

/// Seed offset of the pose-noise stream ([`SimConfig::pose_noise`]).
pub const POSE_NOISE_SEED_XOR: u64 = 0x9e37_79b9;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulation_is_deterministic_for_a_seed() {
        let cfg = SimConfig {
            seed: 7,
            ..SimConfig::default()
        };
        let (scene_a, a) = simulate_static(&cfg).unwrap();
        let (scene_b, b) = simulate_static(&cfg).unwrap();
        assert_eq!(scene_a, scene_b, "the scene does not depend on anything");
        assert_eq!(a, b, "same seed, same scans");
        let (_, c) = simulate_static(&SimConfig {
            seed: 8,
            ..cfg.clone()
        })
        .unwrap();
        assert_eq!(
            a.len(),
            c.len(),
            "the trajectory does not depend on the seed"
        );
        let differing = a
            .iter()
            .zip(&c)
            .filter(|(x, y)| x.ranges != y.ranges)
            .count();
        assert!(
            differing > a.len() / 2,
            "another seed must change most scans, changed {differing} of {}",
            a.len()
        );
        assert!(
            a.iter()
                .zip(&c)
                .all(|(x, y)| x.sensor_pose == y.sensor_pose),
            "poses do not depend on the seed"
        );
    }

    #[test]
    fn default_config_has_the_documented_shape() {
        let cfg = SimConfig::default();
        let (scene, scans) = simulate_static(&cfg).unwrap();
        assert_eq!(
            (
                scene.geometry.width,
                scene.geometry.height,
                scene.geometry.resolution
            ),
            (100, 100, 0.1),
            "grid"
        );
        assert!(
            (lap_length() - 38.4).abs() < 1e-9,
            "lap length {}",
            lap_length()
        );
        assert_eq!(scans.len(), 384, "one scan per 0.1 m of a 38.4 m lap");
        let s = &scans[0];
        assert_eq!(s.ranges.len(), 19, "19 beams");
        assert!(
            (s.angle_start + std::f64::consts::FRAC_PI_2).abs() < 1e-15,
            "starts at -90°: {}",
            s.angle_start
        );
        assert!(
            (s.angle_step - 10f64.to_radians()).abs() < 1e-15,
            "10° apart: {}",
            s.angle_step
        );
        assert_eq!(s.sensor_max, Some(3.0), "sensor max is z_max");
        assert!(
            scans.windows(2).all(|w| w[1].timestamp > w[0].timestamp),
            "timestamps increase"
        );
        assert!(
            (scans[10].timestamp - 1.0).abs() < 1e-9,
            "0.1 s apart: {}",
            scans[10].timestamp
        );
        let (_, two) = simulate_static(&SimConfig {
            laps: 2,
            ..cfg.clone()
        })
        .unwrap();
        assert_eq!(two.len(), 768, "two laps");
        assert_eq!(
            two[384].sensor_pose, scans[0].sensor_pose,
            "the second lap repeats the first"
        );
        let (_, ir) = simulate_static(&SimConfig::ir_like()).unwrap();
        let s = &ir[0];
        assert_eq!(s.ranges.len(), 2, "IR preset: 2 beams");
        assert!(
            (s.angle_start + std::f64::consts::FRAC_PI_2).abs() < 1e-15
                && (s.angle_step - std::f64::consts::PI).abs() < 1e-15,
            "at ±90°"
        );
    }

    #[test]
    fn every_pose_is_free_with_clearance() {
        let scene = static_scene();
        let poses = static_trajectory(0.1, 1, u64::MAX).unwrap();
        for (j, p) in poses.iter().enumerate() {
            assert!(
                !scene.occupied_at(p.x, p.y),
                "pose {j} {p:?} is inside an obstacle"
            );
            let d = scene.clearance(p.x, p.y, 1.0);
            assert!(
                d >= MIN_CLEARANCE - 1e-9,
                "pose {j} at ({}, {}) is only {d:.3} m from an obstacle",
                p.x,
                p.y
            );
        }
        // A finer step visits every part of the path, corners included.
        for p in static_trajectory(0.013, 1, u64::MAX).unwrap() {
            assert!(
                scene.clearance(p.x, p.y, 1.0) >= MIN_CLEARANCE - 1e-9,
                "pose {p:?} too close to an obstacle"
            );
        }
        // Poses are 0.1 m apart along the path, heading along it.
        for w in poses.windows(2) {
            let d = (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
            assert!(
                (d - 0.1).abs() < 1e-5 || d < 0.1,
                "consecutive poses {d} m apart"
            );
        }
        let last = poses[poses.len() - 1];
        assert!(
            (last.x - poses[0].x).hypot(last.y - poses[0].y) <= 0.1 + 1e-5,
            "the loop closes"
        );
    }

    #[test]
    fn the_unvisited_room_has_no_pose_and_unseen_walls() {
        let [x0, y0, x1, y1] = UNVISITED_ROOM;
        let scene = static_scene();
        // The room is closed but for its door: walls at its sides and north.
        assert!(
            scene.occupied_at(x0 - 0.05, (y0 + y1) / 2.0)
                && scene.occupied_at(x1 + 0.05, (y0 + y1) / 2.0),
            "side walls"
        );
        assert!(scene.occupied_at((x0 + x1) / 2.0, y1 + 0.05), "north wall");
        for p in static_trajectory(0.01, 1, u64::MAX).unwrap() {
            let inside = p.x >= x0 && p.x <= x1 && p.y >= y0 && p.y <= y1;
            assert!(
                !inside,
                "pose {p:?} is inside the room that must stay unvisited"
            );
            // Its north wall is out of range from everywhere.
            assert!(
                ((x0 + x1) / 2.0 - p.x).abs().max(y1 - p.y) > 3.0,
                "pose {p:?} within 3 m of the unseen wall"
            );
        }
    }

    /// Per-cell beam incidences (hits + misses) of all scans (also used by the layout tests).
    pub(super) fn incidences(
        scene: &StaticScene,
        scans: &[Scan],
        max_range_is_free: bool,
    ) -> Vec<u32> {
        use crate::evidence::{NoReturn, SensorConfig, scan_beams};
        use kernels_ref::beams::BeamFrame;
        use kernels_ref::types::EvidenceParams;
        use std::sync::atomic::{AtomicU32, Ordering};
        let g = scene.geometry;
        let frame = BeamFrame {
            origin_x: g.origin_x,
            origin_y: g.origin_y,
            resolution: g.resolution,
        };
        let sensor = SensorConfig {
            max_range_is_free,
            ..SensorConfig::default()
        };
        let no_return = NoReturn {
            threshold: None,
            source: "test".into(),
        };
        let mut beams = Vec::new();
        for s in scans {
            scan_beams(s, &frame, &sensor, &no_return, &mut beams);
        }
        let (h, m): (Vec<AtomicU32>, Vec<AtomicU32>) = (0..g.len())
            .map(|_| (AtomicU32::new(0), AtomicU32::new(0)))
            .unzip();
        let p = EvidenceParams {
            width: g.width,
            row0: 0,
            rows: g.height,
            n_beams: beams.len() as u32,
        };
        kernels_ref::beam_evidence(&p, &beams, &h, &m);
        h.iter()
            .zip(&m)
            .map(|(a, b)| a.load(Ordering::Relaxed) + b.load(Ordering::Relaxed))
            .collect()
    }

    #[test]
    fn parts_of_the_scene_stay_unobserved() {
        let (scene, scans) = simulate_static(&SimConfig::default()).unwrap();
        let g = scene.geometry;
        // No beam reaches past z_max (3 m), whatever it reads: cells farther than that from every
        // pose are never observed. The unvisited room's box and the middle of its north wall are such.
        let out_of_reach = |c: u32, k: u32| {
            let (x, y) = g.cell_center(c, k);
            scans.iter().all(|s| {
                (x - s.sensor_pose.x).abs().max((y - s.sensor_pose.y).abs()) > 3.0 + g.resolution
            })
        };
        for (x, y, what) in [
            (5.05, 8.45, "box"),
            (4.85, 9.85, "north wall"),
            (5.15, 9.95, "north wall"),
        ] {
            let (c, k) = g.cell_of(x, y).unwrap();
            assert!(
                scene.occupied[g.index(c, k)],
                "the {what} of the unvisited room at ({x}, {y}) is occupied"
            );
            assert!(
                out_of_reach(c, k),
                "the {what} of the unvisited room at ({x}, {y}) is out of reach"
            );
        }
        for free in [false, true] {
            let n = incidences(&scene, &scans, free);
            for k in 0..g.height {
                for c in 0..g.width {
                    if n[g.index(c, k)] > 0 {
                        assert!(
                            !out_of_reach(c, k),
                            "cell ({c}, {k}) is out of reach but observed"
                        );
                    }
                }
            }
        }
        // Random and max-range readings pass through walls (A.2's failure modes), so "unobserved" is
        // statistical elsewhere: the unvisited room's far half is almost never touched.
        let n = incidences(&scene, &scans, false);
        let [x0, _, x1, y1] = UNVISITED_ROOM;
        let (mut cells, mut seen) = (0, 0);
        for k in 0..g.height {
            for c in 0..g.width {
                let (x, y) = g.cell_center(c, k);
                if x > x0 && x < x1 && y > 7.6 && y < y1 {
                    cells += 1;
                    seen += (n[g.index(c, k)] > 0) as usize;
                }
            }
        }
        assert!(
            seen * 50 < cells,
            "{seen} of {cells} cells of the unvisited room's far half observed"
        );
        let seen_entered = |x0: f64, y0: f64| {
            let (c, k) = g.cell_of(x0, y0).unwrap();
            n[g.index(c, k)] > 0
        };
        assert!(
            seen_entered(8.85, 9.15) && seen_entered(2.45, 8.75),
            "boxes of the entered rooms are seen"
        );
        let walls = (0..g.len())
            .filter(|&i| scene.inside[i] && scene.occupied[i])
            .count();
        let unseen = (0..g.len())
            .filter(|&i| scene.inside[i] && scene.occupied[i] && n[i] == 0)
            .count();
        assert!(
            unseen * 10 > walls,
            "{unseen} of {walls} interior wall and box cells unobserved: too few for prediction"
        );
        let e = scene.inside.iter().filter(|&&v| v).count();
        let e_seen = (0..g.len())
            .filter(|&i| scene.inside[i] && n[i] > 0)
            .count();
        assert!(
            e_seen * 10 > e * 5 && e_seen * 10 < e * 9,
            "{e_seen} of {e} cells of E observed"
        );
    }

    #[test]
    fn readings_follow_the_beam_model() {
        let cfg = SimConfig {
            seed: 3,
            ..SimConfig::default()
        };
        let (scene, scans) = simulate_static(&cfg).unwrap();
        let (mut n, mut at_max, mut expected_max) = (0usize, 0usize, 0.0f64);
        let (mut in_range, mut near_truth) = (0usize, 0usize);
        for s in &scans {
            for (i, &z) in s.ranges.iter().enumerate() {
                let (p, a) = (s.sensor_pose, s.beam_angle(i));
                let z_star = ray_cast(&scene.geometry, &scene.occupied, p.x, p.y, a, cfg.z_max);
                assert!((0.0..=3.0).contains(&z), "reading {z} outside [0, z_max]");
                n += 1;
                at_max += (z == 3.0) as usize;
                expected_max += cfg.w_max + if z_star >= cfg.z_max { cfg.w_hit } else { 0.0 };
                if z_star < cfg.z_max - 0.1 {
                    in_range += 1;
                    near_truth +=
                        ((z as f64 - z_star).abs() < 3.0 * cfg.sigma_hit + 0.001) as usize;
                }
            }
        }
        let frac = at_max as f64 / n as f64;
        let want = expected_max / n as f64;
        assert!(
            frac > 0.05 && frac < 0.9,
            "implausible no-return fraction {frac}"
        );
        assert!(
            (frac - want).abs() < 0.02,
            "no-return fraction {frac}, the model expects {want}"
        );
        let near = near_truth as f64 / in_range as f64;
        assert!(
            (near - 0.9).abs() < 0.025,
            "{near} of in-range readings within 3σ of z*, expected about 0.90"
        );
    }

    #[test]
    fn bad_configs_are_errors() {
        let d = SimConfig::default();
        for (what, cfg) in [
            (
                "no beams",
                SimConfig {
                    beams: 0,
                    ..d.clone()
                },
            ),
            (
                "NaN fov",
                SimConfig {
                    fov_deg: f64::NAN,
                    ..d.clone()
                },
            ),
            (
                "zero range",
                SimConfig {
                    z_max: 0.0,
                    ..d.clone()
                },
            ),
            (
                "sub-mm range",
                SimConfig {
                    z_max: 2.5005,
                    ..d.clone()
                },
            ),
            (
                "weights",
                SimConfig {
                    w_hit: 0.5,
                    ..d.clone()
                },
            ),
            (
                "negative weight",
                SimConfig {
                    w_hit: 0.96,
                    w_rand: -0.02,
                    ..d.clone()
                },
            ),
            (
                "zero step",
                SimConfig {
                    pose_step: 0.0,
                    ..d.clone()
                },
            ),
            (
                "zero laps",
                SimConfig {
                    laps: 0,
                    ..d.clone()
                },
            ),
            (
                "too many",
                SimConfig {
                    laps: 1 << 40,
                    ..d.clone()
                },
            ),
        ] {
            assert!(
                matches!(simulate_static(&cfg), Err(Error::Param(_))),
                "{what} must be a parameter error"
            );
        }
    }
}
