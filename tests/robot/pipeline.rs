//! The robot chain end to end, through the binary: `simulate robot` → its frames written into a
//! real pseudo-terminal → `fieldmap capture` → `localize` (with the truth: pose RMSEs) → `map
//! static` at the smoothed poses with and without their covariance → `eval` against the walls.

use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fieldmap::robot::capture::read_frames;
use serialport::{SerialPort, TTYPort};

fn fieldmap(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .args(args)
        .output()
        .expect("run fieldmap");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "fieldmap {args:?}: {}\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn capture_localize_and_map_a_simulated_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = |s: &str| dir.path().join(s).to_string_lossy().to_string();
    fieldmap(&["simulate", "robot", "--out", &d("sim"), "--quiet"]);
    let (sim_frames, _) = read_frames(&dir.path().join("sim/run.fmlog")).unwrap();

    // The radio: the simulated frames into a pseudo-terminal, fast, then the other end closes.
    let (mut master, slave) = {
        let (m, s) = TTYPort::pair().expect("open a pseudo-terminal pair");
        (m.try_clone_native().unwrap(), s.try_clone_native().unwrap())
    };
    let slave_path = slave.name().unwrap();
    let run = d("run.fmlog");
    let mut child = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .args(["capture", "--port", &slave_path, "--out", &run])
        .args(["--duration", "60", "--quiet"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run fieldmap capture");
    let t = Instant::now();
    while std::fs::metadata(&run).map_or(0, |m| m.len()) < 16 {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "capture did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(slave);
    for chunk in sim_frames.chunks(20) {
        let bytes: Vec<u8> = chunk.iter().flat_map(|c| c.frame.encode()).collect();
        master.write_all(&bytes).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    let want = 16 + (4 + 1 + 8 + 24 + 4) * sim_frames.len() as u64;
    while std::fs::metadata(&run).map_or(0, |m| m.len()) < want {
        assert!(t.elapsed() < Duration::from_secs(40), "capture fell behind");
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(master);
    let status = child.wait().unwrap();
    let mut stdout = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut stdout)
        .unwrap();
    assert!(status.success(), "{stdout}");
    let (captured, _) = read_frames(Path::new(&run)).unwrap();
    assert_eq!(captured.len(), sim_frames.len());
    assert!(
        captured
            .iter()
            .zip(&sim_frames)
            .all(|(a, b)| a.frame == b.frame)
    );

    // Localisation: smoother ≤ filter < dead reckoning.
    fieldmap(&[
        "localize",
        &run,
        "--track",
        &d("sim/track.toml"),
        "--truth",
        &d("sim/truth_poses.csv"),
        "--out",
        &d("loc"),
        "--quiet",
    ]);
    let r = json(&dir.path().join("loc/report.json"));
    let rmse = |k: &str| r[k]["position_rmse"].as_f64().unwrap();
    let (dr, ukf, urts) = (rmse("dead_reckoning"), rmse("filter"), rmse("smoother"));
    eprintln!("pose RMSE: dead reckoning {dr:.4} m, UKF {ukf:.4} m, URTS {urts:.4} m");
    assert!(urts <= ukf && ukf < dr, "{r}");
    assert!(urts < 0.02, "{r}");

    // Maps at the smoothed poses, with and without their uncertainty, against the walls.
    let mut scores = Vec::new();
    for (input, extra) in [
        ("loc/scans.fmlog", None),
        ("loc/scans.fmlog", Some("--mean-poses")),
    ] {
        let out = d(if extra.is_some() {
            "map_mean"
        } else {
            "map_sigma"
        });
        let mut args = vec![
            "map",
            "static",
            "--input",
            &d(input),
            "--out",
            &out,
            "--resolution",
            "0.01",
            "--bounds=-0.9,-0.7,0.9,0.7",
            "--backend",
            "cpu",
            "--quiet",
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
        args.extend(extra.map(String::from));
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        fieldmap(&a);
        let e: serde_json::Value =
            serde_json::from_str(&fieldmap(&["eval", "--map", &out, "--truth", &d("sim")]))
                .unwrap();
        let mse = e["mse_observed"].as_f64().unwrap();
        let acc = e["accuracy_observed"].as_f64().unwrap();
        eprintln!("{out}: MSE on observed cells {mse:.4}, accuracy {acc:.4}");
        assert!(acc > 0.9, "{e}");
        scores.push(mse);
    }
    // Pose uncertainty makes the map softer, not wrong: no worse than the mean-pose map.
    assert!(scores[0] <= scores[1] * 1.05, "{scores:?}");
}
