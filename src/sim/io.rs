//! Files the simulator writes: the scans as a CARMEN `ROBOTLASER1` log, and the truth as a ROS map
//! (`truth.pgm` + `truth.yaml`) and an OpenEXR image (`truth.exr`, layers `occupancy` and `inside`).

use std::io::Write as _;
use std::path::Path;

use super::scene::StaticScene;
use crate::error::{Error, Location, Result};
use crate::grid::LayerSet;
use crate::output::{
    ROS_FREE_THRESH, ROS_OCCUPIED_THRESH, read_exr, write_atomic, write_exr, write_ros_map,
};
use crate::scan::Scan;

/// Host name written in every message.
const HOSTNAME: &str = "fieldmap-sim";

/// Stem of the truth files in a directory.
const TRUTH_STEM: &str = "truth";

/// Write `scans` to `path` as a CARMEN log, atomically.
///
/// Line 1 is `# fieldmap simulate static seed=<seed>`, then two `PARAM` lines (the first scan's
/// maximum range and angular resolution), then one line per scan in the CARMEN layout
/// `ROBOTLASER1 laser_type start_angle fov angular_res max_range accuracy remission_mode n r1..rn
/// n_remissions laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv forward_safety_dist
/// side_safety_dist turn_axis ipc_timestamp ipc_hostname logger_timestamp` with laser type 0,
/// accuracy 0.01, remission mode 0, no remissions, the robot pose equal to the laser pose, zero
/// velocities and safety distances, and host name `fieldmap-sim`. `fov = (n − 1)·angular_res`.
///
/// Precision: ranges and the maximum range `{:.3}` (millimetres), positions and timestamps `{:.6}`,
/// angles (start, resolution, headings) in Rust's shortest round-trip form, so a simulated scan
/// (ranges already whole millimetres, positions whole micrometres) reads back exactly.
///
/// Errors: [`Error::Param`] for a scan without a `sensor_max` (ROBOTLASER1 needs a maximum range)
/// or with non-finite or negative values; [`Error::Io`] naming `path`.
pub fn write_carmen_robotlaser(path: &Path, scans: &[Scan], seed: u64) -> Result<()> {
    for (j, s) in scans.iter().enumerate() {
        check_scan(s).map_err(|m| Error::Param(format!("{}: scan {j}: {m}", path.display())))?;
    }
    let io = |e: std::io::Error| Error::io(path, e);
    write_atomic(path, |w| {
        writeln!(w, "# fieldmap simulate static seed={seed}").map_err(io)?;
        if let Some(s) = scans.first() {
            let max = s.sensor_max.unwrap_or(0.0);
            writeln!(
                w,
                "PARAM robot_front_laser_max {max:.3} 0.000000 {HOSTNAME} 0.000000"
            )
            .map_err(io)?;
            let res_deg = s.angle_step.to_degrees();
            writeln!(
                w,
                "PARAM laser_front_laser_resolution {res_deg} 0.000000 {HOSTNAME} 0.000000"
            )
            .map_err(io)?;
        }
        for s in scans {
            let n = s.ranges.len();
            let fov = s.angle_step * n.saturating_sub(1) as f64;
            let max = s.sensor_max.unwrap_or(0.0);
            write!(
                w,
                "ROBOTLASER1 0 {} {} {} {max:.3} 0.01 0 {n}",
                s.angle_start, fov, s.angle_step
            )
            .map_err(io)?;
            for r in &s.ranges {
                write!(w, " {r:.3}").map_err(io)?;
            }
            let p = s.sensor_pose;
            let pose = format!("{:.6} {:.6} {}", p.x, p.y, p.theta);
            writeln!(
                w,
                " 0 {pose} {pose} 0 0 0 0 0 {t:.6} {HOSTNAME} {t:.6}",
                t = s.timestamp
            )
            .map_err(io)?;
        }
        Ok(())
    })
}

/// Why a scan cannot be written as ROBOTLASER1, if it cannot.
fn check_scan(s: &Scan) -> std::result::Result<(), String> {
    let Some(max) = s.sensor_max else {
        return Err("has no maximum range, which ROBOTLASER1 requires".into());
    };
    if !(max.is_finite() && max > 0.0) {
        return Err(format!("maximum range {max} must be finite and > 0"));
    }
    let p = s.sensor_pose;
    if ![p.x, p.y, p.theta, s.angle_start, s.angle_step, s.timestamp]
        .iter()
        .all(|v| v.is_finite())
    {
        return Err("pose, angles and timestamp must be finite".into());
    }
    if let Some(r) = s.ranges.iter().find(|r| !(r.is_finite() && **r >= 0.0)) {
        return Err(format!("range {r} must be finite and >= 0"));
    }
    if s.ranges.len() > crate::log::MAX_BEAMS {
        return Err(format!(
            "{} beams, more than a log may hold ({})",
            s.ranges.len(),
            crate::log::MAX_BEAMS
        ));
    }
    Ok(())
}

/// Write the truth of `scene` into `dir` (created if missing): `truth.pgm` + `truth.yaml`, a ROS map
/// with every cell known (walls and boxes occupied, the rest free), and `truth.exr` with layers
/// `occupancy` (1 occupied, 0 free) and `inside` (1 in the evaluation region `E`, else 0). Each file
/// is written atomically.
pub fn write_truth(dir: &Path, scene: &StaticScene) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let g = &scene.geometry;
    if scene.occupied.len() != g.len() || scene.inside.len() != g.len() {
        return Err(Error::Param(format!(
            "scene layers have {} and {} cells, the grid has {}",
            scene.occupied.len(),
            scene.inside.len(),
            g.len()
        )));
    }
    let occupancy: Vec<f32> = scene
        .occupied
        .iter()
        .map(|&o| if o { 1.0 } else { 0.0 })
        .collect();
    let inside: Vec<f32> = scene
        .inside
        .iter()
        .map(|&o| if o { 1.0 } else { 0.0 })
        .collect();
    let known = vec![1.0f32; g.len()];
    write_ros_map(
        dir,
        TRUTH_STEM,
        g,
        &occupancy,
        &known,
        ROS_OCCUPIED_THRESH,
        ROS_FREE_THRESH,
    )?;
    let mut set = LayerSet::new(*g);
    set.push("occupancy", occupancy);
    set.push("inside", inside);
    write_exr(&dir.join(format!("{TRUTH_STEM}.exr")), &set)
}

/// Read `dir/truth.exr` back: a layer set with (at least) layers `occupancy` and `inside`.
///
/// Errors: those of [`read_exr`], and [`Error::Parse`] naming the file if either layer is missing.
pub fn read_truth(dir: &Path) -> Result<LayerSet> {
    let path = dir.join(format!("{TRUTH_STEM}.exr"));
    let set = read_exr(&path)?;
    for name in ["occupancy", "inside"] {
        if set.get(name).is_none() {
            return Err(Error::parse(
                &path,
                Location::File,
                format!("a truth image needs a layer `{name}`"),
            ));
        }
    }
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::{ReadOptions, open_scans};
    use crate::output::{RosCell, read_ros_map};
    use crate::sim::{SimConfig, simulate_static, static_scene};

    #[test]
    fn robotlaser_log_reads_back_exactly() {
        let cfg = SimConfig {
            seed: 5,
            ..SimConfig::default()
        };
        let (_, scans) = simulate_static(&cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sim.log");
        write_carmen_robotlaser(&path, &scans, cfg.seed).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text.lines().next(),
            Some("# fieldmap simulate static seed=5"),
            "header comment"
        );
        let first = text.lines().find(|l| l.starts_with("ROBOTLASER1")).unwrap();
        assert_eq!(
            first.split_ascii_whitespace().count(),
            1 + 7 + 1 + 19 + 1 + 14,
            "field count of {first}"
        );
        let mut reader = open_scans(&path, &ReadOptions::default()).unwrap();
        let back: Vec<Scan> = reader.by_ref().map(|s| s.unwrap()).collect();
        assert_eq!(back.len(), scans.len(), "every scan is read back");
        assert_eq!(reader.stats().params, 2, "two PARAM lines");
        for (a, b) in scans.iter().zip(&back) {
            assert_eq!(
                a.ranges, b.ranges,
                "ranges are whole millimetres and read back exactly"
            );
            assert_eq!(
                (a.sensor_pose.x, a.sensor_pose.y),
                (b.sensor_pose.x, b.sensor_pose.y),
                "positions"
            );
            let dth = crate::scan::wrap_angle(a.sensor_pose.theta - b.sensor_pose.theta);
            assert!(
                dth.abs() < 1e-12,
                "heading {} read back as {}",
                a.sensor_pose.theta,
                b.sensor_pose.theta
            );
            assert_eq!(
                (a.angle_start, a.angle_step, a.sensor_max),
                (b.angle_start, b.angle_step, b.sensor_max),
                "beam geometry"
            );
            assert!((a.timestamp - b.timestamp).abs() < 1e-9, "timestamp");
        }
    }

    #[test]
    fn a_scan_without_max_range_is_refused() {
        let (_, mut scans) = simulate_static(&SimConfig::default()).unwrap();
        scans[3].sensor_max = None;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.log");
        assert!(
            matches!(
                write_carmen_robotlaser(&path, &scans, 1),
                Err(Error::Param(_))
            ),
            "no max range"
        );
        assert!(!path.exists(), "nothing is written");
    }

    #[test]
    fn truth_files_round_trip() {
        let scene = static_scene();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("truth-dir");
        write_truth(&out, &scene).unwrap();
        let set = read_truth(&out).unwrap();
        assert_eq!(set.geometry, scene.geometry, "geometry");
        let occ = set.get("occupancy").unwrap();
        let ins = set.get("inside").unwrap();
        for i in 0..scene.geometry.len() {
            assert_eq!(occ[i] == 1.0, scene.occupied[i], "occupancy of cell {i}");
            assert_eq!(ins[i] == 1.0, scene.inside[i], "inside of cell {i}");
        }
        let ros = read_ros_map(&out.join("truth.yaml")).unwrap();
        assert_eq!(ros.geometry.width, 100, "ROS map width");
        for (i, c) in ros.cells.iter().enumerate() {
            let want = if scene.occupied[i] {
                RosCell::Occupied
            } else {
                RosCell::Free
            };
            assert_eq!(*c, want, "ROS class of cell {i}");
        }
        assert!(
            matches!(read_truth(dir.path()), Err(Error::Io { .. })),
            "no truth.exr there"
        );
    }
}
