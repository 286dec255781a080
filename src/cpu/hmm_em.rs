//! Production twin of `kernels_ref::hmm_em` (and `shaders/hmm_em.wgsl`): one Baum–Welch iteration of
//! every cell's 2-state HMM, by the reference's algorithm (gaps in closed form, forward smoothing;
//! see `kernels_ref/src/hmm_em.rs`), with its per-observation work cut:
//!
//! * the gap's quantities (`A^g`, `λ`-powers and the four gap-count matrices) depend only on the
//!   cell's `(a, b)` and the gap `g`: they are computed once per cell and gap below 64 steps (kept
//!   in a table), and for longer gaps re-used while the gap repeats (a cell seen every k-th step),
//!   not once per observation and end-state pair;
//! * the emission table is read through one reference, and the divisions by the predicted
//!   probabilities become one reciprocal per state;
//! * the log-likelihood is the log of a running product of the normalisers, folded into a sum
//!   whenever the product gets small (one `ln` per ~30 observations instead of one each).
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

/// One EM iteration of every cell (`cells[..p.n_cells]`); returns the number still active.
pub fn hmm_em(p: &HmmParams, codes: &[u32], cells: &mut [HmmCell]) -> u32 {
    cells[..p.n_cells as usize]
        .par_iter_mut()
        .enumerate()
        .map(|(i, cell)| {
            if cell.flags & (hmm_flag::CONVERGED | hmm_flag::UNOBSERVED) != 0 {
                return 0;
            }
            let st = stats_gaps(
                cell.a as f64,
                cell.b as f64,
                cell.rho1 as f64,
                p.n_steps,
                |t| kernels_ref::hmm_em::code_at(codes, p.words_per_step, i as u32, t),
            );
            m_step_update(p, &st, cell) as u32
        })
        .sum()
}

/// What an observation after a gap of `g` steps needs: `A^g`, and `G[x][y]` (the expected
/// transition counts inside the gap from `x` to `y`, times `P(x → y)`), as the reference computes
/// them.
struct Gap {
    g: u64,
    p: [[f64; 2]; 2],
    counts: [[[[f64; 2]; 2]; 2]; 2],
}

impl Gap {
    fn new(a: f64, b: f64, g: u64) -> Self {
        let powers = (lambda_powers(a + b, g - 1).0, lambda_powers(a + b, g).1);
        let mut counts = [[[[0.0; 2]; 2]; 2]; 2];
        for (x, row) in counts.iter_mut().enumerate() {
            for (y, c) in row.iter_mut().enumerate() {
                *c = gap_counts_with(a, b, g, powers, x, y);
            }
        }
        Gap {
            g,
            p: transition_power(a, b, g),
            counts,
        }
    }
}

/// Gaps kept per cell (`stats_gaps`).
const GAP_TABLE: usize = 64;

/// Fold the running product of normalisers into the log-likelihood below this.
const FOLD: f64 = 1e-250;

/// `kernels_ref::hmm_em::stats_gaps`, computed as the module says.
pub fn stats_gaps(a: f64, b: f64, rho1: f64, n_steps: u32, code: impl Fn(u32) -> u32) -> Stats {
    let table = emission_table();
    // t[j] = [n00, n01, n10, n11, s0 = 0, s0 = 1], conditional on the current state j.
    let mut t = [[0.0f64; Q]; 2];
    t[0][4] = 1.0;
    t[1][5] = 1.0;
    let mut alpha = [1.0 - rho1, rho1];
    let (mut loglik, mut product) = (0.0f64, 1.0f64);
    let mut n_obs = 0;
    let mut observe = |alpha: &mut [f64; 2], o: u32| {
        let e = &table[(o & 0xff) as usize];
        alpha[0] *= e[0];
        alpha[1] *= e[1];
        let c = alpha[0] + alpha[1];
        let inv = 1.0 / c;
        alpha[0] *= inv;
        alpha[1] *= inv;
        product *= c;
        if product < FOLD {
            loglik += product.ln();
            product = 1.0;
        }
    };
    let c0 = code(0);
    if c0 != hmm_code::NONE {
        observe(&mut alpha, c0);
        n_obs += 1;
    }
    // Gaps below GAP_TABLE steps are computed once per cell (on first use) and kept: a cell seen
    // at random steps has gaps 1, 2, 3, … over and over, and a `Gap` costs several observations'
    // arithmetic. Longer ones keep the last (a cell seen every k-th step repeats it).
    let mut table: [Option<Gap>; GAP_TABLE] = [const { None }; GAP_TABLE];
    let mut other: Option<Gap> = None;
    let mut last = 0u32;
    for step in 1..n_steps {
        let o = code(step);
        if o == hmm_code::NONE {
            continue;
        }
        let g = (step - last) as u64;
        let gap: &Gap = if (g as usize) < GAP_TABLE {
            table[g as usize].get_or_insert_with(|| Gap::new(a, b, g))
        } else {
            if other.as_ref().is_none_or(|x| x.g != g) {
                other = Some(Gap::new(a, b, g));
            }
            other.as_ref().expect("just set")
        };
        let p = &gap.p;
        let pred = [
            alpha[0] * p[0][0] + alpha[1] * p[1][0],
            alpha[0] * p[0][1] + alpha[1] * p[1][1],
        ];
        let inv_pred = [1.0 / pred[0], 1.0 / pred[1]];
        let mut nt = [[0.0f64; Q]; 2];
        for (j, ntj) in nt.iter_mut().enumerate() {
            for i in 0..2 {
                let ai = alpha[i] * inv_pred[j];
                let w = ai * p[i][j];
                for q in 0..Q {
                    ntj[q] += w * t[i][q];
                }
                for (q, v) in gap.counts[i][j].iter().flatten().enumerate() {
                    ntj[q] += ai * v;
                }
            }
        }
        t = nt;
        alpha = pred;
        observe(&mut alpha, o);
        n_obs += 1;
        last = step;
    }
    loglik += product.ln();
    finish_stats(a, b, (alpha, t), n_steps - 1 - last, loglik, n_obs)
}

#[cfg(test)]
mod tests {
    use kernels_ref::rng::SplitMix64;

    use super::*;

    /// Against the reference on 2000 random cells: lengths 1 … 3000, 0–99 % unobserved steps, the
    /// parameters EM reaches (`a` or `b` at `EPS_P` or `1 − EPS_P`). Tolerance 1e-10 relative to
    /// `1 + |value|` (reciprocals instead of divisions, and the log of a product instead of a sum
    /// of logs, round differently).
    #[test]
    fn stats_gaps_equal_the_reference() {
        use kernels_ref::hmm_em::EPS_P;
        let mut rng = SplitMix64::new(23);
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
            let got = stats_gaps(a, b, rho1, n as u32, |t| seq[t as usize]);
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-10 * (1.0 + y.abs());
            let ok = (0..4).all(|q| close(got.n[q / 2][q % 2], want.n[q / 2][q % 2]))
                && (0..2).all(|j| close(got.gamma0[j], want.gamma0[j]))
                && close(got.loglik, want.loglik)
                && got.n_obs == want.n_obs;
            assert!(ok, "case {case} (n {n}, a {a}, b {b}): {got:?} vs {want:?}");
        }
    }

    /// The whole iteration (E-step, M-step, flags) against the reference's on a random band.
    #[test]
    fn hmm_em_equals_the_reference() {
        let (codes, _) = crate::bench::random_sequences(997, 300, 5);
        // Tolerances 0: no cell freezes, every cell runs all five iterations.
        let p = HmmParams::new(997, 300, 0.0, 0.0, 0.0, 0.0);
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
            let nb = hmm_em(&p, &codes, &mut got);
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
