//! JSON reports (run summaries, evaluation metrics): pretty-printed, written atomically so that a
//! script polling for the report never reads half of one.

use std::io::Write;
use std::path::Path;

use super::atomic::write_atomic;
use crate::error::{Error, Location, Result};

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

#[cfg(test)]
mod tests {
    use super::*;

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
