//! Production twin of `kernels_ref::hmm_em` (and `shaders/hmm_em.wgsl`): one Baum–Welch iteration of
//! every cell's 2-state HMM, by the reference's algorithm (gaps in closed form, forward smoothing;
//! see `kernels_ref/src/hmm_em.rs`), restructured for throughput:
//!
//! * **per-cell observation lists** ([`Observations`], built once per EM run): an iteration walks
//!   each cell's observed steps only, instead of every step's packed code word (a cell observed in
//!   a third of the steps used to spend most of its time skipping the rest, with a data-dependent
//!   branch per step). 5 bytes per observation (step and code), against the codes' 1 per
//!   cell-step;
//! * **no division per observation**: the reference keeps the filtered probabilities `α̂` and the
//!   statistics conditional on the current state `T(j)`, normalising both at every observation (two
//!   reciprocals and one `ln` on the dependency chain). Here the recursion runs unnormalised, on
//!   `β(j) = p(s_t = j, O_{≤t})` and `V(j) = β(j)·T(j)`:
//!   `V'(j) = e_j · Σ_i (A^g_ij V(i) + β(i) G^g_ij)`, `β'(j) = e_j · Σ_i β(i) A^g_ij` (linear in
//!   both, the reference's update multiplied through by its normaliser), rescaled by an exact power
//!   of two whenever `Σβ` drops below 2⁻¹⁰⁰; `ln p(O)` is `ln Σβ` plus the exponents shed;
//! * the gap's quantities (`A^g` and the gap-count matrices `G^g`) depend only on the cell's
//!   `(a, b)` and the gap `g`: computed once per cell and gap below 64 steps (a table with a
//!   validity mask), and for longer gaps re-used while the gap repeats;
//! * the statistics update is a handful of 4-wide multiply–adds: compiled twice, for AVX2+FMA
//!   (chosen at run time when the CPU has them) and for the baseline x86-64 (SSE2); the default
//!   build needs no `target-cpu`.
//!
//! The statistics equal the reference's to ~1e-12 relative (tested on random sequences with gaps,
//! saturated codes and extreme parameters); the M-step and the convergence test are the reference's
//! own (`kernels_ref::hmm_em::m_step_update`).

use kernels_ref::hmm_em::{
    Q, Stats, emission_table, finish_stats, gap_counts_with, lambda_powers, m_step_update,
    transition_power,
};
use kernels_ref::types::{HmmCell, HmmParams, hmm_code, hmm_flag};
use rayon::prelude::*;

/// Cells per list chunk: the unit of parallel work (and of the list build's pass over the codes).
const CHUNK_CELLS: usize = 256;

/// Every cell's observed steps, from the time-major packed codes (`kernels_ref::hmm_em::code_at`),
/// as per-cell lists (step, code) in chunks of [`CHUNK_CELLS`] cells: 5 bytes per observation.
pub struct Observations {
    n_cells: u32,
    n_steps: u32,
    chunks: Vec<Chunk>,
}

struct Chunk {
    /// The chunk's `k`-th cell's observations are `offsets[k] .. offsets[k + 1] − 1`: each cell's
    /// range has one spare slot, where the build writes unobserved steps (no branch per step).
    offsets: Vec<usize>,
    steps: Vec<u32>,
    codes: Vec<u8>,
}

impl Chunk {
    fn cell(&self, k: usize) -> (&[u32], &[u8]) {
        let r = self.offsets[k]..self.offsets[k + 1] - 1;
        (&self.steps[r.clone()], &self.codes[r])
    }
}

impl Observations {
    /// The lists of `p.n_cells` cells over `p.n_steps` steps of `codes`, in parallel by chunk.
    pub fn new(p: &HmmParams, codes: &[u32]) -> Self {
        let n = p.n_cells as usize;
        let wps = p.words_per_step as usize;
        let per_word = hmm_code::PER_WORD as usize;
        let chunks = (0..n.div_ceil(CHUNK_CELLS))
            .into_par_iter()
            .map(|c| {
                // Two passes, step-major over the chunk's words (contiguous rows of the
                // time-major codes): count each cell's observations, then place them. Neither
                // branches on the (random) codes: NONE is 0, and a pass adds `o != NONE`.
                let cells = c * CHUNK_CELLS..((c + 1) * CHUNK_CELLS).min(n);
                let words = cells.start / per_word..cells.end.div_ceil(per_word);
                // The last word's lanes past the band are counted into spare cells, dropped.
                let lanes = words.len() * per_word;
                let mut count = vec![0usize; lanes];
                each_code(codes, wps, p.n_steps, words.clone(), |k, _, o| {
                    count[k] += (o != hmm_code::NONE) as usize
                });
                let mut offsets = Vec::with_capacity(lanes + 1);
                offsets.push(0);
                for &m in &count {
                    offsets.push(offsets[offsets.len() - 1] + m + 1);
                }
                let mut cursor = offsets[..lanes].to_vec();
                let mut steps = vec![0u32; offsets[lanes]];
                let mut out = vec![0u8; offsets[lanes]];
                each_code(codes, wps, p.n_steps, words, |k, t, o| {
                    steps[cursor[k]] = t;
                    out[cursor[k]] = o as u8;
                    cursor[k] += (o != hmm_code::NONE) as usize;
                });
                offsets.truncate(cells.len() + 1);
                steps.truncate(offsets[cells.len()]);
                out.truncate(offsets[cells.len()]);
                Chunk {
                    offsets,
                    steps,
                    codes: out,
                }
            })
            .collect();
        Observations {
            n_cells: p.n_cells,
            n_steps: p.n_steps,
            chunks,
        }
    }

    /// Observations held.
    pub fn len(&self) -> usize {
        self.chunks
            .iter()
            .map(|c| c.steps.len() - (c.offsets.len() - 1))
            .sum()
    }

    /// Whether no cell has an observation.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes the lists take.
    pub fn bytes(&self) -> usize {
        self.chunks
            .iter()
            .map(|c| 5 * c.steps.len() + 8 * c.offsets.len())
            .sum()
    }

    #[cfg(test)]
    fn cell(&self, i: usize) -> (&[u32], &[u8]) {
        self.chunks[i / CHUNK_CELLS].cell(i % CHUNK_CELLS)
    }
}

/// `f(k, t, code)` for every step `t` and lane `k` (cells from the first word's) of the code
/// `words` of time-major `codes` (`wps` words per step), step-major: the rows are contiguous.
#[inline(always)]
fn each_code(
    codes: &[u32],
    wps: usize,
    n_steps: u32,
    words: std::ops::Range<usize>,
    mut f: impl FnMut(usize, u32, u32),
) {
    let per_word = hmm_code::PER_WORD as usize;
    for t in 0..n_steps {
        let row = &codes[t as usize * wps..][words.clone()];
        for (w, &word) in row.iter().enumerate() {
            for l in 0..per_word {
                f(
                    w * per_word + l,
                    t,
                    (word >> (hmm_code::BITS as usize * l)) & 0xff,
                );
            }
        }
    }
}

/// One EM iteration of every cell (`cells[..p.n_cells]`) over `obs` (built from the same codes and
/// parameters); returns the number still active.
pub fn hmm_em(p: &HmmParams, obs: &Observations, cells: &mut [HmmCell]) -> u32 {
    assert!(
        obs.n_cells == p.n_cells && obs.n_steps == p.n_steps,
        "hmm_em: observation lists of {} cells × {} steps for parameters of {} × {}",
        obs.n_cells,
        obs.n_steps,
        p.n_cells,
        p.n_steps
    );
    let fast = Simd::detect();
    cells[..p.n_cells as usize]
        .par_chunks_mut(CHUNK_CELLS)
        .zip(&obs.chunks)
        .map_init(GapTable::new, |gaps, (cells, chunk)| {
            let mut active = 0;
            for (k, cell) in cells.iter_mut().enumerate() {
                if cell.flags & (hmm_flag::CONVERGED | hmm_flag::UNOBSERVED) != 0 {
                    continue;
                }
                let (a, b, rho1) = (cell.a as f64, cell.b as f64, cell.rho1 as f64);
                let st = fast.stats(gaps, a, b, rho1, p.n_steps, chunk.cell(k));
                active += m_step_update(p, &st, cell) as u32;
            }
            active
        })
        .sum()
}

/// What an observation after a gap of `g` steps needs: `A^g` and the gap-count matrices
/// `G[i][j] = [n00, n01, n10, n11]` from `i` to `j` (`kernels_ref::hmm_em::gap_counts`, the expected
/// transition counts inside the gap times `P(i → j)`).
#[derive(Clone, Copy, Default)]
struct Gap {
    g: u64,
    p: [[f64; 2]; 2],
    counts: [[[f64; 4]; 2]; 2],
}

impl Gap {
    fn new(a: f64, b: f64, g: u64) -> Self {
        let powers = (lambda_powers(a + b, g - 1).0, lambda_powers(a + b, g).1);
        let mut counts = [[[0.0; 4]; 2]; 2];
        for (x, row) in counts.iter_mut().enumerate() {
            for (y, c) in row.iter_mut().enumerate() {
                let m = gap_counts_with(a, b, g, powers, x, y);
                *c = [m[0][0], m[0][1], m[1][0], m[1][1]];
            }
        }
        Gap {
            g,
            p: transition_power(a, b, g),
            counts,
        }
    }
}

/// Gaps kept per cell.
const GAP_TABLE: usize = 64;

/// The per-thread gap table, re-validated per cell by a bit mask (no clearing of 10 KB per cell).
struct GapTable {
    gaps: [Gap; GAP_TABLE],
    valid: u64,
    other: Gap,
}

impl GapTable {
    fn new() -> Self {
        GapTable {
            gaps: [Gap::default(); GAP_TABLE],
            valid: 0,
            other: Gap::default(),
        }
    }

    /// The gap `g ≥ 1` of the cell `(a, b)`; `start` forgets the previous cell's.
    #[inline(always)]
    fn get(&mut self, a: f64, b: f64, g: u64) -> &Gap {
        if (g as usize) < GAP_TABLE {
            if self.valid & (1 << g) == 0 {
                self.gaps[g as usize] = Gap::new(a, b, g);
                self.valid |= 1 << g;
            }
            &self.gaps[g as usize]
        } else {
            if self.other.g != g {
                self.other = Gap::new(a, b, g);
            }
            &self.other
        }
    }

    fn start(&mut self) {
        self.valid = 0;
        self.other.g = 0;
    }
}

/// Which compilation of the statistics loop runs.
#[derive(Clone, Copy)]
enum Simd {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
}

impl Simd {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Simd::Avx2Fma;
        }
        Simd::Baseline
    }

    fn stats(
        self,
        gaps: &mut GapTable,
        a: f64,
        b: f64,
        rho1: f64,
        n_steps: u32,
        list: (&[u32], &[u8]),
    ) -> Stats {
        match self {
            Simd::Baseline => stats_lists::<false>(gaps, a, b, rho1, n_steps, list),
            // SAFETY: `detect` chose this variant only where the CPU has AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2Fma => unsafe { stats_avx2_fma(gaps, a, b, rho1, n_steps, list) },
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn stats_avx2_fma(
    gaps: &mut GapTable,
    a: f64,
    b: f64,
    rho1: f64,
    n_steps: u32,
    list: (&[u32], &[u8]),
) -> Stats {
    stats_lists::<true>(gaps, a, b, rho1, n_steps, list)
}

/// `x·y + z`: fused where the CPU has FMA (`F`; `mul_add` without it is a library call).
#[inline(always)]
fn madd<const F: bool>(x: f64, y: f64, z: f64) -> f64 {
    if F { x.mul_add(y, z) } else { x * y + z }
}

/// Rescale when `Σβ` drops below 2⁻¹⁰⁰ (by 2¹⁰⁰: exact).
const RESCALE_BELOW: f64 = 7.888609052210118e-31;
const RESCALE_BY: f64 = 1.2676506002282294e30;

/// `kernels_ref::hmm_em::stats_gaps` over one cell's list, unnormalised (module docs). `V[j]` is
/// `[n00, n01, n10, n11, s0 = 0, s0 = 1, 0, 0]·β(j)`: padded to two 4-wide halves.
#[inline(always)]
fn stats_lists<const F: bool>(
    gaps: &mut GapTable,
    a: f64,
    b: f64,
    rho1: f64,
    n_steps: u32,
    list: (&[u32], &[u8]),
) -> Stats {
    let table = emission_table();
    gaps.start();
    let mut beta = [1.0 - rho1, rho1];
    let mut v = [[0.0f64; 8]; 2];
    v[0][4] = beta[0];
    v[1][5] = beta[1];
    let mut shed = 0i64; // rescalings by 2¹⁰⁰
    let (steps, codes) = list;
    let mut last = 0u32;
    let mut from = 0;
    if steps.first() == Some(&0) {
        // An observation at step 0: no transition before it.
        let e = &table[codes[0] as usize];
        for j in 0..2 {
            beta[j] *= e[j];
            v[j].iter_mut().for_each(|x| *x *= e[j]);
        }
        from = 1;
    }
    for (&step, &code) in steps[from..].iter().zip(&codes[from..]) {
        let gap = gaps.get(a, b, (step - last) as u64);
        last = step;
        let e = &table[code as usize];
        let (p, gc) = (&gap.p, &gap.counts);
        // The emission multiplies the gap's matrices (off the dependency chain), so that β's and
        // V's chains are two multiply–adds per observation.
        let mut nv = [[0.0f64; 8]; 2];
        let mut nb = [0.0f64; 2];
        for j in 0..2 {
            let (ep0, ep1) = (e[j] * p[0][j], e[j] * p[1][j]);
            for q in 0..4 {
                nv[j][q] = madd::<F>(beta[0], e[j] * gc[0][j][q], beta[1] * (e[j] * gc[1][j][q]));
            }
            for q in 0..8 {
                nv[j][q] = madd::<F>(ep0, v[0][q], madd::<F>(ep1, v[1][q], nv[j][q]));
            }
            nb[j] = madd::<F>(ep0, beta[0], ep1 * beta[1]);
        }
        beta = nb;
        v = nv;
        if beta[0] + beta[1] < RESCALE_BELOW {
            shed += 1;
            for j in 0..2 {
                beta[j] *= RESCALE_BY;
                v[j].iter_mut().for_each(|x| *x *= RESCALE_BY);
            }
        }
    }
    let s = beta[0] + beta[1];
    let loglik = s.ln() - shed as f64 * RESCALE_BY.ln();
    let alpha = [beta[0] / s, beta[1] / s];
    let mut t = [[0.0f64; Q]; 2];
    for j in 0..2 {
        // T(j) = V(j)/β(j); a state of probability 0 carries no weight (and V(j) = 0).
        if beta[j] > 0.0 {
            for q in 0..Q {
                t[j][q] = v[j][q] / beta[j];
            }
        }
    }
    let tail = n_steps.saturating_sub(1 + last);
    finish_stats(a, b, (alpha, t), tail, loglik, steps.len() as u32)
}

#[cfg(test)]
mod tests {
    use kernels_ref::rng::SplitMix64;

    use super::*;

    /// The lists of one cell's sequence `seq` (`n_cells` 1, one code word per step).
    fn one_cell(seq: &[u32]) -> Observations {
        let p = HmmParams::new(1, seq.len() as u32, 0.0, 0.0, 0.0, 0.0);
        Observations::new(&p, seq)
    }

    fn close(got: &Stats, want: &Stats, tol: f64) -> bool {
        let close = |x: f64, y: f64| (x - y).abs() <= tol * (1.0 + y.abs());
        (0..4).all(|q| close(got.n[q / 2][q % 2], want.n[q / 2][q % 2]))
            && (0..2).all(|j| close(got.gamma0[j], want.gamma0[j]))
            && close(got.loglik, want.loglik)
            && got.n_obs == want.n_obs
    }

    /// Against the reference on 2000 random cells: lengths 1 … 3000, 0–99 % unobserved steps, the
    /// parameters EM reaches (`a` or `b` at `EPS_P` or `1 − EPS_P`), both compilations of the loop.
    /// Tolerance 1e-10 relative to `1 + |value|` (the unnormalised recursion, fused multiply–adds
    /// and the log of a product instead of a sum of logs round differently).
    #[test]
    fn stats_lists_equal_the_reference() {
        use kernels_ref::hmm_em::EPS_P;
        let mut rng = SplitMix64::new(23);
        let mut gaps = GapTable::new();
        for case in 0..2000 {
            let n = 1 + (rng.uniform() * rng.uniform() * 3000.0) as usize;
            let p_none = [0.0, 0.5, 0.9, 0.99][case % 4];
            let seq = kernels_ref::hmm_em::random_codes(&mut rng, n, p_none);
            let pick = |rng: &mut SplitMix64| match (rng.uniform() * 4.0) as u32 {
                0 => EPS_P,
                1 => 1.0 - EPS_P,
                _ => rng.range(0.01, 0.99),
            };
            let (a, b, rho1) = (pick(&mut rng), pick(&mut rng), rng.uniform());
            let want = kernels_ref::hmm_em::stats_gaps(a, b, rho1, n as u32, |t| seq[t as usize]);
            let obs = one_cell(&seq);
            let simd = [Simd::Baseline, Simd::detect()];
            for s in simd {
                let got = s.stats(&mut gaps, a, b, rho1, n as u32, obs.cell(0));
                assert!(
                    close(&got, &want, 1e-10),
                    "case {case} (n {n}, a {a}, b {b}): {got:?} vs {want:?}"
                );
            }
        }
    }

    /// A long sequence whose probability underflows many times over (the rescaling).
    #[test]
    fn rescaling() {
        let mut rng = SplitMix64::new(5);
        let mut gaps = GapTable::new();
        let seq = kernels_ref::hmm_em::random_codes(&mut rng, 20_000, 0.2);
        let want = kernels_ref::hmm_em::stats_gaps(0.05, 0.2, 0.3, 20_000, |t| seq[t as usize]);
        let obs = one_cell(&seq);
        let got = Simd::detect().stats(&mut gaps, 0.05, 0.2, 0.3, 20_000, obs.cell(0));
        assert!(want.loglik < -2000.0, "the test needs underflow: {want:?}");
        assert!(close(&got, &want, 1e-10), "{got:?} vs {want:?}");
    }

    /// The lists hold exactly each cell's observed steps and codes, for band sizes off the chunk
    /// and the word (997 cells: a partial last word and chunk).
    #[test]
    fn lists_are_the_observed_steps() {
        let (codes, observations) = crate::bench::random_sequences(997, 300, 7);
        let p = HmmParams::new(997, 300, 0.0, 0.0, 0.0, 0.0);
        let obs = Observations::new(&p, &codes);
        assert_eq!(obs.len() as u64, observations);
        for i in 0..997u32 {
            let want: Vec<(u32, u8)> = (0..300)
                .map(|t| {
                    (
                        t,
                        kernels_ref::hmm_em::code_at(&codes, p.words_per_step, i, t),
                    )
                })
                .filter(|&(_, o)| o != hmm_code::NONE)
                .map(|(t, o)| (t, o as u8))
                .collect();
            let (steps, cs) = obs.cell(i as usize);
            let got: Vec<(u32, u8)> = steps.iter().copied().zip(cs.iter().copied()).collect();
            assert_eq!(got, want, "cell {i}");
        }
    }

    /// The whole iteration (lists, E-step, M-step, flags) against the reference's on a random band
    /// of cells not a multiple of the chunk.
    #[test]
    fn hmm_em_equals_the_reference() {
        let (codes, _) = crate::bench::random_sequences(997, 300, 5);
        // Tolerances 0: no cell freezes, every cell runs all five iterations.
        let p = HmmParams::new(997, 300, 0.0, 0.0, 0.0, 0.0);
        let obs = Observations::new(&p, &codes);
        let init = |i: u32| HmmCell {
            a: 0.1 + 0.0005 * (i % 500) as f32,
            b: 0.2,
            rho1: 0.5,
            ..HmmCell::default()
        };
        let mut want: Vec<HmmCell> = (0..997).map(init).collect();
        let mut got = want.clone();
        for it in 0..5 {
            let na = kernels_ref::hmm_em(&p, &codes, &mut want);
            let nb = hmm_em(&p, &obs, &mut got);
            assert_eq!(na, nb, "iteration {it}: active cells");
            for (i, (x, y)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (x.a - y.a).abs() <= 1e-6 && (x.b - y.b).abs() <= 1e-6 && x.flags == y.flags,
                    "iteration {it}, cell {i}: {x:?} vs {y:?}"
                );
            }
        }
    }
}
