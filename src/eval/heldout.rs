//! Held-out beams: how well a map predicts what beams it was not built from saw.
//!
//! Every `holdout_every`-th scan of a log (the same scans `map static --holdout N` left out, see
//! [`is_heldout`]) is turned into beams against the map's geometry and traversed exactly as mapping
//! traverses them ([`kernels_ref::beam_evidence`], i.e. [`kernels_ref::traverse`] with the same
//! inverse sensor model): a cell the model calls *hit* is a label 1 (occupied), a cell it calls *free*
//! a label 0. One label per (beam, cell) incidence. The score of a label is the map's probability at
//! the cell. Reported: ROC AUC and mean log loss.
//!
//! Labels are counted per cell (occupied and free counts), so memory is two counters per cell however
//! long the log is, and the AUC is computed on the distinct cells in `O(cells log cells)`.

use std::path::Path;
use std::sync::atomic::AtomicU32;

use kernels_ref::beams::BeamFrame;
use kernels_ref::types::{Beam, EvidenceParams};
use rayon::prelude::*;

use super::{flag, log_loss_term, sanitize};
use crate::error::{Error, Result};
use crate::evidence::{NoReturn, SensorConfig, is_heldout, scan_beams};
use crate::grid::{GridGeometry, LayerSet};
use crate::log::{ReadOptions, open_scans};
use crate::scan::Scan;

/// Scans per batch: beams of a batch are prepared in parallel and traversed in one call.
const SCAN_BATCH: usize = 2048;

/// Scores of a map on the held-out beams of a log.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HeldoutMetrics {
    /// Held-out scans read.
    pub scans: u64,
    /// Beams of those scans that were traversed (readings that contribute nothing are not counted).
    pub beams: u64,
    /// Labels 1: (beam, cell) incidences the inverse model calls occupied.
    pub labels_occupied: u64,
    /// Labels 0: (beam, cell) incidences the inverse model calls free.
    pub labels_free: u64,
    /// ROC AUC of the map's probability as a score for the labels (ties count ½); `None` when one
    /// class has no labels.
    pub auc: Option<f64>,
    /// Mean log loss over all labels (probabilities clamped to `[1e-6, 1 − 1e-6]`); `None` without labels.
    pub log_loss: Option<f64>,
    /// Labels that fell on cells the map did not observe (its `observed` layer is 0 there) — those
    /// the map could only predict; `None` when the map has no `observed` layer.
    pub labels_on_unobserved: Option<u64>,
    /// Share of the occupied labels (held-out beam ends) on cells whose occupancy (the map's
    /// `probability` layer) is above 0.5.
    pub hits_above_half: Option<f64>,
    /// Share of the occupied labels on cells marked occupied by a given classification (the map's
    /// ROS export in `eval --baselines`); `None` when none was given.
    pub hits_marked_occupied: Option<f64>,
    /// Share of the free labels (held-out beams passing through a cell) on cells marked occupied:
    /// the false obstacles a planner would meet, the price of `hits_marked_occupied`.
    pub passes_marked_occupied: Option<f64>,
}

/// The labels of a log's held-out beams on a grid: per cell, how many held-out beams ended there
/// (occupied labels) and passed through it (free labels). Computed once, they score any number of
/// maps on that grid ([`score_heldout`]).
#[derive(Debug, Clone, PartialEq)]
pub struct HeldoutLabels {
    /// The grid the beams were traversed on.
    pub geometry: GridGeometry,
    /// Held-out scans read.
    pub scans: u64,
    /// Beams of those scans that were traversed.
    pub beams: u64,
    /// Occupied labels per cell.
    pub occupied: Vec<u32>,
    /// Free labels per cell.
    pub free: Vec<u32>,
}

/// Traverse the held-out scans of the log at `path` (0-based index `i` with
/// `is_heldout(i, Some(holdout_every))`) on `geometry`, exactly as mapping traverses beams.
///
/// `sensor` and `no_return` must be those the map was made with (they decide which cells a beam
/// labels). Labels outside the grid are dropped, as in mapping.
///
/// Errors: [`Error::Param`] for `holdout_every == 0`; the log reader's errors (naming the file and
/// line).
pub fn heldout_labels(
    geometry: &GridGeometry,
    path: &Path,
    read: &ReadOptions,
    sensor: &SensorConfig,
    no_return: &NoReturn,
    holdout_every: u32,
) -> Result<HeldoutLabels> {
    if holdout_every == 0 {
        return Err(Error::Param(
            "holdout must be at least 1 (every N-th scan is held out)".into(),
        ));
    }
    let g = *geometry;
    let frame = BeamFrame {
        origin_x: g.origin_x,
        origin_y: g.origin_y,
        resolution: g.resolution,
    };
    let zeros = |n: usize| (0..n).map(|_| AtomicU32::new(0)).collect::<Vec<_>>();
    let (occ, free) = (zeros(g.len()), zeros(g.len()));
    let mut scans = 0u64;
    let mut n_beams = 0u64;
    let mut batch: Vec<Scan> = Vec::with_capacity(SCAN_BATCH);
    let mut beams: Vec<Beam> = Vec::new();
    // A scan without a pose covariance is traversed once (as mapping does: it turns pose
    // uncertainty off for logs without covariances); one with a covariance at its sigma points,
    // each of its beams then labelling its cells once per point — as many labels as the map's
    // counts weigh it, and the beam counted once.
    let single = SensorConfig {
        pose_uncertainty: false,
        ..sensor.clone()
    };
    let mut flush = |batch: &mut Vec<Scan>, beams: &mut Vec<Beam>| {
        let per_scan: Vec<(Vec<Beam>, u64)> = batch
            .par_iter()
            .map(|s| {
                let mut v = Vec::with_capacity(s.ranges.len());
                let (cfg, k) = if sensor.pose_uncertainty && s.pose_cov.is_some() {
                    (sensor, crate::evidence::POSE_SIGMA_POINTS as u64)
                } else {
                    (&single, 1)
                };
                scan_beams(s, &frame, cfg, no_return, &mut v);
                let n = v.len() as u64 / k;
                (v, n)
            })
            .collect();
        beams.clear();
        for (v, n) in &per_scan {
            beams.extend_from_slice(v);
            n_beams += n;
        }
        for chunk in beams.chunks(u32::MAX as usize) {
            let p = EvidenceParams {
                width: g.width,
                row0: 0,
                rows: g.height,
                n_beams: chunk.len() as u32,
            };
            kernels_ref::beam_evidence(&p, chunk, &occ, &free);
        }
        batch.clear();
    };
    for (index, scan) in open_scans(path, read)?.enumerate() {
        let scan = scan?;
        if !is_heldout(index as u64, Some(holdout_every)) {
            continue;
        }
        scans += 1;
        batch.push(scan);
        if batch.len() == SCAN_BATCH {
            flush(&mut batch, &mut beams);
        }
    }
    if !batch.is_empty() {
        flush(&mut batch, &mut beams);
    }
    Ok(HeldoutLabels {
        geometry: g,
        scans,
        beams: n_beams,
        occupied: occ.into_iter().map(AtomicU32::into_inner).collect(),
        free: free.into_iter().map(AtomicU32::into_inner).collect(),
    })
}

/// Score a map on held-out labels of its grid: `probability` is the map's probability that a beam
/// reaching a cell ends there (AUC, log loss); `occupancy` (default: the same) the layer a user
/// thresholds, for [`HeldoutMetrics::hits_above_half`]. `observed` (optional) counts the labels on
/// cells the map did not observe; `marked_occupied` (optional: e.g. the cells a ROS export marks
/// occupied) gives [`HeldoutMetrics::hits_marked_occupied`].
///
/// Errors: [`Error::Param`] for layers whose length is not the grid's.
pub fn score_heldout(
    labels: &HeldoutLabels,
    probability: &[f32],
    occupancy: Option<&[f32]>,
    observed: Option<&[f32]>,
    marked_occupied: Option<&[bool]>,
) -> Result<HeldoutMetrics> {
    let occupancy = occupancy.unwrap_or(probability);
    let n = labels.geometry.len();
    for (name, len) in [
        ("probability", Some(probability.len())),
        ("occupancy", Some(occupancy.len())),
        ("observed", observed.map(<[f32]>::len)),
        ("marked-occupied", marked_occupied.map(<[bool]>::len)),
    ] {
        if let Some(l) = len.filter(|&l| l != n) {
            return Err(Error::Param(format!(
                "the map's {name} layer has {l} cells, its grid {n}"
            )));
        }
    }
    let (mut labels_occupied, mut labels_free, mut on_unobserved) = (0u64, 0u64, 0u64);
    let (mut above_half, mut marked, mut marked_free) = (0u64, 0u64, 0u64);
    let mut log_loss = 0.0f64;
    let mut cells: Vec<(f32, u64, u64)> = Vec::new();
    for i in 0..n {
        let (o, f) = (labels.occupied[i] as u64, labels.free[i] as u64);
        if o + f == 0 {
            continue;
        }
        let p = sanitize(probability[i]);
        labels_occupied += o;
        labels_free += f;
        log_loss += o as f64 * log_loss_term(p, true) + f as f64 * log_loss_term(p, false);
        if observed.is_some_and(|obs| !flag(obs[i], 0.0)) {
            on_unobserved += o + f;
        }
        if sanitize(occupancy[i]) > 0.5 {
            above_half += o;
        }
        if marked_occupied.is_some_and(|m| m[i]) {
            marked += o;
            marked_free += f;
        }
        cells.push((p as f32, o, f));
    }
    let labels_n = labels_occupied + labels_free;
    let share = |k: u64| (labels_occupied > 0).then(|| k as f64 / labels_occupied as f64);
    Ok(HeldoutMetrics {
        scans: labels.scans,
        beams: labels.beams,
        labels_occupied,
        labels_free,
        auc: auc_of_counts(&mut cells),
        log_loss: (labels_n > 0).then(|| log_loss / labels_n as f64),
        labels_on_unobserved: observed.map(|_| on_unobserved),
        hits_above_half: share(above_half),
        hits_marked_occupied: marked_occupied.and_then(|_| share(marked)),
        passes_marked_occupied: marked_occupied
            .and_then(|_| (labels_free > 0).then(|| marked_free as f64 / labels_free as f64)),
    })
}

/// Score the map `map` (layer `probability` required; `beam_probability`, when present, is what
/// the beams are scored on; `observed` optional) on the held-out scans of the log at `path`
/// ([`heldout_labels`] then [`score_heldout`]).
///
/// Errors: [`Error::Param`] for `holdout_every == 0`, a missing `probability` layer or layers of the
/// wrong length; the log reader's errors (naming the file and line).
pub fn eval_heldout(
    map: &LayerSet,
    path: &Path,
    read: &ReadOptions,
    sensor: &SensorConfig,
    no_return: &NoReturn,
    holdout_every: u32,
) -> Result<HeldoutMetrics> {
    let probability = map
        .get("probability")
        .ok_or_else(|| Error::Param("the map has no `probability` layer to evaluate".into()))?;
    let g = map.geometry;
    if probability.len() != g.len() {
        return Err(Error::Param(format!(
            "the map's probability layer has {} cells, its grid {}",
            probability.len(),
            g.len()
        )));
    }
    let labels = heldout_labels(&g, path, read, sensor, no_return, holdout_every)?;
    // A calibrated map predicts beams by its beam layer; every other map by its probability.
    let beam = map.get("beam_probability").unwrap_or(probability);
    score_heldout(&labels, beam, Some(probability), map.get("observed"), None)
}

/// ROC AUC of `scores` for binary `labels` (`true` = positive) by the rank statistic
/// (Mann–Whitney U with average ranks for ties): the probability that a random positive scores
/// above a random negative, ties counting ½. `O(n log n)`. NaN scores count as 0.5.
///
/// `None` if the lengths differ or either class is empty.
pub fn auc(scores: &[f32], labels: &[bool]) -> Option<f64> {
    if scores.len() != labels.len() {
        return None;
    }
    let mut items: Vec<(f32, u64, u64)> = scores
        .iter()
        .zip(labels)
        .map(|(&s, &l)| (sanitize_score(s), l as u64, (!l) as u64))
        .collect();
    auc_of_counts(&mut items)
}

/// A score as ranked: NaN → 0.5.
fn sanitize_score(s: f32) -> f32 {
    if s.is_nan() { 0.5 } else { s }
}

/// AUC of items `(score, positives, negatives)`: sorts by score, then for each group of equal
/// scores adds `P_g·(negatives below) + ½·P_g·N_g`, divided by `P·N`. Exact integer arithmetic.
fn auc_of_counts(items: &mut [(f32, u64, u64)]) -> Option<f64> {
    items.par_sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let (mut neg_below, mut twice_u) = (0u128, 0u128);
    let (mut pos_total, mut neg_total) = (0u128, 0u128);
    let mut i = 0;
    while i < items.len() {
        let s = items[i].0;
        let (mut p, mut q) = (0u128, 0u128);
        while i < items.len() && items[i].0 == s {
            p += items[i].1 as u128;
            q += items[i].2 as u128;
            i += 1;
        }
        twice_u += 2 * p * neg_below + p * q;
        neg_below += q;
        pos_total += p;
        neg_total += q;
    }
    (pos_total > 0 && neg_total > 0).then(|| twice_u as f64 / (2 * pos_total * neg_total) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kernels_ref::rng::SplitMix64;

    /// Pairwise definition: P(score⁺ > score⁻) + ½ P(score⁺ = score⁻).
    fn brute_auc(scores: &[f32], labels: &[bool]) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for (i, &si) in scores.iter().enumerate() {
            for (j, &sj) in scores.iter().enumerate() {
                if labels[i] && !labels[j] {
                    den += 1.0;
                    num += if si > sj {
                        1.0
                    } else if si == sj {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
        }
        num / den
    }

    #[test]
    fn auc_equals_the_pairwise_count() {
        let mut rng = SplitMix64::new(42);
        for case in 0..20 {
            let n = 50 + case * 13;
            // Scores on a coarse lattice so that ties are common; labels correlated with scores.
            let scores: Vec<f32> = (0..n)
                .map(|_| (rng.uniform() * 8.0).floor() as f32 / 8.0)
                .collect();
            let labels: Vec<bool> = scores
                .iter()
                .map(|&s| rng.uniform() < 0.2 + 0.6 * s as f64)
                .collect();
            if labels.iter().all(|&l| l) || labels.iter().all(|&l| !l) {
                continue;
            }
            let a = auc(&scores, &labels).unwrap();
            let b = brute_auc(&scores, &labels);
            assert!(
                (a - b).abs() < 1e-12,
                "case {case}: rank AUC {a} vs pairwise {b}"
            );
        }
    }

    #[test]
    fn marked_cells_count_the_hits_they_keep_and_the_passes_they_block() {
        let geometry = GridGeometry::new(0.0, 0.0, 1.0, 4, 1).unwrap();
        let labels = HeldoutLabels {
            geometry,
            scans: 1,
            beams: 4,
            occupied: vec![3, 0, 1, 0],
            free: vec![1, 5, 0, 4],
        };
        let p = [0.9f32, 0.6, 0.4, 0.1];
        let marked = [true, true, false, false];
        let m = score_heldout(&labels, &p, None, None, Some(&marked)).unwrap();
        assert_eq!(m.hits_above_half, Some(0.75), "3 of 4 beam ends on p > 0.5");
        assert_eq!(
            m.hits_marked_occupied,
            Some(0.75),
            "3 of 4 beam ends marked"
        );
        assert_eq!(
            m.passes_marked_occupied,
            Some(0.6),
            "6 of 10 passes blocked"
        );
        let unmarked = score_heldout(&labels, &p, None, None, None).unwrap();
        assert_eq!(
            (
                unmarked.hits_marked_occupied,
                unmarked.passes_marked_occupied
            ),
            (None, None),
            "no classification given"
        );
    }

    #[test]
    fn auc_extremes() {
        let labels = [false, true, false, true, true];
        assert_eq!(
            auc(&[0.1, 0.9, 0.2, 0.8, 0.7], &labels),
            Some(1.0),
            "perfect ranking"
        );
        assert_eq!(
            auc(&[0.9, 0.1, 0.8, 0.2, 0.3], &labels),
            Some(0.0),
            "inverted ranking"
        );
        assert_eq!(auc(&[0.5; 5], &labels), Some(0.5), "constant scores");
        assert_eq!(
            auc(&[f32::NAN; 5], &labels),
            Some(0.5),
            "NaN scores are one tie"
        );
        assert_eq!(auc(&[0.1, 0.2], &[true, true]), None, "one class only");
        assert_eq!(auc(&[0.1, 0.2], &[true]), None, "length mismatch");
    }

    #[test]
    fn heldout_scores_truth_above_a_constant_map() {
        use crate::sim::{SimConfig, simulate_static, write_carmen_robotlaser};
        let cfg = SimConfig {
            seed: 11,
            ..SimConfig::default()
        };
        let (scene, scans) = simulate_static(&cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sim.log");
        write_carmen_robotlaser(&path, &scans, cfg.seed).unwrap();
        let sensor = SensorConfig::default();
        let no_return = NoReturn {
            threshold: None,
            source: "test".into(),
        };
        let read = ReadOptions::default();

        let truth: Vec<f32> = scene
            .occupied
            .iter()
            .map(|&o| if o { 1.0 } else { 0.0 })
            .collect();
        let mut map = LayerSet::new(scene.geometry);
        map.push("probability", truth.clone());
        let m = eval_heldout(&map, &path, &read, &sensor, &no_return, 10).unwrap();
        assert_eq!(
            m.scans,
            scans.len().div_ceil(10) as u64,
            "every 10th scan from the first: {m:?}"
        );
        assert!(m.beams > 0 && m.beams <= m.scans * 19, "beams {m:?}");
        assert!(
            m.labels_occupied > 0 && m.labels_free > 10 * m.labels_occupied,
            "labels {m:?}"
        );
        // Not 1: with α = one cell, a reading just short of a wall face also labels the free cell in
        // front of it a hit (about half of the readings, by the σ_hit noise), and those score 0.
        let a = m.auc.unwrap();
        assert!(a > 0.75, "the truth must rank hits above free cells: {m:?}");
        assert_eq!(m.labels_on_unobserved, None, "no observed layer");

        let mut flat = LayerSet::new(scene.geometry);
        flat.push("probability", vec![0.5; scene.geometry.len()]);
        flat.push("observed", vec![0.0; scene.geometry.len()]);
        let f = eval_heldout(&flat, &path, &read, &sensor, &no_return, 10).unwrap();
        assert_eq!(f.auc, Some(0.5), "a constant map has AUC 0.5");
        assert!(
            (f.log_loss.unwrap() - std::f64::consts::LN_2).abs() < 1e-9,
            "log loss of 0.5 is ln 2"
        );
        assert_eq!(
            f.labels_on_unobserved,
            Some(f.labels_occupied + f.labels_free),
            "nothing observed"
        );
        assert_eq!(
            (f.labels_occupied, f.labels_free),
            (m.labels_occupied, m.labels_free),
            "labels do not depend on the map"
        );

        let inverted: Vec<f32> = truth.iter().map(|p| 1.0 - p).collect();
        let mut inv = LayerSet::new(scene.geometry);
        inv.push("probability", inverted);
        let i = eval_heldout(&inv, &path, &read, &sensor, &no_return, 10).unwrap();
        assert!(
            (i.auc.unwrap() - (1.0 - a)).abs() < 1e-12,
            "inverting the map mirrors the AUC"
        );
        assert!(
            i.log_loss.unwrap() > m.log_loss.unwrap(),
            "and costs more log loss"
        );

        assert!(
            eval_heldout(&map, &path, &read, &sensor, &no_return, 0).is_err(),
            "holdout 0"
        );
        let empty = LayerSet::new(scene.geometry);
        assert!(
            eval_heldout(&empty, &path, &read, &sensor, &no_return, 10).is_err(),
            "no probability layer"
        );
    }
}
