//! A map's fingerprint, band by band: per band of image rows and per layer, the CRC-32 of its f32
//! bits and a few sums ([`digest_map`]). Kept (~1 kB of JSON per band) instead of the map, it lets a
//! later run be checked against this one bit for bit without both multi-GB files on one disk at
//! once: `fieldmap digest MAP --out F.json`, later `fieldmap compare OTHER F.json`.
//!
//! A digest proves bit identity or finds the bands that differ; it cannot measure by how much
//! (the sums hint at it). To put a number on a difference, compare the maps themselves
//! ([`super::compare_maps`]), or rerun only the differing bands.
//!
//! Definition (stable, so another tool can recompute it): bands are `band_rows` image rows from
//! the north edge (the last one may be shorter); per band and layer, `crc32` is CRC-32 (IEEE)
//! of the layer's samples as little-endian f32, rows north first, each row west to east; `nan`
//! counts NaN samples; `min`, `max` and `sum` (f64, summed per 16-row block then over the
//! band's blocks in row order) are over the others, `min`/`max` null when there are none.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Location, Result};
use crate::output::exr_blocks::{ExrBlock, ExrBlocks};

/// One layer of one band.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LayerDigest {
    pub crc32: u32,
    pub nan: u64,
    pub min: Option<f32>,
    pub max: Option<f32>,
    pub sum: f64,
}

/// One band: image rows `top .. top + rows`, per layer in [`MapDigest::layers`]' order.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BandDigest {
    pub top: u32,
    pub rows: u32,
    pub layers: Vec<LayerDigest>,
}

/// A map's fingerprint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapDigest {
    /// Marks the JSON as a digest (`compare` tells it from a map by this).
    pub fieldmap_digest: u32,
    /// The map it was made from (informative).
    pub source: PathBuf,
    pub width: u32,
    pub height: u32,
    pub origin_x: f64,
    pub origin_y: f64,
    pub resolution: f64,
    pub layers: Vec<String>,
    pub band_rows: u32,
    pub bands: Vec<BandDigest>,
}

/// The digest format's version.
const DIGEST_VERSION: u32 = 1;

/// A block's contribution: per layer its CRC state and sums.
struct BlockDigest {
    rows: usize,
    layers: Vec<(crc32fast::Hasher, LayerDigest)>,
}

fn digest_block(b: &ExrBlock) -> BlockDigest {
    let layers = b
        .data
        .iter()
        .map(|samples| {
            let mut h = crc32fast::Hasher::new();
            let mut d = LayerDigest {
                crc32: 0,
                nan: 0,
                min: None,
                max: None,
                sum: 0.0,
            };
            // Hash in slices of a few kB: one call per sample would be slow, a copy of the
            // block twice the memory.
            let mut bytes = Vec::with_capacity(4096 * 4);
            for chunk in samples.chunks(4096) {
                bytes.clear();
                for &x in chunk {
                    bytes.extend_from_slice(&x.to_le_bytes());
                    if x.is_nan() {
                        d.nan += 1;
                    } else {
                        d.min = Some(d.min.map_or(x, |m| m.min(x)));
                        d.max = Some(d.max.map_or(x, |m| m.max(x)));
                        d.sum += f64::from(x);
                    }
                }
                h.update(&bytes);
            }
            (h, d)
        })
        .collect();
    BlockDigest {
        rows: b.rows,
        layers,
    }
}

/// The digest of the map `path` (a folder's map.exr or an .exr file) in bands of `band_rows`
/// image rows, a multiple of the file's block height (16 for fieldmap's maps). Streams the file;
/// memory is a few blocks plus one small record per block.
pub fn digest_map(
    path: &Path,
    band_rows: u32,
    progress: &indicatif::ProgressBar,
) -> Result<MapDigest> {
    let path = super::map_exr(path);
    if band_rows == 0 {
        return Err(Error::Param("--band-rows must be at least 1".into()));
    }
    let reader = ExrBlocks::open(&path)?;
    let g = reader.geometry();
    let names = reader.names().to_vec();
    progress.set_length(reader.len() as u64);
    progress.set_message("digesting");
    let band = band_rows as usize;
    let mut blocks: BTreeMap<usize, BlockDigest> = BTreeMap::new();
    for block in reader {
        let block = block?;
        if block.top / band != (block.top + block.rows - 1) / band {
            return Err(Error::parse(
                &path,
                Location::File,
                format!(
                    "the block of image rows {}..{} straddles two bands of {band_rows} rows: \
                     choose --band-rows as a multiple of {}",
                    block.top,
                    block.top + block.rows,
                    block.rows
                ),
            ));
        }
        blocks.insert(block.top, digest_block(&block));
        progress.inc(1);
    }
    // Fold the blocks of each band in row order; a missing or overlapping row is a broken file.
    let empty = LayerDigest {
        crc32: 0,
        nan: 0,
        min: None,
        max: None,
        sum: 0.0,
    };
    let mut bands: Vec<BandDigest> = Vec::new();
    let mut crcs: Vec<Vec<crc32fast::Hasher>> = Vec::new();
    let mut next_row = 0usize;
    for (top, b) in blocks {
        if top != next_row {
            return Err(Error::parse(
                &path,
                Location::File,
                format!("image rows {next_row}..{top} are in no block"),
            ));
        }
        next_row = top + b.rows;
        let i = top / band;
        if bands.len() <= i {
            bands.push(BandDigest {
                top: (i * band) as u32,
                rows: 0,
                layers: vec![empty.clone(); names.len()],
            });
            crcs.push(vec![crc32fast::Hasher::new(); names.len()]);
        }
        bands[i].rows += b.rows as u32;
        for ((o, crc), (h, d)) in bands[i].layers.iter_mut().zip(&mut crcs[i]).zip(b.layers) {
            crc.combine(&h);
            o.nan += d.nan;
            o.min = match (o.min, d.min) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            o.max = match (o.max, d.max) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            o.sum += d.sum;
        }
    }
    for (band, crcs) in bands.iter_mut().zip(crcs) {
        for (l, crc) in band.layers.iter_mut().zip(crcs) {
            l.crc32 = crc.finalize();
        }
    }
    if next_row != g.height as usize {
        return Err(Error::parse(
            &path,
            Location::File,
            format!(
                "the blocks end at image row {next_row}, the image has {} rows",
                g.height
            ),
        ));
    }
    Ok(MapDigest {
        fieldmap_digest: DIGEST_VERSION,
        source: path,
        width: g.width,
        height: g.height,
        origin_x: g.origin_x,
        origin_y: g.origin_y,
        resolution: g.resolution,
        layers: names,
        band_rows,
        bands,
    })
}

/// Read a digest written by `fieldmap digest`, or `None` when `path` is not one (a map).
pub fn read_digest(path: &Path) -> Result<Option<MapDigest>> {
    if path.is_dir() || path.extension().is_none_or(|e| e != "json") {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        Error::parse(
            path,
            Location::Line(e.line() as u64),
            format!("not JSON: {e}"),
        )
    })?;
    match value
        .get("fieldmap_digest")
        .and_then(serde_json::Value::as_u64)
    {
        Some(v) if v == u64::from(DIGEST_VERSION) => {}
        Some(v) => {
            return Err(Error::parse(
                path,
                Location::File,
                format!("digest version {v}; this fieldmap reads version {DIGEST_VERSION}"),
            ));
        }
        None => {
            return Err(Error::parse(
                path,
                Location::File,
                "a JSON file that is not a fieldmap digest (no \"fieldmap_digest\")".to_string(),
            ));
        }
    }
    serde_json::from_value(value)
        .map(Some)
        .map_err(|e| Error::parse(path, Location::File, format!("a malformed digest: {e}")))
}

/// One layer of one band whose bits differ between two digests.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DigestDiff {
    pub top: u32,
    pub rows: u32,
    pub layer: String,
    pub a: LayerDigest,
    pub b: LayerDigest,
}

/// The bands × layers where `a` and `b` differ; an error ([`Error::Differ`]) when they describe
/// different grids, layers or bands, which no band-by-band comparison can pair.
pub fn compare_digests(a: &MapDigest, b: &MapDigest) -> Result<Vec<DigestDiff>> {
    let grid = |d: &MapDigest| {
        (
            d.width,
            d.height,
            d.origin_x.to_bits(),
            d.origin_y.to_bits(),
            d.resolution.to_bits(),
        )
    };
    if grid(a) != grid(b) {
        return Err(Error::Differ(format!(
            "{} is a {}×{} grid at {} m from ({}, {}), {} a {}×{} grid at {} m from ({}, {})",
            a.source.display(),
            a.width,
            a.height,
            a.resolution,
            a.origin_x,
            a.origin_y,
            b.source.display(),
            b.width,
            b.height,
            b.resolution,
            b.origin_x,
            b.origin_y
        )));
    }
    if a.layers != b.layers {
        return Err(Error::Differ(format!(
            "{} has the layers {:?}, {} has {:?}",
            a.source.display(),
            a.layers,
            b.source.display(),
            b.layers
        )));
    }
    if a.band_rows != b.band_rows || a.bands.len() != b.bands.len() {
        return Err(Error::Differ(format!(
            "bands of {} rows against bands of {}",
            a.band_rows, b.band_rows
        )));
    }
    let mut out = Vec::new();
    for (ba, bb) in a.bands.iter().zip(&b.bands) {
        for ((la, lb), name) in ba.layers.iter().zip(&bb.layers).zip(&a.layers) {
            // The CRC decides; the sums are compared too so that a CRC collision still shows.
            let same = la.crc32 == lb.crc32
                && la.nan == lb.nan
                && la.min.map(f32::to_bits) == lb.min.map(f32::to_bits)
                && la.max.map(f32::to_bits) == lb.max.map(f32::to_bits)
                && la.sum.to_bits() == lb.sum.to_bits();
            if !same {
                out.push(DigestDiff {
                    top: ba.top,
                    rows: ba.rows,
                    layer: name.clone(),
                    a: la.clone(),
                    b: lb.clone(),
                });
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::compare::tests::{dir, map};
    use crate::output::write_exr;

    /// The digest follows its stated definition (CRC-32 of the band's rows north first, NaN
    /// count, min / max / sum of the rest), equal maps give equal digests, and one changed cell
    /// shows in exactly its band and layer; a band height that splits a 16-row block is refused.
    /// The grid (37 × 53) ends in a short block and a short band.
    #[test]
    fn digest_pins_the_changed_band() {
        let d = dir();
        let (w, h) = (37usize, 53usize);
        let base = map(w as u32, h as u32, 0);
        write_exr(&d.join("a.exr"), &base).unwrap();
        write_exr(&d.join("b.exr"), &base).unwrap();
        let pb = indicatif::ProgressBar::hidden();
        let da = digest_map(&d.join("a.exr"), 32, &pb).unwrap();
        let db = digest_map(&d.join("b.exr"), 32, &pb).unwrap();
        assert_eq!(da.bands.len(), 2);
        assert_eq!((da.bands[1].top, da.bands[1].rows), (32, 21));
        assert!(compare_digests(&da, &db).unwrap().is_empty());

        // The definition, recomputed from the layer (data rows run south to north).
        let band = &da.bands[1];
        for (l, layer) in base.layers.iter().enumerate() {
            let mut bytes = Vec::new();
            let (mut nan, mut sum) = (0u64, 0f64);
            for image_row in band.top as usize..(band.top + band.rows) as usize {
                let r = h - 1 - image_row;
                for &x in &layer.data[r * w..(r + 1) * w] {
                    bytes.extend_from_slice(&x.to_le_bytes());
                    if x.is_nan() {
                        nan += 1;
                    } else {
                        sum += f64::from(x);
                    }
                }
            }
            assert_eq!(band.layers[l].crc32, crc32fast::hash(&bytes));
            assert_eq!(band.layers[l].nan, nan);
            assert!((band.layers[l].sum - sum).abs() <= 1e-9 * sum.abs().max(1.0));
        }

        // One cell in image row 5 (data row h - 6), band 0, layer 0.
        let mut changed = base.clone();
        changed.layers[0].data[(h - 6) * w + 3] += 0.125;
        write_exr(&d.join("b.exr"), &changed).unwrap();
        let db = digest_map(&d.join("b.exr"), 32, &pb).unwrap();
        let diffs = compare_digests(&da, &db).unwrap();
        assert_eq!(diffs.len(), 1, "{diffs:?}");
        assert_eq!((diffs[0].top, diffs[0].layer.as_str()), (0, "probability"));

        // Round trip through the JSON `fieldmap digest` writes.
        let json = d.join("a.json");
        crate::output::report::write_json(&json, &da).unwrap();
        assert_eq!(read_digest(&json).unwrap(), Some(da.clone()));
        assert_eq!(read_digest(&d.join("a.exr")).unwrap(), None);

        // Bands that split blocks, and digests in other bands, are errors.
        assert!(digest_map(&d.join("a.exr"), 24, &pb).is_err());
        let d16 = digest_map(&d.join("a.exr"), 16, &pb).unwrap();
        assert!(matches!(compare_digests(&da, &d16), Err(Error::Differ(_))));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
