//! The count emission of the dynamic maps: how likely a cell-step's hit and miss counts are in
//! each hidden state, and its fit to the log at hand.
//!
//! # The model (RECONSTRUCTED where F.2 has a 2-symbol emission matrix)
//! Given the state `j` of a cell during a step, each beam that reaches the cell ends there with
//! probability `r`, and `r` itself varies from step to step around the state's mean `q_j` —
//! `r ~ Beta(q_j κ, (1 − q_j) κ)`: the beams of one step are not independent (consecutive scans
//! from nearly one pose see the same edge; a registration error of a cell moves a whole step's
//! beams at once). So the `h` hits and `m` misses of a step are beta-binomial:
//! `p(h, m | j) ∝ B(h + q_j κ, m + (1 − q_j) κ) / B(q_j κ, (1 − q_j) κ)`, with `q_free` the
//! false-hit rate and `1 − q_occ` the missed-hit rate of the static maps' beam model. As `κ → ∞`
//! it is the static maps' Bernoulli likelihood; for finite `κ` a step's evidence grows like the
//! logarithm of its beam count, so 200 beams of a free cell do not make one stray step decisive.
//! The chain only needs the ratio `ℓ = ln p(h, m | occupied) − ln p(h, m | free)` per step
//! (`kernels_ref::types::hmm_code`).
//!
//! # The fit (`--emission auto`, the default)
//! * `κ` measures how much a cell's hit rate varies from step to step while the cell does not
//!   change: on a sample of cells (~2 M cell-steps), each at its best constant hit rate (a grid of
//!   48 levels), the likelihood of their steps is maximised over `κ` ∈ {1, 2, 4, … 256, ∞}. Why not
//!   from the pooled counts: pooled, the differences *between* cells (an edge cell's hit rate of
//!   0.3 against a wall's 0.9) pass for variation within a cell, and `κ` came out near 3 — so weak
//!   a step's evidence that a door's switching no longer showed.
//! * `q_free`, `q_occ`: every observed cell-step is a draw from the two-component mixture
//!   `π p(h, m | occupied) + (1 − π) p(h, m | free)` — the HMM's marginal at each step; at that
//!   `κ` its likelihood over the histogram of distinct `(h, m)` pairs (a few thousand, however
//!   long the log) is maximised over a grid of `q_free` (0.002 … 0.5) and `q_occ` (0.05 … 0.98,
//!   above `q_free`), `π` by EM at each point, then on a finer grid around the best point.
//! * The static model of the model selection (`hmm::p_dynamic`) uses the same `κ` with the cell's
//!   own best constant hit rate ([`PairTables::static_ll`]).

use std::collections::HashMap;

use kernels_ref::ordered::ordered_fold;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::evidence::steps::{StepCounts, unpack};

/// A count emission: the per-state mean hit rates and the shared concentration.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CountEmission {
    /// Mean probability that a beam reaching a free cell ends there (the false-hit rate).
    pub q_free: f64,
    /// Mean probability that a beam reaching an occupied cell ends there (1 − missed-hit rate).
    pub q_occ: f64,
    /// Concentration κ of the step-to-step variation (`None`: ∞, the Bernoulli counts).
    pub kappa: Option<f64>,
}

impl Default for CountEmission {
    /// What `--emission fixed` starts from without values: a 5 % false-hit rate, a 60 % hit rate
    /// on occupied cells, κ = 8.
    fn default() -> Self {
        CountEmission {
            q_free: 0.05,
            q_occ: 0.6,
            kappa: Some(8.0),
        }
    }
}

/// `ln Γ(x)` for `x > 0` (Lanczos, g = 7, n = 9: ~1e-15 relative).
pub fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x)Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// `ln B(a, b)`.
pub fn ln_beta(a: f64, b: f64) -> f64 {
    ln_gamma(a) + ln_gamma(b) - ln_gamma(a + b)
}

impl CountEmission {
    /// Reject values outside their domain.
    pub fn validate(&self) -> Result<()> {
        let open = |v: f64| v.is_finite() && v > 0.0 && v < 1.0;
        if !open(self.q_free) || !open(self.q_occ) || self.q_free >= self.q_occ {
            return Err(Error::Param(format!(
                "the emission's hit rates need 0 < free ({}) < occupied ({}) < 1",
                self.q_free, self.q_occ
            )));
        }
        if self.kappa.is_some_and(|k| !(k.is_finite() && k > 0.0)) {
            return Err(Error::Param("the emission's κ must be positive".into()));
        }
        Ok(())
    }

    /// `ln p(h, m | q, κ)` up to the state-independent binomial coefficient; `h`, `m` are beam
    /// counts (already weighted).
    fn ln_p(q: f64, kappa: Option<f64>, h: f64, m: f64) -> f64 {
        match kappa {
            None => h * q.ln() + m * (1.0 - q).ln(),
            Some(k) => {
                let (a, b) = (q * k, (1.0 - q) * k);
                ln_beta(h + a, m + b) - ln_beta(a, b)
            }
        }
    }

    /// `ln p(h, m | state)`, state 0 free, 1 occupied.
    pub fn ln_p_state(&self, state: usize, h: f64, m: f64) -> f64 {
        let q = if state == 1 { self.q_occ } else { self.q_free };
        Self::ln_p(q, self.kappa, h, m)
    }

    /// The step's log-likelihood ratio `ℓ = ln p(h, m | occupied) − ln p(h, m | free)`.
    pub fn llr(&self, h: f64, m: f64) -> f64 {
        if h == 0.0 && m == 0.0 {
            return 0.0;
        }
        self.ln_p_state(1, h, m) - self.ln_p_state(0, h, m)
    }
}

/// How the emission is chosen (`--emission`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum EmissionChoice {
    /// Fitted to the log's own counts (the default).
    Auto,
    /// Given.
    Fixed(CountEmission),
}

/// The fit's record (`report.json` → `emission`; a dynamic job's manifest keeps it for every tile).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EmissionReport {
    /// The emission used.
    pub emission: CountEmission,
    /// `auto` or `fixed`.
    pub chosen_by: String,
    /// Mixture weight of the occupied component at the optimum (share of occupied cell-steps).
    pub occupied_share: Option<f64>,
    /// Distinct `(hits, misses)` pairs and observed cell-steps the fit saw.
    pub distinct_pairs: usize,
    /// Observed cell-steps.
    pub observed_cell_steps: u64,
    /// Per κ (`null`: ∞): the within-cell fit's log-likelihood per observed cell-step (each
    /// sampled cell at its best constant hit rate).
    pub curve: Vec<(Option<f64>, f64)>,
    /// Seconds.
    pub seconds: f64,
}

/// The histogram of observed `(hits, misses)` pairs.
pub fn histogram(counts: &StepCounts) -> Vec<(u16, u64)> {
    let map = counts
        .pairs
        .par_chunks(1 << 20)
        .fold(HashMap::<u16, u64>::new, |mut h, chunk| {
            for &p in chunk {
                if p != 0 {
                    *h.entry(p).or_default() += 1;
                }
            }
            h
        })
        .reduce(HashMap::new, |mut a, b| {
            for (k, v) in b {
                *a.entry(k).or_default() += v;
            }
            a
        });
    let mut v: Vec<(u16, u64)> = map.into_iter().collect();
    v.sort_unstable();
    v
}

/// The mixture's best log-likelihood over π (EM from π = ½) for the component log-likelihoods
/// `l0` (free), `l1` (occupied) of every distinct pair, `w` its multiplicity: `(loglik, π)`.
fn mixture(l0: &[f64], l1: &[f64], w: &[f64]) -> (f64, f64) {
    let mut pi = 0.5f64;
    let mut ll = f64::NEG_INFINITY;
    for _ in 0..50 {
        let (mut resp, mut total) = (0.0, 0.0);
        for ((&a, &b), &n) in l0.iter().zip(l1).zip(w) {
            let (x, y) = ((1.0 - pi).ln() + a, pi.ln() + b);
            let mx = x.max(y);
            let lse = mx + ((x - mx).exp() + (y - mx).exp()).ln();
            resp += n * (y - lse).exp();
            total += n * lse;
        }
        let n: f64 = w.iter().sum();
        let new = (resp / n).clamp(1e-6, 1.0 - 1e-6);
        let done = (total - ll).abs() <= 1e-9 * total.abs() || (new - pi).abs() < 1e-7;
        ll = total;
        pi = new;
        if done {
            break;
        }
    }
    (ll, pi)
}

/// Hit-rate levels of the static model's per-cell rate (a grid in log odds, −7 … 4.5).
pub fn static_levels() -> Vec<f64> {
    (0..STATIC_LEVELS)
        .map(|k| {
            let x = -7.0 + 11.5 * k as f64 / (STATIC_LEVELS - 1) as f64;
            1.0 / (1.0 + (-x).exp())
        })
        .collect()
}

/// Levels of [`static_levels`].
pub const STATIC_LEVELS: usize = 48;

/// Per-step log-likelihood tables over the distinct pairs of `counts`: the index of every pair
/// value, and for each static level `ln p(h, m | r, κ)`.
pub struct PairTables {
    /// Distinct observed pairs, sorted.
    pub pairs: Vec<u16>,
    /// Their multiplicities.
    pub counts: Vec<u64>,
    /// `level_ll[k][d]`: `ln p(pair d | level k, κ)`.
    pub level_ll: Vec<Vec<f64>>,
}

impl PairTables {
    /// Tables for `hist` (from [`histogram`]) at concentration `kappa`, counts weighted by `w`.
    pub fn new(hist: &[(u16, u64)], w: f64, kappa: Option<f64>) -> Self {
        let levels = static_levels();
        let hm: Vec<(f64, f64)> = hist
            .iter()
            .map(|&(p, _)| {
                let (h, m) = unpack(p);
                (h as f64 * w, m as f64 * w)
            })
            .collect();
        PairTables {
            pairs: hist.iter().map(|h| h.0).collect(),
            counts: hist.iter().map(|h| h.1).collect(),
            level_ll: levels
                .par_iter()
                .map(|&r| {
                    hm.iter()
                        .map(|&(h, m)| CountEmission::ln_p(r, kappa, h, m))
                        .collect()
                })
                .collect(),
        }
    }

    /// Index of a pair value in [`Self::pairs`].
    pub fn index(&self, pair: u16) -> Option<usize> {
        self.pairs.binary_search(&pair).ok()
    }

    /// The static model's best log-likelihood of one cell's steps (`idx`: the pair indices of its
    /// observed steps): the maximum over the levels.
    pub fn static_ll(&self, idx: &[u32]) -> f64 {
        self.level_ll
            .iter()
            .map(|l| idx.iter().map(|&d| l[d as usize]).sum::<f64>())
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// The profile log-likelihood of one cell's steps under a 2-state chain with the cell's own
    /// hit rate in each state, along the state path `states` (one per entry of `idx`, `true` =
    /// occupied): each state's steps at their best level ([`Self::static_ll`] of that subset) plus
    /// the path's transitions at their maximum-likelihood rates (consecutive observed steps
    /// adjacent). With one state throughout it equals [`Self::static_ll`].
    pub fn segmented_ll(&self, idx: &[u32], states: &[bool]) -> f64 {
        let pick = |want: bool| -> Vec<u32> {
            idx.iter()
                .zip(states)
                .filter(|(_, s)| **s == want)
                .map(|(&d, _)| d)
                .collect()
        };
        let part = |v: Vec<u32>| {
            if v.is_empty() {
                0.0
            } else {
                self.static_ll(&v)
            }
        };
        // Transitions: from free `n[0]` times, switching `k[0]`; from occupied `n[1]`, `k[1]`.
        let (mut n, mut k) = ([0u32; 2], [0u32; 2]);
        for w in states.windows(2) {
            let from = w[0] as usize;
            n[from] += 1;
            k[from] += (w[0] != w[1]) as u32;
        }
        let xlnx = |a: f64, b: f64| if a > 0.0 { a * (a / b).ln() } else { 0.0 };
        let trans: f64 = (0..2)
            .map(|j| {
                let (n, k) = (n[j] as f64, k[j] as f64);
                xlnx(k, n) + xlnx(n - k, n)
            })
            .sum();
        part(pick(false)) + part(pick(true)) + trans
    }
}

/// The stride of [`fit`]'s sample of cells on a grid of `cells` cells whose pairs are `hist`:
/// up to ~2 M observed cell-steps, between 1 000 and 200 000 cells.
pub fn sample_stride(hist: &[(u16, u64)], cells: usize) -> usize {
    let observed: u64 = hist.iter().map(|h| h.1).sum();
    let per_cell = (observed as f64 / cells.max(1) as f64).max(1.0);
    let max_cells = ((2e6 / per_cell) as usize).clamp(1000, 200_000);
    cells.div_ceil(max_cells).max(1)
}

/// The observed steps, as pair indices of `tables`, of the cells of `counts` whose index on the
/// whole grid is a multiple of `stride` (`first`: the whole-grid index of `counts`' first cell;
/// 0 for a whole grid), those with at least 3 observed steps, in cell order.
pub fn sample_cells(
    counts: &StepCounts,
    tables: &PairTables,
    stride: usize,
    first: usize,
) -> Vec<Vec<u32>> {
    let n = counts.geometry.len();
    let start = (stride - first % stride) % stride;
    (start..n.max(start))
        .into_par_iter()
        .step_by(stride)
        .filter_map(|i| {
            let idx: Vec<u32> = (0..counts.n_steps)
                .filter_map(|t| {
                    let p = counts.pairs[t as usize * n + i];
                    (p != 0)
                        .then(|| tables.index(p).map(|d| d as u32))
                        .flatten()
                })
                .collect();
            (idx.len() >= 3).then_some(idx)
        })
        .collect()
}

/// Add histogram `b` (sorted, from [`histogram`]) into `a` (sorted): the histogram of both
/// parts' cell-steps.
pub fn merge_histograms(a: &mut Vec<(u16, u64)>, b: &[(u16, u64)]) {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() || j < b.len() {
        match (a.get(i), b.get(j)) {
            (Some(x), Some(y)) if x.0 == y.0 => {
                out.push((x.0, x.1 + y.1));
                (i, j) = (i + 1, j + 1);
            }
            (Some(x), Some(y)) if x.0 < y.0 => {
                out.push(*x);
                i += 1;
            }
            (Some(x), None) => {
                out.push(*x);
                i += 1;
            }
            (_, Some(y)) => {
                out.push(*y);
                j += 1;
            }
            (None, None) => unreachable!("the loop's condition"),
        }
    }
    *a = out;
}

/// Fit the emission to `counts` (module doc): `κ` from the cells' own step-to-step variation
/// (each cell at its best constant hit rate), then `q_free`, `q_occ` by the pooled mixture at
/// that `κ`.
pub fn fit(counts: &StepCounts) -> Result<EmissionReport> {
    let t = std::time::Instant::now();
    let hist = histogram(counts);
    check_fittable(&hist)?;
    let probe = PairTables::new(&hist, counts.weight, None);
    let stride = sample_stride(&hist, counts.geometry.len());
    let cells = sample_cells(counts, &probe, stride, 0);
    Ok(fit_sampled(&hist, counts.weight, &cells, t))
}

/// [`fit`]'s refusal of counts with fewer than two distinct pairs.
pub fn check_fittable(hist: &[(u16, u64)]) -> Result<()> {
    if hist.len() < 2 {
        return Err(Error::Param(format!(
            "the log's cell-steps show {} distinct hit/miss count(s): too little to fit the \
             emission; give it with --emission fixed",
            hist.len()
        )));
    }
    Ok(())
}

/// [`fit`] from its parts: the whole grid's histogram of pairs (`hist`, two or more), the counts'
/// weight `wt`, and the sampled cells' pair indices ([`sample_cells`] at [`sample_stride`], in
/// cell order). A banded run gathers them band by band and fits the emission [`fit`] would fit
/// to the whole grid's counts, bit for bit.
pub fn fit_sampled(
    hist: &[(u16, u64)],
    wt: f64,
    cells: &[Vec<u32>],
    t: std::time::Instant,
) -> EmissionReport {
    let observed: u64 = hist.iter().map(|h| h.1).sum();
    let geo = |lo: f64, hi: f64, n: usize| -> Vec<f64> {
        (0..n)
            .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
            .collect()
    };
    // κ: the within-cell fit on the sampled cells.
    let mut kappas: Vec<Option<f64>> = geo(1.0, 256.0, 9).into_iter().map(Some).collect();
    kappas.push(None);
    let curve: Vec<(Option<f64>, f64)> = kappas
        .iter()
        .map(|&k| {
            let tables = PairTables::new(hist, wt, k);
            // Fixed chunks summed in order: the same bits whatever the threads did (a tile job's
            // plan and the single run fit the same emission).
            let parts: Vec<f64> = cells
                .par_chunks(256)
                .map(|c| c.iter().map(|idx| tables.static_ll(idx)).sum())
                .collect();
            let total: f64 = parts.iter().sum();
            let steps: usize = cells.iter().map(|c| c.len()).sum();
            (k, total / steps.max(1) as f64)
        })
        .collect();
    let kappa = curve
        .iter()
        .copied()
        .fold(
            (None, f64::NEG_INFINITY),
            |a, b| if b.1 > a.1 { b } else { a },
        )
        .0;
    // q_free, q_occ: the pooled two-component mixture at that κ.
    let hm: Vec<(f64, f64)> = hist
        .iter()
        .map(|&(p, _)| {
            let (h, m) = unpack(p);
            (h as f64 * wt, m as f64 * wt)
        })
        .collect();
    let w: Vec<f64> = hist.iter().map(|h| h.1 as f64).collect();
    let comp = |q: f64| -> Vec<f64> {
        hm.iter()
            .map(|&(h, m)| CountEmission::ln_p(q, kappa, h, m))
            .collect()
    };
    let search = |q0s: &[f64], q1s: &[f64]| {
        let c0: Vec<Vec<f64>> = q0s.par_iter().map(|&q| comp(q)).collect();
        let c1: Vec<Vec<f64>> = q1s.par_iter().map(|&q| comp(q)).collect();
        let pairs: Vec<(usize, usize)> = (0..q0s.len())
            .flat_map(|i| (0..q1s.len()).map(move |j| (i, j)))
            .filter(|&(i, j)| q1s[j] > q0s[i])
            .collect();
        let scored = pairs.par_iter().map(|&(i, j)| {
            let (ll, pi) = mixture(&c0[i], &c1[j], &w);
            (ll, pi, q0s[i], q1s[j])
        });
        // The first best in grid order whatever the threads did (ties are exact ties).
        ordered_fold(scored, 1, (f64::NEG_INFINITY, 0.5, 0.05, 0.6), |a, b| {
            if b.0 > a.0 { b } else { a }
        })
    };
    let q0s = geo(0.002, 0.5, 12);
    let q1s: Vec<f64> = (0..12).map(|i| 0.05 + 0.93 * i as f64 / 11.0).collect();
    let best = search(&q0s, &q1s);
    let around = |x: f64, f: f64| geo(x / f, x * f, 7);
    let q0_fine: Vec<f64> = around(best.2, 1.65)
        .into_iter()
        .map(|q| q.clamp(1e-4, 0.9))
        .collect();
    let q1_fine: Vec<f64> = around(best.3, 1.12)
        .into_iter()
        .map(|q| q.clamp(0.02, 0.995))
        .collect();
    let fine = search(&q0_fine, &q1_fine);
    let fine = if fine.0 > best.0 { fine } else { best };
    let emission = CountEmission {
        q_free: fine.2,
        q_occ: fine.3,
        kappa,
    };
    EmissionReport {
        emission,
        chosen_by: "auto".into(),
        occupied_share: Some(fine.1),
        distinct_pairs: hist.len(),
        observed_cell_steps: observed,
        curve,
        seconds: t.elapsed().as_secs_f64(),
    }
}

/// The emission `choice` asks for on `counts`.
pub fn choose(choice: EmissionChoice, counts: &StepCounts) -> Result<EmissionReport> {
    match choice {
        EmissionChoice::Auto => fit(counts),
        EmissionChoice::Fixed(e) => {
            e.validate()?;
            Ok(EmissionReport {
                emission: e,
                chosen_by: "fixed".into(),
                occupied_share: None,
                distinct_pairs: 0,
                observed_cell_steps: 0,
                curve: Vec::new(),
                seconds: 0.0,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_gamma_matches_factorials_and_half_integers() {
        let mut f = 1.0f64;
        for n in 1..30u32 {
            assert!((ln_gamma(n as f64) - f.ln()).abs() < 1e-12 * f.ln().abs().max(1.0));
            f *= n as f64;
        }
        let sqrt_pi = std::f64::consts::PI.sqrt();
        assert!((ln_gamma(0.5) - sqrt_pi.ln()).abs() < 1e-13);
        assert!((ln_gamma(1.5) - (sqrt_pi / 2.0).ln()).abs() < 1e-13);
        assert!((ln_gamma(0.1) - 2.252_712_651_734_206).abs() < 1e-12);
    }

    #[test]
    fn beta_binomial_sums_to_one_and_tends_to_the_binomial() {
        let e = |k| CountEmission {
            q_free: 0.1,
            q_occ: 0.7,
            kappa: k,
        };
        // With the binomial coefficient back, the pmf over h = 0..n sums to 1.
        let n = 12u32;
        for k in [Some(0.7), Some(5.0), None] {
            let total: f64 = (0..=n)
                .map(|h| {
                    let c = ln_gamma(n as f64 + 1.0)
                        - ln_gamma(h as f64 + 1.0)
                        - ln_gamma((n - h) as f64 + 1.0);
                    (c + e(k).ln_p_state(1, h as f64, (n - h) as f64)).exp()
                })
                .sum();
            assert!((total - 1.0).abs() < 1e-10, "κ {k:?}: {total}");
        }
        let big = e(Some(1e7)).llr(3.0, 20.0);
        let bern = e(None).llr(3.0, 20.0);
        assert!((big - bern).abs() < 1e-4, "{big} vs {bern}");
    }

    /// Overdispersion bounds a step's evidence: the ratio grows like ln n for a finite κ, like n
    /// for the Bernoulli counts.
    #[test]
    fn overdispersed_evidence_grows_slowly_with_the_beam_count() {
        let e = CountEmission::default();
        let l = |m: f64| e.llr(0.0, m);
        assert!(l(10.0) < 0.0 && l(200.0) < l(10.0));
        // For m → ∞, ln p(0, m | q, κ) ≈ −qκ ln m + const: doubling m moves ℓ by
        // −(q_occ − q_free)·κ·ln 2 ≈ −3.05 nat, whatever m.
        let slope = -(e.q_occ - e.q_free) * e.kappa.unwrap() * 2f64.ln();
        // (measured: −2.946 at m = 100, the O(1/m) terms fading as m grows).
        let err = |m: f64| (l(2.0 * m) - l(m) - slope).abs();
        assert!(err(100.0) < 0.15, "{} vs {slope}", l(200.0) - l(100.0));
        assert!(err(1000.0) < err(100.0) / 5.0);
        let b = CountEmission { kappa: None, ..e };
        assert!(b.llr(0.0, 200.0) - b.llr(0.0, 100.0) < -50.0);
    }
}
