//! The built binary, as a user runs it: the README's main command, failures that name the fix, and
//! outputs that other tools read back the way we meant them.

use std::path::Path;
use std::process::{Command, Output};

use fieldmap::output::ros::{
    ROS_FREE_THRESH, ROS_OCCUPIED_THRESH, RosCell, read_ros_map, ros_classify,
};

use crate::common::data;

fn fieldmap(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fieldmap"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run fieldmap")
}

/// `fieldmap map static --input INPUT --out OUT EXTRA…`.
fn map_static(input: &Path, out: &Path, extra: &[&str], env: &[(&str, &str)]) -> Output {
    let mut args = vec![
        "map",
        "static",
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    fieldmap(&args, env)
}

/// The `report.json` of an output folder.
fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

#[test]
fn cli_demo_runs_and_scores_the_map() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = fieldmap(&["demo", "--out", out.to_str().unwrap(), "--quiet"], &[]);
    assert!(o.status.success(), "demo failed: {}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("ogm") && t.contains("MSE obs") && t.contains("blur") && t.contains("grf"),
        "demo prints its table, baselines included: {t}"
    );
    for f in [
        "sim.log",
        "truth.exr",
        "truth.pgm",
        "truth.yaml",
        "ogm/map.exr",
        "ogm/probability.png",
        "ogm/map.pgm",
        "ogm/map.yaml",
        "ogm/report.json",
        "grf/map.exr",
        "dynamic/sim.log",
        "dynamic/truth_dynamic.exr",
        "dynamic/hmm/map.exr",
        "dynamic/hmm/class.png",
        "dynamic/hmm/expected_duration.png",
        "dynamic/hmm/report.json",
    ] {
        assert!(out.join(f).exists(), "demo wrote {f}");
    }
    assert!(
        t.contains("confusion") && t.contains("demo --full"),
        "demo prints the dynamic scores and where the rest is: {t}"
    );
    assert!(
        !out.join("dynamic/table5_5").exists(),
        "Table 5.5 is --full's"
    );
    let report = report(&out.join("ogm"));
    assert!(
        report["extra"]["demo"]["sim"]["laps"].is_number(),
        "the simulation's parameters as JSON"
    );
    let mse_obs = report["extra"]["demo"]["truth"]["mse_observed"]
        .as_f64()
        .expect("mse_observed in report");
    let mse_half = report["extra"]["demo"]["unknown_half"]["mse_observed"]
        .as_f64()
        .unwrap();
    assert!(
        mse_obs < 0.05 && mse_obs < mse_half / 5.0,
        "ogm MSE on observed cells {mse_obs} vs 0.5-map {mse_half}"
    );
}

/// `demo --full`'s Table 5.5 (run alone: the other parts have tests of their own).
#[test]
fn cli_demo_table_5_5_predicts_hidden_dynamic_cells() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = fieldmap(
        &[
            "demo",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
            "--only",
            "dynamic,table5_5",
        ],
        &[],
    );
    assert!(o.status.success(), "demo failed: {}", text(&o));
    let t = text(&o);
    for f in [
        "dynamic/table5_5/hmm/map.exr",
        "dynamic/table5_5/hmm-mrf/map.exr",
        "dynamic/table5_5/hmm-mrf-logit/map.exr",
        "dynamic/table5_5/hmm-grf/map.exr",
        "dynamic/table5_5/hmm-grf/logit_p10_var.png",
        "dynamic/table5_5/traces_parameters.png",
        "dynamic/table5_5/traces_derivatives.png",
        "dynamic/table5_5/traces.csv",
        "dynamic/table5_5/parameter_maps.png",
    ] {
        assert!(out.join(f).exists(), "demo wrote {f}");
    }
    assert!(
        t.contains("confusion"),
        "demo prints the dynamic scores: {t}"
    );
    // Table 5.5: hidden dynamic cells — hmm says nothing, the spatial priors predict every one,
    // hmm-grf closer to the truth than calling them static.
    assert!(t.contains("Table 5.5") && t.contains("hmm-grf"), "{t}");
    let x: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("dynamic/table5_5/experiment.json")).unwrap(),
    )
    .unwrap();
    let hidden = x["hidden_cells"].as_u64().unwrap();
    assert!(hidden > 10, "{x}");
    let rows = x["rows"].as_array().unwrap();
    assert_eq!(rows[0]["hidden"]["well_observed"].as_u64(), Some(0), "hmm");
    for r in &rows[1..] {
        assert_eq!(
            r["hidden"]["well_observed"].as_u64(),
            Some(hidden),
            "{}",
            r["method"]
        );
    }
    let labels: Vec<&str> = rows.iter().map(|r| r["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["hmm", "hmm-mrf", "hmm-mrf logit", "hmm-grf"]);
    // Issue 6's "Done means" on the scene, as they stand since issue 14: on hidden dynamic cells
    // hmm-mrf (prior on probabilities, the default) and hmm-grf predict closer to the truth than
    // calling them static, and hmm-mrf predicts some of them dynamic (issue 14: ≥ 0.6 for one of
    // them); on sparsely observed static cells the log-odds hmm-mrf's parameter errors are below
    // hmm's — hmm has a rate prior of its own now, which the default prob-space prior does not
    // beat there (Table 5.5 in the README).
    let guess = x["hidden_static_guess"][1].as_f64().unwrap();
    for k in [1, 3] {
        let e = rows[k]["hidden"]["mae_p10_dynamic"].as_f64().unwrap();
        assert!(
            e < guess,
            "{} p10 error {e} vs calling the cells static {guess}",
            labels[k]
        );
    }
    let dyn_recall = rows[1]["hidden"]["recall"][3].as_f64().unwrap();
    let grf_recall = rows[3]["hidden"]["recall"][3].as_f64().unwrap();
    assert!(
        dyn_recall.max(grf_recall) >= 0.6,
        "hmm-mrf calls {dyn_recall}, hmm-grf {grf_recall} of the hidden cells dynamic"
    );
    // Without lowering hmm's precision on the observed cells.
    let precision = |r: &serde_json::Value| r["detection"]["precision"].as_f64().unwrap();
    for r in &rows[1..] {
        assert!(
            precision(r) >= precision(&rows[0]) - 1e-12,
            "{}",
            r["label"]
        );
    }
    for key in ["mae_p01_static_free", "mae_p10_static_occupied"] {
        let (h, m) = (
            rows[0]["sparse"][key].as_f64().unwrap(),
            rows[2]["sparse"][key].as_f64().unwrap(),
        );
        assert!(m < h, "sparse cells {key}: hmm-mrf logit {m} vs hmm {h}");
    }
    let traces = x["traces"].as_array().unwrap();
    assert!(
        traces.len() >= 3
            && traces
                .iter()
                .all(|t| t["hmm"].as_array().unwrap().len() == 101)
    );
}

#[test]
fn cli_gpu_without_adapter_fails_naming_the_fix_and_auto_falls_back() {
    let dir = tempfile::tempdir().unwrap();
    let log = data("orebro-gfs-corrected/orebro-corrected.log.gz");
    let out = dir.path().join("m");
    // Only the Vulkan backend is compiled in, so asking wgpu for GL leaves no adapter at all.
    let no_gpu = [("WGPU_BACKEND", "gl")];
    let o = map_static(&log, &out, &["--backend", "gpu"], &no_gpu);
    assert_eq!(
        o.status.code(),
        Some(1),
        "gpu without adapter must fail: {}",
        text(&o)
    );
    let t = text(&o);
    assert!(
        t.contains("mesa-vulkan-drivers") && t.contains("--backend cpu"),
        "the error names the fix: {t}"
    );
    assert!(!out.exists(), "a failed run writes nothing");
    let o = map_static(&log, &out, &["--backend", "auto"], &no_gpu);
    assert!(o.status.success(), "auto falls back: {}", text(&o));
    assert!(
        text(&o).contains("falling back to the CPU"),
        "and says so: {}",
        text(&o)
    );
    let report = std::fs::read_to_string(out.join("report.json")).unwrap();
    assert!(
        report.contains("\"used\": \"cpu\""),
        "report names the backend used"
    );
    // A software adapter (lavapipe, where these tests run) is slower than the CPU path: `auto`
    // passes it by and says so; on a machine with a real GPU `auto` takes the GPU.
    let software = crate::common::gpu().info.device_type == wgpu::DeviceType::Cpu;
    let out2 = dir.path().join("m2");
    let o = map_static(&log, &out2, &["--backend", "auto"], &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(
        text(&o).contains("is a software renderer") && report_used(&out2) == "cpu",
        software,
        "{}",
        text(&o)
    );
}

fn report_used(dir: &Path) -> String {
    report(dir)["backend"]["used"]
        .as_str()
        .unwrap_or("")
        .to_string()
}

#[test]
fn cli_bad_log_fails_with_file_and_line_and_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.log");
    std::fs::write(&bad, "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.0 host 1.0\nFLASER 3 1.0 nan 3.0 0 0 0 0 0 0 1.0 host 1.0\n").unwrap();
    let out = dir.path().join("m");
    let o = map_static(&bad, &out, &["--backend", "cpu"], &[]);
    assert_eq!(o.status.code(), Some(65), "bad input data: {}", text(&o));
    let t = text(&o);
    assert!(
        t.contains("bad.log") && t.contains("line 2"),
        "error names file and line: {t}"
    );
    assert!(!out.exists(), "nothing written");
    let o = map_static(&dir.path().join("missing.log"), &out, &[], &[]);
    assert_eq!(o.status.code(), Some(66), "missing input: {}", text(&o));
    assert_eq!(
        text(&o).matches("no such file").count(),
        1,
        "the OS error once: {}",
        text(&o)
    );
    let o = map_static(
        &bad,
        &out,
        &["--backend", "cpu", "--lenient", "--quiet"],
        &[],
    );
    assert!(
        o.status.success(),
        "--lenient skips the bad record: {}",
        text(&o)
    );
    let report = report(&out);
    assert_eq!(
        report["read_stats"]["bad_records_skipped"], 1,
        "one record skipped and reported"
    );
    // Not quiet: the skipped record is named by file and line, as plain text (no `Some("…")`).
    let o = map_static(&bad, &out, &["--backend", "cpu", "--lenient"], &[]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    let note = t
        .lines()
        .skip_while(|l| !l.starts_with("--lenient: skipped 1 malformed record(s):"))
        .nth(1)
        .unwrap_or_else(|| panic!("no skipped-record note: {t}"));
    assert!(
        note.contains("bad.log") && note.contains("line 2") && !t.contains("Some("),
        "{t}"
    );
}

#[test]
fn cli_impossible_grid_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let log = data("orebro-gfs-corrected/orebro-corrected.log.gz");
    let out = dir.path().join("m");
    let o = map_static(
        &log,
        &out,
        &["--resolution", "0.00001", "--backend", "cpu"],
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("cells"),
        "says the grid is too big: {}",
        text(&o)
    );
    // Under the cell limit but over the machine's memory (1.2 G cells × ~200 B for mrf-predict):
    // refused before allocating, naming the bytes and the flags.
    let o = map_static(
        &log,
        &out,
        &[
            "--resolution",
            "0.002",
            "--method",
            "mrf-predict",
            "--backend",
            "cpu",
        ],
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        text(&o).contains("GiB") && text(&o).contains("--resolution"),
        "{}",
        text(&o)
    );
    assert!(!out.exists(), "nothing written");
    let o = map_static(&log, &out, &["--resolution=-1"], &[]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "negative resolution: {}",
        text(&o)
    );
}

/// Reload map.yaml + map.pgm with map_server's rules and compare with what the map meant, at the
/// thresholds the export should have used (and report.json says it used).
fn assert_ros_reload_matches(dir: &Path, occupied_thresh: f64, free_thresh: f64) {
    let yaml = std::fs::read_to_string(dir.join("map.yaml")).unwrap();
    assert!(
        yaml.contains(&format!("occupied_thresh: {occupied_thresh:?}\n"))
            && yaml.contains(&format!("free_thresh: {free_thresh:?}\n")),
        "{yaml}"
    );
    let r = report(dir);
    assert_eq!(
        (
            r["ros"]["occupied_thresh"].as_f64(),
            r["ros"]["free_thresh"].as_f64()
        ),
        (Some(occupied_thresh), Some(free_thresh)),
        "report.json's ros entry"
    );
    let map = fieldmap::output::exr::read_exr(&dir.join("map.exr")).unwrap();
    let ros = read_ros_map(&dir.join("map.yaml")).unwrap();
    assert_eq!(ros.geometry.width, map.geometry.width, "width");
    assert_eq!(ros.geometry.height, map.geometry.height, "height");
    assert!(
        (ros.geometry.origin_x - map.geometry.origin_x).abs() < 1e-6
            && (ros.geometry.origin_y - map.geometry.origin_y).abs() < 1e-6,
        "origin"
    );
    let (p, o) = (
        map.get("probability").unwrap(),
        map.get("observed").unwrap(),
    );
    let mut n = [0usize; 3];
    for i in 0..p.len() {
        let want = ros_classify(p[i], o[i] > 0.0, occupied_thresh, free_thresh);
        assert_eq!(ros.cells[i], want, "cell {i}: p {} observed {}", p[i], o[i]);
        n[want as usize] += 1;
        if o[i] == 0.0 {
            assert_eq!(
                ros.cells[i],
                RosCell::Unknown,
                "unobserved cell {i} must reload as unknown"
            );
        }
    }
    assert!(
        n.iter().all(|&c| c > 100),
        "all three classes present: {n:?}"
    );
}

#[test]
fn cli_intel_map_reloads_in_ros_semantics_and_scores_on_heldout_scans() {
    let dir = tempfile::tempdir().unwrap();
    let log = data("intel-lab-gfs-corrected/intel-corrected.log.gz");
    let out = dir.path().join("intel");
    let o = map_static(&log, &out, &["--holdout", "10", "--quiet"], &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert_ros_reload_matches(&out, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH);
    let r = report(&out);
    assert!(
        r["parameters"]["mrf"].is_null() && r["parameters"]["grf"].is_null(),
        "ogm's report has no other method's parameters"
    );
    // `export` rewrites the ROS files at other thresholds from map.exr.
    let o = fieldmap(
        &[
            "export",
            "--map",
            out.to_str().unwrap(),
            "--ros-occupied",
            "0.9",
            "--ros-free",
            "0.1",
        ],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert_ros_reload_matches(&out, 0.9, 0.1);
    let o = fieldmap(
        &[
            "export",
            "--map",
            out.to_str().unwrap(),
            "--ros-occupied",
            "1.5",
        ],
        &[],
    );
    assert!(
        !o.status.success() && text(&o).contains("occupied"),
        "an impossible threshold is an error: {}",
        text(&o)
    );
    let o = fieldmap(&["export", "--map", out.to_str().unwrap()], &[]);
    assert!(o.status.success(), "{}", text(&o));
    assert_ros_reload_matches(&out, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH);
    // A calibrated map exports at 0.5: its probability is a posterior (README, "Which layer for
    // what").
    let calibrated = dir.path().join("calibrated");
    let o = map_static(
        &log,
        &calibrated,
        &["--method", "mrf-predict", "--fit", "off", "--quiet"],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert_ros_reload_matches(
        &calibrated,
        fieldmap::output::ros::ROS_OCCUPIED_THRESH_CALIBRATED,
        ROS_FREE_THRESH,
    );
    let json = dir.path().join("heldout.json");
    let o = fieldmap(
        &[
            "eval",
            "--map",
            out.to_str().unwrap(),
            "--heldout",
            log.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(m["scans"], 91, "every 10th of 910 scans");
    // One beam per reading that contributes (a log without pose covariances is not traversed
    // at six sigma points), so at most 91 × 180.
    let beams = m["beams"].as_u64().unwrap();
    assert!(
        beams <= 91 * 180 && beams > 91 * 150,
        "{beams} held-out beams"
    );
    let auc = m["auc"].as_f64().expect("auc");
    // Measured 0.920 (README); a map from the other 90 % of scans must rank hit cells far above free ones.
    assert!(auc > 0.88, "held-out AUC {auc}");
}

#[test]
fn cli_convert_then_map_gives_the_same_counts() {
    let dir = tempfile::tempdir().unwrap();
    let log = data("mit-csail-course-robotlaser/csail.log");
    let fm = dir.path().join("csail.fmlog");
    let o = fieldmap(
        &["convert", log.to_str().unwrap(), fm.to_str().unwrap()],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (input, out) in [(&log, &a), (&fm, &b)] {
        let o = map_static(input, out, &["--backend", "cpu", "--quiet"], &[]);
        assert!(o.status.success(), "{}", text(&o));
    }
    let (ma, mb) = (
        fieldmap::output::exr::read_exr(&a.join("map.exr")).unwrap(),
        fieldmap::output::exr::read_exr(&b.join("map.exr")).unwrap(),
    );
    assert_eq!(ma.geometry, mb.geometry, "same grid from text and fmlog");
    assert_eq!(ma.get("hits"), mb.get("hits"), "same hits");
    assert_eq!(ma.get("misses"), mb.get("misses"), "same misses");
}

#[test]
fn cli_bounds_set_the_grid() {
    let dir = tempfile::tempdir().unwrap();
    let log = data("orebro-gfs-corrected/orebro-corrected.log.gz");
    let out = dir.path().join("m");
    // `--bounds=` form: the value starts with a minus sign.
    let o = map_static(
        &log,
        &out,
        &[
            "--backend",
            "cpu",
            "--quiet",
            "--resolution",
            "0.5",
            "--bounds=-10,-20.2,30,40",
        ],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o));
    let r = report(&out);
    assert_eq!(
        r["geometry"]["origin_x"], -10.0,
        "origin snapped to the resolution: {}",
        r["geometry"]
    );
    assert_eq!(
        r["geometry"]["origin_y"], -20.5,
        "origin snapped to the resolution: {}",
        r["geometry"]
    );
    assert_eq!(
        r["geometry"]["width"], 81,
        "(30 − (−10))/0.5 + 1 columns: {}",
        r["geometry"]
    );
    let o = map_static(&log, &out, &["--bounds", "1,2,3"], &[]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "three numbers are an error: {}",
        text(&o)
    );
}

#[test]
fn cli_map_dynamic_writes_every_layer_and_rejects_a_bad_step() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = fieldmap(
        &[
            "simulate",
            "dynamic",
            "--out",
            sim.to_str().unwrap(),
            "--laps",
            "3",
            "-q",
        ],
        &[],
    );
    assert!(o.status.success(), "simulate dynamic: {}", text(&o));
    let log = sim.join("sim.log");
    let out = dir.path().join("hmm");
    let args = |step: &str| {
        vec![
            "map".to_string(),
            "dynamic".into(),
            "--input".into(),
            log.to_str().unwrap().into(),
            "--out".into(),
            out.to_str().unwrap().into(),
            "--step".into(),
            step.into(),
            "--backend".into(),
            "cpu".into(),
            "-q".into(),
        ]
    };
    let a = args("0scans");
    let o = fieldmap(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>(), &[]);
    assert!(
        !o.status.success() && text(&o).contains("--step"),
        "{}",
        text(&o)
    );
    assert!(!out.exists(), "a refused run writes nothing");
    let a = args("38.4s");
    let o = fieldmap(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>(), &[]);
    assert!(o.status.success(), "map dynamic: {}", text(&o));
    let set = fieldmap::output::exr::read_exr(&out.join("map.exr")).unwrap();
    for l in [
        "p01",
        "p10",
        "occupancy",
        "expected_duration",
        "class",
        "observations",
    ] {
        assert!(set.get(l).is_some(), "layer {l}");
    }
    let r = report(&out);
    assert_eq!(r["steps"]["count"], 3, "3 laps of 38.4 s: {r}");
    assert!(r["em"]["cells_estimated"].as_u64().unwrap() > 1000);
}

#[test]
fn cli_map_dynamic_hmm_grf_writes_the_variance_layers_and_its_report() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = fieldmap(
        &[
            "simulate",
            "dynamic",
            "--out",
            sim.to_str().unwrap(),
            "--laps",
            "3",
            "-q",
        ],
        &[],
    );
    assert!(o.status.success(), "simulate dynamic: {}", text(&o));
    let out = dir.path().join("hmm-grf");
    let o = fieldmap(
        &[
            "map",
            "dynamic",
            "--method",
            "hmm-grf",
            "--input",
            sim.join("sim.log").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--step",
            "38.4s",
            "--ell",
            "0.2",
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    );
    assert!(
        o.status.success(),
        "map dynamic --method hmm-grf: {}",
        text(&o)
    );
    let set = fieldmap::output::exr::read_exr(&out.join("map.exr")).unwrap();
    for l in [
        "p01",
        "p10",
        "class",
        "predicted",
        "logit_p01_var",
        "logit_p10_var",
    ] {
        assert!(set.get(l).is_some(), "layer {l}");
    }
    assert!(set.get("p01").unwrap().iter().all(|p| p.is_finite()));
    for png in ["logit_p01_var.png", "logit_p10_var.png", "class.png"] {
        assert!(out.join(png).exists(), "{png}");
    }
    let r = report(&out);
    let g = &r["hmm_grf"][0];
    assert!(g["u"]["training"].as_u64().unwrap() > 1000, "{g}");
    // --ell 0.2 m at 0.05 m cells: ℓ = 4 cells.
    assert!(
        (g["u"]["grf"]["ell_cells"].as_f64().unwrap() - 4.0).abs() < 1e-9,
        "{g}"
    );
    assert!(g["v"]["mu0"].as_f64().unwrap().is_finite(), "{g}");
    // The GRF predicts at the evidence resolution only.
    let o = fieldmap(
        &[
            "map",
            "dynamic",
            "--method",
            "hmm-grf",
            "--input",
            sim.join("sim.log").to_str().unwrap(),
            "--out",
            dir.path().join("refused").to_str().unwrap(),
            "--step",
            "38.4s",
            "--query-resolution",
            "0.01",
            "-q",
        ],
        &[],
    );
    assert!(
        !o.status.success() && text(&o).contains("--query-resolution"),
        "{}",
        text(&o)
    );
}

/// `simulate dynamic --layout random ...` prints the command that maps it; running that command and
/// `eval --truth` gives detection scores, and a bad flag value is a clear error.
#[test]
fn cli_simulate_dynamic_random_scene_maps_with_the_printed_command_and_scores() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = fieldmap(
        &[
            "simulate",
            "dynamic",
            "--out",
            sim.to_str().unwrap(),
            "--layout",
            "random",
            "--seed",
            "9",
            "--rates",
            "fast",
            "--people",
            "1",
            "--laps",
            "8",
            "--laps-per-step",
            "2",
        ],
        &[],
    );
    assert!(o.status.success(), "simulate dynamic: {}", text(&o));
    let said = text(&o);
    assert!(said.contains("4 steps of"), "{said}");
    let cmd = said
        .lines()
        .find_map(|l| l.trim().strip_prefix("fieldmap "))
        .unwrap_or_else(|| panic!("no command in {said}"));
    let out = dir.path().join("map");
    let mut args: Vec<String> = cmd
        .split_whitespace()
        .map(|a| a.replace("MAP", out.to_str().unwrap()))
        .collect();
    args.extend(["--backend".into(), "cpu".into(), "-q".into()]);
    let args: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    let o = fieldmap(&args, &[]);
    assert!(o.status.success(), "{cmd}: {}", text(&o));
    let json = dir.path().join("eval.json");
    let o = fieldmap(
        &[
            "eval",
            "--map",
            out.to_str().unwrap(),
            "--truth",
            sim.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
        &[],
    );
    assert!(o.status.success(), "eval: {}", text(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let d = &v["detection"];
    assert!(d["dynamic_cells"].as_u64().unwrap() > 0, "{d}");
    assert!(d["static_accuracy"].as_f64().unwrap() > 0.95, "{d}");
    assert!(
        d["transient_cells"].as_u64().unwrap() > 0,
        "the person was seen: {d}"
    );
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sim.join("truth_dynamic.json")).unwrap())
            .unwrap();
    assert_eq!(t["steps"], 4);
    assert_eq!(t["people"].as_array().unwrap().len(), 1);
    let o = fieldmap(
        &[
            "simulate",
            "dynamic",
            "--out",
            dir.path().join("bad").to_str().unwrap(),
            "--object-sides",
            "3,x",
        ],
        &[],
    );
    assert!(
        !o.status.success() && text(&o).contains("--object-sides"),
        "{}",
        text(&o)
    );
}

/// Bad inputs the fuzzing pass of issue 15 found: a timestamp of 1e308 (the step index overflowed:
/// a panic), `convert X X` (it replaced the log it read).
#[test]
fn cli_refuses_a_far_timestamp_and_converting_a_log_onto_itself() {
    let dir = tempfile::tempdir().unwrap();
    let line = |ts: &str| {
        let ranges = vec!["1.5"; 180].join(" ");
        format!("FLASER 180 {ranges} 0 0 0 0 0 0 {ts} host {ts}\n")
    };
    let log = dir.path().join("far.log");
    std::fs::write(&log, format!("{}{}", line("0.5"), line("1e308"))).unwrap();
    let o = fieldmap(
        &[
            "map",
            "dynamic",
            "--input",
            log.to_str().unwrap(),
            "--step",
            "2s",
            "--out",
            dir.path().join("m").to_str().unwrap(),
            "--backend",
            "cpu",
            "-q",
        ],
        &[],
    );
    let t = text(&o);
    assert!(!o.status.success() && !t.contains("panicked"), "{t}");
    assert!(
        t.contains("far.log: line 2") && t.contains("time step"),
        "{t}"
    );
    // A grid far larger than memory is refused before anything is allocated, with what it needs.
    let ok = dir.path().join("ok.log");
    std::fs::write(&ok, format!("{}{}", line("0.5"), line("1.5"))).unwrap();
    let o = fieldmap(
        &[
            "map",
            "dynamic",
            "--input",
            ok.to_str().unwrap(),
            "--step",
            "1s",
            "--resolution",
            "0.0001",
            "--out",
            dir.path().join("m2").to_str().unwrap(),
            "-q",
        ],
        &[],
    );
    let t = text(&o);
    assert!(!o.status.success() && !t.contains("panicked"), "{t}");
    assert!(t.contains("GiB") && t.contains("--resolution"), "{t}");
    assert!(!dir.path().join("m2").join("map.exr").exists());
    let before = std::fs::read(&log).unwrap();
    let o = fieldmap(
        &["convert", log.to_str().unwrap(), log.to_str().unwrap()],
        &[],
    );
    let t = text(&o);
    assert!(
        !o.status.success() && t.contains("both the input and the output"),
        "{t}"
    );
    assert_eq!(std::fs::read(&log).unwrap(), before, "the log is untouched");
}

/// Every file of a folder, by name.
fn folder(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

#[test]
fn cli_a_killed_map_leaves_the_whole_old_output_set_or_the_whole_new_one() {
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let log = data("orebro-gfs-corrected/orebro-corrected.log.gz");
    let args = |res: &'static str| ["--resolution", res, "--backend", "cpu", "--quiet"];
    // The old set: a 0.1 m map, with a file of the user's beside it; the new set: 0.05 m.
    let out = dir.path().join("m");
    assert!(map_static(&log, &out, &args("0.1"), &[]).status.success());
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let old = folder(&out);
    let reference = dir.path().join("ref");
    let t0 = Instant::now();
    assert!(
        map_static(&log, &reference, &args("0.05"), &[])
            .status
            .success()
    );
    let run = t0.elapsed();
    let mut new = folder(&reference);
    new.insert("notes.txt".into(), b"mine".to_vec());
    let mut rng = kernels_ref::rng::SplitMix64::new(7);
    let (mut saw_old, mut saw_new) = (0, 0);
    for _ in 0..16 {
        // Back to the old set, then a new run killed at a random moment of it.
        std::fs::remove_dir_all(&out).unwrap();
        std::fs::create_dir(&out).unwrap();
        for (name, bytes) in &old {
            std::fs::write(out.join(name), bytes).unwrap();
        }
        let mut child = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
            .args(["map", "static", "--input", log.to_str().unwrap(), "--out"])
            .arg(&out)
            .args(args("0.05"))
            .spawn()
            .unwrap();
        std::thread::sleep(run.mul_f64(1.2 * rng.uniform()));
        let _ = child.kill();
        child.wait().unwrap();
        let now = folder(&out);
        if now == old {
            saw_old += 1;
            continue;
        }
        assert_eq!(
            now.keys().collect::<Vec<_>>(),
            new.keys().collect::<Vec<_>>(),
            "neither the old set nor the new one"
        );
        for (name, bytes) in &now {
            // map.exr's header attributes come in hash order and report.json has timings: those
            // two are checked by content, the rest byte for byte.
            match name.as_str() {
                "report.json" => {
                    assert_eq!(report(&out)["geometry"], report(&reference)["geometry"])
                }
                "map.exr" => assert_eq!(
                    fieldmap::output::exr::read_exr(&out.join(name)).unwrap(),
                    fieldmap::output::exr::read_exr(&reference.join(name)).unwrap()
                ),
                _ => assert!(*bytes == new[name], "{name} is not the new set's"),
            }
        }
        saw_new += 1;
    }
    // A run to the end removes what the killed ones left (their staging folders).
    assert!(map_static(&log, &out, &args("0.05"), &[]).status.success());
    let left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(left.len(), 2, "only m and ref: {left:?}");
    eprintln!("killed runs: {saw_old} left the old set, {saw_new} the new one");
    assert!(
        run < Duration::from_secs(3),
        "the map must be quick for this test to kill it often"
    );
}

/// `map dynamic` refuses the static methods' solver and prior flags it would ignore (issue 17), and
/// names them; flags it uses still pass.
#[test]
fn map_dynamic_rejects_flags_it_does_not_use() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    let log = data("intel-lab-gfs-corrected/intel-corrected.log.gz");
    let base = [
        "map",
        "dynamic",
        "--input",
        log.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--step",
        "400scans",
        "--backend",
        "cpu",
        "-q",
    ];
    for extra in [
        &["--solver", "cg"][..],
        &["--omega", "1.5"],
        &["--tol", "1e-3"],
        &["--order", "1"],
        &["--lambda", "0.1"],
        &["--holdout", "10", "--tol", "1e-4"],
        &["--kernel", "se"],
        &["--prior-beta", "2"],
        &["--prior-mean", "0.1"],
    ] {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        let o = fieldmap(&a, &[]);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {t}");
        assert!(
            t.contains("map dynamic --method hmm does not use") && t.contains(extra[0]),
            "{extra:?}: {t}"
        );
        assert!(!out.exists(), "a refused run writes nothing");
    }
}

/// `map static` refuses what its method would ignore (issue 17: `--method ogm --omega 1.5` ran and
/// said nothing), on the command line and in a job's arguments (`plan`, before any tile runs);
/// what the method uses passes the check.
#[test]
fn map_static_rejects_flags_its_method_does_not_use() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m");
    let log = data("intel-lab-gfs-corrected/intel-corrected.log.gz");
    let (log, out_s) = (log.to_str().unwrap(), out.to_str().unwrap());
    for (method, extra) in [
        ("ogm", &["--omega", "1.5"][..]),
        ("ogm", &["--solver", "cg"]),
        ("ogm", &["--evidence", "summed"]),
        ("ogm", &["--ell", "0.2"]),
        ("mrf-filter", &["--omega", "1.5"]),
        ("mrf-filter", &["--solver", "cg", "--omega", "1.5"]),
        ("mrf-predict", &["--kernel", "se"]),
        ("grf", &["--j", "0.5"]),
        ("grf", &["--tol", "1e-3"]),
    ] {
        let mut a = vec!["map", "static", "--method", method, "--input", log];
        a.extend(["--out", out_s, "--backend", "cpu", "-q"]);
        a.extend_from_slice(extra);
        let o = fieldmap(&a, &[]);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(2), "{method} {extra:?}: {t}");
        let said = format!("map static --method {method} does not use");
        let flag = extra.iter().rev().find(|f| f.starts_with("--")).unwrap();
        assert!(
            t.contains(&said) && t.contains(flag),
            "{method} {extra:?}: {t}"
        );
        assert!(!out.exists(), "a refused run writes nothing");
        // The same arguments in a job: refused by plan, with the job's name for them.
        let job = dir.path().join("job");
        let mut p = vec!["plan", "--job", job.to_str().unwrap(), "--quiet", "--"];
        p.extend_from_slice(&a[2..]);
        let o = fieldmap(&p, &[]);
        let t = text(&o);
        assert_ne!(o.status.code(), Some(0), "plan {method} {extra:?}: {t}");
        assert!(
            t.contains("the job's map static arguments") && t.contains(flag),
            "plan {method} {extra:?}: {t}"
        );
        assert!(
            !job.join("manifest.json").exists(),
            "a refused plan writes no manifest"
        );
    }
    // Used flags pass the check (the run itself then goes on; stopped here by a bad value, which
    // comes after the check).
    for (method, extra) in [
        (
            "mrf-filter",
            &["--solver", "sor", "--omega", "1.5", "--resolution=-1"][..],
        ),
        (
            "grf",
            &["--ell", "0.2", "--evidence", "summed", "--resolution=-1"],
        ),
        ("ogm", &["--p-occ", "0.8", "--resolution=-1"]),
    ] {
        let mut a = vec!["map", "static", "--method", method, "--input", log];
        a.extend(["--out", out_s, "--backend", "cpu", "-q"]);
        a.extend_from_slice(extra);
        let t = text(&fieldmap(&a, &[]));
        assert!(
            !t.contains("does not use") && t.contains("--resolution must be"),
            "{method} {extra:?}: {t}"
        );
    }
}
