//! The baselines every static map is scored beside (`eval --heldout LOG --baselines`): maps any
//! user can make from the same counts without a random field.
//!
//! * `ogm`: the classical grid, log odds clamped to ±6.9 (what `map static --method ogm` writes);
//! * `ogm-unclamped`: the same sum without the clamp — the clamp ties every well-seen free cell at
//!   p = 0.001, which costs ranking (AUC) through ties;
//! * `blur`: a Gaussian blur (σ = 1 cell) of the unclamped probability, unobserved cells at 0.5,
//!   normalised by the kernel weight inside the grid — a registration-error smoother with no
//!   parameter fitted.
//!
//! Each comes with the ROS export `map static` would write for it (observed cells only, the
//! customary thresholds), so the share of held-out beam ends a planner would see as obstacles is
//! scored for them as for the map.

use crate::grid::GridGeometry;
use crate::methods::static_map::beam_model::blur_normalised;
use crate::methods::static_map::ogm::{OgmParams, logit, sigmoid};
use crate::output::ros::{ROS_FREE_THRESH, ROS_OCCUPIED_THRESH, RosCell, ros_classify};

/// One baseline map.
#[derive(Debug, Clone, PartialEq)]
pub struct Baseline {
    /// `ogm`, `ogm-unclamped` or `blur`.
    pub name: &'static str,
    /// Its probability layer.
    pub probability: Vec<f32>,
    /// Cells its ROS export marks occupied.
    pub ros_occupied: Vec<bool>,
}

/// The three baselines from the counts of a map (`hits`, `misses` as stored, each worth `weight`
/// beams) with the inverse-model parameters `ogm`.
pub fn baselines(
    geometry: &GridGeometry,
    hits: &[f32],
    misses: &[f32],
    weight: f64,
    ogm: &OgmParams,
) -> Vec<Baseline> {
    let (l0, lo, lf) = (logit(ogm.p0), logit(ogm.p_occ), logit(ogm.p_free));
    let observed: Vec<bool> = hits.iter().zip(misses).map(|(h, m)| h + m > 0.0).collect();
    let sum: Vec<f64> = hits
        .iter()
        .zip(misses)
        .map(|(&h, &m)| l0 + weight * (h as f64 * (lo - l0) + m as f64 * (lf - l0)))
        .collect();
    let prob = |l: &dyn Fn(f64) -> f64| -> Vec<f32> {
        sum.iter()
            .zip(&observed)
            .map(|(&s, &o)| if o { sigmoid(l(s)) as f32 } else { 0.5 })
            .collect()
    };
    let clamped = prob(&|s| s.clamp(ogm.clamp[0], ogm.clamp[1]));
    let unclamped = prob(&|s| s);
    let blur: Vec<f32> = blur_normalised(
        &unclamped.iter().map(|&p| p as f64).collect::<Vec<_>>(),
        geometry,
        1.0,
    )
    .into_iter()
    .map(|p| p as f32)
    .collect();
    let ros = |p: &[f32]| -> Vec<bool> {
        p.iter()
            .zip(&observed)
            .map(|(&p, &o)| {
                ros_classify(p, o, ROS_OCCUPIED_THRESH, ROS_FREE_THRESH) == RosCell::Occupied
            })
            .collect()
    };
    [
        ("ogm", clamped),
        ("ogm-unclamped", unclamped),
        ("blur", blur),
    ]
    .into_iter()
    .map(|(name, probability)| Baseline {
        name,
        ros_occupied: ros(&probability),
        probability,
    })
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baselines_follow_their_definitions() {
        let g = GridGeometry::new(0.0, 0.0, 0.05, 5, 3).unwrap();
        let mut hits = vec![0.0f32; 15];
        let mut misses = vec![0.0f32; 15];
        hits[7] = 3.0;
        misses[6] = 40.0;
        let b = baselines(&g, &hits, &misses, 1.0, &OgmParams::default());
        let names: Vec<_> = b.iter().map(|b| b.name).collect();
        assert_eq!(names, ["ogm", "ogm-unclamped", "blur"]);
        let want = sigmoid(3.0 * logit(0.7)) as f32;
        assert!((b[0].probability[7] - want).abs() < 1e-6);
        assert!((b[0].probability[6] - 0.001).abs() < 1e-6, "clamped");
        assert!(b[1].probability[6] < 1e-6, "unclamped: 40 misses");
        assert_eq!(b[1].probability[0], 0.5, "unobserved");
        assert!(
            b[2].probability[7] < b[1].probability[7],
            "blur lowers a peak"
        );
        assert!(b[2].probability[8] > 0.5, "and spreads it");
        assert!(
            b[0].ros_occupied[7] && !b[0].ros_occupied[8],
            "ROS: observed cells only"
        );
    }
}
