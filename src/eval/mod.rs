//! Metrics of docs/methods.md K for static maps made by any method: against a ground truth
//! ([`eval_truth`]) and against held-out beams of a log ([`eval_heldout`]); and of dynamic maps
//! against the dynamic simulator's truth ([`eval_dynamic`]).
//!
//! Why both: a simulated scene has a truth, so its maps are scored cell by cell, split into what the
//! robot observed and what it did not (the prediction methods are judged on the latter). Real logs
//! have no truth; there, every N-th scan is left out of the map (`map static --holdout N`) and the
//! map is asked to predict what those beams saw.
//!
//! Conventions (ours where docs/methods.md is open):
//! * A probability that is NaN counts as 0.5 (unknown); others are clamped to [0, 1]. Log loss clamps
//!   further to `[1e-6, 1 − 1e-6]`.
//! * A cell is *decided* if `|p − 0.5| ≥ τ_u` (B.4); accuracy is over decided cells (`p ≥ 0.5` means
//!   occupied), coverage is the fraction decided.
//! * A metric over an empty set is `None` (`null` in JSON), never NaN.

mod baselines;
mod compare;
mod digest;
mod dynamic;
mod heldout;
mod truth;

pub use baselines::{Baseline, baselines};
pub use compare::{CompareReport, LayerDiff, compare_maps, map_exr};
pub use digest::{
    BandDigest, DigestBuilder, DigestDiff, LayerDigest, MapDigest, compare_digests, digest_map,
    read_digest,
};
pub use dynamic::{
    DetectionMetrics, DynamicMetrics, eval_detection, eval_dynamic, eval_dynamic_between,
    eval_dynamic_cells,
};
pub use heldout::{
    HeldoutLabels, HeldoutMetrics, auc, eval_heldout, heldout_labels, score_heldout,
};
pub use truth::{TruthMetrics, eval_truth};

/// Bounds of the clamp applied to probabilities before taking logarithms.
pub const LOG_LOSS_CLAMP: f64 = 1e-6;

/// A map probability as scored: NaN → 0.5, otherwise clamped to [0, 1].
fn sanitize(p: f32) -> f64 {
    if p.is_nan() {
        0.5
    } else {
        (p as f64).clamp(0.0, 1.0)
    }
}

/// Is a 0/1-style layer value set (`v > above`; NaN is not)?
fn flag(v: f32, above: f32) -> bool {
    v > above
}

/// `−ln p` for an occupied label, `−ln(1 − p)` for a free one, with `p` clamped for finiteness.
fn log_loss_term(p: f64, occupied: bool) -> f64 {
    let p = p.clamp(LOG_LOSS_CLAMP, 1.0 - LOG_LOSS_CLAMP);
    if occupied { -p.ln() } else { -(1.0 - p).ln() }
}
