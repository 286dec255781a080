//! Two maps compared layer by layer, streamed block by block ([`ExrBlocks`]): a tiled job's merged
//! map against the single-process run of the same plan, a run against an earlier one. Memory is a
//! few blocks of each file however large the maps (a 65 536² map is 4 096 blocks of 16 rows).
//!
//! Per layer: the largest `|a − b|` and where it lies, how many cells differ in their bits, and how
//! many lie beyond the tolerance — `|a − b| > tolerance`, or NaN on one side only (NaN on both
//! sides is equal: unobserved cells of some layers are NaN by design). The two files must have
//! the same grid (size, origin, resolution to the bit) and the same layers.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::grid::GridGeometry;
use crate::output::exr_blocks::{ExrBlock, ExrBlocks};

/// Largest buffered blocks (bytes) while pairing two files that store their blocks in different
/// orders; beyond it the comparison stops with an error rather than hold a whole map.
const PENDING_MAX_BYTES: usize = 2 << 30;

/// How one layer compares.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LayerDiff {
    pub name: String,
    /// Largest `|a − b|` over cells finite or equal on both sides (0 when none differ).
    pub max_abs: f64,
    /// Where `max_abs` lies, `[column, row]` (row 0 south), when it is above 0.
    pub at: Option<[u32; 2]>,
    /// Cells whose bits differ.
    pub differing: u64,
    /// Cells with `|a − b| >` the tolerance or NaN on one side only.
    pub beyond: u64,
}

/// The comparison of two maps.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CompareReport {
    pub a: PathBuf,
    pub b: PathBuf,
    pub width: u32,
    pub height: u32,
    pub tolerance: f64,
    pub blocks: usize,
    pub layers: Vec<LayerDiff>,
}

impl CompareReport {
    /// Whether every layer is within the tolerance.
    pub fn within(&self) -> bool {
        self.layers.iter().all(|l| l.beyond == 0)
    }
}

/// `path`'s map.exr: `path` itself if it is a file, else `path/map.exr`.
pub fn map_exr(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("map.exr")
    } else {
        path.to_path_buf()
    }
}

fn same_grid(a: &GridGeometry, b: &GridGeometry) -> bool {
    a.width == b.width
        && a.height == b.height
        && a.origin_x.to_bits() == b.origin_x.to_bits()
        && a.origin_y.to_bits() == b.origin_y.to_bits()
        && a.resolution.to_bits() == b.resolution.to_bits()
}

/// Compare the maps `a` and `b` (folders or `.exr` files) within `tolerance`, reporting each
/// block to `progress`. Errors: unreadable files (naming them), [`Error::Differ`] for different
/// grids or layer sets, [`Error::Param`] for a negative or NaN tolerance.
pub fn compare_maps(
    a: &Path,
    b: &Path,
    tolerance: f64,
    progress: &indicatif::ProgressBar,
) -> Result<CompareReport> {
    if tolerance.is_nan() || tolerance < 0.0 {
        return Err(Error::Param(format!(
            "--tolerance {tolerance}: must be a number ≥ 0"
        )));
    }
    let (pa, pb) = (map_exr(a), map_exr(b));
    let mut ra = ExrBlocks::open(&pa)?;
    let mut rb = ExrBlocks::open(&pb)?;
    let (ga, gb) = (ra.geometry(), rb.geometry());
    if !same_grid(&ga, &gb) {
        return Err(Error::Differ(format!(
            "{} is a {}×{} grid at {} m from ({}, {}), {} a {}×{} grid at {} m from ({}, {})",
            pa.display(),
            ga.width,
            ga.height,
            ga.resolution,
            ga.origin_x,
            ga.origin_y,
            pb.display(),
            gb.width,
            gb.height,
            gb.resolution,
            gb.origin_x,
            gb.origin_y
        )));
    }
    if ra.names() != rb.names() {
        return Err(Error::Differ(format!(
            "{} has the layers {:?}, {} has {:?}",
            pa.display(),
            ra.names(),
            pb.display(),
            rb.names()
        )));
    }
    let mut layers: Vec<LayerDiff> = ra
        .names()
        .iter()
        .map(|name| LayerDiff {
            name: name.clone(),
            max_abs: 0.0,
            at: None,
            differing: 0,
            beyond: 0,
        })
        .collect();
    let blocks = ra.len();
    progress.set_length(blocks as u64);
    progress.set_message("comparing");
    let (mut pend_a, mut pend_b) = (HashMap::new(), HashMap::new());
    let mut pending_bytes = 0usize;
    let mut compared = 0usize;
    loop {
        // Decompress the next block of each file on its own thread.
        let (na, nb) = rayon::join(|| ra.next(), || rb.next());
        if na.is_none() && nb.is_none() {
            break;
        }
        let mut pair = |next: Option<Result<ExrBlock>>,
                        own: &mut HashMap<usize, ExrBlock>,
                        other: &mut HashMap<usize, ExrBlock>|
         -> Result<()> {
            let Some(block) = next.transpose()? else {
                return Ok(());
            };
            match other.remove(&block.top) {
                Some(partner) => {
                    pending_bytes -= bytes(&partner);
                    diff_block(&block, &partner, &ga, tolerance, &mut layers)?;
                    compared += 1;
                    progress.inc(1);
                }
                None => {
                    pending_bytes += bytes(&block);
                    own.insert(block.top, block);
                }
            }
            Ok(())
        };
        pair(na, &mut pend_a, &mut pend_b)?;
        pair(nb, &mut pend_b, &mut pend_a)?;
        if pending_bytes > PENDING_MAX_BYTES {
            return Err(Error::Param(format!(
                "{} and {} store their blocks in orders too different to compare streamed",
                pa.display(),
                pb.display()
            )));
        }
    }
    if compared != blocks || !pend_a.is_empty() || !pend_b.is_empty() {
        return Err(Error::Differ(format!(
            "{} and {} have different row blocks ({} of {} paired)",
            pa.display(),
            pb.display(),
            compared,
            blocks
        )));
    }
    Ok(CompareReport {
        a: pa,
        b: pb,
        width: ga.width,
        height: ga.height,
        tolerance,
        blocks,
        layers,
    })
}

fn bytes(b: &ExrBlock) -> usize {
    b.data.iter().map(|c| c.len() * 4).sum()
}

/// Fold one pair of blocks (the same rows of both files) into `layers`.
fn diff_block(
    a: &ExrBlock,
    b: &ExrBlock,
    g: &GridGeometry,
    tolerance: f64,
    layers: &mut [LayerDiff],
) -> Result<()> {
    if a.rows != b.rows {
        return Err(Error::Differ(format!(
            "the block at image row {} has {} rows in one file, {} in the other",
            a.top, a.rows, b.rows
        )));
    }
    let w = g.width as usize;
    for ((ca, cb), layer) in a.data.iter().zip(&b.data).zip(layers.iter_mut()) {
        for (i, (&x, &y)) in ca.iter().zip(cb).enumerate() {
            if x.to_bits() == y.to_bits() {
                continue;
            }
            layer.differing += 1;
            let d = match (x.is_nan(), y.is_nan()) {
                (true, true) => continue,
                (false, false) if x == y => 0.0,
                (false, false) => (f64::from(x) - f64::from(y)).abs(),
                _ => {
                    layer.beyond += 1;
                    continue;
                }
            };
            if d > tolerance || d.is_nan() {
                layer.beyond += 1;
            }
            if d > layer.max_abs {
                layer.max_abs = d;
                let (col, line) = (i % w, i / w);
                // Image rows run north to south, grid rows south to north.
                let row = g.height as usize - 1 - (a.top + line);
                layer.at = Some([col as u32, row as u32]);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::grid::LayerSet;
    use crate::output::write_exr;

    /// A two-layer test map (probability-like values, a variance with NaN); `eval`'s other
    /// tests share it.
    pub(in crate::eval) fn map(w: u32, h: u32, seed: u32) -> LayerSet {
        let g = GridGeometry::new(-1.5, 2.0, 0.05, w, h).unwrap();
        let mut set = LayerSet::new(g);
        let n = g.len();
        set.push(
            "probability",
            (0..n)
                .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 1000.0)
                .collect(),
        );
        set.push(
            "variance",
            (0..n)
                .map(|i| if i % 7 == 0 { f32::NAN } else { i as f32 })
                .collect(),
        );
        set
    }

    /// A fresh temporary folder.
    pub(in crate::eval) fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "fieldmap-compare-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Equal maps compare equal (NaN on both sides included); one changed cell is found with its
    /// size and place (row 0 south), in a grid whose height is not a multiple of the 16-row block;
    /// NaN against a number is beyond any tolerance.
    #[test]
    fn compare_finds_the_changed_cells() {
        let d = dir();
        let (w, h) = (37, 53);
        let base = map(w, h, 1);
        write_exr(&d.join("a.exr"), &base).unwrap();
        write_exr(&d.join("b.exr"), &base).unwrap();
        let pb = indicatif::ProgressBar::hidden();
        let same = compare_maps(&d.join("a.exr"), &d.join("b.exr"), 0.0, &pb).unwrap();
        assert!(same.within());
        assert_eq!(same.blocks, 4);
        assert!(
            same.layers
                .iter()
                .all(|l| l.differing == 0 && l.max_abs == 0.0)
        );

        let mut changed = base.clone();
        let (col, row) = (5usize, 50usize);
        changed.layers[0].data[row * w as usize + col] += 0.25;
        changed.layers[1].data[3] = f32::NAN;
        write_exr(&d.join("c.exr"), &changed).unwrap();
        let r = compare_maps(&d.join("a.exr"), &d.join("c.exr"), 0.1, &pb).unwrap();
        assert!(!r.within());
        let p = &r.layers.iter().find(|l| l.name == "probability").unwrap();
        assert_eq!((p.differing, p.beyond), (1, 1));
        assert!((p.max_abs - 0.25).abs() < 1e-6, "{}", p.max_abs);
        assert_eq!(p.at, Some([col as u32, row as u32]));
        let v = &r.layers.iter().find(|l| l.name == "variance").unwrap();
        assert_eq!((v.differing, v.beyond), (1, 1));
        // Within a tolerance above the change, only the NaN counts.
        let r = compare_maps(&d.join("a.exr"), &d.join("c.exr"), 0.3, &pb).unwrap();
        assert_eq!(r.layers.iter().map(|l| l.beyond).sum::<u64>(), 1);
        std::fs::remove_dir_all(&d).unwrap();
    }

    /// Different grids and layer sets are `Differ`; a file that is not EXR is a parse error naming
    /// it; a negative tolerance is a parameter error.
    #[test]
    fn compare_refuses_what_it_cannot_pair() {
        let d = dir();
        write_exr(&d.join("a.exr"), &map(20, 20, 1)).unwrap();
        write_exr(&d.join("b.exr"), &map(20, 21, 1)).unwrap();
        let mut fewer = map(20, 20, 1);
        fewer.layers.pop();
        write_exr(&d.join("c.exr"), &fewer).unwrap();
        std::fs::write(d.join("d.exr"), b"P5 not an exr").unwrap();
        let pb = indicatif::ProgressBar::hidden();
        let a = d.join("a.exr");
        assert!(matches!(
            compare_maps(&a, &d.join("b.exr"), 0.0, &pb),
            Err(Error::Differ(_))
        ));
        assert!(matches!(
            compare_maps(&a, &d.join("c.exr"), 0.0, &pb),
            Err(Error::Differ(_))
        ));
        match compare_maps(&a, &d.join("d.exr"), 0.0, &pb) {
            Err(e @ Error::Parse { .. }) => assert!(e.to_string().contains("d.exr"), "{e}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            compare_maps(&a, &a, -1.0, &pb),
            Err(Error::Param(_))
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
