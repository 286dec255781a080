//! CPU reference of `shaders/hmm_em.wgsl`: one Baum–Welch (EM) iteration of every cell's 2-state
//! HMM (docs/methods.md F.2–F.4), one cell per invocation, f64 inside, state stored as the shader's f32.
//!
//! # Why not the textbook forward–backward
//! Rabiner's scaled forward–backward (F.4, [`stats_stepwise`] here, the oracle) stores `α̂_t` for every
//! step and costs `O(ζ)` per cell and iteration. Two facts make the kernel cheaper and memory-free:
//!
//! 1. **Gaps in closed form.** Most steps of a real sequence are "not observed"; their emission is
//!    state-independent (F.2), so a run of `g` of them only propagates the chain by `A^g`, and a
//!    2-state chain has `A^u = Π + λ^u (I − Π)` (`λ = 1 − a − b`, `Π` the rows of the stationary
//!    distribution `π = (b, a)/(a + b)`). The expected transition counts *inside* a gap given its end
//!    states `x → y` also have a closed form ([`gap_counts`]). The arithmetic therefore follows the
//!    number of observations, not of steps; reading the codes still touches every step's 2 bits.
//! 2. **Forward-only smoothing.** Instead of a backward pass, each state `j` carries
//!    `T(j) = E[statistics so far | s_t = j, o_0..t]` (the 4 transition counts and the indicator of
//!    `s_0`, for the M-step of `ρ`), updated at each observation through the backward kernel
//!    `r(i | j) = α̂(i)·P_ij / Σ_i' α̂(i')·P_i'j`. At the end `E[stat | O] = Σ_j α̂(j)·T(j)`. This is
//!    exact for additive statistics (Cappé & Moulines' forward smoothing), needs O(1) memory per cell
//!    and one pass — tested equal to the step-by-step forward–backward and to brute-force enumeration.
//!
//! Per-cell choices: cells never observed are flagged [`hmm_flag::UNOBSERVED`] and not estimated;
//! a converged cell is frozen (F.4's stopping rule per cell), so every cell runs its own number of
//! iterations and a dispatch over converged cells costs nothing; `a, b` are clamped to
//! `[EPS_P, 1 − EPS_P]`; a denominator of the M-step below `1e-12` keeps the old value (F.4).

use rayon::prelude::*;

use crate::types::{HmmCell, HmmParams, hmm_code, hmm_flag};

/// Clamp of the transition probabilities (F.4's `ε_p`).
pub const EPS_P: f64 = 1e-6;

/// Sufficient statistics of one E-step: expected transition counts `n[i][k]` (`i → k`),
/// `P(s_0 = j | O)` and the log-likelihood.
///
/// The log-likelihood is that of the normalised emissions `(σ(−ℓ_t), σ(ℓ_t))` ([`emission`]): it
/// differs from `ln p(counts | θ)` by `−Σ_t ln(p(counts_t | free) + p(counts_t | occupied))`, a
/// term that depends on the data alone — EM and every comparison of models on the same cell
/// (`p_dynamic`) are unchanged by it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    /// Expected counts of `i → k` transitions, `n[i][k]`.
    pub n: [[f64; 2]; 2],
    /// `γ_0(j) = P(s_0 = j | O)`.
    pub gamma0: [f64; 2],
    /// `ln p(O | θ)`.
    pub loglik: f64,
    /// Observed steps.
    pub n_obs: u32,
}

/// The code (one byte, [`hmm_code`]) of `cell` at step `t` in time-major packed `codes`.
pub fn code_at(codes: &[u32], words_per_step: u32, cell: u32, t: u32) -> u32 {
    let w = codes[(t as usize) * words_per_step as usize + (cell / hmm_code::PER_WORD) as usize];
    (w >> (hmm_code::BITS * (cell % hmm_code::PER_WORD))) & 0xff
}

/// Emission of state `j` for `code`, normalised over the two states: `σ(−ℓ)` (free), `σ(ℓ)`
/// (occupied) — the likelihood ratio `e^ℓ` of the step's counts is all the chain needs. "None"
/// (`ℓ = 0`) gives ½ to both: state-independent, as F.2's "not observed" column.
pub fn emission(j: usize, code: u32) -> f64 {
    EMISSIONS[(code & 0xff) as usize][j]
}

/// `[σ(−ℓ), σ(ℓ)]` of a step's log-likelihood ratio from one `exp`: with `z = e^{−|ℓ|}`,
/// `σ(|ℓ|) = 1/(1 + z)` and `σ(−|ℓ|) = z/(1 + z)`, both to full relative precision (the shader's
/// formula too).
pub fn emissions_of(l: f64) -> [f64; 2] {
    let z = (-l.abs()).exp();
    let big = 1.0 / (1.0 + z);
    let small = z * big;
    if l >= 0.0 { [small, big] } else { [big, small] }
}

/// The table of [`emission`]: `[σ(−ℓ), σ(ℓ)]` of every code.
pub fn emission_table() -> &'static [[f64; 2]; 256] {
    &EMISSIONS
}

/// [`emissions_of`] every code, once: the E-step reads a table instead of computing
/// transcendentals per observation (codes take 256 values).
static EMISSIONS: std::sync::LazyLock<[[f64; 2]; 256]> = std::sync::LazyLock::new(|| {
    let mut t = [[0.5; 2]; 256];
    for (c, e) in t.iter_mut().enumerate() {
        *e = emissions_of(hmm_code::llr(c as u32));
    }
    t
});

/// `λ^g` and `S = Σ_{u<g} λ^u` for `λ = 1 − s`, accurate when `s` is tiny (static cells): through
/// `log1p`/`expm1`, as the shader does with its series.
pub fn lambda_powers(s: f64, g: u64) -> (f64, f64) {
    if g == 0 {
        (1.0, 0.0)
    } else if g == 1 {
        // The common case of consecutive observations: no transcendental needed.
        (1.0 - s, 1.0)
    } else if s <= 1.0 {
        let l = (-s).ln_1p() * g as f64;
        (l.exp(), -l.exp_m1() / s)
    } else {
        let lam = 1.0 - s;
        let lg = lam.powi(g.min(i32::MAX as u64) as i32);
        (lg, (1.0 - lg) / s)
    }
}

/// `A^g` of the chain with `a`, `b`.
pub fn transition_power(a: f64, b: f64, g: u64) -> [[f64; 2]; 2] {
    let s = a + b;
    let pi = [b / s, a / s];
    let (lg, _) = lambda_powers(s, g);
    let mut p = [[0.0; 2]; 2];
    for (x, row) in p.iter_mut().enumerate() {
        for (y, v) in row.iter_mut().enumerate() {
            *v = pi[y] + lg * ((x == y) as u8 as f64 - pi[y]);
        }
    }
    p
}

/// `G[i][k] = A_ik · Σ_{u=0}^{g−1} (A^u)_xi (A^{g−1−u})_ky`: the expected number of `i → k`
/// transitions in `g` steps from state `x` to state `y`, times `P(x → y in g steps)` (so it is
/// finite where that probability is 0). With `A^u = Π + λ^u D`, `D_xy = δ_xy − π_y`:
/// `Σ = g π_i π_y + (π_i D_ky + D_xi π_y)·S + D_xi D_ky · g λ^{g−1}`, `S = Σ_{u<g} λ^u`.
pub fn gap_counts(a: f64, b: f64, g: u64, x: usize, y: usize) -> [[f64; 2]; 2] {
    let s = a + b;
    let (_, sum) = lambda_powers(s, g);
    let (lg1, _) = lambda_powers(s, g - 1);
    gap_counts_with(a, b, g, (lg1, sum), x, y)
}

/// [`gap_counts`] with `(λ^{g−1}, Σ_{u<g} λ^u)` given (computed once per gap, not per end pair).
pub fn gap_counts_with(
    a: f64,
    b: f64,
    g: u64,
    (lg1, sum): (f64, f64),
    x: usize,
    y: usize,
) -> [[f64; 2]; 2] {
    let s = a + b;
    let pi = [b / s, a / s];
    let d = |p: usize, q: usize| (p == q) as u8 as f64 - pi[q];
    let at = [[1.0 - a, a], [b, 1.0 - b]];
    let gf = g as f64;
    let mut out = [[0.0; 2]; 2];
    for (i, row) in out.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            let total = gf * pi[i] * pi[y]
                + (pi[i] * d(k, y) + d(x, i) * pi[y]) * sum
                + d(x, i) * d(k, y) * gf * lg1;
            *v = at[i][k] * total;
        }
    }
    out
}

/// `H[i][k] = A_ik · Σ_{u=0}^{g−1} (A^u)_xi`: expected `i → k` transitions in `g` free-running
/// steps from state `x` (the tail after the last observation).
fn tail_counts(a: f64, b: f64, g: u64, x: usize) -> [[f64; 2]; 2] {
    let s = a + b;
    let pi = [b / s, a / s];
    let (_, sum) = lambda_powers(s, g);
    let at = [[1.0 - a, a], [b, 1.0 - b]];
    let mut out = [[0.0; 2]; 2];
    for (i, row) in out.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            let d = (x == i) as u8 as f64 - pi[i];
            *v = at[i][k] * (g as f64 * pi[i] + d * sum);
        }
    }
    out
}

/// The E-step of one cell with gap skipping and forward smoothing (the kernel's algorithm).
/// `code(t)` gives the code at step `t < n_steps`.
pub fn stats_gaps(a: f64, b: f64, rho1: f64, n_steps: u32, code: impl Fn(u32) -> u32) -> Stats {
    // t[j] = [n00, n01, n10, n11, s0 = 0, s0 = 1], conditional on the current state j.
    let mut t = [[0.0f64; Q]; 2];
    t[0][4] = 1.0;
    t[1][5] = 1.0;
    let mut alpha = [1.0 - rho1, rho1];
    let mut loglik = 0.0;
    let mut n_obs = 0;
    let observe = |alpha: &mut [f64; 2], o: u32| {
        let mut c = 0.0;
        for (j, al) in alpha.iter_mut().enumerate() {
            *al *= emission(j, o);
            c += *al;
        }
        alpha.iter_mut().for_each(|al| *al /= c);
        c.ln()
    };
    let c0 = code(0);
    if c0 != hmm_code::NONE {
        loglik += observe(&mut alpha, c0);
        n_obs += 1;
    }
    let mut last = 0u32;
    for step in 1..n_steps {
        let o = code(step);
        if o == hmm_code::NONE {
            continue;
        }
        let g = (step - last) as u64;
        let p = transition_power(a, b, g);
        let powers = (lambda_powers(a + b, g - 1).0, lambda_powers(a + b, g).1);
        let pred = [
            alpha[0] * p[0][0] + alpha[1] * p[1][0],
            alpha[0] * p[0][1] + alpha[1] * p[1][1],
        ];
        let mut nt = [[0.0f64; Q]; 2];
        for (j, ntj) in nt.iter_mut().enumerate() {
            for i in 0..2 {
                let w = alpha[i] * p[i][j] / pred[j];
                let gc = gap_counts_with(a, b, g, powers, i, j);
                for q in 0..Q {
                    ntj[q] += w * t[i][q];
                }
                for (q, v) in gc.iter().flatten().enumerate() {
                    ntj[q] += alpha[i] * v / pred[j];
                }
            }
        }
        t = nt;
        alpha = pred;
        loglik += observe(&mut alpha, o);
        n_obs += 1;
        last = step;
    }
    finish_stats(a, b, (alpha, t), n_steps - 1 - last, loglik, n_obs)
}

/// The end of the forward smoothing: the free-running tail of `tail` steps after the last
/// observation, and `E[stat | O] = Σ_j α̂(j)·T(j)`, from the filtered `alpha` and the per-state
/// statistics `t` of [`stats_gaps`].
pub fn finish_stats(
    a: f64,
    b: f64,
    (alpha, t): ([f64; 2], [[f64; Q]; 2]),
    tail: u32,
    loglik: f64,
    n_obs: u32,
) -> Stats {
    let tail = tail as u64;
    let mut st = Stats {
        loglik,
        n_obs,
        ..Stats::default()
    };
    for j in 0..2 {
        let h = if tail > 0 {
            tail_counts(a, b, tail, j)
        } else {
            [[0.0; 2]; 2]
        };
        for (q, v) in h.iter().flatten().enumerate() {
            st.n[q / 2][q % 2] += alpha[j] * (t[j][q] + v);
        }
        st.gamma0[0] += alpha[j] * t[j][4];
        st.gamma0[1] += alpha[j] * t[j][5];
    }
    st
}

/// Statistics carried per state by the forward smoothing of [`stats_gaps`].
pub const Q: usize = 6;

/// The oracle: Rabiner's scaled forward–backward step by step (F.4), `O(ζ)` memory.
pub fn stats_stepwise(a: f64, b: f64, rho1: f64, codes: &[u32]) -> Stats {
    let at = [[1.0 - a, a], [b, 1.0 - b]];
    // "None" counts 1 (not ½) so that the log-likelihood matches the kernel's, which skips it.
    let e = |j: usize, o: u32| {
        if o == hmm_code::NONE {
            1.0
        } else {
            emission(j, o)
        }
    };
    let n = codes.len();
    let mut alpha = vec![[0.0f64; 2]; n];
    let mut c = vec![0.0f64; n];
    for j in 0..2 {
        alpha[0][j] = [1.0 - rho1, rho1][j] * e(j, codes[0]);
    }
    for t in 0..n {
        if t > 0 {
            for j in 0..2 {
                alpha[t][j] =
                    e(j, codes[t]) * (alpha[t - 1][0] * at[0][j] + alpha[t - 1][1] * at[1][j]);
            }
        }
        c[t] = alpha[t][0] + alpha[t][1];
        alpha[t][0] /= c[t];
        alpha[t][1] /= c[t];
    }
    let mut beta = vec![[1.0f64; 2]; n];
    for t in (0..n - 1).rev() {
        for i in 0..2 {
            beta[t][i] = (0..2)
                .map(|j| at[i][j] * e(j, codes[t + 1]) * beta[t + 1][j])
                .sum::<f64>()
                / c[t + 1];
        }
    }
    let mut st = Stats {
        loglik: c.iter().map(|c| c.ln()).sum(),
        n_obs: codes.iter().filter(|&&o| o != hmm_code::NONE).count() as u32,
        ..Stats::default()
    };
    for j in 0..2 {
        st.gamma0[j] = alpha[0][j] * beta[0][j];
    }
    for t in 0..n - 1 {
        for i in 0..2 {
            for j in 0..2 {
                st.n[i][j] +=
                    alpha[t][i] * at[i][j] * e(j, codes[t + 1]) * beta[t + 1][j] / c[t + 1];
            }
        }
    }
    st
}

/// The oracle's oracle: enumerate all `2^n` state paths (n ≤ 20).
pub fn stats_brute_force(a: f64, b: f64, rho1: f64, codes: &[u32]) -> Stats {
    let n = codes.len();
    assert!(n <= 20, "brute force over 2^{n} paths");
    let at = [[1.0 - a, a], [b, 1.0 - b]];
    let e = |j: usize, o: u32| {
        if o == hmm_code::NONE {
            1.0
        } else {
            emission(j, o)
        }
    };
    let mut total = 0.0;
    let mut st = Stats::default();
    for path in 0u32..(1 << n) {
        let s = |t: usize| ((path >> t) & 1) as usize;
        let mut p = [1.0 - rho1, rho1][s(0)] * e(s(0), codes[0]);
        for t in 1..n {
            p *= at[s(t - 1)][s(t)] * e(s(t), codes[t]);
        }
        total += p;
        st.gamma0[s(0)] += p;
        for t in 1..n {
            st.n[s(t - 1)][s(t)] += p;
        }
    }
    st.n.iter_mut().flatten().for_each(|v| *v /= total);
    st.gamma0.iter_mut().for_each(|v| *v /= total);
    st.loglik = total.ln();
    st.n_obs = codes.iter().filter(|&&o| o != hmm_code::NONE).count() as u32;
    st
}

/// The M-step (F.4) from `st`, for a cell at `(a, b)`: `(a', b', ρ₁')`, MAP under the Beta
/// prior `Beta(1 + prior.0, 1 + prior.1)` on `a` and on `b` (`prior.0` pseudo-transitions,
/// `prior.1` pseudo-stays; `(0, 0)` is F.4's maximum likelihood): a rate the data cannot identify
/// (a wall never seen free has no `0 → ·` counts) goes to the prior's mode instead of drifting.
pub fn m_step(a: f64, b: f64, st: &Stats, prior: (f64, f64)) -> (f64, f64, f64) {
    let clamp = |v: f64| v.clamp(EPS_P, 1.0 - EPS_P);
    let da = st.n[0][0] + st.n[0][1] + prior.0 + prior.1;
    let db = st.n[1][0] + st.n[1][1] + prior.0 + prior.1;
    let a1 = if da > 1e-12 {
        (st.n[0][1] + prior.0) / da
    } else {
        a
    };
    let b1 = if db > 1e-12 {
        (st.n[1][0] + prior.0) / db
    } else {
        b
    };
    (clamp(a1), clamp(b1), st.gamma0[1].clamp(0.0, 1.0))
}

/// One EM iteration of cell `i` (one invocation of the shader); returns whether it is still active
/// (not converged, observed) after the iteration.
pub fn hmm_em_main(p: &HmmParams, codes: &[u32], i: u32, cell: &mut HmmCell) -> bool {
    if cell.flags & (hmm_flag::CONVERGED | hmm_flag::UNOBSERVED) != 0 {
        return false;
    }
    let (a, b, rho1) = (cell.a as f64, cell.b as f64, cell.rho1 as f64);
    let st = stats_gaps(a, b, rho1, p.n_steps, |t| {
        code_at(codes, p.words_per_step, i, t)
    });
    m_step_update(p, &st, cell)
}

/// What follows the E-step in [`hmm_em_main`]: the M-step from `st` into `cell`, its flags and
/// the convergence test; returns whether the cell is still active.
pub fn m_step_update(p: &HmmParams, st: &Stats, cell: &mut HmmCell) -> bool {
    let (a, b) = (cell.a as f64, cell.b as f64);
    cell.n_obs = st.n_obs;
    if st.n_obs == 0 {
        cell.flags |= hmm_flag::UNOBSERVED;
        return false;
    }
    let prior = (p.prior_move as f64, p.prior_stay as f64);
    let (a1, b1, r1) = m_step(a, b, st, prior);
    let (a1, b1, r1) = (a1 as f32, b1 as f32, r1 as f32);
    let ll = st.loglik as f32;
    // The first iteration has no previous log-likelihood to compare with.
    let converged = cell.iters > 0
        && (ll - cell.loglik).abs() <= p.tol_ll * ll.abs()
        && (a1 - cell.a).abs().max((b1 - cell.b).abs()) <= p.tol_param;
    cell.a = a1;
    cell.b = b1;
    cell.rho1 = r1;
    cell.loglik = ll;
    cell.iters += 1;
    if converged {
        cell.flags |= hmm_flag::CONVERGED;
    }
    !converged
}

/// One EM iteration of every cell (`cells[..p.n_cells]`); returns the number still active.
pub fn hmm_em(p: &HmmParams, codes: &[u32], cells: &mut [HmmCell]) -> u32 {
    cells[..p.n_cells as usize]
        .par_iter_mut()
        .enumerate()
        .map(|(i, c)| hmm_em_main(p, codes, i as u32, c) as u32)
        .sum()
}

/// Random codes for tests of the E-step (here and in the production twin): each step "none" with
/// probability `p_none`, else a log-likelihood ratio in −16 … 12 nat, 30 % of them at the clamps
/// (saturated codes included).
pub fn random_codes(rng: &mut crate::rng::SplitMix64, n: usize, p_none: f64) -> Vec<u32> {
    (0..n)
        .map(|_| {
            if rng.uniform() < p_none {
                hmm_code::NONE
            } else {
                hmm_code::encode(rng.range(-20.0, 20.0).clamp(-16.0, 12.0))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn close(x: &Stats, y: &Stats, tol: f64, what: &str) {
        let d = |u: f64, v: f64| (u - v).abs() / (1.0 + v.abs());
        for i in 0..2 {
            for k in 0..2 {
                assert!(
                    d(x.n[i][k], y.n[i][k]) < tol,
                    "{what}: n[{i}][{k}] {x:?} vs {y:?}"
                );
            }
            assert!(
                d(x.gamma0[i], y.gamma0[i]) < tol,
                "{what}: γ0 {x:?} vs {y:?}"
            );
        }
        assert!(d(x.loglik, y.loglik) < tol, "{what}: logL {x:?} vs {y:?}");
        assert_eq!(x.n_obs, y.n_obs);
    }

    /// Random parameters including the extremes EM reaches (static cells: `a` or `b` at `EPS_P`;
    /// alternating ones: `a + b > 1`).
    fn random_params(rng: &mut SplitMix64) -> (f64, f64, f64) {
        let pick = |rng: &mut SplitMix64| match (rng.uniform() * 4.0) as u32 {
            0 => EPS_P,
            1 => 1.0 - EPS_P,
            _ => rng.range(0.01, 0.99),
        };
        (pick(rng), pick(rng), rng.uniform())
    }

    #[test]
    fn forward_backward_matches_brute_force_on_short_sequences() {
        let mut rng = SplitMix64::new(11);
        for case in 0..300 {
            let n = 1 + (rng.uniform() * 12.0) as usize;
            let codes = random_codes(&mut rng, n, 0.5);
            let (a, b, r) = random_params(&mut rng);
            let brute = stats_brute_force(a, b, r, &codes);
            let step = stats_stepwise(a, b, r, &codes);
            let gaps = stats_gaps(a, b, r, n as u32, |t| codes[t as usize]);
            close(&step, &brute, 1e-9, &format!("case {case} stepwise"));
            close(
                &gaps,
                &brute,
                1e-9,
                &format!("case {case} gaps {codes:?} a {a} b {b}"),
            );
        }
    }

    #[test]
    fn gap_skipping_matches_step_by_step_on_long_sparse_sequences() {
        let mut rng = SplitMix64::new(12);
        for case in 0..200 {
            let n = 1 + (rng.uniform() * 2000.0) as usize;
            let p_none = [0.0, 0.5, 0.95, 0.999][case % 4];
            let codes = random_codes(&mut rng, n, p_none);
            let (a, b, r) = random_params(&mut rng);
            let step = stats_stepwise(a, b, r, &codes);
            let gaps = stats_gaps(a, b, r, n as u32, |t| codes[t as usize]);
            close(
                &gaps,
                &step,
                1e-8,
                &format!("case {case} (n {n}, a {a}, b {b})"),
            );
        }
    }

    #[test]
    fn em_never_decreases_the_likelihood() {
        let mut rng = SplitMix64::new(13);
        for _ in 0..50 {
            let codes = random_codes(&mut rng, 300, 0.7);
            let (mut a, mut b, mut r) = (0.1, 0.1, 0.5);
            let mut last = f64::NEG_INFINITY;
            for _ in 0..40 {
                let st = stats_gaps(a, b, r, 300, |t| codes[t as usize]);
                assert!(
                    st.loglik >= last - 1e-9 * last.abs(),
                    "{} < {last}",
                    st.loglik
                );
                last = st.loglik;
                (a, b, r) = m_step(a, b, &st, (0.0, 0.0));
            }
        }
    }

    /// MAP-EM under the Beta prior raises the log posterior `ln p(O | a, b) + ln Beta(a) + ln Beta(b)`
    /// at every iteration.
    #[test]
    fn map_em_never_decreases_the_log_posterior() {
        let mut rng = SplitMix64::new(14);
        let prior = (0.5, 5.0);
        let log_prior = |x: f64| prior.0 * x.ln() + prior.1 * (1.0 - x).ln();
        for _ in 0..50 {
            let codes = random_codes(&mut rng, 200, 0.6);
            let (mut a, mut b, mut r) = (0.1, 0.1, 0.5);
            let mut last = f64::NEG_INFINITY;
            for _ in 0..40 {
                let st = stats_gaps(a, b, r, 200, |t| codes[t as usize]);
                let post = st.loglik + log_prior(a) + log_prior(b);
                assert!(post >= last - 1e-9 * last.abs(), "{post} < {last}");
                last = post;
                (a, b, r) = m_step(a, b, &st, prior);
            }
        }
    }

    #[test]
    fn codes_round_trip_their_log_likelihood_ratio() {
        for q in -127i32..=127 {
            let l = q as f64 / hmm_code::SCALE;
            assert_eq!(hmm_code::llr(hmm_code::encode(l)), l);
        }
        assert_eq!(hmm_code::encode(0.04), hmm_code::NONE);
        assert_eq!(
            hmm_code::llr(hmm_code::encode(1e9)),
            127.0 / hmm_code::SCALE
        );
        assert_eq!(
            hmm_code::llr(hmm_code::encode(-1e9)),
            -127.0 / hmm_code::SCALE
        );
        assert_eq!(hmm_code::encode(f64::NAN), hmm_code::NONE);
    }

    #[test]
    fn packed_codes_round_trip() {
        let (cells, steps) = (37u32, 5u32);
        let wps = cells.div_ceil(hmm_code::PER_WORD);
        let mut codes = vec![0u32; (wps * steps) as usize];
        for t in 0..steps {
            for i in 0..cells {
                let c = (i * 37 + t * 11) % 256;
                codes[(t * wps + i / 4) as usize] |= c << (8 * (i % 4));
            }
        }
        for t in 0..steps {
            for i in 0..cells {
                assert_eq!(code_at(&codes, wps, i, t), (i * 37 + t * 11) % 256);
            }
        }
    }
}
