//! ROS bags as input: the Örebro log written as a ROS 1 bag (lz4 and bz2 chunks), ROS 2 MCAP (zstd)
//! and ROS 2 sqlite3 by `scripts/make-bag-fixtures` (tests/fixtures/bags/SOURCE.md) must map to the
//! very counts the CARMEN log gives; the pose sources and the TF static offset must give the
//! laser's pose; damaged bags must be errors naming the file and where.

use std::path::{Path, PathBuf};

use fieldmap::evidence::Backend;
use fieldmap::log::bag::msgs::Transform;
use fieldmap::log::bag::{BagOptions, PoseSource, tf};
use fieldmap::log::{ReadOptions, open_scans};
use fieldmap::mapping::{StaticConfig, run_static};
use fieldmap::scan::Scan;

use crate::common::data;

const CARMEN: &str = "orebro-gfs-corrected/orebro-corrected.log.gz";

fn fixture(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/bags")
        .join(name);
    assert!(
        p.is_file(),
        "missing bag fixture {} (made by scripts/make-bag-fixtures)",
        p.display()
    );
    p
}

fn scans(path: &Path, read: &ReadOptions) -> Vec<Scan> {
    open_scans(path, read)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .map(|s| s.unwrap_or_else(|e| panic!("{e}")))
        .collect()
}

fn counts(path: &Path, read: ReadOptions) -> (Vec<u32>, Vec<u32>) {
    let mut cfg = StaticConfig::new(path);
    cfg.source.read = read;
    let run = run_static(&cfg, Backend::Cpu, &indicatif::ProgressBar::hidden())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(run.accumulate.scans_used, 237, "{}", path.display());
    (run.counts.hits.to_vec(), run.counts.misses.to_vec())
}

/// The CARMEN log as a bag stores it: `LaserScan` keeps its angles in float32, and TF keeps the
/// heading as a quaternion (written from `sin(θ/2)`, `cos(θ/2)` in float64). Nothing else is
/// rounded — ranges are float32 in both — so this log's counts must equal each bag's exactly.
fn carmen_as_a_bag_stores_it(dir: &Path) -> PathBuf {
    let out = dir.join("carmen-as-stored.fmlog");
    let mut w = fieldmap::log::FmlogWriter::create(&out).unwrap();
    for mut s in scans(&data(CARMEN), &ReadOptions::default()) {
        s.angle_start = s.angle_start as f32 as f64;
        s.angle_step = s.angle_step as f32 as f64;
        let p = s.sensor_pose;
        let t = Transform {
            translation: [p.x, p.y, 0.0],
            rotation: [0.0, 0.0, (p.theta / 2.0).sin(), (p.theta / 2.0).cos()],
        };
        s.sensor_pose = tf::pose2(&tf::isometry(&t));
        w.append_scan(&s).unwrap();
    }
    w.finish().unwrap();
    out
}

#[test]
fn bags_give_the_carmen_logs_counts_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let want = counts(
        &carmen_as_a_bag_stores_it(dir.path()),
        ReadOptions::default(),
    );
    // The float32 angles alone move a few beams across cell edges: measured, 24 of the 2 M cells'
    // miss counts differ from the CARMEN log read in float64 (orebro.bag).
    let exact = counts(&data(CARMEN), ReadOptions::default());
    let moved = exact.1.iter().zip(&want.1).filter(|(a, b)| a != b).count();
    assert!(moved < 100, "{moved} cells moved by float32 angles");
    let visits: u64 = want.0.iter().chain(&want.1).map(|&v| v as u64).sum();
    assert!(visits > 1_000_000, "{visits} cell visits");
    for name in ["orebro.bag", "orebro-bz2.bag", "orebro.mcap", "orebro.db3"] {
        let got = counts(&fixture(name), ReadOptions::default());
        for (layer, a, b) in [("hits", &want.0, &got.0), ("misses", &want.1, &got.1)] {
            let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
            assert_eq!(a.len(), b.len(), "{name}: grid size");
            assert_eq!(
                differ, 0,
                "{name}: {differ} cells of {layer} differ from the CARMEN log's"
            );
        }
    }
}

#[test]
fn every_pose_source_and_the_static_laser_offset_give_the_lasers_pose() {
    let carmen = scans(&data(CARMEN), &ReadOptions::default());
    let with = |source: Option<&str>| ReadOptions {
        lenient: false,
        bag: BagOptions {
            scan_topic: Some("/scan".into()),
            pose_source: source.map(|s| s.parse::<PoseSource>().unwrap()),
        },
    };
    for (file, source) in [
        ("orebro.mcap", None),
        ("orebro.db3", Some("odom:/odom")),
        ("orebro.bag", Some("pose:/pose")),
        ("orebro.bag", Some("tf:odom")),
        // The laser sits 0.25 m ahead, 0.1 m right and turned 0.2 rad on the base: the TF static
        // transform base_link → laser must be composed.
        ("orebro-offset.mcap", None),
        ("orebro-offset.mcap", Some("odom:/odom")),
        ("orebro-offset.mcap", Some("pose:/pose")),
    ] {
        let got = scans(&fixture(file), &with(source));
        assert_eq!(got.len(), carmen.len(), "{file} {source:?}");
        let mut worst = 0.0f64;
        for (a, b) in carmen.iter().zip(&got) {
            let d = (a.sensor_pose.x - b.sensor_pose.x)
                .abs()
                .max((a.sensor_pose.y - b.sensor_pose.y).abs())
                .max(fieldmap::scan::wrap_angle(a.sensor_pose.theta - b.sensor_pose.theta).abs());
            worst = worst.max(d);
            assert_eq!(a.ranges, b.ranges, "{file}: ranges");
            // Odometry / pose messages carry a covariance: its (x, y, yaw) block reaches the scan,
            // carried through the lever arm where the laser is offset (a heading error of the base
            // moves the laser sideways by the arm: var = var_base + var_yaw · arm_⊥²).
            let cov = b.pose_cov.map(|c| [c[0], c[1], c[4], c[8]]);
            match source {
                Some(s) if !s.starts_with("tf:") => {
                    let (ax, ay) = if file.contains("offset") {
                        (0.25, -0.10)
                    } else {
                        (0.0, 0.0)
                    };
                    let yaw = b.sensor_pose.theta - if file.contains("offset") { 0.2 } else { 0.0 };
                    let (dx, dy) = (
                        -yaw.sin() * ax - yaw.cos() * ay,
                        yaw.cos() * ax - yaw.sin() * ay,
                    );
                    let want = [
                        0.01 + 0.0025 * dx * dx,
                        0.0025 * dx * dy,
                        0.01 + 0.0025 * dy * dy,
                        0.0025,
                    ];
                    let got = cov.unwrap_or_else(|| panic!("{file} {s}: no covariance"));
                    for k in 0..4 {
                        assert!(
                            (got[k] - want[k]).abs() < 1e-12,
                            "{file} {s}: {got:?} vs {want:?}"
                        );
                    }
                }
                _ => assert_eq!(cov, None, "{file} {source:?}"),
            }
        }
        assert!(worst < 1e-9, "{file} {source:?}: pose off by {worst}");
    }
}

#[test]
fn bag_choices_and_damage_are_errors_that_say_what_and_where() {
    let dir = tempfile::tempdir().unwrap();
    let err = |path: &Path, read: &ReadOptions| -> String {
        match open_scans(path, read) {
            Err(e) => e.to_string(),
            Ok(mut r) => match r.find(|s| s.is_err()) {
                Some(Err(e)) => e.to_string(),
                _ => panic!("{}: read without an error", path.display()),
            },
        }
    };
    let read = |scan: Option<&str>, pose: Option<&str>| ReadOptions {
        lenient: false,
        bag: BagOptions {
            scan_topic: scan.map(Into::into),
            pose_source: pose.map(|p| p.parse().unwrap()),
        },
    };
    let mcap = fixture("orebro.mcap");
    let e = err(&mcap, &read(Some("/front"), None));
    assert!(
        e.contains("orebro.mcap")
            && e.contains("--scan-topic /front")
            && e.contains("/scan (sensor_msgs/msg/LaserScan, 237 messages)"),
        "{e}"
    );
    let e = err(&mcap, &read(None, Some("tf:world")));
    assert!(
        e.contains("frame `world`") && e.contains("base_link"),
        "{e}"
    );
    let e = err(&mcap, &read(None, Some("odom:/pose")));
    assert!(
        e.contains("/pose") && e.contains("nav_msgs/Odometry"),
        "{e}"
    );
    assert!("gps:/fix".parse::<PoseSource>().is_err());

    // Truncated anywhere: an error naming the file and a byte offset or message, never a panic.
    for name in ["orebro.bag", "orebro-bz2.bag", "orebro.mcap", "orebro.db3"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        for cut in [20, bytes.len() / 3, bytes.len() / 2, bytes.len() - 7] {
            let p = dir.path().join(format!("cut-{cut}-{name}"));
            std::fs::write(&p, &bytes[..cut]).unwrap();
            if name.ends_with(".db3") {
                // sqlite: a cut through pages that hold rows is an error; through free space at
                // the end it is not (the rows are all there), so only "no panic, file named".
                if let Ok(r) = open_scans(&p, &ReadOptions::default()) {
                    let got: Vec<_> = r.collect();
                    assert!(got.len() <= 237, "{name} cut at {cut}");
                    for e in got.iter().filter_map(|s| s.as_ref().err()) {
                        assert!(e.to_string().contains(&format!("cut-{cut}-")), "{e}");
                    }
                } else if let Err(e) = open_scans(&p, &ReadOptions::default()) {
                    assert!(e.to_string().contains(&format!("cut-{cut}-")), "{e}");
                }
                continue;
            }
            let e = err(&p, &ReadOptions::default());
            assert!(
                e.contains(&format!("cut-{cut}-{name}"))
                    && (e.contains("byte offset") || e.contains("message")),
                "{name} cut at {cut}: {e}"
            );
        }
        // Bytes flipped in the middle: an error or a read, never a panic.
        let mut bad = bytes.clone();
        for b in &mut bad[bytes.len() / 2..bytes.len() / 2 + 64] {
            *b ^= 0x5a;
        }
        let p = dir.path().join(format!("flipped-{name}"));
        std::fs::write(&p, &bad).unwrap();
        if let Ok(r) = open_scans(&p, &ReadOptions::default()) {
            for s in r {
                if let Err(e) = s {
                    assert!(e.to_string().contains("flipped-"), "{e}");
                }
            }
        }
    }
}
