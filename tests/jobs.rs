//! Tile jobs (`plan`, `tile`, `merge`) through the built binary: the merged outputs equal the
//! single banded run's, tiles done are skipped, a killed tile leaves nothing that counts, and a
//! changed input or a missing tile is refused with a message.

use std::path::Path;
use std::process::{Command, Output};

use fieldmap::output::exr::read_exr;

use crate::common::data;

fn fieldmap(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("run fieldmap")
}

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `map static --band-rows 40` and the same as a job of 40-row tiles (48 after rounding to the
/// EXR blocks), run with `tile --all --jobs 2`, on the Intel log at 0.1 m in `dir` (relative
/// paths, so the manifest's folder resolves them).
fn single_and_merged(dir: &Path, method: &str) {
    let log = data("intel-lab-gfs-corrected/intel-corrected.log.gz");
    std::fs::copy(&log, dir.join("intel.log.gz")).unwrap();
    let map = |out: &str| {
        vec![
            "--input",
            "intel.log.gz",
            "--method",
            method,
            "--resolution",
            "0.1",
            "--band-rows",
            "40",
            "--backend",
            "cpu",
            "--quiet",
            "--out",
        ]
        .into_iter()
        .map(String::from)
        .chain([out.to_string()])
        .collect::<Vec<_>>()
    };
    let mut single = vec!["map".to_string(), "static".to_string()];
    single.extend(map("single"));
    let single: Vec<&str> = single.iter().map(String::as_str).collect();
    ok(&fieldmap(dir, &single), "map static");
    let mut plan = vec!["plan", "--job", "job", "--slurm", "--quiet", "--"]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
    plan.extend(map("merged"));
    let plan: Vec<&str> = plan.iter().map(String::as_str).collect();
    ok(&fieldmap(dir, &plan), "plan");
    ok(
        &fieldmap(dir, &["tile", "job", "--all", "--jobs", "2", "--quiet"]),
        "tile --all",
    );
    ok(&fieldmap(dir, &["merge", "job", "--quiet"]), "merge");
}

/// Every layer bit for bit, and the ROS export and preview byte for byte (map.exr's bytes differ:
/// the exr crate writes its header attributes in hash order).
fn assert_same_outputs(dir: &Path) {
    let (a, b) = (
        read_exr(&dir.join("single/map.exr")).unwrap(),
        read_exr(&dir.join("merged/map.exr")).unwrap(),
    );
    assert_eq!(a.geometry, b.geometry);
    assert_eq!(a.layers, b.layers, "every layer bit for bit");
    // `compare`, streamed, agrees: exit 0 at tolerance 0, no cell differing.
    let c = fieldmap(dir, &["compare", "single", "merged", "--quiet"]);
    ok(&c, "compare");
    let table = String::from_utf8_lossy(&c.stdout);
    assert!(
        table.lines().skip(2).all(|l| l.trim_end().ends_with(" 0")),
        "{table}"
    );
    for f in ["map.pgm", "map.yaml", "probability.png", "digest.json"] {
        assert_eq!(
            std::fs::read(dir.join("single").join(f)).unwrap(),
            std::fs::read(dir.join("merged").join(f)).unwrap(),
            "{f} byte for byte"
        );
    }
    // The digest the run wrote beside its map is the map's (`fieldmap digest` of map.exr).
    let pb = indicatif::ProgressBar::hidden();
    let mut read = fieldmap::eval::digest_map(&dir.join("merged/map.exr"), 512, &pb).unwrap();
    read.source = "map.exr".into();
    let written = fieldmap::eval::read_digest(&dir.join("merged/digest.json"))
        .unwrap()
        .unwrap();
    assert_eq!(written, read, "digest.json against the map's digest");
    ok(
        &fieldmap(dir, &["compare", "single", "merged/digest.json", "--quiet"]),
        "compare with the written digest",
    );
}

#[test]
fn a_tiled_ogm_job_merges_to_the_banded_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    single_and_merged(d, "ogm");
    assert_same_outputs(d);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("job/manifest.json")).unwrap())
            .unwrap();
    let n = m["tiles"].as_array().unwrap().len();
    assert!(n >= 7, "381 rows in tiles of 48: {n}");
    // The Slurm scripts: an array over the tiles, then the merge after all of them.
    let sbatch = std::fs::read_to_string(d.join("job/slurm/tiles.sbatch")).unwrap();
    assert!(
        sbatch.contains(&format!("#SBATCH --array=0-{}%16", n - 1)),
        "{sbatch}"
    );
    assert!(
        sbatch.contains("--index \"$SLURM_ARRAY_TASK_ID\""),
        "{sbatch}"
    );
    // No --slurm-cpus: the cluster's default, and a thread per CPU the task sees.
    assert!(
        !sbatch.contains("--cpus-per-task") && !sbatch.contains("RAYON_NUM_THREADS"),
        "{sbatch}"
    );
    let submit = std::fs::read_to_string(d.join("job/slurm/submit.sh")).unwrap();
    assert!(submit.contains("--dependency=afterok:"), "{submit}");

    // A tile done is skipped; the index may come from the scheduler's environment.
    let t0 = std::fs::metadata(d.join("job/tiles/00003.json"))
        .unwrap()
        .modified()
        .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .current_dir(d)
        .args(["tile", "job"])
        .env("SLURM_ARRAY_TASK_ID", "3")
        .output()
        .unwrap();
    ok(&o, "tile from SLURM_ARRAY_TASK_ID");
    assert!(String::from_utf8_lossy(&o.stderr).contains("already done, skipped"));
    let t1 = std::fs::metadata(d.join("job/tiles/00003.json"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(t0, t1, "a done tile is not rewritten");

    // A tile killed mid-run leaves at most a temporary file: it is not done, merge refuses and
    // names it, a rerun of the remaining tiles merges to the same outputs.
    std::fs::remove_file(d.join("job/tiles/00005.json")).unwrap();
    std::fs::write(d.join("job/tiles/.00005.json.tmp-killed"), b"{\"tile\":").unwrap();
    let o = fieldmap(d, &["merge", "job", "--quiet"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not done yet (indices 5)"), "{err}");
    ok(&fieldmap(d, &["tile", "job", "--all", "--quiet"]), "rerun");
    ok(&fieldmap(d, &["merge", "job", "--quiet"]), "merge again");
    assert_same_outputs(d);

    // The input changed since the plan: refused.
    let mut bytes = std::fs::read(d.join("intel.log.gz")).unwrap();
    bytes.push(0);
    std::fs::write(d.join("intel.log.gz"), bytes).unwrap();
    std::fs::remove_file(d.join("job/tiles/00000.json")).unwrap();
    let o = fieldmap(d, &["tile", "job", "--index", "0"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("changed since the job was planned"), "{err}");
}

#[test]
fn a_tiled_mrf_filter_job_merges_to_the_banded_run() {
    let dir = tempfile::tempdir().unwrap();
    single_and_merged(dir.path(), "mrf-filter");
    assert_same_outputs(dir.path());
}

#[test]
fn tile_jobs_refuse_what_they_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::copy(
        data("intel-lab-gfs-corrected/intel-corrected.log.gz"),
        d.join("intel.log.gz"),
    )
    .unwrap();
    // grf tiles only at the evidence resolution; mrf-predict only where the whole grid would not
    // take the exact variance (then tiles could not reproduce it).
    for (method, res, why) in [
        (
            "grf --query-resolution 0.05",
            "0.1",
            "--query-resolution is tiled",
        ),
        ("mrf-predict", "0.3", "small enough for one process"),
    ] {
        let mut words: Vec<&str> = method.split(' ').collect();
        let method = words.remove(0);
        let o = fieldmap(
            d,
            &[
                "plan",
                "--job",
                "job",
                "--",
                "--input",
                "intel.log.gz",
                "--method",
                method,
                "--resolution",
                res,
                "--out",
                "m",
            ]
            .into_iter()
            .chain(words)
            .collect::<Vec<_>>(),
        );
        assert!(!o.status.success(), "{method}");
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(why),
            "{method}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // No manifest: the error names the file.
    let o = fieldmap(d, &["tile", "nowhere", "--index", "0"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("manifest.json"));
    // No index and no scheduler variable.
    ok(
        &fieldmap(
            d,
            &[
                "plan",
                "--job",
                "job",
                "--quiet",
                "--",
                "--input",
                "intel.log.gz",
                "--out",
                "m",
                "--resolution",
                "0.2",
            ],
        ),
        "plan",
    );
    let o = Command::new(env!("CARGO_BIN_EXE_fieldmap"))
        .current_dir(d)
        .args(["tile", "job"])
        .env_remove("SLURM_ARRAY_TASK_ID")
        .env_remove("JOB_COMPLETION_INDEX")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("which tile?"));
    let o = fieldmap(d, &["tile", "job", "--index", "999"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("out of range"));
}

/// Issue 17's tolerance for the tiled `mrf-predict` and `grf` against the whole-grid run: max |Δp|.
const ITERATED_MAX_DP: f64 = 1e-3;

/// `method` (`mrf-predict` or `grf`) on `log` at 0.1 m: the whole-grid run, and the job in tiles
/// of `rows` rows through its Schwarz rounds. One wave by hand first: merge then says the next round is pending
/// (exit 75); a tile whose round record is lost (killed before it wrote it) runs that round
/// again. Returns the largest |Δ| of `probability` and `beam_probability` and the report's
/// `schwarz` block.
fn iterated_tiled(log: &str, rows: &str, method: &str) -> (f64, f64, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::copy(data(log), d.join("log.gz")).unwrap();
    let map = [
        "--input",
        "log.gz",
        "--method",
        method,
        "--resolution",
        "0.1",
        "--backend",
        "cpu",
        "--quiet",
    ];
    let mut single = vec!["map", "static"];
    single.extend(map);
    single.extend(["--out", "single"]);
    ok(&fieldmap(d, &single), "map static");
    let mut plan = vec!["plan", "--job", "job", "--tile-rows", rows, "--quiet", "--"];
    plan.extend(map);
    plan.extend(["--out", "merged"]);
    ok(&fieldmap(d, &plan), "plan");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("job/manifest.json")).unwrap())
            .unwrap();
    let n = m["tiles"].as_array().unwrap().len();
    assert!(n >= 3, "{n} tiles");
    for i in 0..n {
        ok(
            &fieldmap(d, &["tile", "job", "--index", &i.to_string(), "--quiet"]),
            "tile",
        );
    }
    let o = fieldmap(d, &["merge", "job", "--quiet"]);
    assert_eq!(o.status.code(), Some(75), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("Schwarz round"));
    std::fs::remove_file(d.join("job/schwarz/r0001/00001.json")).unwrap();
    ok(
        &fieldmap(d, &["tile", "job", "--all", "--jobs", "2", "--quiet"]),
        "tile --all",
    );
    ok(&fieldmap(d, &["merge", "job", "--quiet"]), "merge");
    let (a, b) = (
        read_exr(&d.join("single/map.exr")).unwrap(),
        read_exr(&d.join("merged/map.exr")).unwrap(),
    );
    assert_eq!(a.geometry, b.geometry);
    let dmax = |name: &str| {
        let (p, q) = (a.get(name).unwrap(), b.get(name).unwrap());
        p.iter()
            .zip(q)
            .fold(0.0f64, |m, (x, y)| m.max((*x as f64 - *y as f64).abs()))
    };
    for exact in ["hits", "misses", "observed"] {
        assert_eq!(dmax(exact), 0.0, "{exact}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("merged/report.json")).unwrap())
            .unwrap();
    (
        dmax("probability"),
        dmax("beam_probability"),
        report["tiled"]["schwarz"].clone(),
    )
}

fn check_iterated(log: &str, rows: &str, method: &str) {
    let (dp, dbeam, s) = iterated_tiled(log, rows, method);
    eprintln!(
        "{method} on {log}: tiles of {rows} rows, {} Schwarz rounds, max |Δp| {dp:.2e}, max |Δ beam p| \
         {dbeam:.2e}, changes {}",
        s["rounds"], s["change"]
    );
    assert_eq!(s["converged"], true, "{s}");
    assert!(s["rounds"].as_u64().unwrap() >= 2, "{s}");
    // Per round, the slowest tile and the largest tile memory.
    let per_round = |k: &str| s[k].as_array().map_or(0, Vec::len) as u64;
    assert_eq!(
        per_round("tile_seconds_max"),
        s["rounds"].as_u64().unwrap(),
        "{s}"
    );
    assert_eq!(
        per_round("tile_peak_rss_bytes_max"),
        s["rounds"].as_u64().unwrap(),
        "{s}"
    );
    assert!(
        dp <= ITERATED_MAX_DP,
        "max |Δp| {dp:.3e} > {ITERATED_MAX_DP}"
    );
    assert!(dbeam <= ITERATED_MAX_DP, "max |Δ beam p| {dbeam:.3e}");
}

const INTEL: &str = "intel-lab-gfs-corrected/intel-corrected.log.gz";
const FR079: &str = "fr079-gfs-corrected/freiburg-079-corrected.log.gz";

#[test]
fn a_tiled_mrf_predict_job_matches_the_whole_grid_run_on_intel() {
    check_iterated(INTEL, "96", "mrf-predict");
}

#[test]
fn a_tiled_mrf_predict_job_matches_the_whole_grid_run_on_fr079() {
    check_iterated(FR079, "48", "mrf-predict");
}

#[test]
fn a_tiled_grf_job_matches_the_whole_grid_run_on_intel() {
    check_iterated(INTEL, "96", "grf");
}

#[test]
fn a_tiled_grf_job_matches_the_whole_grid_run_on_fr079() {
    check_iterated(FR079, "48", "grf");
}

/// A banded `map dynamic` (`hmm`, and `hmm-grf`, which refused to band before) fits its emission
/// and its prior share of dynamic cells to the whole grid (issue 17: both were the first band's
/// with data: q_free 0.22 and κ 1, π 1e-4 on this scene): the same emission, prior, classes and
/// map, bit for bit, as the run that holds every cell at once.
#[test]
fn a_banded_dynamic_run_fits_the_whole_grids_emission_and_prior() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &fieldmap(d, &["simulate", "dynamic", "--out", "sim", "-q"]),
        "simulate dynamic",
    );
    // hmm-grf bands too: EM band by band, its GRF step on the whole grid, the layers band by band.
    for method in ["hmm", "hmm-grf"] {
        let run = |out: String, extra: &[&str]| {
            let mut a = vec![
                "map",
                "dynamic",
                "--method",
                method,
                "--input",
                "sim/sim.log",
            ];
            a.extend(["--step", "38.4s", "--backend", "cpu", "-q", "--out", &out]);
            a.extend_from_slice(extra);
            ok(&fieldmap(d, &a), &out);
            let r: serde_json::Value =
                serde_json::from_slice(&std::fs::read(d.join(&out).join("report.json")).unwrap())
                    .unwrap();
            r
        };
        let (w, b) = (format!("{method}-whole"), format!("{method}-banded"));
        let whole = run(w.clone(), &[]);
        let banded = run(b.clone(), &["--codes-budget-mib", "1"]);
        assert_eq!(whole["bands"].as_u64(), Some(1), "{method}");
        let bands = banded["bands"].as_u64().unwrap() as usize;
        assert!(bands >= 3, "{method}: {bands} bands");
        let (mut ew, mut eb) = (whole["emission"].clone(), banded["emission"].clone());
        // The fit's time is the run's own.
        ew["seconds"] = 0.into();
        eb["seconds"] = 0.into();
        assert_eq!(ew, eb, "{method}: the banded run's emission");
        let pw = whole["prior_dynamic"][0].as_f64().unwrap();
        assert_eq!(
            banded["prior_dynamic"],
            serde_json::json!(vec![pw; bands]),
            "{method}: the prior"
        );
        assert_eq!(whole["classes"], banded["classes"], "{method}: the classes");
        assert_same_bits(
            &read_exr(&d.join(&w).join("map.exr")).unwrap(),
            &read_exr(&d.join(&b).join("map.exr")).unwrap(),
            &format!("{method}: the banded map"),
        );
    }
}

/// `map dynamic` (method hmm, the emission and the prior share of dynamic cells fitted) on the
/// simulated dynamic scene in bands of rows (a 1 MiB codes budget: 100 steps × 327 cells a row
/// give 30 bands of 10 rows), and the same arguments as a dynamic job: both fit the emission and
/// the prior share of dynamic cells to the whole grid; a tile, deleted, is rerun from the manifest
/// to the same layers; the merged outputs equal the single run's bit for bit.
#[test]
fn a_tiled_hmm_job_merges_to_the_single_dynamic_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &fieldmap(d, &["simulate", "dynamic", "--out", "sim", "-q"]),
        "simulate dynamic",
    );
    let map = |out: &'static str, method: &'static str| {
        vec![
            "--method",
            method,
            "--input",
            "sim/sim.log",
            "--step",
            "38.4s",
            "--codes-budget-mib",
            "1",
            "--backend",
            "cpu",
            "-q",
            "--out",
            out,
        ]
    };
    let with = |head: &[&'static str], out, method| {
        head.iter()
            .copied()
            .chain(map(out, method))
            .collect::<Vec<_>>()
    };
    ok(
        &fieldmap(d, &with(&["map", "dynamic"], "single", "hmm")),
        "map dynamic",
    );
    let plan = [
        "plan",
        "--job",
        "job",
        "--dynamic",
        "--slurm",
        "--slurm-cpus",
        "1",
        "--quiet",
        "--",
    ];
    ok(
        &fieldmap(d, &with(&plan, "merged", "hmm")),
        "plan --dynamic",
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("job/manifest.json")).unwrap()).unwrap();
    let tiles = manifest["tiles"].as_array().unwrap().len();
    assert!(tiles >= 3, "{tiles} tiles");
    // One CPU per task, and one thread: Slurm without CPU binding would not limit them.
    let sbatch = std::fs::read_to_string(d.join("job/slurm/tiles.sbatch")).unwrap();
    assert!(
        sbatch.contains("#SBATCH --cpus-per-task=1\n")
            && sbatch.contains("\nexport RAYON_NUM_THREADS=1\n"),
        "{sbatch}"
    );
    // The emission is the whole grid's (plan fitted it band by band): plan wrote no tile.
    assert!(
        manifest["dynamic"]["fitted_tile"].is_null(),
        "{}",
        manifest["dynamic"]
    );
    ok(
        &fieldmap(d, &["tile", "job", "--all", "--jobs", "2", "--quiet"]),
        "tile --all",
    );
    // A tile rerun from the manifest (its record deleted): the same layers and selection record.
    let k = tiles / 2;
    let (exr, json) = (
        d.join(format!("job/tiles/{k:05}.exr")),
        d.join(format!("job/tiles/{k:05}.json")),
    );
    let sel = d.join(format!("job/tiles/{k:05}.sel"));
    let (first, first_sel) = (read_exr(&exr).unwrap(), std::fs::read(&sel).unwrap());
    std::fs::remove_file(&json).unwrap();
    ok(
        &fieldmap(d, &["tile", "job", "--index", &k.to_string(), "--quiet"]),
        "tile --index",
    );
    assert_same_bits(&first, &read_exr(&exr).unwrap(), "the tile rerun");
    assert_eq!(
        first_sel,
        std::fs::read(&sel).unwrap(),
        "the rerun's selection record"
    );
    ok(&fieldmap(d, &["merge", "job", "--quiet"]), "merge");
    assert_same_bits(
        &read_exr(&d.join("single/map.exr")).unwrap(),
        &read_exr(&d.join("merged/map.exr")).unwrap(),
        "the merged map",
    );
    for f in ["class.png", "p01.png", "expected_duration.png"] {
        assert_eq!(
            std::fs::read(d.join("single").join(f)).unwrap(),
            std::fs::read(d.join("merged").join(f)).unwrap(),
            "{f} byte for byte"
        );
    }
    let report = |dir: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join(dir).join("report.json")).unwrap()).unwrap()
    };
    let (rs, rm) = (report("single"), report("merged"));
    assert_eq!(rs["bands"].as_u64(), Some(tiles as u64));
    for k in [
        "bands",
        "prior_dynamic",
        "emission",
        "classes",
        "steps",
        "beams_used",
    ] {
        let (mut s, mut m) = (rs[k].clone(), rm[k].clone());
        if k == "emission" {
            // The fit's time is the run's own.
            s["seconds"] = 0.into();
            m["seconds"] = 0.into();
        }
        assert_eq!(s, m, "report.json {k}");
    }
    assert_eq!(
        rs["em"]["cells_estimated"], rm["em"]["cells_estimated"],
        "EM's cells"
    );
    assert_eq!(rm["extra"]["tiled"]["tiles"].as_u64(), Some(tiles as u64));
    // hmm-mrf's prior couples every cell: refused, naming what to do.
    let o = fieldmap(d, &with(&plan, "m2", "hmm-mrf"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("couples every cell") && err.contains("one process"),
        "{err}"
    );
    // A dynamic job's tiles are the single run's bands: --tile-rows is refused.
    let o = fieldmap(
        d,
        &with(
            &[
                "plan",
                "--job",
                "j3",
                "--dynamic",
                "--tile-rows",
                "32",
                "--",
            ],
            "m3",
            "hmm",
        ),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--tile-rows"));
}

/// `map dynamic --method hmm-grf` in 30 bands of rows and the same arguments as a dynamic job of
/// two waves (EM, then the GRF step and the layers, whose local maps read the neighbouring tiles'
/// EM cells): a tile waits until every tile has done EM, `merge` answers 75 until every tile has
/// its layers, a tile deleted is rerun to the same layers, and the merged outputs equal the single
/// run's bit for bit, the GRF step's report (μ₀, s_f², training cells, median noise, local maps
/// and their work) included.
#[test]
fn a_tiled_hmm_grf_job_merges_to_the_single_dynamic_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        &fieldmap(d, &["simulate", "dynamic", "--out", "sim", "-q"]),
        "simulate dynamic",
    );
    let map = |head: &[&'static str], out: &'static str| {
        let mut a = head.to_vec();
        a.extend([
            "--method",
            "hmm-grf",
            "--input",
            "sim/sim.log",
            "--step",
            "38.4s",
            "--codes-budget-mib",
            "1",
            "--backend",
            "cpu",
            "-q",
            "--out",
            out,
        ]);
        a
    };
    ok(
        &fieldmap(d, &map(&["map", "dynamic"], "single")),
        "map dynamic",
    );
    let plan = [
        "plan",
        "--job",
        "job",
        "--dynamic",
        "--slurm",
        "--quiet",
        "--",
    ];
    ok(&fieldmap(d, &map(&plan, "merged")), "plan --dynamic");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("job/manifest.json")).unwrap()).unwrap();
    let tiles = manifest["tiles"].as_array().unwrap().len();
    assert!(tiles >= 3, "{tiles} tiles");
    assert_eq!(manifest["waves"].as_u64(), Some(2));
    // The Slurm merge job submits the next wave when merge answers 75.
    let merge_sh = std::fs::read_to_string(d.join("job/slurm/merge.sbatch")).unwrap();
    assert!(merge_sh.contains("-eq 75"), "{merge_sh}");
    // Tile 0 alone: EM, then it waits for the others; merge answers 75.
    for _ in 0..2 {
        ok(
            &fieldmap(d, &["tile", "job", "--index", "0", "--quiet"]),
            "tile 0",
        );
    }
    assert!(d.join("job/hmm-grf/00000.json").exists());
    assert!(
        !d.join("job/tiles/00000.json").exists(),
        "tile 0 ran its GRF wave early"
    );
    let o = fieldmap(d, &["merge", "job", "--quiet"]);
    assert_eq!(
        o.status.code(),
        Some(75),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    ok(
        &fieldmap(d, &["tile", "job", "--all", "--jobs", "2", "--quiet"]),
        "tile --all",
    );
    // A tile rerun (its record deleted) from the EM files: the same layers and selection.
    let k = tiles / 2;
    let (exr, json) = (
        d.join(format!("job/tiles/{k:05}.exr")),
        d.join(format!("job/tiles/{k:05}.json")),
    );
    let sel = d.join(format!("job/tiles/{k:05}.sel"));
    let (first, first_sel) = (read_exr(&exr).unwrap(), std::fs::read(&sel).unwrap());
    std::fs::remove_file(&json).unwrap();
    let o = fieldmap(d, &["merge", "job", "--quiet"]);
    assert_eq!(o.status.code(), Some(75), "merge with tile {k} missing");
    ok(
        &fieldmap(d, &["tile", "job", "--index", &k.to_string(), "--quiet"]),
        "tile --index",
    );
    assert_same_bits(&first, &read_exr(&exr).unwrap(), "the tile rerun");
    assert_eq!(
        first_sel,
        std::fs::read(&sel).unwrap(),
        "the rerun's selection"
    );
    ok(&fieldmap(d, &["merge", "job", "--quiet"]), "merge");
    assert_same_bits(
        &read_exr(&d.join("single/map.exr")).unwrap(),
        &read_exr(&d.join("merged/map.exr")).unwrap(),
        "the merged map",
    );
    for f in ["class.png", "p01.png", "logit_p10_var.png"] {
        assert_eq!(
            std::fs::read(d.join("single").join(f)).unwrap(),
            std::fs::read(d.join("merged").join(f)).unwrap(),
            "{f} byte for byte"
        );
    }
    let report = |dir: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join(dir).join("report.json")).unwrap()).unwrap()
    };
    let (rs, rm) = (report("single"), report("merged"));
    assert_eq!(rs["bands"].as_u64(), Some(tiles as u64));
    for k in ["bands", "prior_dynamic", "classes", "steps", "beams_used"] {
        assert_eq!(rs[k], rm[k], "report.json {k}");
    }
    assert_eq!(rs["em"]["cells_estimated"], rm["em"]["cells_estimated"]);
    // The GRF step's figures, its times aside.
    let untimed = |r: &serde_json::Value| {
        let mut g = r["hmm_grf"][0].clone();
        for m in ["u", "v"] {
            g[m]["seconds"] = 0.into();
            g[m]["grf"]["kernel_s"] = 0.into();
        }
        for t in ["seconds", "em_s", "counts_s"] {
            g[t] = 0.into();
        }
        g
    };
    assert!(rs["hmm_grf"][0]["u"]["training"].as_u64().unwrap() > 0);
    assert_eq!(untimed(&rs), untimed(&rm), "report.json hmm_grf");
}

/// Same grid, same layers in the same order, every cell's bits equal (NaN included); else the
/// layers that differ and in how many cells.
fn assert_same_bits(a: &fieldmap::grid::LayerSet, b: &fieldmap::grid::LayerSet, what: &str) {
    assert_eq!(a.geometry, b.geometry, "{what}: the grid");
    let names =
        |s: &fieldmap::grid::LayerSet| s.layers.iter().map(|l| l.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: the layers");
    let differ: Vec<(String, usize)> = a
        .layers
        .iter()
        .zip(&b.layers)
        .map(|(x, y)| {
            let n = x
                .data
                .iter()
                .zip(&y.data)
                .filter(|(p, q)| p.to_bits() != q.to_bits())
                .count();
            (x.name.clone(), n)
        })
        .filter(|d| d.1 > 0)
        .collect();
    assert!(differ.is_empty(), "{what}: cells differ in {differ:?}");
}
