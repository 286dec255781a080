//! Cell-by-cell comparison of a map with the ground truth over the evaluation region `E`
//! (docs/methods.md K, static part), split into observed and unobserved cells.

use super::{flag, log_loss_term, sanitize};
use crate::error::{Error, Result};

/// Metrics of one map against the truth. `*_observed` are over `E_O` (cells of `E` the map observed),
/// `*_unobserved` over `E_U`, `*_all` over `E`. `None` where the set (or, for accuracy, its decided
/// cells) is empty.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TruthMetrics {
    /// The threshold `τ_u` used for "decided".
    pub tau_u: f64,
    /// Cells in `E_O`.
    pub cells_observed: u64,
    /// Cells in `E_U`.
    pub cells_unobserved: u64,
    /// `mean (p − m)²` over `E`.
    pub mse_all: Option<f64>,
    /// `mean (p − m)²` over `E_O`.
    pub mse_observed: Option<f64>,
    /// `mean (p − m)²` over `E_U`.
    pub mse_unobserved: Option<f64>,
    /// Fraction of decided cells of `E` classified correctly.
    pub accuracy_all: Option<f64>,
    /// Fraction of decided cells of `E_O` classified correctly.
    pub accuracy_observed: Option<f64>,
    /// Fraction of decided cells of `E_U` classified correctly.
    pub accuracy_unobserved: Option<f64>,
    /// Fraction of `E` decided.
    pub coverage_all: Option<f64>,
    /// Fraction of `E_O` decided.
    pub coverage_observed: Option<f64>,
    /// Fraction of `E_U` decided.
    pub coverage_unobserved: Option<f64>,
    /// Mean log loss over `E` (probabilities clamped to `[1e-6, 1 − 1e-6]`).
    pub log_loss_all: Option<f64>,
    /// Mean log loss over `E_O`.
    pub log_loss_observed: Option<f64>,
    /// Mean log loss over `E_U`.
    pub log_loss_unobserved: Option<f64>,
}

/// Running sums over one set of cells.
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    cells: u64,
    squared_error: f64,
    decided: u64,
    correct: u64,
    log_loss: f64,
}

impl Sums {
    fn add(&mut self, p: f64, occupied: bool, tau_u: f64) {
        let m = if occupied { 1.0 } else { 0.0 };
        self.cells += 1;
        self.squared_error += (p - m) * (p - m);
        if (p - 0.5).abs() >= tau_u {
            self.decided += 1;
            self.correct += ((p >= 0.5) == occupied) as u64;
        }
        self.log_loss += log_loss_term(p, occupied);
    }

    fn merged(self, o: Sums) -> Sums {
        Sums {
            cells: self.cells + o.cells,
            squared_error: self.squared_error + o.squared_error,
            decided: self.decided + o.decided,
            correct: self.correct + o.correct,
            log_loss: self.log_loss + o.log_loss,
        }
    }

    fn mean(sum: f64, n: u64) -> Option<f64> {
        (n > 0).then(|| sum / n as f64)
    }
    fn mse(&self) -> Option<f64> {
        Self::mean(self.squared_error, self.cells)
    }
    fn accuracy(&self) -> Option<f64> {
        Self::mean(self.correct as f64, self.decided)
    }
    fn coverage(&self) -> Option<f64> {
        Self::mean(self.decided as f64, self.cells)
    }
    fn log_loss(&self) -> Option<f64> {
        Self::mean(self.log_loss, self.cells)
    }
}

/// Score a map against the truth (docs/methods.md K).
///
/// Per cell: `probability` (the map's occupancy probability), `observed` (> 0: the map observed
/// the cell), `truth_occupied` (> 0.5: occupied), `inside` (> 0.5: in the evaluation region `E`).
/// All four must have the same length (one geometry); `tau_u` is the "decided" threshold (B.4
/// default 0.05), in `[0, 0.5]`.
///
/// Errors: [`Error::Param`] for layers of different lengths or a bad `tau_u`.
pub fn eval_truth(
    probability: &[f32],
    observed: &[f32],
    truth_occupied: &[f32],
    inside: &[f32],
    tau_u: f64,
) -> Result<TruthMetrics> {
    let n = probability.len();
    for (name, len) in [
        ("observed", observed.len()),
        ("truth occupancy", truth_occupied.len()),
        ("inside", inside.len()),
    ] {
        if len != n {
            return Err(Error::Param(format!(
                "the {name} layer has {len} cells, the probability layer {n}: not one grid"
            )));
        }
    }
    if !(0.0..=0.5).contains(&tau_u) {
        return Err(Error::Param(format!(
            "tau_u must be in [0, 0.5], got {tau_u}"
        )));
    }
    let (mut obs, mut unobs) = (Sums::default(), Sums::default());
    for i in 0..n {
        if !flag(inside[i], 0.5) {
            continue;
        }
        let set = if flag(observed[i], 0.0) {
            &mut obs
        } else {
            &mut unobs
        };
        set.add(
            sanitize(probability[i]),
            flag(truth_occupied[i], 0.5),
            tau_u,
        );
    }
    let all = obs.merged(unobs);
    Ok(TruthMetrics {
        tau_u,
        cells_observed: obs.cells,
        cells_unobserved: unobs.cells,
        mse_all: all.mse(),
        mse_observed: obs.mse(),
        mse_unobserved: unobs.mse(),
        accuracy_all: all.accuracy(),
        accuracy_observed: obs.accuracy(),
        accuracy_unobserved: unobs.accuracy(),
        coverage_all: all.coverage(),
        coverage_observed: obs.coverage(),
        coverage_unobserved: unobs.coverage(),
        log_loss_all: all.log_loss(),
        log_loss_observed: obs.log_loss(),
        log_loss_unobserved: unobs.log_loss(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    #[test]
    fn truth_metrics_on_a_hand_made_map() {
        // Cells: 0..4 observed, 4..6 unobserved, 6 outside E.
        let p = [0.9, 0.2, 0.52, 0.4, 0.5, f32::NAN, 0.0];
        let obs = [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0];
        let m = [1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 1.0];
        let ins = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        let t = eval_truth(&p, &obs, &m, &ins, 0.05).unwrap();
        assert_eq!((t.cells_observed, t.cells_unobserved), (4, 2), "split");
        let p = [0.9f32 as f64, 0.2f32 as f64, 0.52f32 as f64, 0.4f32 as f64];
        let mse_o =
            ((p[0] - 1.0).powi(2) + p[1].powi(2) + p[2].powi(2) + (p[3] - 1.0).powi(2)) / 4.0;
        assert!(
            close(t.mse_observed, mse_o),
            "mse observed {:?} vs {mse_o}",
            t.mse_observed
        );
        assert!(
            close(t.mse_unobserved, 0.25),
            "unknown cells cost 0.25: {:?}",
            t.mse_unobserved
        );
        assert!(
            close(t.mse_all, (4.0 * mse_o + 0.5) / 6.0),
            "mse all {:?}",
            t.mse_all
        );
        // Decided observed cells: 0.9 (right), 0.2 (right), 0.4 (wrong); 0.52 is undecided.
        assert!(
            close(t.accuracy_observed, 2.0 / 3.0),
            "accuracy {:?}",
            t.accuracy_observed
        );
        assert!(
            close(t.coverage_observed, 0.75),
            "coverage {:?}",
            t.coverage_observed
        );
        assert_eq!(t.accuracy_unobserved, None, "no decided unobserved cell");
        assert!(
            close(t.coverage_unobserved, 0.0),
            "coverage unobserved {:?}",
            t.coverage_unobserved
        );
        let ll_o = (-(p[0].ln()) - (1.0 - p[1]).ln() - (1.0 - p[2]).ln() - p[3].ln()) / 4.0;
        assert!(
            close(t.log_loss_observed, ll_o),
            "log loss {:?} vs {ll_o}",
            t.log_loss_observed
        );
        assert!(
            close(t.log_loss_unobserved, std::f64::consts::LN_2),
            "log loss of 0.5 is ln 2"
        );
    }

    #[test]
    fn perfect_and_empty_maps() {
        let m = [1.0, 0.0, 0.0, 1.0];
        let t = eval_truth(&m, &[1.0; 4], &m, &[1.0; 4], 0.05).unwrap();
        assert!(
            close(t.mse_all, 0.0) && close(t.accuracy_all, 1.0) && close(t.coverage_all, 1.0),
            "{t:?}"
        );
        assert!(
            t.log_loss_all.unwrap() < 1e-5,
            "clamped log loss of a perfect map is tiny: {t:?}"
        );
        assert_eq!(t.mse_unobserved, None, "no unobserved cells → None");
        let json = serde_json::to_string(&t).unwrap();
        assert!(
            json.contains("\"mse_unobserved\":null"),
            "empty sets serialise as null: {json}"
        );
        assert!(
            eval_truth(&m, &[1.0; 3], &m, &[1.0; 4], 0.05).is_err(),
            "length mismatch is an error"
        );
        assert!(
            eval_truth(&m, &[1.0; 4], &m, &[1.0; 4], f64::NAN).is_err(),
            "NaN tau is an error"
        );
    }
}
