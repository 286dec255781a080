//! ROS `map_server` maps: a binary PGM image plus a small YAML file, the format `map_server`,
//! `map_saver`, nav2 and most robot navigation stacks load.
//!
//! `map_server` (trinary mode) reads a pixel value `v` as occupancy `p = (255 − v) / 255` (with
//! `negate: 1`, `v` is first replaced by `255 − v`) and classifies *strictly*: `p > occupied_thresh`
//! is occupied, `p < free_thresh` is free, anything else unknown. The writer uses map_saver's pixel
//! values 0 (occupied), 254 (free) and 205 (unknown) — but 205 reads as p = 50/255 = 0.19608, only
//! just above the customary `free_thresh` 0.196, so the values are *checked* against the thresholds
//! actually written, through the very function the reader uses ([`map_server_cell`]); when a
//! caller's thresholds would misread a value, another value of the right class is chosen (for
//! unknown, the middle of the unknown band), and thresholds with no value for some class are
//! rejected. Hence a written map reads back, in `map_server` and in [`read_ros_map`], with exactly the
//! classes [`ros_classify`] assigned.
//!
//! The YAML is parsed by hand: flat `key: value` lines, `#` comments, and the `origin: [x, y, yaw]`
//! flow list are all a map file contains. The PGM reader takes binary (P5) 8-bit images, comments
//! in the header included.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use super::atomic::AtomicFile;
use crate::error::{Error, Location, Result};
use crate::grid::GridGeometry;

/// map_server's customary `occupied_thresh` (what map_saver writes).
pub const ROS_OCCUPIED_THRESH: f64 = 0.65;
/// map_server's customary `free_thresh` (what map_saver writes).
pub const ROS_FREE_THRESH: f64 = 0.196;
/// `occupied_thresh` of the calibrated maps' exports (`mrf-filter`, `mrf-predict`, `grf` under
/// bernoulli evidence). Their `probability` is a posterior probability of the event "this cell is
/// an obstacle" (its beam-end rate above the inverse model's break-even,
/// [`crate::methods::static_map::beam_model::occupancy`]), so the export marks a cell occupied when
/// that event is more likely than not — the Bayes decision when a missed obstacle and a false one
/// cost the same. map_saver's 0.65 is a convention for the classical grid, whose `p` is not a
/// posterior (one hit gives 0.7): on a calibrated map it asks for 65 % certainty before a cell
/// blocks a planner, which drops walls seen by few beams (measured on the Freiburg campus log: see
/// the README's "Which layer for what"). `map static --ros-occupied` overrides it.
pub const ROS_OCCUPIED_THRESH_CALIBRATED: f64 = 0.5;

/// The default `occupied_thresh` of a map: [`ROS_OCCUPIED_THRESH_CALIBRATED`] for a calibrated
/// one, map_saver's [`ROS_OCCUPIED_THRESH`] otherwise.
pub fn default_occupied_thresh(calibrated: bool) -> f64 {
    if calibrated {
        ROS_OCCUPIED_THRESH_CALIBRATED
    } else {
        ROS_OCCUPIED_THRESH
    }
}

/// Preferred pixel value of occupied cells (map_saver's).
const PIXEL_OCCUPIED: u8 = 0;
/// Preferred pixel value of free cells (map_saver's).
const PIXEL_FREE: u8 = 254;
/// Preferred pixel value of unknown cells (map_saver's).
const PIXEL_UNKNOWN: u8 = 205;

/// The class of one cell of a ROS trinary map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RosCell {
    /// Traversable (occupancy grid value 0).
    Free,
    /// An obstacle (occupancy grid value 100).
    Occupied,
    /// Not known (occupancy grid value −1).
    Unknown,
}

/// A map as `map_server` would load it.
#[derive(Debug, Clone, PartialEq)]
pub struct RosMap {
    /// Size from the image, resolution and origin (lower-left corner) from the YAML.
    pub geometry: GridGeometry,
    /// One class per cell, row 0 south (like our grids; the image's rows are flipped).
    pub cells: Vec<RosCell>,
}

/// The class we intend for a cell of occupancy probability `p`: unknown if unobserved or NaN, else
/// `map_server`'s strict rule — occupied if `p > occupied_thresh`, free if `p < free_thresh`,
/// unknown in between. The thresholds are compared as f32, so a probability *equal* to a
/// threshold as written (e.g. `0.196_f32`) is unknown.
pub fn ros_classify(p: f32, observed: bool, occupied_thresh: f64, free_thresh: f64) -> RosCell {
    if !observed || p.is_nan() {
        RosCell::Unknown
    } else if p > occupied_thresh as f32 {
        RosCell::Occupied
    } else if p < free_thresh as f32 {
        RosCell::Free
    } else {
        RosCell::Unknown
    }
}

/// How `map_server` (trinary mode) classifies a pixel value `v` of a grey image.
pub fn map_server_cell(v: u8, negate: bool, occupied_thresh: f64, free_thresh: f64) -> RosCell {
    let v = if negate { 255 - v } else { v };
    let p = (255.0 - f64::from(v)) / 255.0;
    if p > occupied_thresh {
        RosCell::Occupied
    } else if p < free_thresh {
        RosCell::Free
    } else {
        RosCell::Unknown
    }
}

/// Check that an export can be written with these thresholds (finite, `free <= occupied`, and
/// an 8-bit pixel value for each class); the errors of [`write_ros_map`].
pub fn check_thresholds(occupied_thresh: f64, free_thresh: f64) -> Result<()> {
    pixel_values(occupied_thresh, free_thresh).map(|_| ())
}

/// Pixel values `(occupied, free, unknown)` that `map_server` reads back as those classes under
/// the given thresholds (with `negate: 0`): map_saver's 0 / 254 / 205 where they work, else the
/// nearest working value (for unknown: the middle of the unknown band).
fn pixel_values(occupied_thresh: f64, free_thresh: f64) -> Result<(u8, u8, u8)> {
    if !(occupied_thresh.is_finite() && free_thresh.is_finite() && free_thresh <= occupied_thresh) {
        return Err(Error::Param(format!(
            "ROS thresholds must be finite with free_thresh <= occupied_thresh, got free {free_thresh}, occupied {occupied_thresh}"
        )));
    }
    let class = |v: u8| map_server_cell(v, false, occupied_thresh, free_thresh);
    let none = |what: &str| {
        Error::Param(format!(
            "no 8-bit pixel value reads as {what} with occupied_thresh {occupied_thresh} and free_thresh {free_thresh}"
        ))
    };
    let occupied = (PIXEL_OCCUPIED..=255)
        .find(|&v| class(v) == RosCell::Occupied)
        .ok_or_else(|| none("occupied"))?;
    let free = [PIXEL_FREE, 255]
        .into_iter()
        .chain((0..PIXEL_FREE).rev())
        .find(|&v| class(v) == RosCell::Free)
        .ok_or_else(|| none("free"))?;
    let unknown = if class(PIXEL_UNKNOWN) == RosCell::Unknown {
        PIXEL_UNKNOWN
    } else {
        let band: Vec<u8> = (0..=255)
            .filter(|&v| class(v) == RosCell::Unknown)
            .collect();
        *band.get(band.len() / 2).ok_or_else(|| none("unknown"))?
    };
    Ok((occupied, free, unknown))
}

/// Reject stems that would escape `dir` or break the YAML line.
fn check_stem(stem: &str) -> Result<()> {
    let bad = stem.is_empty()
        || stem == "."
        || stem == ".."
        || stem.trim() != stem
        || stem
            .chars()
            .any(|c| c.is_control() || matches!(c, '/' | '\\' | '"'));
    if bad {
        Err(Error::Param(format!(
            "map name {stem:?} must be a plain file name (no path separators, quotes or control characters)"
        )))
    } else {
        Ok(())
    }
}

/// Write `<dir>/<stem>.pgm` (binary P5, 8-bit, north up) and `<dir>/<stem>.yaml` for `map_server`,
/// each atomically, the image first (so a YAML never points at a missing image).
///
/// Each cell is classified by [`ros_classify`] (`observed > 0` counts as observed) and written as a
/// pixel value that `map_server` reads back as that class under the thresholds written to the YAML
/// (see the module docs). The YAML has `mode: trinary`, `negate: 0` and `origin: [x, y, 0.0]`, the
/// world position of the lower-left corner of the lower-left cell.
///
/// Errors: [`Error::Param`] for a bad stem, wrong layer lengths, or thresholds for which some class
/// has no pixel value; [`Error::Io`] naming the file for file system failures.
pub fn write_ros_map(
    dir: &Path,
    stem: &str,
    geometry: &GridGeometry,
    probability: &[f32],
    observed: &[f32],
    occupied_thresh: f64,
    free_thresh: f64,
) -> Result<()> {
    for (what, len) in [
        ("probability", probability.len()),
        ("observed", observed.len()),
    ] {
        if len != geometry.len() {
            return Err(Error::Param(format!(
                "ROS map {stem}: {what} has {len} values, the grid has {} cells",
                geometry.len()
            )));
        }
    }
    let mut out = RosMapWriter::create(dir, stem, geometry, occupied_thresh, free_thresh)?;
    let w = geometry.width as usize;
    for k in (0..geometry.height as usize).rev() {
        out.push_row(
            &probability[k * w..(k + 1) * w],
            &observed[k * w..(k + 1) * w],
        )?;
    }
    out.finish()
}

/// [`write_ros_map`] row by row, north to south, for maps too large to hold (`crate::banded`):
/// the PGM is written atomically as rows arrive, the YAML after the last row.
pub struct RosMapWriter {
    pgm: AtomicFile,
    yaml_path: PathBuf,
    yaml: String,
    geometry: GridGeometry,
    rows_left: u32,
    pixels: (u8, u8, u8),
    thresh: (f64, f64),
    row: Vec<u8>,
}

impl RosMapWriter {
    /// Start `<dir>/<stem>.pgm`; errors as [`write_ros_map`].
    pub fn create(
        dir: &Path,
        stem: &str,
        geometry: &GridGeometry,
        occupied_thresh: f64,
        free_thresh: f64,
    ) -> Result<Self> {
        check_stem(stem)?;
        let pixels = pixel_values(occupied_thresh, free_thresh)?;
        let image_name = format!("{stem}.pgm");
        let mut pgm = AtomicFile::create(&dir.join(&image_name))?;
        let (w, h) = (geometry.width, geometry.height);
        write!(
            pgm.writer(),
            "P5\n# CREATOR: fieldmap {:?} m/pix\n{w} {h}\n255\n",
            geometry.resolution
        )
        .map_err(|e| Error::io(pgm.path(), e))?;
        let plain = image_name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
        let mut yaml = String::new();
        if plain {
            let _ = writeln!(yaml, "image: {image_name}");
        } else {
            let _ = writeln!(yaml, "image: \"{image_name}\"");
        }
        let _ = writeln!(yaml, "mode: trinary");
        let _ = writeln!(yaml, "resolution: {:?}", geometry.resolution);
        let _ = writeln!(
            yaml,
            "origin: [{:?}, {:?}, 0.0]",
            geometry.origin_x, geometry.origin_y
        );
        let _ = writeln!(yaml, "negate: 0");
        let _ = writeln!(yaml, "occupied_thresh: {occupied_thresh:?}");
        let _ = writeln!(yaml, "free_thresh: {free_thresh:?}");
        Ok(RosMapWriter {
            pgm,
            yaml_path: dir.join(format!("{stem}.yaml")),
            yaml,
            geometry: *geometry,
            rows_left: h,
            pixels,
            thresh: (occupied_thresh, free_thresh),
            row: vec![0; w as usize],
        })
    }

    /// The next row (north first): its probabilities and observed flags.
    pub fn push_row(&mut self, probability: &[f32], observed: &[f32]) -> Result<()> {
        let w = self.geometry.width as usize;
        if self.rows_left == 0 || probability.len() != w || observed.len() != w {
            return Err(Error::Param(format!(
                "{}: row of {} values pushed to a {}-column map with {} rows left",
                self.pgm.path().display(),
                probability.len(),
                w,
                self.rows_left
            )));
        }
        let (px_occupied, px_free, px_unknown) = self.pixels;
        for ((px, &p), &o) in self.row.iter_mut().zip(probability).zip(observed) {
            *px = match ros_classify(p, o > 0.0, self.thresh.0, self.thresh.1) {
                RosCell::Occupied => px_occupied,
                RosCell::Free => px_free,
                RosCell::Unknown => px_unknown,
            };
        }
        let path = self.pgm.path().to_path_buf();
        self.pgm
            .writer()
            .write_all(&self.row)
            .map_err(|e| Error::io(&path, e))?;
        self.rows_left -= 1;
        Ok(())
    }

    /// Commit the image, then write the YAML (so a YAML never points at a missing image).
    pub fn finish(self) -> Result<()> {
        if self.rows_left != 0 {
            return Err(Error::Param(format!(
                "{}: {} rows missing",
                self.pgm.path().display(),
                self.rows_left
            )));
        }
        self.pgm.commit()?;
        super::atomic::write_atomic_bytes(&self.yaml_path, self.yaml.as_bytes())
    }
}

/// One `key: value` line of the map YAML.
struct Entry {
    key: String,
    value: String,
    line: u64,
}

/// `line` without its comment: `#` outside quotes, at the start or after whitespace.
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut prev_space = true;
    for (i, ch) in line.char_indices() {
        match quote {
            Some(q) if ch == q => quote = None,
            Some(_) => {}
            None if ch == '"' || ch == '\'' => quote = Some(ch),
            None if ch == '#' && prev_space => return &line[..i],
            None => {}
        }
        prev_space = ch.is_whitespace();
    }
    line
}

/// A scalar without surrounding quotes.
fn unquote(v: &str) -> &str {
    for q in ['"', '\''] {
        if v.len() >= 2 && v.starts_with(q) && v.ends_with(q) {
            return &v[1..v.len() - 1];
        }
    }
    v
}

/// The flat `key: value` entries of a map YAML.
fn parse_yaml(path: &Path, text: &str) -> Result<Vec<Entry>> {
    let mut entries: Vec<Entry> = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line = n as u64 + 1;
        let err = |m: String| Error::parse(path, Location::Line(line), m);
        let content = strip_comment(raw).trim_end();
        if content.trim().is_empty() || content == "---" || content == "..." {
            continue;
        }
        if content.starts_with(char::is_whitespace) {
            return Err(err(
                "indented line: only flat `key: value` map files are supported".into(),
            ));
        }
        let Some((key, value)) = content.split_once(':') else {
            return Err(err(format!("expected `key: value`, found {content:?}")));
        };
        let key = key.trim();
        if key.is_empty() || key.contains(char::is_whitespace) {
            return Err(err(format!("expected `key: value`, found {content:?}")));
        }
        if entries.iter().any(|e| e.key == key) {
            return Err(err(format!("duplicate key `{key}`")));
        }
        entries.push(Entry {
            key: key.to_string(),
            value: value.trim().to_string(),
            line,
        });
    }
    Ok(entries)
}

/// A number in the YAML.
fn yaml_f64(path: &Path, e: &Entry) -> Result<f64> {
    let v: f64 = unquote(&e.value).trim().parse().map_err(|_| {
        Error::parse(
            path,
            Location::Line(e.line),
            format!("`{}` must be a number, found {:?}", e.key, e.value),
        )
    })?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::parse(
            path,
            Location::Line(e.line),
            format!("`{}` must be finite, found {v}", e.key),
        ))
    }
}

/// The grey image of a PGM file: `(width, height, pixels)`, rows top-down, values scaled to 0..=255.
fn parse_pgm(path: &Path, bytes: &[u8]) -> Result<(u32, u32, Vec<u8>)> {
    let err = |offset: usize, m: String| Error::parse(path, Location::Offset(offset as u64), m);
    let mut pos = 0usize;
    // Next header token: skips whitespace and `#` comments (to the end of the line).
    let mut token = |what: &str| -> Result<(usize, String)> {
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&b| b != b'\n' && b != b'\r') {
                        pos += 1;
                    }
                }
                Some(_) => break,
                None => return Err(err(pos, format!("file ends before the {what}"))),
            }
        }
        let start = pos;
        while bytes
            .get(pos)
            .is_some_and(|b| !b.is_ascii_whitespace() && *b != b'#')
        {
            pos += 1;
        }
        Ok((
            start,
            String::from_utf8_lossy(&bytes[start..pos]).into_owned(),
        ))
    };
    let (at, magic) = token("magic number")?;
    if magic != "P5" {
        let hint = if magic == "P2" {
            " (ASCII PGM is not supported)"
        } else {
            ""
        };
        return Err(err(
            at,
            format!("not a binary PGM: magic {magic:?}, expected \"P5\"{hint}"),
        ));
    }
    // Next header number: `(offset, value, offset just past it)`.
    let mut number = |what: &str| -> Result<(usize, u32, usize)> {
        let (at, t) = token(what)?;
        let v = t
            .parse::<u32>()
            .ok()
            .filter(|_| t.bytes().all(|b| b.is_ascii_digit()))
            .ok_or_else(|| {
                err(
                    at,
                    format!("expected the {what} as a decimal number, found {t:?}"),
                )
            })?;
        Ok((at, v, at + t.len()))
    };
    let (at_w, width, _) = number("width")?;
    let (at_h, height, _) = number("height")?;
    let (at_m, maxval, mut pos) = number("maximum value")?;
    if width == 0 {
        return Err(err(at_w, "image width is 0".into()));
    }
    if height == 0 {
        return Err(err(at_h, "image height is 0".into()));
    }
    if !(1..=255).contains(&maxval) {
        return Err(err(
            at_m,
            format!("maximum value {maxval} is not supported (8-bit PGM needs 1..=255)"),
        ));
    }
    match bytes.get(pos) {
        Some(b) if b.is_ascii_whitespace() => pos += 1,
        _ => {
            return Err(err(
                pos,
                "expected one whitespace byte after the maximum value".into(),
            ));
        }
    }
    let n = width as u64 * height as u64;
    let available = (bytes.len() - pos) as u64;
    if available < n {
        return Err(err(
            bytes.len(),
            format!(
                "truncated image: {width} x {height} needs {n} pixel bytes from offset {pos}, found {available}"
            ),
        ));
    }
    let raster = &bytes[pos..pos + n as usize];
    if maxval == 255 {
        return Ok((width, height, raster.to_vec()));
    }
    let mut out = Vec::with_capacity(raster.len());
    for (i, &v) in raster.iter().enumerate() {
        if u32::from(v) > maxval {
            return Err(err(
                pos + i,
                format!("pixel value {v} exceeds the maximum value {maxval}"),
            ));
        }
        out.push(((u32::from(v) * 255 + maxval / 2) / maxval) as u8);
    }
    Ok((width, height, out))
}

/// Load a `map_server` map from its YAML file, with `map_server`'s semantics: trinary mode,
/// `negate` 0 or 1, thresholds from the YAML, the image path relative to the YAML's directory.
///
/// Supported: binary 8-bit PGM images (P5, header comments allowed), `origin` with zero yaw
/// (our grids are axis aligned). Errors name the file and the line (YAML) or byte offset (PGM):
/// missing or malformed keys, modes other than `trinary`, a rotated origin, a truncated image.
pub fn read_ros_map(yaml_path: &Path) -> Result<RosMap> {
    let text = std::fs::read_to_string(yaml_path).map_err(|e| Error::io(yaml_path, e))?;
    let entries = parse_yaml(yaml_path, &text)?;
    let get = |key: &str| -> Result<&Entry> {
        entries
            .iter()
            .find(|e| e.key == key)
            .ok_or_else(|| Error::parse(yaml_path, Location::File, format!("missing key `{key}`")))
    };
    let at = |e: &Entry, m: String| Error::parse(yaml_path, Location::Line(e.line), m);

    let image = get("image")?;
    let image_name = unquote(&image.value);
    if image_name.is_empty() {
        return Err(at(image, "`image` is empty".into()));
    }
    let resolution_entry = get("resolution")?;
    let resolution = yaml_f64(yaml_path, resolution_entry)?;
    if resolution <= 0.0 {
        return Err(at(
            resolution_entry,
            format!("`resolution` must be positive, found {resolution}"),
        ));
    }
    let origin = get("origin")?;
    let list = origin
        .value
        .strip_prefix('[')
        .and_then(|v| v.strip_suffix(']'))
        .ok_or_else(|| {
            at(
                origin,
                format!(
                    "`origin` must be a list [x, y, yaw], found {:?}",
                    origin.value
                ),
            )
        })?;
    let coords: Vec<f64> = list
        .split(',')
        .map(|s| s.trim().parse::<f64>().ok().filter(|v| v.is_finite()))
        .collect::<Option<_>>()
        .filter(|v: &Vec<f64>| v.len() == 3)
        .ok_or_else(|| {
            at(
                origin,
                format!(
                    "`origin` must be three finite numbers [x, y, yaw], found {:?}",
                    origin.value
                ),
            )
        })?;
    if coords[2] != 0.0 {
        return Err(at(
            origin,
            format!("rotated maps (origin yaw {}) are not supported", coords[2]),
        ));
    }
    let negate_entry = get("negate")?;
    let negate = match unquote(&negate_entry.value) {
        "0" => false,
        "1" => true,
        other => {
            return Err(at(
                negate_entry,
                format!("`negate` must be 0 or 1, found {other:?}"),
            ));
        }
    };
    let occupied_thresh = yaml_f64(yaml_path, get("occupied_thresh")?)?;
    let free_thresh = yaml_f64(yaml_path, get("free_thresh")?)?;
    if let Some(mode) = entries.iter().find(|e| e.key == "mode")
        && unquote(&mode.value) != "trinary"
    {
        return Err(at(
            mode,
            format!("mode {:?} is not supported (only trinary)", mode.value),
        ));
    }

    let image_path: PathBuf = {
        let p = Path::new(image_name);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            yaml_path.parent().unwrap_or(Path::new("")).join(p)
        }
    };
    let bytes = std::fs::read(&image_path).map_err(|e| Error::io(&image_path, e))?;
    let (width, height, pixels) = parse_pgm(&image_path, &bytes)?;
    let geometry =
        GridGeometry::new(coords[0], coords[1], resolution, width, height).map_err(|e| {
            Error::parse(
                &image_path,
                Location::File,
                format!("image gives no valid grid: {e}"),
            )
        })?;

    let (w, h) = (width as usize, height as usize);
    let mut cells = Vec::with_capacity(w * h);
    for k in 0..h {
        let row = &pixels[(h - 1 - k) * w..(h - k) * w];
        cells.extend(
            row.iter()
                .map(|&v| map_server_cell(v, negate, occupied_thresh, free_thresh)),
        );
    }
    Ok(RosMap { geometry, cells })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_thresholds_use_map_saver_values() {
        assert_eq!(
            pixel_values(ROS_OCCUPIED_THRESH, ROS_FREE_THRESH).unwrap(),
            (0, 254, 205)
        );
        // The pitfall, numerically: 205 reads as 0.19608, not below 0.196.
        let p205 = (255.0 - 205.0) / 255.0;
        assert!(
            (ROS_FREE_THRESH..ROS_FREE_THRESH + 1e-4).contains(&p205),
            "p(205) = {p205}"
        );
        assert_eq!(
            map_server_cell(205, false, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH),
            RosCell::Unknown
        );
    }

    #[test]
    fn other_thresholds_move_the_unknown_value_into_the_band() {
        // free_thresh 0.25 would read 205 (p = 0.196) as free.
        let (o, f, u) = pixel_values(0.65, 0.25).unwrap();
        assert_eq!((o, f), (0, 254));
        assert_ne!(u, 205, "205 would read as free");
        assert_eq!(map_server_cell(u, false, 0.65, 0.25), RosCell::Unknown);
        assert_eq!(u, 141, "middle of the unknown band 90..=191");
    }

    #[test]
    fn impossible_thresholds_are_rejected() {
        assert!(
            pixel_values(0.5, 0.5).is_err(),
            "no k/255 equals 0.5: no unknown value"
        );
        assert!(pixel_values(1.0, 0.196).is_err(), "nothing reads above 1.0");
        assert!(pixel_values(0.65, 0.0).is_err(), "nothing reads below 0.0");
        assert!(pixel_values(0.2, 0.6).is_err(), "free above occupied");
        assert!(pixel_values(f64::NAN, 0.1).is_err(), "NaN");
    }

    #[test]
    fn classify_is_strict_at_the_thresholds() {
        let c = |p| ros_classify(p, true, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH);
        assert_eq!(c(0.65), RosCell::Unknown);
        assert_eq!(c(0.196), RosCell::Unknown);
        assert_eq!(c(0.5), RosCell::Unknown);
        assert_eq!(c(0.651), RosCell::Occupied);
        assert_eq!(c(0.195), RosCell::Free);
        assert_eq!(c(f32::NAN), RosCell::Unknown);
        assert_eq!(
            ros_classify(1.0, false, 0.65, 0.196),
            RosCell::Unknown,
            "unobserved"
        );
    }

    #[test]
    fn negate_inverts_pixel_values() {
        assert_eq!(map_server_cell(0, true, 0.65, 0.196), RosCell::Free);
        assert_eq!(map_server_cell(255, true, 0.65, 0.196), RosCell::Occupied);
    }

    #[test]
    fn yaml_comments_and_quotes() {
        assert_eq!(strip_comment("image: a.pgm # the map"), "image: a.pgm ");
        assert_eq!(strip_comment("image: \"a #1.pgm\""), "image: \"a #1.pgm\"");
        assert_eq!(
            strip_comment("image: a#1.pgm"),
            "image: a#1.pgm",
            "# inside a word is no comment"
        );
        assert_eq!(unquote("'x.pgm'"), "x.pgm");
        let p = Path::new("m.yaml");
        assert!(parse_yaml(p, "a: 1\na: 2\n").is_err(), "duplicate key");
        assert!(parse_yaml(p, "just text\n").is_err(), "no colon");
        assert!(parse_yaml(p, "a:\n  - 1\n").is_err(), "nested");
        assert_eq!(
            parse_yaml(p, "---\n# c\n\nk: v # c\n").unwrap()[0].value,
            "v"
        );
    }

    #[test]
    fn pgm_header_comments_and_maxval_scaling() {
        let p = Path::new("m.pgm");
        let mut b = b"P5 # c1\n# c2\n2 1\n# c3\n15\n".to_vec();
        b.extend_from_slice(&[0, 15]);
        assert_eq!(parse_pgm(p, &b).unwrap(), (2, 1, vec![0, 255]));
        let mut bad = b"P5\n2 1\n15\n".to_vec();
        bad.extend_from_slice(&[0, 16]);
        assert!(parse_pgm(p, &bad).is_err(), "value over maxval");
        assert!(parse_pgm(p, b"P5\n2 2\n255\n\x00").is_err(), "truncated");
        assert!(parse_pgm(p, b"P2\n1 1\n255\n0").is_err(), "ASCII");
        assert!(parse_pgm(p, b"P5\n-1 1\n255\n0").is_err(), "negative width");
        assert!(parse_pgm(p, b"").is_err(), "empty");
    }
}
