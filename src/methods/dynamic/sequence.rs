//! Per-cell evidence sequences (docs/methods.md F.1, with counts): the per-step hit and miss counts
//! of `evidence::steps` turned into one code per cell and step — the step's log-likelihood ratio
//! under the count emission ([`super::emission`]), one byte, time-major
//! (`kernels_ref::types::hmm_code`), so a GPU invocation per cell reads coalesced words.
//!
//! Memory: the counts take 2 B per cell-step while they are turned into codes, the codes 1 B
//! (1 M cells × 1000 steps = 1 GB); the GPU EM streams ranges of cells that fit a binding
//! (`crate::gpu::hmm`). The thesis's rule — the sign of the summed log odds as a 2-symbol
//! observation — is gone: one stray step of a static cell then weighed as much as a real change.

use kernels_ref::types::hmm_code;
use rayon::prelude::*;

pub use crate::evidence::steps::{MAX_STEPS, Step};
use crate::evidence::steps::{StepCounts, unpack};
use crate::grid::GridGeometry;

use super::emission::CountEmission;

/// Evidence sequences of every cell.
#[derive(Debug, Clone)]
pub struct Sequences {
    /// The grid.
    pub geometry: GridGeometry,
    /// Time steps.
    pub n_steps: u32,
    /// Code words per step (`cells.div_ceil(4)`).
    pub words_per_step: u32,
    /// `n_steps × words_per_step` words, time-major.
    pub codes: Vec<u32>,
    /// Per cell: steps with a code other than none ("total observed times", Fig. 5.4).
    pub observed: Vec<u32>,
    /// Per cell: the static model's log-likelihood of its observed steps — one hit rate for all
    /// steps, the cell's best, under the emission's `κ` — in the chain's normalisation (each
    /// step's `ln p(counts | level) − ln(p(counts | free) + p(counts | occupied))`). Empty for
    /// sequences made from codes alone: then the static model is the two states' (`static_ll2`).
    pub static_ll: Vec<f32>,
    /// Per cell: the 2-state chain's profile log-likelihood with the cell's own hit rate in each
    /// state ([`super::emission::PairTables::segmented_ll`] along the Viterbi path of
    /// [`viterbi_path`]), same normalisation: what model selection compares with `static_ll`, so
    /// that both models may fit the cell's own rates. Empty like `static_ll`.
    pub chain_ll: Vec<f32>,
    /// Per step: scans in it.
    pub scans_per_step: Vec<u32>,
    /// Scans whose timestamp went backwards (counted into the current step).
    pub scans_out_of_order: u64,
    /// Beams traversed.
    pub beams: u64,
}

/// The log's time steps as a run reports them (`report.json` → `steps`): what every band of rows
/// of a run shares (a dynamic tile's record carries them to the merge).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepStats {
    /// Time steps.
    pub n_steps: u32,
    /// Per step: scans in it.
    pub scans_per_step: Vec<u32>,
    /// Scans whose timestamp went backwards.
    pub scans_out_of_order: u64,
    /// Beams traversed.
    pub beams: u64,
}

impl Sequences {
    /// Its step statistics.
    pub fn stats(&self) -> StepStats {
        StepStats {
            n_steps: self.n_steps,
            scans_per_step: self.scans_per_step.clone(),
            scans_out_of_order: self.scans_out_of_order,
            beams: self.beams,
        }
    }

    /// All-"none" sequences of `cells` cells × `n_steps` steps (tests, simulators).
    pub fn empty(geometry: GridGeometry, n_steps: u32) -> Self {
        let wps = (geometry.len() as u32).div_ceil(hmm_code::PER_WORD);
        Sequences {
            geometry,
            n_steps,
            words_per_step: wps,
            codes: vec![0; (n_steps * wps) as usize],
            observed: vec![0; geometry.len()],
            static_ll: Vec::new(),
            chain_ll: Vec::new(),
            scans_per_step: vec![0; n_steps as usize],
            scans_out_of_order: 0,
            beams: 0,
        }
    }

    /// The code of `cell` at step `t`.
    pub fn code(&self, cell: u32, t: u32) -> u32 {
        kernels_ref::hmm_em::code_at(&self.codes, self.words_per_step, cell, t)
    }

    /// Set the code of `cell` at step `t`.
    pub fn set(&mut self, cell: u32, t: u32, code: u32) {
        let ix = (t * self.words_per_step + cell / hmm_code::PER_WORD) as usize;
        let sh = hmm_code::BITS * (cell % hmm_code::PER_WORD);
        let old = (self.codes[ix] >> sh) & 0xff;
        self.codes[ix] = (self.codes[ix] & !(0xff << sh)) | ((code & 0xff) << sh);
        self.observed[cell as usize] += (code != hmm_code::NONE) as u32;
        self.observed[cell as usize] -= (old != hmm_code::NONE) as u32;
    }

    /// The codes of `counts` under `emission`.
    pub fn from_counts(counts: &StepCounts, emission: &CountEmission) -> Self {
        let mut seqs = Sequences::empty(counts.geometry, counts.n_steps);
        seqs.scans_per_step = counts.scans_per_step.clone();
        seqs.scans_out_of_order = counts.scans_out_of_order;
        seqs.beams = counts.beams;
        // One code per distinct pair: the emission's lgammas are computed once per pair value.
        let w = counts.weight;
        let table: Vec<u8> = (0..=u16::MAX)
            .into_par_iter()
            .map(|p| {
                let (h, m) = unpack(p);
                hmm_code::encode(emission.llr(h as f64 * w, m as f64 * w)) as u8
            })
            .collect();
        let n = counts.geometry.len();
        let wps = seqs.words_per_step as usize;
        seqs.codes
            .par_chunks_mut(wps)
            .enumerate()
            .for_each(|(t, words)| {
                let pairs = &counts.pairs[t * n..(t + 1) * n];
                for (wi, word) in words.iter_mut().enumerate() {
                    let mut v = 0u32;
                    for k in 0..hmm_code::PER_WORD as usize {
                        if let Some(&p) = pairs.get(wi * 4 + k) {
                            v |= (table[p as usize] as u32) << (hmm_code::BITS as usize * k);
                        }
                    }
                    *word = v;
                }
            });
        let hist = super::emission::histogram(counts);
        let tables = super::emission::PairTables::new(&hist, w, emission.kappa);
        // Per distinct pair: the two states' normaliser and the log-likelihood ratio.
        let (norm, llr): (Vec<f64>, Vec<f64>) = tables
            .pairs
            .iter()
            .map(|&p| {
                let (h, m) = unpack(p);
                let (h, m) = (h as f64 * w, m as f64 * w);
                let (a, b) = (emission.ln_p_state(0, h, m), emission.ln_p_state(1, h, m));
                (a.max(b) + (-(a - b).abs()).exp().ln_1p(), b - a)
            })
            .unzip();
        let cells: Vec<(u32, f32, f32)> = (0..n)
            .into_par_iter()
            .map(|i| {
                let idx: Vec<u32> = (0..counts.n_steps as usize)
                    .filter_map(|t| {
                        let p = counts.pairs[t * n + i];
                        (table[p as usize] != 0)
                            .then(|| tables.index(p).map(|d| d as u32))
                            .flatten()
                    })
                    .collect();
                if idx.is_empty() {
                    return (0, 0.0, 0.0);
                }
                let z: f64 = idx.iter().map(|&d| norm[d as usize]).sum();
                let lr: Vec<f64> = idx.iter().map(|&d| llr[d as usize]).collect();
                let path = viterbi_path(&lr, SEGMENT_SWITCH);
                let occupied = path.iter().filter(|&&s| s).count();
                let stat = tables.static_ll(&idx);
                // A path that shows a state in fewer than MIN_STATE_STEPS steps is no evidence of
                // a cell that changes: the chain then reduces to the static model.
                let chain = if occupied.min(path.len() - occupied) >= MIN_STATE_STEPS {
                    tables.segmented_ll(&idx, &path)
                } else {
                    stat
                };
                (idx.len() as u32, (stat - z) as f32, (chain - z) as f32)
            })
            .collect();
        seqs.observed = cells.iter().map(|c| c.0).collect();
        seqs.static_ll = cells.iter().map(|c| c.1).collect();
        seqs.chain_ll = cells.iter().map(|c| c.2).collect();
        seqs
    }

    /// Remove every observation of `cell` (experiments: cells hidden from the methods).
    pub fn hide(&mut self, cell: u32) {
        for t in 0..self.n_steps {
            self.set(cell, t, hmm_code::NONE);
        }
        if let Some(s) = self.static_ll.get_mut(cell as usize) {
            *s = 0.0;
        }
        if let Some(s) = self.chain_ll.get_mut(cell as usize) {
            *s = 0.0;
        }
    }

    /// The chain's log-likelihood of `cell` for model selection and the parameters it has more
    /// than the static model: [`Self::chain_ll`] (per-cell rates: `q_free`, `q_occ`, `p01`, `p10`
    /// against one rate, 3 more), or without it `em_ll`, EM's fit under the shared emission (`p01`,
    /// `p10` against the static state, 2 more).
    pub fn chain_loglik(&self, cell: usize, em_ll: f64) -> (f64, u32) {
        match self.chain_ll.get(cell) {
            Some(&c) => (c as f64, 3),
            None => (em_ll, 2),
        }
    }

    /// The static model's log-likelihood of `cell` ([`Self::static_ll`], or from the codes alone
    /// the better of the two states).
    pub fn static_loglik(&self, cell: usize, two_state: [f64; 2]) -> f64 {
        match self.static_ll.get(cell) {
            Some(&s) => s as f64,
            None => two_state[0].max(two_state[1]),
        }
    }

    /// Per cell, the steps whose evidence favours occupied (`ℓ > ln 10`) and free (`ℓ < −ln 10`)
    /// by a likelihood ratio above 10: steps that *saw* the state (an edge cell's 4 hits and 6
    /// misses favour neither, whatever the state).
    pub fn evidence_steps(&self) -> (Vec<f32>, Vec<f32>) {
        (0..self.geometry.len() as u32)
            .into_par_iter()
            .map(|i| {
                let (mut o, mut f) = (0u32, 0u32);
                for t in 0..self.n_steps {
                    let c = self.code(i, t);
                    let l = hmm_code::llr(c);
                    o += (l > DECISIVE) as u32;
                    f += (l < -DECISIVE) as u32;
                }
                (o as f32, f as f32)
            })
            .unzip()
    }

    /// Per cell, the log-likelihoods of its codes under the static model — one state for all
    /// steps: `[Σ_t ln σ(−ℓ_t), Σ_t ln σ(ℓ_t)]` (free, occupied), in the chain's normalisation.
    pub fn static_logliks(&self) -> Vec<[f64; 2]> {
        (0..self.geometry.len() as u32)
            .into_par_iter()
            .map(|i| {
                let mut l = [0.0f64; 2];
                for t in 0..self.n_steps {
                    let c = self.code(i, t);
                    if c != hmm_code::NONE {
                        let x = hmm_code::llr(c);
                        // ln σ(x) = −ln(1 + e^{−x}), stably.
                        let ls = |x: f64| -((-x.abs()).exp().ln_1p()) + x.min(0.0);
                        l[0] += ls(-x);
                        l[1] += ls(x);
                    }
                }
                l
            })
            .collect()
    }
}

/// Least steps the state path must spend in each state for the chain to compete with the static
/// model. Why 2: a passer-by crossing a cell leaves one step of hits in an otherwise free cell, a
/// stray reflection one step of hits; a cell seen in each state in two steps or more is what the
/// evaluation calls identifiable, and a single occupied step says no more than "something passed".
pub const MIN_STATE_STEPS: usize = 2;

/// Switch probability per step of the path model selection segments along ([`viterbi_path`]):
/// the rate prior's scale (Beta(1.5, 9) has mean 0.14). It only places the path: the rates scored
/// are the path's own.
pub const SEGMENT_SWITCH: f64 = 0.1;

/// The most likely state path (`true` = occupied) of a cell's observed steps with per-step
/// log-likelihood ratios `llr` (`ln p(obs | occupied) − ln p(obs | free)`) under a symmetric
/// chain switching with probability `switch` (consecutive observed steps taken as adjacent), equal
/// initial odds. Ties go to free.
pub fn viterbi_path(llr: &[f64], switch: f64) -> Vec<bool> {
    let (stay, go) = ((1.0 - switch).ln(), switch.ln());
    // Scores in the normalisation ln p(obs | free) = 0.
    let mut score = [0.0f64, 0.0];
    let mut back: Vec<[bool; 2]> = Vec::with_capacity(llr.len());
    for (t, &l) in llr.iter().enumerate() {
        let e = [0.0, l];
        if t == 0 {
            score = e;
            back.push([false, true]);
            continue;
        }
        let mut next = [0.0; 2];
        let mut from = [false; 2];
        for j in 0..2 {
            let (same, other) = (score[j] + stay, score[1 - j] + go);
            // `from[j]`: the previous state (true = occupied).
            if same >= other {
                next[j] = same + e[j];
                from[j] = j == 1;
            } else {
                next[j] = other + e[j];
                from[j] = j == 0;
            }
        }
        score = next;
        back.push(from);
    }
    let mut path = vec![false; llr.len()];
    if let Some(last) = path.last_mut() {
        *last = score[1] > score[0];
    }
    for t in (1..llr.len()).rev() {
        path[t - 1] = back[t][path[t] as usize];
    }
    path
}

/// `ln 10`: a step that favours a state by a likelihood ratio above 10 saw it.
pub const DECISIVE: f64 = std::f64::consts::LN_10;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evidence::steps::pack;
    use kernels_ref::rng::SplitMix64;

    /// Counts of `cells` cells over `steps` steps, drawn small so no code clamps.
    fn random_counts(rng: &mut SplitMix64, cells: u32, steps: u32) -> StepCounts {
        let geometry = GridGeometry::new(0.0, 0.0, 0.1, cells, 1).unwrap();
        let pairs = (0..cells * steps)
            .map(|_| {
                if rng.uniform() < 0.2 {
                    return 0; // not observed in this step
                }
                let n = 1 + (rng.uniform() * 5.0) as u32;
                let h = (rng.uniform() * (n + 1) as f64) as u32;
                pack(h.min(n), n - h.min(n))
            })
            .collect();
        StepCounts {
            geometry,
            n_steps: steps,
            pairs,
            weight: 1.0,
            scans_per_step: vec![1; steps as usize],
            scans_out_of_order: 0,
            beams: 0,
        }
    }

    /// The chain's log-likelihood of the coded counts equals the brute-force sum over every state
    /// path of the beta-binomial likelihoods of the raw counts (in the chain's normalisation, each
    /// step divided by `p(o | free) + p(o | occupied)`), within the codes' rounding: ℓ to 1/8 nat,
    /// so at most 1/16 nat per observed step.
    #[test]
    fn count_emission_chain_equals_brute_force_on_raw_counts() {
        let mut rng = SplitMix64::new(5);
        let em = CountEmission {
            q_free: 0.03,
            q_occ: 0.7,
            kappa: Some(12.0),
        };
        for case in 0..40 {
            let steps = 2 + (rng.uniform() * 9.0) as u32;
            let counts = random_counts(&mut rng, 3, steps);
            let seqs = Sequences::from_counts(&counts, &em);
            let (a, b, rho1) = (
                rng.range(0.02, 0.6),
                rng.range(0.02, 0.6),
                rng.range(0.1, 0.9),
            );
            for cell in 0..3u32 {
                let n = counts.geometry.len();
                let obs: Vec<(f64, f64)> = (0..steps as usize)
                    .map(|t| {
                        let (h, m) = unpack(counts.pairs[t * n + cell as usize]);
                        (h as f64, m as f64)
                    })
                    .collect();
                // Brute force over the 2^steps paths, unobserved steps contributing 1.
                let at = [[1.0 - a, a], [b, 1.0 - b]];
                let mut total = 0.0f64;
                for path in 0..1u32 << steps {
                    let s = |t: usize| ((path >> t) & 1) as usize;
                    let mut p = if s(0) == 1 { rho1 } else { 1.0 - rho1 };
                    for (t, &(h, m)) in obs.iter().enumerate() {
                        if t > 0 {
                            p *= at[s(t - 1)][s(t)];
                        }
                        if h + m > 0.0 {
                            let (l0, l1) = (em.ln_p_state(0, h, m), em.ln_p_state(1, h, m));
                            let l = if s(t) == 1 { l1 } else { l0 };
                            p *= (l - (l0.exp() + l1.exp()).ln()).exp();
                        }
                    }
                    total += p;
                }
                let observed = obs.iter().filter(|o| o.0 + o.1 > 0.0).count();
                let st = kernels_ref::hmm_em::stats_gaps(a, b, rho1, steps, |t| seqs.code(cell, t));
                let tol = observed as f64 / 16.0 + 1e-9;
                assert!(
                    (st.loglik - total.ln()).abs() <= tol,
                    "case {case} cell {cell}: coded {} vs brute force {} (tol {tol})",
                    st.loglik,
                    total.ln()
                );
            }
        }
    }

    /// The Viterbi path is the best of all paths, found by enumeration.
    #[test]
    fn viterbi_path_is_the_best_path() {
        let mut rng = SplitMix64::new(8);
        let (stay, go) = ((1.0 - SEGMENT_SWITCH).ln(), SEGMENT_SWITCH.ln());
        for _ in 0..200 {
            let n = 1 + (rng.uniform() * 10.0) as usize;
            let llr: Vec<f64> = (0..n).map(|_| rng.range(-6.0, 6.0)).collect();
            let score = |p: &[bool]| -> f64 {
                let e: f64 = p
                    .iter()
                    .zip(&llr)
                    .map(|(&s, &l)| if s { l } else { 0.0 })
                    .sum();
                let t: f64 = p
                    .windows(2)
                    .map(|w| if w[0] == w[1] { stay } else { go })
                    .sum();
                e + t
            };
            let best = (0..1u32 << n)
                .map(|m| score(&(0..n).map(|t| (m >> t) & 1 == 1).collect::<Vec<_>>()))
                .fold(f64::NEG_INFINITY, f64::max);
            let v = viterbi_path(&llr, SEGMENT_SWITCH);
            assert!((score(&v) - best).abs() < 1e-9, "{llr:?}: {v:?}");
        }
    }

    /// One state throughout: the segmented chain is the static model; a clean switch between a
    /// free and an occupied run beats it.
    #[test]
    fn segmented_chain_reduces_to_the_static_model() {
        let w = 1.0;
        let hist: Vec<(u16, u64)> = vec![(pack(0, 20), 5), (pack(18, 2), 5), (pack(5, 15), 1)];
        let tables = super::super::emission::PairTables::new(&hist, w, None);
        let idx: Vec<u32> = vec![0, 0, 0, 0, 1, 1, 1, 1];
        let all_free = vec![false; 8];
        assert!((tables.segmented_ll(&idx, &all_free) - tables.static_ll(&idx)).abs() < 1e-12);
        let path: Vec<bool> = (0..8).map(|t| t >= 4).collect();
        assert!(tables.segmented_ll(&idx, &path) > tables.static_ll(&idx) + 20.0);
    }
}
