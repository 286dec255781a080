//! Log readers on bad input: every malformed log in `tests/corpus/` (plus a few made at test time:
//! truncated `.gz`, damaged `.fmlog`) must give an error that names the file, the line or byte
//! offset and the problem, never a panic; `lenient` must skip exactly the bad records. Also reads
//! the real logs of `data/` in full and checks their counts.

use std::io::Write;
use std::path::{Path, PathBuf};

use fieldmap::log::{FmlogWriter, ReadOptions, ReadStats, open_scans};
use fieldmap::scan::Scan;

const STRICT: ReadOptions = ReadOptions::new(false);
const LENIENT: ReadOptions = ReadOptions::new(true);

fn corpus(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/corpus")
        .join(name)
}

/// Read a whole log: the scans before the first error, the error (from opening or reading), the stats.
fn read(path: &Path, opts: &ReadOptions) -> (Vec<Scan>, Option<String>, ReadStats) {
    let mut reader = match open_scans(path, opts) {
        Ok(r) => r,
        Err(e) => return (Vec::new(), Some(e.to_string()), ReadStats::default()),
    };
    let mut scans = Vec::new();
    let mut error = None;
    for item in &mut reader {
        match item {
            Ok(s) => scans.push(s),
            Err(e) => {
                assert!(
                    error.is_none(),
                    "{}: a second item after an error",
                    path.display()
                );
                error = Some(e.to_string());
            }
        }
    }
    assert!(reader.next().is_none(), "the reader must stay finished");
    (scans, error, reader.stats().clone())
}

/// What lenient reading of a damaged log must give.
enum Lenient {
    /// These many scans, these many bad records skipped, no error.
    Skips(usize, u64),
    /// The same error as strict mode (the file is not a log, or its header is damaged).
    Fails,
}

/// One corpus case: strict reading of `path` fails with a message holding the file name, the
/// location (`"line 3"`, `"byte offset 0"`) and `word`; lenient reading behaves as `lenient` says.
fn case_at(path: &Path, location: &str, word: &str, lenient: Lenient) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let (_, error, _) = read(path, &STRICT);
    let error = error.unwrap_or_else(|| panic!("{name}: strict reading gave no error"));
    assert!(
        error.contains(&name),
        "{name}: message does not name the file: {error}"
    );
    assert!(
        error.contains(&format!(": {location}: ")),
        "{name}: message does not say {location}: {error}"
    );
    assert!(
        error.contains(word),
        "{name}: message does not say {word:?}: {error}"
    );

    let (scans, lenient_error, stats) = read(path, &LENIENT);
    match lenient {
        Lenient::Skips(n, bad) => {
            assert_eq!(lenient_error, None, "{name}: lenient reading failed");
            assert_eq!(
                (scans.len(), stats.bad_records_skipped),
                (n, bad),
                "{name}: lenient scans / bad records"
            );
            assert_eq!(stats.scans, n as u64);
            assert!(
                stats
                    .bad_record_examples
                    .first()
                    .is_some_and(|e| *e == error),
                "{name}: {stats:?}"
            );
        }
        Lenient::Fails => assert_eq!(lenient_error.as_ref(), Some(&error), "{name}: lenient"),
    }
}

fn case(file: &str, location: &str, word: &str, lenient: Lenient) {
    case_at(&corpus(file), location, word, lenient);
}

#[test]
fn log_errors_text_corpus() {
    use Lenient::*;
    case(
        "bad_number.log",
        "line 3",
        "range 2: '2.5x' is not a number",
        Skips(2, 1),
    );
    case(
        "wrong_beam_count.log",
        "line 3",
        "FLASER says 5 beams but the line has 12 fields",
        Skips(2, 1),
    );
    case(
        "truncated_flaser.log",
        "line 4",
        "says 3 beams",
        Skips(2, 1),
    );
    case(
        "nan_range.log",
        "line 3",
        "range 2 is NaN: ranges must be finite and >= 0",
        Skips(2, 1),
    );
    case(
        "negative_range.log",
        "line 3",
        "range 3 is -1.5: ranges must be finite",
        Skips(2, 1),
    );
    case("inf_range.log", "line 3", "range 1 is inf", Skips(2, 1));
    case(
        "nonfinite_pose.log",
        "line 3",
        "pose y is NaN: poses must be finite",
        Skips(2, 1),
    );
    case(
        "huge_beam_count.log",
        "line 3",
        "4000000000 beams",
        Skips(2, 1),
    );
    case(
        "bad_message_name.log",
        "line 3",
        "'flaser' is not a CARMEN message name",
        Skips(2, 1),
    );
    case("bad_odom.log", "line 3", "ODOM needs 9 fields", Skips(2, 1));
    case(
        "robotlaser_remissions.log",
        "line 3",
        "3 beams and 2 remissions",
        Skips(1, 1),
    );
    case("nul_bytes.log", "line 3", "NUL byte", Skips(2, 1));
    case("invalid_utf8.log", "line 3", "invalid UTF-8", Skips(2, 1));
    case("not_carmen.log", "line 1", "not a CARMEN log", Fails);
    case(
        "picture.log",
        "byte offset 0",
        "PNG image, not a log",
        Fails,
    );
}

#[test]
fn log_errors_fmlog_corpus() {
    use Lenient::*;
    case("bad_magic.fmlog", "byte offset 0", "bad magic", Fails);
    case(
        "future_version.fmlog",
        "byte offset 0",
        "unsupported fmlog version 7",
        Fails,
    );

    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.fmlog");
    let scans = text_scans();
    let mut w = FmlogWriter::create(&good).unwrap();
    for s in &scans {
        w.append_scan(s).unwrap();
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let record = (bytes.len() - 16) / scans.len(); // all three scans have the same size

    // A flipped byte of the second record's CRC.
    let flipped = dir.path().join("flipped_crc.fmlog");
    let mut b = bytes.clone();
    b[16 + 2 * record - 1] ^= 0x40;
    std::fs::write(&flipped, &b).unwrap();
    case_at(
        &flipped,
        &format!("byte offset {}", 16 + record),
        "CRC mismatch",
        Skips(2, 1),
    );

    // A crash in the middle of the last record.
    let truncated = dir.path().join("truncated.fmlog");
    std::fs::write(&truncated, &bytes[..bytes.len() - record / 2]).unwrap();
    case_at(
        &truncated,
        &format!("byte offset {}", 16 + 2 * record),
        "truncated record",
        Skips(2, 1),
    );

    // The good file reads back as written, with record indices for lines.
    let (back, error, stats) = read(&good, &STRICT);
    assert_eq!(error, None);
    assert_eq!(stats.format, "fmlog");
    assert_eq!(
        back.iter().map(|s| s.source_line).collect::<Vec<_>>(),
        [1, 2, 3]
    );
    for (a, b) in scans.iter().zip(&back) {
        assert_eq!(
            Scan {
                source_line: 0,
                ..a.clone()
            },
            Scan {
                source_line: 0,
                ..b.clone()
            }
        );
    }
}

/// The three good scans of `mixed.log`.
fn text_scans() -> Vec<Scan> {
    let (scans, _, _) = read(&corpus("mixed.log"), &LENIENT);
    assert_eq!(scans.len(), 3);
    scans
}

#[test]
fn log_errors_truncated_gzip() {
    // A valid log of 200 scans, gzipped, then cut in the middle of the compressed stream.
    let mut text = String::new();
    for i in 0..200 {
        text.push_str(&format!("FLASER 3 1.5 2.5 {}.5 {i} 0.2 0.3 {i} 0.2 0.3 {i}.5 host {i}.5\nODOM {i} 0.2 0.3 0 0 0 {i} host {i}\n", i % 9));
    }
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(text.as_bytes()).unwrap();
    let gz = gz.finish().unwrap();

    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole.log"); // no .gz: the format is found from the content
    std::fs::write(&whole, &gz).unwrap();
    let (scans, error, stats) = read(&whole, &STRICT);
    assert_eq!(
        (scans.len(), error, stats.odom, stats.format.as_str()),
        (200, None, 200, "carmen.gz")
    );

    let cut = gz.len() / 2;
    let path = dir.path().join("cut.log.gz");
    std::fs::write(&path, &gz[..cut]).unwrap();
    let (before, error, _) = read(&path, &STRICT);
    let error = error.expect("a truncated gzip must be an error");
    assert!(
        error.contains("cut.log.gz") && error.contains("truncated gzip"),
        "{error}"
    );
    assert!(error.contains(&format!("byte offset {cut}")), "{error}");
    assert!(
        error.contains("after line") && before.len() < 200,
        "{error}"
    );
    let (lenient, lenient_error, stats) = read(&path, &LENIENT);
    assert_eq!(lenient_error, None);
    assert_eq!(
        lenient.len(),
        before.len(),
        "lenient reads the scans before the cut"
    );
    assert_eq!(stats.bad_records_skipped, 1);
    assert!(stats.bad_record_examples[0].contains("truncated gzip"));

    // Only the 8-byte trailer (CRC and size) missing: still truncated.
    std::fs::write(&path, &gz[..gz.len() - 8]).unwrap();
    assert!(
        read(&path, &STRICT)
            .1
            .is_some_and(|e| e.contains("truncated gzip"))
    );
}

#[test]
fn log_errors_lenient_skips_and_counts() {
    let path = corpus("mixed.log");
    let (scans, error, _) = read(&path, &STRICT);
    assert_eq!(scans.len(), 1);
    assert!(error.is_some_and(|e| e.contains(": line 4: range 2 is -2")));

    let (scans, error, stats) = read(&path, &LENIENT);
    assert_eq!(error, None);
    assert_eq!(
        scans.iter().map(|s| s.source_line).collect::<Vec<_>>(),
        [3, 6, 10]
    );
    assert_eq!(stats.bad_records_skipped, 2);
    assert_eq!(stats.bad_record_examples.len(), 2);
    assert!(stats.bad_record_examples[0].contains("mixed.log: line 4: range 2 is -2"));
    assert!(stats.bad_record_examples[1].contains("mixed.log: line 9: FLASER says 3 beams"));
    assert_eq!(
        (
            stats.lines,
            stats.scans,
            stats.odom,
            stats.params,
            stats.neff,
            stats.comments
        ),
        (10, 3, 1, 1, 1, 1)
    );
    assert_eq!(stats.unknown.get("SYNC"), Some(&1));
    assert_eq!(stats.format, "carmen");
}

#[test]
fn log_errors_missing_file_is_an_io_error() {
    let err = open_scans(&corpus("no_such_file.log"), &STRICT)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no_such_file.log"), "{err}");
}

// ---- the real logs of data/ ----

fn data_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
    assert!(
        dir.is_dir(),
        "the robot logs are expected at {} (the repository's data/ folder); \
         these tests need them and do not skip",
        dir.display()
    );
    dir
}

struct Expect {
    file: &'static str,
    scans: u64,
    beams: usize,
    odom: u64,
    params: u64,
    neff: u64,
    comments: u64,
    sensor_max: Option<f32>,
}

/// Every CARMEN log of `data/`, with its counts (see each folder's SOURCE.md).
#[rustfmt::skip]
const CARMEN_LOGS: &[Expect] = &[
    Expect { file: "intel-lab-gfs-corrected/intel-corrected.log.gz", scans: 910, beams: 180, odom: 14541, params: 2, neff: 910, comments: 2, sensor_max: None },
    Expect { file: "mit-csail-course-robotlaser/csail.log", scans: 686, beams: 361, odom: 0, params: 0, neff: 0, comments: 0, sensor_max: Some(80.0) },
    Expect { file: "mit-csail-raw-benchmark/mit-csail.clf", scans: 1988, beams: 361, odom: 0, params: 0, neff: 0, comments: 3, sensor_max: None },
    Expect { file: "fr079-gfs-corrected/freiburg-079-corrected.log.gz", scans: 4791, beams: 360, odom: 9725, params: 187, neff: 4791, comments: 2, sensor_max: None },
    Expect { file: "aces-gfs-corrected/aces-corrected.log.gz", scans: 440, beams: 180, odom: 7814, params: 4, neff: 440, comments: 2, sensor_max: None },
    Expect { file: "mit-csail-gfs-corrected/csail-corrected.log.gz", scans: 406, beams: 361, odom: 2394, params: 119, neff: 406, comments: 2, sensor_max: None },
    Expect { file: "freiburg-campus-gfs-corrected/freiburg-campus-corrected.log.gz", scans: 2008, beams: 360, odom: 17691, params: 245, neff: 2008, comments: 5, sensor_max: None },
    Expect { file: "mit-infinite-corridor-gfs-corrected/infinite-corridor-corrected.log.gz", scans: 1941, beams: 180, odom: 18191, params: 0, neff: 1941, comments: 0, sensor_max: None },
    Expect { file: "orebro-gfs-corrected/orebro-corrected.log.gz", scans: 237, beams: 181, odom: 255, params: 0, neff: 237, comments: 0, sensor_max: None },
    Expect { file: "fhw-museum-gfs-corrected/fhw-corrected.log.gz", scans: 488, beams: 180, odom: 13935, params: 3, neff: 488, comments: 2, sensor_max: None },
    Expect { file: "fr101-gfs-corrected/freiburg-101-corrected.log.gz", scans: 292, beams: 360, odom: 4569, params: 168, neff: 292, comments: 3, sensor_max: None },
];

fn check_log(e: &Expect) {
    let path = data_dir().join(e.file);
    assert!(path.is_file(), "missing log {}", path.display());
    let t0 = std::time::Instant::now();
    let mut reader = open_scans(&path, &STRICT).unwrap();
    let mut n = 0u64;
    let mut last_line = 0;
    for scan in &mut reader {
        let s = scan.unwrap_or_else(|err| panic!("{err}"));
        assert_eq!(
            s.ranges.len(),
            e.beams,
            "{}: line {}",
            e.file,
            s.source_line
        );
        assert_eq!(s.sensor_max, e.sensor_max, "{}", e.file);
        assert!(s.source_line > last_line, "scans come in line order");
        last_line = s.source_line;
        n += 1;
    }
    let st = reader.stats();
    eprintln!(
        "{}: {n} scans, {} lines in {:.3} s",
        e.file,
        st.lines,
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(
        (
            n,
            st.scans,
            st.odom,
            st.params,
            st.neff,
            st.comments,
            st.bad_records_skipped
        ),
        (e.scans, e.scans, e.odom, e.params, e.neff, e.comments, 0),
        "{}: scans, stats.scans, odom, params, neff, comments, bad",
        e.file
    );
    assert!(st.unknown.is_empty(), "{}: {:?}", e.file, st.unknown);
    let format = if e.file.ends_with(".gz") {
        "carmen.gz"
    } else {
        "carmen"
    };
    assert_eq!(st.format, format);
}

#[test]
fn log_errors_real_intel_and_csail() {
    check_log(&CARMEN_LOGS[0]);
    check_log(&CARMEN_LOGS[1]);
    // The FLASER convention on a real scan: 180 beams of 1°, from -90°.
    let mut r = open_scans(&data_dir().join(CARMEN_LOGS[0].file), &STRICT).unwrap();
    let first = r.next().unwrap().unwrap();
    assert_eq!(first.source_line, 175);
    assert_eq!(first.angle_start, -std::f64::consts::FRAC_PI_2);
    assert!((first.angle_step - 1f64.to_radians()).abs() < 1e-12);
    assert_eq!((first.sensor_pose.x, first.timestamp), (0.600266, 32.9068));
    // ROBOTLASER1 carries its own geometry.
    let mut r = open_scans(&data_dir().join(CARMEN_LOGS[1].file), &STRICT).unwrap();
    let first = r.next().unwrap().unwrap();
    let logged_start: f64 = "-1.570796".parse().unwrap();
    assert_eq!(
        (first.angle_start, first.angle_step, first.timestamp),
        (logged_start, 0.008727, 1134864642.914187)
    );
}

#[test]
fn log_errors_every_carmen_log_in_data_parses_strictly() {
    for e in CARMEN_LOGS {
        check_log(e);
    }
}

#[test]
fn log_errors_non_carmen_logs_in_data_are_refused() {
    for (file, first_field) in [
        ("duke-loop5-dpslam/loop5.log", "'Odometry'"),
        ("mines-paristech-coreslam/exp1.dat", "'212387282'"),
    ] {
        let path = data_dir().join(file);
        assert!(path.is_file(), "missing log {}", path.display());
        for opts in [STRICT, LENIENT] {
            let (scans, error, _) = read(&path, &opts);
            let error = error.unwrap_or_else(|| panic!("{file} was read as CARMEN"));
            assert!(scans.is_empty());
            assert!(
                error.contains(": line 1: not a CARMEN log") && error.contains(first_field),
                "{error}"
            );
        }
    }
}

/// Inputs that broke (or would break) a reader, replayed through the fuzz targets' entry points
/// on stable: each must be read to an error or an end, never a panic or an abort. Found by
/// reading the readers (a bag whose header points past its end, a chunk or record claiming GiBs,
/// counts of 2³² − 1) and by `fuzz/` (any crasher goes here, in the folder of its target).
#[test]
fn fuzz_regressions_read_without_panicking() {
    use fieldmap::log::fuzzing;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions");
    let mut n = 0;
    for target in ["carmen", "fmlog", "frames", "bag_messages", "log_file"] {
        let Ok(dir) = std::fs::read_dir(root.join(target)) else {
            continue;
        };
        for e in dir {
            let path = e.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            match target {
                "carmen" => {
                    fuzzing::carmen_text(&data, false);
                    fuzzing::carmen_text(&data, true);
                }
                "fmlog" => {
                    fuzzing::fmlog(&data, false);
                    fuzzing::fmlog(&data, true);
                }
                "frames" => {
                    let mut p = fieldmap::robot::parser::FrameParser::new();
                    p.push(&data, &mut Vec::new());
                }
                "bag_messages" => {
                    fuzzing::bag_messages(&data);
                }
                _ => {
                    // Through the real reader, by name: the error must name the file.
                    match open_scans(&path, &ReadOptions::default()) {
                        Err(e) => assert!(e.to_string().contains(path.to_str().unwrap()), "{e}"),
                        Ok(r) => {
                            for s in r {
                                if let Err(e) = s {
                                    assert!(e.to_string().contains(path.to_str().unwrap()), "{e}");
                                }
                            }
                        }
                    }
                    fuzzing::log_file(&data);
                }
            }
            n += 1;
        }
    }
    assert!(n >= 7, "{n} regression inputs");
}
