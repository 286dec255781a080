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

use rayon::prelude::*;

use crate::error::{Error, Location, Result};
use crate::grid::{GridGeometry, LayerSet};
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
    // Layers in parallel (each one's hashing and sums in order: the same bits on any threads).
    let layers = b
        .data
        .par_iter()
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
    let mut folder = Folder::new(names.len(), band);
    for (top, b) in blocks {
        folder
            .add(top, b)
            .map_err(|msg| Error::parse(&path, Location::File, msg))?;
    }
    let bands = folder
        .finish(g.height as usize)
        .map_err(|msg| Error::parse(&path, Location::File, msg))?;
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

/// Blocks folded into bands, in row order.
struct Folder {
    layers: usize,
    band: usize,
    bands: Vec<BandDigest>,
    crcs: Vec<Vec<crc32fast::Hasher>>,
    next_row: usize,
}

impl Folder {
    fn new(layers: usize, band: usize) -> Self {
        Folder {
            layers,
            band,
            bands: Vec::new(),
            crcs: Vec::new(),
            next_row: 0,
        }
    }

    /// The block of image rows from `top`, the next in row order.
    fn add(&mut self, top: usize, b: BlockDigest) -> std::result::Result<(), String> {
        if top != self.next_row {
            return Err(format!(
                "image rows {}..{top} are in no block",
                self.next_row
            ));
        }
        self.next_row = top + b.rows;
        let i = top / self.band;
        if self.bands.len() <= i {
            let empty = LayerDigest {
                crc32: 0,
                nan: 0,
                min: None,
                max: None,
                sum: 0.0,
            };
            self.bands.push(BandDigest {
                top: (i * self.band) as u32,
                rows: 0,
                layers: vec![empty; self.layers],
            });
            self.crcs.push(vec![crc32fast::Hasher::new(); self.layers]);
        }
        let band = &mut self.bands[i];
        band.rows += b.rows as u32;
        for ((o, crc), (h, d)) in band.layers.iter_mut().zip(&mut self.crcs[i]).zip(b.layers) {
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
        Ok(())
    }

    /// The bands of an image of `height` rows (all of them folded).
    fn finish(self, height: usize) -> std::result::Result<Vec<BandDigest>, String> {
        if self.next_row != height {
            return Err(format!(
                "the blocks end at image row {}, the image has {height} rows",
                self.next_row
            ));
        }
        let mut bands = self.bands;
        for (band, crcs) in bands.iter_mut().zip(self.crcs) {
            for (l, crc) in band.layers.iter_mut().zip(crcs) {
                l.crc32 = crc.finalize();
            }
        }
        Ok(bands)
    }
}

/// Image rows per block of the maps fieldmap writes (ZIP16).
const BLOCK_ROWS: usize = crate::output::exr::EXR_BLOCK_LINES as usize;

/// The digest of a map built from its bands as a run writes them (north first), instead of
/// reading the file back: equal to [`digest_map`] of the file written (tested). A banded run and a
/// merge write it beside `map.exr` (`digest.json`), so a 25 GB map is fingerprinted for free.
pub struct DigestBuilder {
    geometry: GridGeometry,
    /// Layer names in the file's (sorted) order, and each one's index in the bands' layers.
    names: Vec<String>,
    order: Vec<usize>,
    band_rows: u32,
    /// The rows of the block being filled, per layer in `names`' order.
    pending: Vec<Vec<f32>>,
    pending_rows: usize,
    /// Image row of that block's first row.
    top: usize,
    folder: Folder,
}

impl DigestBuilder {
    /// For a map of `geometry` with the layers `names` (in the bands' order), in bands of
    /// `band_rows` image rows (a multiple of 16).
    pub fn new(geometry: GridGeometry, names: &[&str], band_rows: u32) -> Result<Self> {
        if band_rows == 0 || !(band_rows as usize).is_multiple_of(BLOCK_ROWS) {
            return Err(Error::Param(format!(
                "digest bands of {band_rows} rows: a positive multiple of {BLOCK_ROWS}"
            )));
        }
        let mut order: Vec<usize> = (0..names.len()).collect();
        order.sort_by(|&a, &b| names[a].cmp(names[b]));
        Ok(DigestBuilder {
            geometry,
            names: order.iter().map(|&i| names[i].to_string()).collect(),
            pending: vec![Vec::new(); names.len()],
            order,
            band_rows,
            pending_rows: 0,
            top: 0,
            folder: Folder::new(names.len(), band_rows as usize),
        })
    }

    /// Add the grid rows `row0 .. row0 + band.geometry.height` (row 0 south) of every layer: the
    /// next band south of those already added.
    pub fn push_band(&mut self, row0: u32, band: &LayerSet) -> Result<()> {
        let (w, h) = (self.geometry.width as usize, self.geometry.height as usize);
        let rows = band.geometry.height as usize;
        let first_image_row = h.checked_sub(row0 as usize + rows);
        if first_image_row != Some(self.top + self.pending_rows)
            || band.layers.len() != self.order.len()
        {
            return Err(Error::Param(format!(
                "digest: rows {row0}..{} out of order or with other layers",
                row0 as usize + rows
            )));
        }
        for k in (0..rows).rev() {
            for (j, &li) in self.order.iter().enumerate() {
                self.pending[j].extend_from_slice(&band.layers[li].data[k * w..(k + 1) * w]);
            }
            self.pending_rows += 1;
            if self.pending_rows == BLOCK_ROWS {
                self.flush();
            }
        }
        Ok(())
    }

    fn flush(&mut self) {
        let block = ExrBlock {
            top: self.top,
            rows: self.pending_rows,
            data: std::mem::replace(&mut self.pending, vec![Vec::new(); self.order.len()]),
        };
        let d = digest_block(&block);
        self.folder
            .add(self.top, d)
            .expect("blocks are added in row order");
        self.top += self.pending_rows;
        self.pending_rows = 0;
    }

    /// The digest, once every row is in (`source`: the map it describes).
    pub fn finish(mut self, source: PathBuf) -> Result<MapDigest> {
        if self.pending_rows > 0 {
            self.flush();
        }
        let g = self.geometry;
        let bands = self
            .folder
            .finish(g.height as usize)
            .map_err(|msg| Error::Param(format!("digest of {}: {msg}", source.display())))?;
        Ok(MapDigest {
            fieldmap_digest: DIGEST_VERSION,
            source,
            width: g.width,
            height: g.height,
            origin_x: g.origin_x,
            origin_y: g.origin_y,
            resolution: g.resolution,
            layers: self.names,
            band_rows: self.band_rows,
            bands,
        })
    }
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

    /// The digest built from bands as a run writes them (north first, layers in the run's order,
    /// not the file's) equals the digest of the file written, including a NaN, a short last block
    /// and band pushes that split blocks; pushes out of order are refused.
    #[test]
    fn a_digest_built_from_the_bands_equals_the_files() {
        let d = dir();
        let (w, h) = (37u32, 77u32);
        let mut set = map(w, h, 5);
        set.layers.reverse(); // "variance" before "probability": the file sorts them
        set.layers[1].data[100] = f32::NAN;
        write_exr(&d.join("m.exr"), &set).unwrap();
        let pb = indicatif::ProgressBar::hidden();
        let want = digest_map(&d.join("m.exr"), 32, &pb).unwrap();
        let names: Vec<&str> = set.layers.iter().map(|l| l.name.as_str()).collect();
        let band = |row0: u32, rows: u32| {
            let mut b = LayerSet::new(
                GridGeometry::new(0.0, 0.0, set.geometry.resolution, w, rows).unwrap(),
            );
            for l in &set.layers {
                let r = (row0 * w) as usize..((row0 + rows) * w) as usize;
                b.push(&l.name, l.data[r].to_vec());
            }
            b
        };
        let mut builder = DigestBuilder::new(set.geometry, &names, 32).unwrap();
        // Grid rows from the north edge down: 70..77, 45..70, 13..45, 0..13.
        for (row0, rows) in [(70, 7), (45, 25), (13, 32), (0, 13)] {
            builder.push_band(row0, &band(row0, rows)).unwrap();
        }
        let got = builder.finish(d.join("m.exr")).unwrap();
        assert_eq!(got, want);
        let mut b = DigestBuilder::new(set.geometry, &names, 32).unwrap();
        assert!(
            b.push_band(0, &band(0, 13)).is_err(),
            "the south edge first"
        );
        assert!(DigestBuilder::new(set.geometry, &names, 24).is_err());
        std::fs::remove_dir_all(&d).unwrap();
    }
}
