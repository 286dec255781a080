//! Scores of a dynamic map against the simulator's truth (`truth_dynamic.exr`): parameter errors on
//! well-observed cells and the confusion matrix of the classes (the thesis's Table 5.5 row).
//!
//! Which parameter is meaningful where: in a dynamic cell both `p01` and `p10`; in a static free
//! cell only `p01` (true 0: it never becomes occupied; `p10` has no data); in a static occupied cell
//! only `p10`. Errors are means of `|estimate − truth|` over the cells observed in at least
//! `min_observations` steps.

use crate::error::{Error, Result};
use crate::grid::LayerSet;
use crate::methods::dynamic::hmm::class;

/// Scores of one dynamic map.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct DynamicMetrics {
    /// Cells counted as well observed (observations ≥ the threshold, inside the scene).
    pub well_observed: u64,
    /// The threshold used.
    pub min_observations: u32,
    /// MAE of p01 on well-observed dynamic cells.
    pub mae_p01_dynamic: Option<f64>,
    /// MAE of p10 on well-observed dynamic cells.
    pub mae_p10_dynamic: Option<f64>,
    /// MAE of p01 on well-observed static free cells (truth 0).
    pub mae_p01_static_free: Option<f64>,
    /// MAE of p10 on well-observed static occupied cells (truth 0).
    pub mae_p10_static_occupied: Option<f64>,
    /// `confusion[truth][estimate]` over the well-observed cells inside the scene, codes of
    /// [`class`] (a cell seen in a handful of steps says little about its dynamics).
    pub confusion: [[u64; 4]; 4],
    /// Cells inside the scene never observed.
    pub unobserved: u64,
    /// Cells inside the scene observed, but in fewer than `min_observations` steps.
    pub sparsely_observed: u64,
    /// Accuracy of the class over the well-observed cells.
    pub accuracy: f64,
    /// Per truth class: the fraction of its well-observed cells classified correctly.
    pub recall: [Option<f64>; 4],
}

/// Score `map` (layers `p01`, `p10`, `class`, `observations`) against `truth` (layers `p01`, `p10`,
/// `class`, `inside`) on the same grid.
pub fn eval_dynamic(
    map: &LayerSet,
    truth: &LayerSet,
    min_observations: u32,
) -> Result<DynamicMetrics> {
    eval_dynamic_between(map, truth, min_observations, u32::MAX)
}

/// [`eval_dynamic`] over the cells observed in `min_observations ≤ n < max_observations` steps (the
/// "sparsely observed" cells of Table 5.5 with a small `max_observations`); parameters count
/// wherever the map has them (the spatial priors predict unobserved cells too: `min = 0`).
pub fn eval_dynamic_between(
    map: &LayerSet,
    truth: &LayerSet,
    min_observations: u32,
    max_observations: u32,
) -> Result<DynamicMetrics> {
    let mut m = eval_dynamic_where(map, truth, |_, n| {
        n >= min_observations as f32 && n < max_observations as f32
    })?;
    m.min_observations = min_observations;
    Ok(m)
}

/// [`eval_dynamic`] over the cells `cells[i]` selects (e.g. cells whose observations an experiment
/// removed: their `observations` layer says 0).
pub fn eval_dynamic_cells(
    map: &LayerSet,
    truth: &LayerSet,
    cells: &[bool],
) -> Result<DynamicMetrics> {
    eval_dynamic_where(map, truth, |i, _| cells.get(i).copied().unwrap_or(false))
}

/// The metrics over the cells inside the scene for which `select(cell, observations)` holds and
/// the map has parameters.
fn eval_dynamic_where(
    map: &LayerSet,
    truth: &LayerSet,
    select: impl Fn(usize, f32) -> bool,
) -> Result<DynamicMetrics> {
    if map.geometry != truth.geometry {
        return Err(Error::Param(format!(
            "the map's grid {:?} is not the truth's {:?}",
            map.geometry, truth.geometry
        )));
    }
    let get = |s: &LayerSet, name: &str, what: &str| {
        s.get(name)
            .map(|v| v.to_vec())
            .ok_or_else(|| Error::Param(format!("the {what} has no {name} layer")))
    };
    let (p01, p10, cls, obs) = (
        get(map, "p01", "map")?,
        get(map, "p10", "map")?,
        get(map, "class", "map")?,
        get(map, "observations", "map")?,
    );
    let (t01, t10, tcls, inside) = (
        get(truth, "p01", "truth")?,
        get(truth, "p10", "truth")?,
        get(truth, "class", "truth")?,
        get(truth, "inside", "truth")?,
    );
    let mut m = DynamicMetrics::default();
    let mut sums = [(0.0f64, 0u64); 4];
    let mut add = |k: usize, e: f32| {
        sums[k].0 += e.abs() as f64;
        sums[k].1 += 1;
    };
    let mut correct = 0u64;
    for i in 0..cls.len() {
        if inside[i] <= 0.0 {
            continue;
        }
        let (t, e) = (tcls[i] as usize, cls[i] as usize);
        if t > 3 || e > 3 {
            return Err(Error::Param(format!(
                "cell {i}: class codes {t} / {e} out of range"
            )));
        }
        if obs[i] <= 0.0 {
            m.unobserved += 1;
        }
        if !select(i, obs[i]) || p01[i].is_nan() {
            m.sparsely_observed += (obs[i] > 0.0) as u64;
            continue;
        }
        m.confusion[t][e] += 1;
        correct += (t == e) as u64;
        m.well_observed += 1;
        match t as u8 {
            class::DYNAMIC => {
                add(0, p01[i] - t01[i]);
                add(1, p10[i] - t10[i]);
            }
            class::STATIC_FREE => add(2, p01[i] - t01[i]),
            class::STATIC_OCCUPIED => add(3, p10[i] - t10[i]),
            _ => {}
        }
    }
    let mean = |(s, n): (f64, u64)| (n > 0).then(|| s / n as f64);
    m.mae_p01_dynamic = mean(sums[0]);
    m.mae_p10_dynamic = mean(sums[1]);
    m.mae_p01_static_free = mean(sums[2]);
    m.mae_p10_static_occupied = mean(sums[3]);
    m.accuracy = correct as f64 / m.well_observed.max(1) as f64;
    for (t, row) in m.confusion.iter().enumerate() {
        let n: u64 = row.iter().sum();
        m.recall[t] = (n > 0).then(|| row[t] as f64 / n as f64);
    }
    Ok(m)
}

/// Detection scores of a dynamic map's `class` against the truth (issue: "find what moves").
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct DetectionMetrics {
    /// Observed cells inside the scene classed dynamic, border cells not counted.
    pub classed_dynamic: u64,
    /// Of those, dynamic in truth.
    pub true_positives: u64,
    /// `true_positives / classed_dynamic`: a border cell classed dynamic is neither right nor
    /// wrong (see `border_cells`).
    pub precision: Option<f64>,
    /// `true_positives / (classed_dynamic + border_classed_dynamic)`: border cells counted wrong.
    pub precision_strict: Option<f64>,
    /// Observed static cells next to (8-neighbourhood) a dynamic cell. An object's face lies on a
    /// cell boundary, and with range noise about half the beams that hit it end in the free cell in
    /// front: that cell's evidence really does change with the object, so the truth, exact at the
    /// cell, cannot say whether it is dynamic. These cells are left out of the precision and the
    /// static accuracy (a one-cell tolerance) and counted here.
    pub border_cells: u64,
    /// Of those, classed dynamic.
    pub border_classed_dynamic: u64,
    /// Observed cells a walking person crossed (truth layer `transient`; static free in truth).
    pub transient_cells: u64,
    /// Share of them not classed dynamic (they are in `static_accuracy` as well).
    pub transient_static_accuracy: Option<f64>,
    /// Truly dynamic cells inside the scene (observed or not).
    pub dynamic_cells: u64,
    /// Share of them classed dynamic.
    pub recall: Option<f64>,
    /// Identifiable dynamic cells: seen occupied and seen free in at least two steps each (the
    /// map's `steps_occupied`, `steps_free`).
    pub identifiable: u64,
    /// Share of them classed dynamic.
    pub recall_identifiable: Option<f64>,
    /// F1 of precision and the identifiable recall.
    pub f1_identifiable: Option<f64>,
    /// Observed truly static cells, border cells not counted.
    pub static_cells: u64,
    /// Share of them classed static (free or occupied): not flagged dynamic.
    pub static_accuracy: Option<f64>,
    /// Share of them classed with their exact static class (free vs occupied as well).
    pub static_class_accuracy: Option<f64>,
    /// MAE of p01 and p10 on the identifiable dynamic cells.
    pub mae_p01_identifiable: Option<f64>,
    /// See `mae_p01_identifiable`.
    pub mae_p10_identifiable: Option<f64>,
}

/// The static cells with a truly dynamic cell among their 8 neighbours (the dynamic cells'
/// neighbourhoods, less the dynamic cells themselves).
fn border_cells(tcls: &[f32], g: &crate::grid::GridGeometry) -> Vec<bool> {
    let dynamic = |i: usize| tcls[i] as u8 == class::DYNAMIC;
    let (w, h) = (g.width as usize, g.height as usize);
    let mut border = vec![false; tcls.len()];
    for i in (0..tcls.len()).filter(|&i| dynamic(i)) {
        let (c, k) = (i % w, i / w);
        for kk in k.saturating_sub(1)..(k + 2).min(h) {
            for cc in c.saturating_sub(1)..(c + 2).min(w) {
                border[kk * w + cc] = true;
            }
        }
    }
    for (i, b) in border.iter_mut().enumerate() {
        *b &= !dynamic(i);
    }
    border
}

/// Score the dynamic class of `map` (layers `class`, `observations`, `steps_occupied`,
/// `steps_free`, `p01`, `p10`) against `truth` (`class`, `inside`, `p01`, `p10`).
pub fn eval_detection(map: &LayerSet, truth: &LayerSet) -> Result<DetectionMetrics> {
    if map.geometry != truth.geometry {
        return Err(Error::Param(format!(
            "the map's grid {:?} is not the truth's {:?}",
            map.geometry, truth.geometry
        )));
    }
    fn get<'a>(s: &'a LayerSet, name: &str, what: &str) -> Result<&'a [f32]> {
        s.get(name)
            .ok_or_else(|| Error::Param(format!("the {what} has no {name} layer")))
    }
    let (cls, obs, so, sf) = (
        get(map, "class", "map")?,
        get(map, "observations", "map")?,
        get(map, "steps_occupied", "map")?,
        get(map, "steps_free", "map")?,
    );
    let (p01, p10) = (get(map, "p01", "map")?, get(map, "p10", "map")?);
    let (tcls, inside) = (
        get(truth, "class", "truth")?,
        get(truth, "inside", "truth")?,
    );
    let (t01, t10) = (get(truth, "p01", "truth")?, get(truth, "p10", "truth")?);
    let transient = truth.get("transient");
    let border = border_cells(tcls, &truth.geometry);
    let mut m = DetectionMetrics::default();
    let mut transient_ok = 0u64;
    let (mut found_all, mut found_id, mut static_ok, mut static_exact) = (0u64, 0u64, 0u64, 0u64);
    let (mut e01, mut e10) = (0.0f64, 0.0f64);
    for i in 0..cls.len() {
        if inside[i] <= 0.0 {
            continue;
        }
        let (t, e) = (tcls[i] as u8, cls[i] as u8);
        let dynamic = e == class::DYNAMIC;
        if t == class::DYNAMIC {
            m.dynamic_cells += 1;
            found_all += dynamic as u64;
            if so[i] >= 2.0 && sf[i] >= 2.0 {
                m.identifiable += 1;
                found_id += dynamic as u64;
                e01 += (p01[i] - t01[i]).abs() as f64;
                e10 += (p10[i] - t10[i]).abs() as f64;
            }
        }
        if obs[i] <= 0.0 {
            continue;
        }
        if border[i] {
            m.border_cells += 1;
            m.border_classed_dynamic += dynamic as u64;
            continue;
        }
        if dynamic {
            m.classed_dynamic += 1;
            m.true_positives += (t == class::DYNAMIC) as u64;
        }
        if transient.is_some_and(|l| l[i] > 0.0) {
            m.transient_cells += 1;
            transient_ok += !dynamic as u64;
        }
        if t == class::STATIC_FREE || t == class::STATIC_OCCUPIED {
            m.static_cells += 1;
            static_ok += !dynamic as u64;
            static_exact += (e == t) as u64;
        }
    }
    let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
    m.precision = ratio(m.true_positives, m.classed_dynamic);
    m.precision_strict = ratio(
        m.true_positives,
        m.classed_dynamic + m.border_classed_dynamic,
    );
    m.transient_static_accuracy = ratio(transient_ok, m.transient_cells);
    m.recall = ratio(found_all, m.dynamic_cells);
    m.recall_identifiable = ratio(found_id, m.identifiable);
    m.f1_identifiable = match (m.precision, m.recall_identifiable) {
        (Some(p), Some(r)) if p + r > 0.0 => Some(2.0 * p * r / (p + r)),
        _ => None,
    };
    m.static_accuracy = ratio(static_ok, m.static_cells);
    m.static_class_accuracy = ratio(static_exact, m.static_cells);
    let n = m.identifiable.max(1) as f64;
    if m.identifiable > 0 {
        m.mae_p01_identifiable = Some(e01 / n);
        m.mae_p10_identifiable = Some(e10 / n);
    }
    Ok(m)
}
