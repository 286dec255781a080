//! JSON reports (run summaries, evaluation metrics): pretty-printed, written atomically so that a
//! script polling for the report never reads half of one.

use std::io::Write;
use std::path::{Path, PathBuf};

use super::atomic::write_atomic;
use crate::error::{Error, Location, Result};
use crate::grid::GridGeometry;

/// Read `path` as JSON into a `T` (`what` it should be, for the message); errors name the file
/// and, for malformed or mismatched JSON, the line.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| {
        Error::parse(
            path,
            Location::Line(e.line() as u64),
            format!("not {what}: {e}"),
        )
    })
}

/// Write `value` as pretty-printed JSON (with a trailing newline) to `path`, atomically.
///
/// Non-finite floats become `null`, as serde_json writes them. Errors name `path`.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    write_atomic(path, |w| {
        serde_json::to_writer_pretty(&mut *w, value).map_err(|e| {
            let io = if e.is_io() {
                std::io::Error::from(e)
            } else {
                std::io::Error::other(e)
            };
            Error::io(path, io)
        })?;
        w.write_all(b"\n").map_err(|e| Error::io(path, e))
    })
}

/// Every run's `report.json`: what each writes first (the fieldmap, the command, the inputs, the
/// grid, the backend), then the run's own typed fields (`run`, flattened beside them: the static
/// runs' [`crate::mapping::StaticReport`], the dynamic runs'
/// [`crate::dynamic_mapping::DynamicReport`]).
#[derive(Debug, serde::Serialize)]
pub struct RunReport<B> {
    /// The fieldmap that wrote it.
    pub fieldmap_version: &'static str,
    /// The command line.
    pub command: Vec<String>,
    /// The input logs.
    pub inputs: Vec<InputRecord>,
    /// The whole grid.
    pub geometry: GridGeometry,
    /// Where it ran.
    pub backend: BackendRecord,
    /// The run's own fields.
    #[serde(flatten)]
    pub run: B,
}

/// An input log of a run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct InputRecord {
    /// As given.
    pub path: PathBuf,
    /// Size (`None`: unknown, or not recorded).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bytes: Option<u64>,
    /// The reader's format name (`carmen.gz`, `ros1-bag`, …).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub format: Option<String>,
}

impl InputRecord {
    /// `path` with its size now and its format as read.
    pub fn read(path: &Path, format: &str) -> Self {
        InputRecord {
            path: path.to_path_buf(),
            bytes: std::fs::metadata(path).map(|m| m.len()).ok(),
            format: Some(format.to_string()),
        }
    }
}

/// The backend a run used.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BackendRecord {
    /// `cpu` or `gpu`.
    pub used: &'static str,
    /// The adapter (or the CPU reference and its threads).
    pub device: String,
    /// Tiles of the evidence pass (whole-grid static runs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiles: Option<usize>,
}

impl<B: serde::Serialize> RunReport<B> {
    /// The report of a run of this process on `inputs`.
    pub fn new(
        inputs: Vec<InputRecord>,
        geometry: GridGeometry,
        backend: BackendRecord,
        run: B,
    ) -> Self {
        RunReport {
            fieldmap_version: env!("CARGO_PKG_VERSION"),
            command: std::env::args().collect(),
            inputs,
            geometry,
            backend,
            run,
        }
    }

    /// Write it as `dir/report.json`, atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        write_json(&dir.join("report.json"), self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_report_has_the_shared_header_and_the_run_fields_beside_it() {
        #[derive(serde::Serialize)]
        struct Body {
            method: &'static str,
        }
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("a.log");
        std::fs::write(&log, b"12345").unwrap();
        let g = GridGeometry::covering(0.0, 0.0, 1.0, 1.0, 0.5).unwrap();
        let r = RunReport::new(
            vec![InputRecord::read(&log, "carmen")],
            g,
            BackendRecord {
                used: "cpu",
                device: "test".into(),
                tiles: None,
            },
            Body { method: "ogm" },
        );
        r.write(dir.path()).unwrap();
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("report.json")).unwrap())
                .unwrap();
        assert_eq!(v["fieldmap_version"], env!("CARGO_PKG_VERSION"));
        assert_eq!(v["inputs"][0]["bytes"], 5);
        assert_eq!(v["inputs"][0]["format"], "carmen");
        assert_eq!(v["geometry"]["width"], g.width);
        assert_eq!(v["backend"]["used"], "cpu");
        assert!(v["backend"].get("tiles").is_none(), "None is left out");
        assert_eq!(
            v["method"], "ogm",
            "the run's fields are flattened beside the header"
        );
    }

    #[test]
    fn writes_pretty_json_that_parses_back() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.json");
        let v = serde_json::json!({"cells": 12, "iou": 0.5, "layers": ["hits", "misses"]});
        write_json(&p, &v).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("\n  \"cells\": 12"), "pretty printed: {text}");
        assert!(text.ends_with("}\n"), "trailing newline");
        let back: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(back, v);
    }

    #[test]
    fn unserializable_value_names_the_file_and_leaves_nothing() {
        use std::collections::BTreeMap;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.json");
        // JSON object keys must be strings: a map keyed by a tuple cannot be written.
        let m: BTreeMap<(u8, u8), u8> = [((1, 2), 3)].into_iter().collect();
        let e = write_json(&p, &m).unwrap_err();
        assert!(e.to_string().contains("bad.json"), "{e}");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "no target, no temp file"
        );
    }
}
