//! `compare` and `digest`: two maps (or a map and a digest of another) side by side.

use anyhow::Result;

use super::config::progress;
use super::{CompareArgs, DigestArgs};
use crate::eval::{self, MapDigest};
use crate::output;

pub(super) fn compare_cmd(a: CompareArgs) -> Result<()> {
    // A digest on either side: compare fingerprints, bit identity only.
    match (eval::read_digest(&a.a)?, eval::read_digest(&a.b)?) {
        (None, None) => {}
        (da, db) => return compare_with_digest(&a, da, db),
    }
    let pb = progress(a.quiet, "blocks");
    let rep = eval::compare_maps(&a.a, &a.b, a.tolerance, &pb)?;
    pb.finish_and_clear();
    println!(
        "{} vs {}: {}×{} cells, {} blocks, tolerance {}",
        rep.a.display(),
        rep.b.display(),
        rep.width,
        rep.height,
        rep.blocks,
        rep.tolerance
    );
    println!(
        "{:<20} {:>12} {:>14} {:>14} {:>14}",
        "layer", "max |Δ|", "at [col, row]", "bits differ", "beyond"
    );
    for l in &rep.layers {
        let at =
            l.at.map_or_else(|| "-".to_string(), |[c, r]| format!("[{c}, {r}]"));
        println!(
            "{:<20} {:>12.3e} {:>14} {:>14} {:>14}",
            l.name, l.max_abs, at, l.differing, l.beyond
        );
    }
    if let Some(path) = &a.json {
        output::report::write_json(path, &rep)?;
    }
    if !rep.within() {
        let worst: Vec<String> = rep
            .layers
            .iter()
            .filter(|l| l.beyond > 0)
            .map(|l| format!("{} ({} cells)", l.name, l.beyond))
            .collect();
        return Err(crate::Error::Differ(format!(
            "beyond the tolerance {} in {}",
            rep.tolerance,
            worst.join(", ")
        ))
        .into());
    }
    Ok(())
}

/// `compare` where one side (or both) is a digest: the other side is digested in the same bands
/// and the two fingerprints compared band by band.
fn compare_with_digest(
    a: &CompareArgs,
    da: Option<MapDigest>,
    db: Option<MapDigest>,
) -> Result<()> {
    let digest_of = |path: &std::path::Path, like: &MapDigest| -> Result<MapDigest> {
        let pb = progress(a.quiet, "blocks");
        let d = eval::digest_map(path, like.band_rows, &pb)?;
        pb.finish_and_clear();
        Ok(d)
    };
    let (da, db) = match (da, db) {
        (Some(x), Some(y)) => (x, y),
        (Some(x), None) => {
            let y = digest_of(&a.b, &x)?;
            (x, y)
        }
        (None, Some(y)) => (digest_of(&a.a, &y)?, y),
        (None, None) => unreachable!("compare_cmd handles two maps"),
    };
    let diffs = eval::compare_digests(&da, &db)?;
    println!(
        "{} vs {}: {}×{} cells, {} bands of {} rows, {} layers, compared by digest (bits only{})",
        da.source.display(),
        db.source.display(),
        da.width,
        da.height,
        da.bands.len(),
        da.band_rows,
        da.layers.len(),
        if a.tolerance > 0.0 {
            "; --tolerance needs both maps"
        } else {
            ""
        }
    );
    for d in &diffs {
        println!(
            "band rows {}..{} {:<16} crc {:08x} vs {:08x}, sum {:.9e} vs {:.9e}, NaN {} vs {}",
            d.top,
            d.top + d.rows,
            d.layer,
            d.a.crc32,
            d.b.crc32,
            d.a.sum,
            d.b.sum,
            d.a.nan,
            d.b.nan
        );
    }
    if let Some(path) = &a.json {
        output::report::write_json(path, &diffs)?;
    }
    if diffs.is_empty() {
        println!("identical: every band of every layer has the same bits");
        return Ok(());
    }
    Err(crate::Error::Differ(format!(
        "{} band layers differ in their bits (a digest cannot tell by how much: compare the maps, \
         or rerun those bands)",
        diffs.len()
    ))
    .into())
}

/// `digest MAP`: write the map's fingerprint.
pub(super) fn digest_cmd(a: DigestArgs) -> Result<()> {
    let pb = progress(a.quiet, "blocks");
    let d = eval::digest_map(&a.map, a.band_rows, &pb)?;
    pb.finish_and_clear();
    output::report::write_json(&a.out, &d)?;
    println!(
        "{}: {}×{} cells, {} layers, {} bands of {} rows → {}",
        d.source.display(),
        d.width,
        d.height,
        d.layers.len(),
        d.bands.len(),
        d.band_rows,
        a.out.display()
    );
    Ok(())
}
