//! `ogm`: the classical log-odds occupancy grid (docs/methods.md §A.1, A.5) from per-cell counts.
//!
//! Every beam incidence adds `ISM − l₀` to its cell, and the inverse model (A.3) only ever returns
//! `l_occ` or `l_free`, so the unclamped map is exactly `l = l₀ + hits·(l_occ − l₀) + misses·(l_free − l₀)`.
//! Counting first and summing after makes the map exact and independent of beam order on any backend.
//!
//! Choice (spec open): classical practice clamps `l` after every update, which depends on the order of
//! updates; from counts we clamp the final sum to `[l_min, l_max]` instead (order-independent; identical
//! whenever a cell never saturates mid-way).

use crate::error::{Error, Result};
use crate::evidence::Counts;
use crate::grid::LayerSet;

/// Parameters of the inverse sensor model and the clamp.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OgmParams {
    /// `p_occ` of a hit cell (default 0.7).
    pub p_occ: f64,
    /// `p_free` of a traversed cell (default 0.35).
    pub p_free: f64,
    /// Prior `p₀` (default 0.5, `l₀ = 0`).
    pub p0: f64,
    /// Clamp of the log odds, `[l_min, l_max]` (default ±logit(0.999) ≈ ±6.91).
    pub clamp: [f64; 2],
}

impl Default for OgmParams {
    fn default() -> Self {
        let l = logit(0.999);
        OgmParams {
            p_occ: 0.7,
            p_free: 0.35,
            p0: 0.5,
            clamp: [-l, l],
        }
    }
}

impl OgmParams {
    /// The break-even beam-end frequency `θ = (l₀ − l_free)/(l_occ − l_free)`: a cell whose
    /// beams end in it more often than this gains log odds with every beam, so the classical
    /// grid calls it occupied in the limit (0.4223 at the defaults). The calibrated methods' occupancy is
    /// `P(σ(x) > θ)` ([`crate::methods::static_map::beam_model::occupancy`]).
    pub fn break_even(&self) -> f64 {
        let (l0, lo, lf) = (logit(self.p0), logit(self.p_occ), logit(self.p_free));
        (l0 - lf) / (lo - lf)
    }

    /// Reject parameters outside their domain.
    pub fn validate(&self) -> Result<()> {
        for (name, p) in [
            ("p_occ", self.p_occ),
            ("p_free", self.p_free),
            ("p0", self.p0),
        ] {
            if !(p > 0.0 && p < 1.0) {
                return Err(Error::Param(format!("{name} must be in (0, 1), got {p}")));
            }
        }
        if self.p_occ <= self.p0 || self.p_free >= self.p0 {
            return Err(Error::Param(format!(
                "need p_free < p0 < p_occ, got p_free {} p0 {} p_occ {}",
                self.p_free, self.p0, self.p_occ
            )));
        }
        if self.clamp.iter().any(|v| v.is_nan()) || self.clamp[0] >= self.clamp[1] {
            return Err(Error::Param(format!(
                "clamp must be [min, max] with min < max, got {:?}",
                self.clamp
            )));
        }
        Ok(())
    }
}

/// `ln(p / (1 − p))`, with `p` clamped to `[1e-12, 1 − 1e-12]` (docs/methods.md conventions).
pub fn logit(p: f64) -> f64 {
    let p = p.clamp(1e-12, 1.0 - 1e-12);
    (p / (1.0 - p)).ln()
}

/// `1 / (1 + e^(−x))`.
pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Layers `probability` (0.5 where unobserved), `logodds`, `hits`, `misses`, `observed`.
pub fn ogm(counts: &Counts, p: &OgmParams) -> Result<LayerSet> {
    p.validate()?;
    let (l0, lo, lf) = (logit(p.p0), logit(p.p_occ), logit(p.p_free));
    let n = counts.geometry.len();
    let mut prob = vec![0.5f32; n];
    let mut logodds = vec![0.0f32; n];
    let mut observed = vec![0.0f32; n];
    for i in 0..n {
        let w = counts.weight;
        let (h, m) = (w * counts.hits[i] as f64, w * counts.misses[i] as f64);
        if h + m > 0.0 {
            let l = (l0 + h * (lo - l0) + m * (lf - l0)).clamp(p.clamp[0], p.clamp[1]);
            logodds[i] = l as f32;
            prob[i] = sigmoid(l) as f32;
            observed[i] = 1.0;
        } else {
            logodds[i] = l0 as f32;
            prob[i] = if p.p0 == 0.5 { 0.5 } else { p.p0 as f32 };
        }
    }
    let mut set = LayerSet::new(counts.geometry);
    set.push("probability", prob);
    set.push("logodds", logodds);
    set.push("hits", counts.hits.iter().map(|&v| v as f32).collect());
    set.push("misses", counts.misses.iter().map(|&v| v as f32).collect());
    set.push("observed", observed);
    Ok(set)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridGeometry;

    #[test]
    fn counts_to_logodds_sum_and_unknown_stays_half() {
        let g = GridGeometry::new(0.0, 0.0, 1.0, 3, 1).unwrap();
        let c = Counts {
            geometry: g,
            hits: vec![0, 2, 1],
            misses: vec![0, 1, 40],
            weight: 1.0,
        };
        let m = ogm(&c, &OgmParams::default()).unwrap();
        let p = m.get("probability").unwrap();
        let l = m.get("logodds").unwrap();
        assert_eq!(p[0], 0.5, "unobserved cell is 0.5");
        let want = 2.0 * logit(0.7) + logit(0.35);
        assert!(
            (l[1] as f64 - want).abs() < 1e-6,
            "two hits and a miss: {} vs {want}",
            l[1]
        );
        assert!(
            (l[2] as f64 + logit(0.999)).abs() < 1e-6,
            "40 misses clamp at l_min: {}",
            l[2]
        );
        assert_eq!(
            m.get("observed").unwrap(),
            &[0.0, 1.0, 1.0],
            "observed mask"
        );
    }

    #[test]
    fn bad_parameters_are_errors() {
        let bad = OgmParams {
            p_occ: 0.4,
            ..OgmParams::default()
        };
        assert!(
            ogm(
                &Counts {
                    geometry: GridGeometry::new(0.0, 0.0, 1.0, 1, 1).unwrap(),
                    hits: vec![0],
                    misses: vec![0],
                    weight: 1.0,
                },
                &bad
            )
            .is_err(),
            "p_occ below p0"
        );
    }
}
