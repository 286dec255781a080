//! CPU reference of `shaders/hmm_mrf_grad.wgsl`: the gradient and diagonal curvature of the M-step
//! objective of `hmm-mrf` (docs/methods.md §G, the thesis's Algorithm 5) over the log-odds transition
//! maps `u = logit(p01)`, `v = logit(p10)` with a Gaussian MRF prior (G.2), with the helpers the three
//! M-step kernels share (the stencil, the preconditioned direction); the objective itself and
//! Algorithm 7's line search are in [`crate::hmm_mrf_objective`], the step in [`crate::hmm_mrf_step`].
//!
//! `Q_MAP(u, v) = Σ_i Q_i(u_i, v_i) − β Σ_{pairs} w_ij [(u_i − u_j)² + (v_i − v_j)²]
//!                − (λ/2) Σ_i [(u_i − μ_u)² + (v_i − μ_v)²]`,
//! `Q_i = N01 ln σ(u) + N00 ln(1 − σ(u)) + N10 ln σ(v) + N11 ln(1 − σ(v))` with the expected
//! transition counts `N` of the E-step (`hmm_stats`; zero for unobserved cells, which then enter
//! only through the prior). Pairs: the 4-neighbourhood with weight 1, plus the diagonals with
//! weight `w_diag` for the second order. Counts are `n[i] = [N00, N01, N10, N11]`, parameters
//! `uv[i] = [u_i, v_i]`, gradient records `[g_u, g_v, h_u, h_v]`.
//!
//! G.1's `prob-space` variant ([`hmm_mrf_space::PROB`]) puts the same energy on `f = σ(u)` (and
//! `σ(v)`) instead of `f = u`, μ then being a probability. We keep the iterate in log odds (so no
//! projection onto `[ε, 1−ε]` is needed and the E-step and step kernels are unchanged); the MAP point
//! is the same, since `σ` is a bijection onto `(0, 1)`. Why the variant exists: in log odds a
//! well-observed static cell sits near −14 and outweighs a dynamic neighbour near −2, so a quadratic
//! prior smooths small dynamic objects away; on probabilities the static cell counts as ≈ 0 and a
//! cell without data is predicted as its neighbours' mean probability. The prior's gradient picks up
//! `f' = σ(1 − σ)`, and its curvature term is the Gauss–Newton one, `−(2β Σ w + λ) f'²` (the dropped
//! term, `−(2β Σ w (f_i − f_j) + λ (f_i − μ)) f''`, has either sign; without it the preconditioner
//! stays negative). In log odds `f' = 1` and the curvature is exact. The energy is then not concave
//! in `u`: each M-step still only has to increase `Q_MAP`, which Algorithm 7 guarantees.

use rayon::prelude::*;

pub use crate::types::{HmmMrfParams, hmm_mrf_space};

/// `ln σ(x)` and `ln(1 − σ(x))` without overflow.
pub fn log_sigmoids(x: f64) -> (f64, f64) {
    // ln σ(x) = −ln(1 + e^{−x}); ln(1 − σ(x)) = ln σ(−x).
    let ls = |x: f64| {
        if x >= 0.0 {
            -(-x).exp().ln_1p()
        } else {
            x - x.exp().ln_1p()
        }
    };
    (ls(x), ls(-x))
}

/// `σ(x)` without overflow.
pub fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// The 8-neighbourhood `(dc, dk, diagonal)` in the shader's order: axial first; indices 0, 2, 4, 5
/// (right, up, up-right, up-left) are the half stencil that counts each pair once.
pub const NEIGHBOURS: [(isize, isize, bool); 8] = [
    (1, 0, false),
    (-1, 0, false),
    (0, 1, false),
    (0, -1, false),
    (1, 1, true),
    (-1, 1, true),
    (1, -1, true),
    (-1, -1, true),
];

/// The half stencil: indices into [`NEIGHBOURS`].
pub const HALF_STENCIL: [usize; 4] = [0, 2, 4, 5];

/// Neighbour `m` of cell `i` and its pair weight, if inside the grid.
pub fn neighbour(p: &HmmMrfParams, i: usize, m: usize) -> Option<(usize, f64)> {
    let (w, h) = (p.width as isize, p.height as isize);
    let (c, k) = ((i as isize) % w, (i as isize) / w);
    let (dc, dk, diag) = NEIGHBOURS[m];
    let (c2, k2) = (c + dc, k + dk);
    ((0..w).contains(&c2) && (0..h).contains(&k2))
        .then(|| ((k2 * w + c2) as usize, if diag { p.w_diag } else { 1.0 }))
}

/// Largest component of the ascent direction, in log odds: a per-cell trust region.
///
/// Why: one line search scales every cell's step by the same `α`. In the prob-space variant the
/// Gauss–Newton curvature of a cell without data vanishes with `σ(1 − σ)`, its Newton step in log
/// odds grows as `1/σ`, and a few such cells held `α` so small that cells with data stalled (a
/// sparsely observed free cell stuck at p01 = 0.053 with ∂F/∂p01 = −24 for 90 EM iterations,
/// measured). In log odds Newton steps are O(1) and the cap rarely binds. Every component keeps
/// the sign of its gradient, so `d` stays an ascent direction.
pub const MAX_STEP: f64 = 4.0;

/// The preconditioned ascent direction `d = g ⊘ |h|` of a gradient record, each component clamped
/// to `±MAX_STEP`; 0 where the curvature is 0 (a zeroed record, before the first gradient).
pub fn direction(g: &[f64; 4]) -> [f64; 2] {
    let d = |g: f64, h: f64| {
        if h == 0.0 {
            0.0
        } else {
            (g / h.abs()).clamp(-MAX_STEP, MAX_STEP)
        }
    };
    [d(g[0], g[2]), d(g[1], g[3])]
}

/// The prior's variable `f(x)` for a log-odds parameter `x` (`x` itself, or `σ(x)` in the
/// `prob-space` variant).
pub fn prior_value(p: &HmmMrfParams, x: f64) -> f64 {
    if p.space == hmm_mrf_space::PROB {
        sigmoid(x)
    } else {
        x
    }
}

/// One invocation of the shader: the gradient record of cell `i`.
pub fn hmm_mrf_grad_main(p: &HmmMrfParams, n: &[[f64; 4]], uv: &[[f64; 2]], i: usize) -> [f64; 4] {
    let f = |x: [f64; 2]| [prior_value(p, x[0]), prior_value(p, x[1])];
    let fi = f(uv[i]);
    let (mut su, mut sv, mut sw) = (0.0, 0.0, 0.0);
    for m in 0..8 {
        if let Some((j, wt)) = neighbour(p, i, m) {
            let fj = f(uv[j]);
            su += wt * (fi[0] - fj[0]);
            sv += wt * (fi[1] - fj[1]);
            sw += wt;
        }
    }
    let [n00, n01, n10, n11] = n[i];
    let [u, v] = uv[i];
    let (s_u, s_v) = (sigmoid(u), sigmoid(v));
    // f'(x): 1 in log odds, σ(1 − σ) on probabilities.
    let (du, dv) = if p.space == hmm_mrf_space::PROB {
        (s_u * (1.0 - s_u), s_v * (1.0 - s_v))
    } else {
        (1.0, 1.0)
    };
    let h_prior = 2.0 * p.beta * sw + p.lambda;
    [
        n01 - (n00 + n01) * s_u - (2.0 * p.beta * su + p.lambda * (fi[0] - p.mu_u)) * du,
        n10 - (n10 + n11) * s_v - (2.0 * p.beta * sv + p.lambda * (fi[1] - p.mu_v)) * dv,
        -(n00 + n01) * s_u * (1.0 - s_u) - h_prior * du * du,
        -(n10 + n11) * s_v * (1.0 - s_v) - h_prior * dv * dv,
    ]
}

/// The gradient record of every cell (`p.n_cells`) into `grad`.
pub fn hmm_mrf_grad(p: &HmmMrfParams, n: &[[f64; 4]], uv: &[[f64; 2]], grad: &mut [[f64; 4]]) {
    grad[..p.n_cells as usize]
        .par_iter_mut()
        .enumerate()
        .for_each(|(i, g)| *g = hmm_mrf_grad_main(p, n, uv, i));
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::hmm_mrf_objective::q_map;
    use crate::rng::SplitMix64;

    /// A random problem: prior, counts (30 % of cells unobserved), parameters.
    /// Seeds 2, 3 (mod 4) use the `prob-space` variant; odd seeds the second order.
    pub(crate) fn random_problem(
        seed: u64,
        w: usize,
        h: usize,
    ) -> (HmmMrfParams, Vec<[f64; 4]>, Vec<[f64; 2]>) {
        let mut rng = SplitMix64::new(seed);
        let prob = seed % 4 >= 2;
        let mu = if prob { 0.05 } else { (0.05f64 / 0.95).ln() };
        let p = HmmMrfParams {
            width: w as u32,
            height: h as u32,
            n_cells: (w * h) as u32,
            space: if prob {
                hmm_mrf_space::PROB
            } else {
                hmm_mrf_space::LOGIT
            },
            beta: rng.range(0.1, 3.0),
            lambda: 1e-4,
            mu_u: mu,
            mu_v: mu,
            w_diag: if seed.is_multiple_of(2) { 0.0 } else { 0.5 },
            ..HmmMrfParams::default()
        };
        let n = (0..w * h)
            .map(|_| {
                if rng.uniform() < 0.3 {
                    [0.0; 4]
                } else {
                    [
                        rng.range(0.0, 50.0),
                        rng.range(0.0, 5.0),
                        rng.range(0.0, 5.0),
                        rng.range(0.0, 50.0),
                    ]
                }
            })
            .collect();
        let uv = (0..w * h)
            .map(|_| [rng.range(-8.0, 3.0), rng.range(-8.0, 3.0)])
            .collect();
        (p, n, uv)
    }

    pub(crate) fn grad_of(p: &HmmMrfParams, n: &[[f64; 4]], uv: &[[f64; 2]]) -> Vec<[f64; 4]> {
        let mut g = vec![[0.0; 4]; uv.len()];
        hmm_mrf_grad(p, n, uv, &mut g);
        g
    }

    #[test]
    fn gradient_matches_finite_differences() {
        for seed in 0..8 {
            let (p, n, mut uv) = random_problem(seed, 13, 7);
            let g = grad_of(&p, &n, &uv);
            for i in [0usize, 6, 13, 45, 90] {
                for which in 0..2 {
                    let x0 = uv[i][which];
                    let mut at = |d: f64| {
                        uv[i][which] = x0 + d;
                        let f = q_map(&p, &n, &uv);
                        uv[i][which] = x0;
                        f
                    };
                    let eps = 1e-5;
                    let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                    let an = g[i][which];
                    assert!(
                        (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                        "seed {seed} cell {i} param {which}: analytic {an} vs finite difference {fd}"
                    );
                    // The diagonal curvature against the second difference (a wider step: rounding
                    // in f over eps² would swamp a 1e-5 one). Exact in log odds; on probabilities
                    // the Gauss–Newton term, checked against its own formula below.
                    let e2 = 1e-3;
                    let fd2 = (at(e2) - 2.0 * at(0.0) + at(-e2)) / (e2 * e2);
                    let h = g[i][2 + which];
                    if p.space == hmm_mrf_space::LOGIT {
                        assert!(
                            (fd2 - h).abs() <= 1e-3 * (1.0 + h.abs()),
                            "seed {seed} cell {i} param {which}: curvature {h} vs {fd2}"
                        );
                    } else {
                        let s = sigmoid(x0);
                        let nn = if which == 0 {
                            n[i][0] + n[i][1]
                        } else {
                            n[i][2] + n[i][3]
                        };
                        let sw: f64 = (0..8)
                            .filter_map(|m| neighbour(&p, i, m))
                            .map(|(_, w)| w)
                            .sum();
                        let gn = -nn * s * (1.0 - s)
                            - (2.0 * p.beta * sw + p.lambda) * (s * (1.0 - s)).powi(2);
                        assert!(
                            (gn - h).abs() <= 1e-12 * (1.0 + h.abs()),
                            "seed {seed} cell {i}: {h} vs {gn}"
                        );
                        assert!(h < 0.0);
                    }
                }
            }
        }
    }

    #[test]
    fn log_sigmoids_and_direction_edge_cases() {
        for x in [-800.0, -40.0, -1.0, 0.0, 1e-9, 2.5, 40.0, 800.0] {
            let (l, l1) = log_sigmoids(x);
            assert!(
                l.is_finite() && l1.is_finite() && l <= 0.0 && l1 <= 0.0,
                "{x}"
            );
            assert!((l - l1 - x).abs() <= 1e-12 * x.abs().max(1.0), "{x}");
            let s = sigmoid(x);
            assert!((0.0..=1.0).contains(&s));
        }
        assert_eq!(direction(&[1.0, -2.0, 0.0, -4.0]), [0.0, -0.5]);
        assert_eq!(direction(&[1.0, -2.0, -0.01, -0.1]), [MAX_STEP, -MAX_STEP]);
    }
}
