//! Entry points for the fuzz targets (`fuzz/`, cargo-fuzz): each reads untrusted bytes the way a
//! user's file would be read and must return, never panic or abort. Not part of the API.

use std::path::Path;

use super::{ReadOptions, bag, carmen, fmlog, open_scans};

/// Read every scan of `data` as a CARMEN text log.
pub fn carmen_text(data: &[u8], lenient: bool) -> usize {
    let r = carmen::CarmenReader::new(
        data,
        Path::new("fuzz.log"),
        &ReadOptions::new(lenient),
        "carmen",
    );
    r.take_while(|s| s.is_ok() || lenient).count()
}

/// Read every scan of `data` as an `.fmlog`.
pub fn fmlog(data: &[u8], lenient: bool) -> usize {
    match fmlog::FmlogReader::open(data, Path::new("fuzz.fmlog"), &ReadOptions::new(lenient)) {
        Ok(r) => r.take_while(|s| s.is_ok() || lenient).count(),
        Err(_) => 0,
    }
}

/// Decode `data` as each bag message type, in both wire formats.
pub fn bag_messages(data: &[u8]) -> usize {
    use bag::msgs::{Kind, Wire, laser_scan, pose_message, tf_message};
    let mut ok = 0;
    for wire in [Wire::Ros1, Wire::Cdr] {
        ok += usize::from(laser_scan(data, wire, Kind::LaserScan).is_ok());
        ok += usize::from(laser_scan(data, wire, Kind::MultiEchoLaserScan).is_ok());
        ok += usize::from(tf_message(data, wire).is_ok());
        for k in [
            Kind::Odometry,
            Kind::PoseStamped,
            Kind::PoseWithCovarianceStamped,
        ] {
            ok += usize::from(pose_message(data, wire, k).is_ok());
        }
    }
    ok
}

/// Write `data` to a file (one per process, in the temporary folder) and read it with
/// [`open_scans`], as `map` would: format detection, gzip, fmlog, ROS 1 bags, MCAP, sqlite3.
pub fn log_file(data: &[u8]) -> usize {
    let path = std::env::temp_dir().join(format!("fieldmap-fuzz-{}", std::process::id()));
    if std::fs::write(&path, data).is_err() {
        return 0;
    }
    let n = match open_scans(&path, &ReadOptions::default()) {
        Ok(r) => r.take(10_000).filter(Result::is_ok).count(),
        Err(_) => 0,
    };
    let _ = std::fs::remove_file(&path);
    n
}
