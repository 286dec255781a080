//! CPU reference of `shaders/hmm_mrf_objective.wgsl`: one line-search evaluation of `hmm-mrf`'s
//! M-step — the terms of `Q_MAP` (see [`crate::hmm_mrf_grad`]) at `θ + α d`, `d = g ⊘ |h|` the
//! preconditioned direction of the last gradient records, with the E-step's log-likelihoods and the
//! largest gradient component — and Algorithm 7's line search (docs/methods.md G.4) that consumes
//! those evaluations.

use rayon::prelude::*;

use crate::hmm_mrf_grad::{HALF_STENCIL, direction, log_sigmoids, neighbour, prior_value};
use crate::ordered::{ROWS, ordered_fold};
use crate::types::HmmMrfParams;

/// One invocation: `[data_i, prior_i, loglik_i, max(|g_u|, |g_v|)]` of cell `i` at `θ + α d`, the
/// pairs of the half stencil counted by their lower-left cell.
pub fn hmm_mrf_objective_main(
    p: &HmmMrfParams,
    n: &[[f64; 4]],
    loglik: &[f64],
    uv: &[[f64; 2]],
    grad: &[[f64; 4]],
    i: usize,
) -> [f64; 4] {
    let moved = |j: usize| {
        let d = direction(&grad[j]);
        [uv[j][0] + p.alpha * d[0], uv[j][1] + p.alpha * d[1]]
    };
    let x = moved(i);
    let (lu, lu1) = log_sigmoids(x[0]);
    let (lv, lv1) = log_sigmoids(x[1]);
    let [n00, n01, n10, n11] = n[i];
    let data = n01 * lu + n00 * lu1 + n10 * lv + n11 * lv1;
    let f = |x: [f64; 2]| [prior_value(p, x[0]), prior_value(p, x[1])];
    let fx = f(x);
    let mut pairs = 0.0;
    for m in HALF_STENCIL {
        if let Some((j, wt)) = neighbour(p, i, m) {
            let fy = f(moved(j));
            pairs += wt * ((fx[0] - fy[0]).powi(2) + (fx[1] - fy[1]).powi(2));
        }
    }
    let prior =
        -0.5 * p.lambda * ((fx[0] - p.mu_u).powi(2) + (fx[1] - p.mu_v).powi(2)) - p.beta * pairs;
    [
        data,
        prior,
        loglik[i],
        grad[i][0].abs().max(grad[i][1].abs()),
    ]
}

/// `[Σ data, Σ prior, Σ loglik, max |g|]` over every cell: `Q_MAP(θ + α d)` is `data + prior`;
/// at `α = 0` after an E-step, the log posterior `F` is `loglik + prior`. The same sums as
/// [`hmm_mrf_objective_main`] over all cells, organised for a CPU: the moved parameters are
/// computed once per cell (the shader recomputes its neighbours'), rows in parallel.
pub fn hmm_mrf_objective(
    p: &HmmMrfParams,
    n: &[[f64; 4]],
    loglik: &[f64],
    uv: &[[f64; 2]],
    grad: &[[f64; 4]],
) -> [f64; 4] {
    let cells = p.n_cells as usize;
    let w = p.width as usize;
    let moved: Vec<[f64; 2]> = (0..cells)
        .into_par_iter()
        .map(|j| {
            let d = direction(&grad[j]);
            [uv[j][0] + p.alpha * d[0], uv[j][1] + p.alpha * d[1]]
        })
        .collect();
    // The prior's variables at the moved point (the moved parameters themselves in log odds).
    let prior_at: Vec<[f64; 2]> = if p.space == crate::types::hmm_mrf_space::PROB {
        moved
            .par_iter()
            .map(|x| [prior_value(p, x[0]), prior_value(p, x[1])])
            .collect()
    } else {
        Vec::new()
    };
    let fv = |i: usize| {
        if prior_at.is_empty() {
            moved[i]
        } else {
            prior_at[i]
        }
    };
    let sq = |x: [f64; 2], y: [f64; 2]| (x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2);
    let rows = (0..p.height as usize).into_par_iter().map(|k| {
        let mut acc = [0.0; 4];
        for c in 0..w {
            let i = k * w + c;
            let x = moved[i];
            let (lu, lu1) = log_sigmoids(x[0]);
            let (lv, lv1) = log_sigmoids(x[1]);
            let [n00, n01, n10, n11] = n[i];
            acc[0] += n01 * lu + n00 * lu1 + n10 * lv + n11 * lv1;
            // The half stencil: right, up, up-right, up-left.
            let fx = fv(i);
            let mut pairs = 0.0;
            if c + 1 < w {
                pairs += sq(fx, fv(i + 1));
            }
            if k + 1 < p.height as usize {
                pairs += sq(fx, fv(i + w));
                if p.w_diag != 0.0 {
                    let mut diag = 0.0;
                    if c + 1 < w {
                        diag += sq(fx, fv(i + w + 1));
                    }
                    if c > 0 {
                        diag += sq(fx, fv(i + w - 1));
                    }
                    pairs += p.w_diag * diag;
                }
            }
            acc[1] += -0.5 * p.lambda * ((fx[0] - p.mu_u).powi(2) + (fx[1] - p.mu_v).powi(2))
                - p.beta * pairs;
            acc[2] += loglik[i];
            acc[3] = acc[3].max(grad[i][0].abs().max(grad[i][1].abs()));
        }
        acc
    });
    ordered_fold(rows, ROWS, [0.0; 4], |a, b| {
        [a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3].max(b[3])]
    })
}

/// `Q_MAP(θ)` itself (`α = 0`): the finite-difference tests' oracle.
pub fn q_map(p: &HmmMrfParams, n: &[[f64; 4]], uv: &[[f64; 2]]) -> f64 {
    let zeros = vec![0.0; uv.len()];
    let grad = vec![[0.0; 4]; uv.len()];
    let p = HmmMrfParams { alpha: 0.0, ..*p };
    let [data, prior, ..] = hmm_mrf_objective(&p, n, &zeros, uv, &grad);
    data + prior
}

/// Algorithm 7 (G.4), minimisation form: expand from `x0` by doubling steps while `f` improves, then
/// contract by halving, trying both sides. Returns `(x, f(x), evaluations)`; `f(x) ≤ f(x0)` always.
pub fn line_search(
    mut f: impl FnMut(f64) -> f64,
    x0: f64,
    step: f64,
    max_eval: usize,
) -> (f64, f64, usize) {
    let tol = 1e-8 * step.abs().max(1.0);
    let (mut x, mut fx) = (x0, f(x0));
    let mut evals = 1;
    let mut h = step;
    let mut eval = |x: f64, evals: &mut usize| {
        *evals += 1;
        f(x)
    };
    let mut expand = true;
    let mut fxh = eval(x + h, &mut evals);
    if fxh >= fx {
        h = -h;
        fxh = eval(x + h, &mut evals);
        expand = fxh < fx;
    }
    if expand {
        while fxh < fx && evals < max_eval {
            x += h;
            fx = fxh;
            h *= 2.0;
            fxh = eval(x + h, &mut evals);
        }
    }
    while h.abs() > tol && evals < max_eval {
        h /= 2.0;
        let fp = eval(x + h, &mut evals);
        if fp < fx {
            x += h;
            fx = fp;
            continue;
        }
        let fm = eval(x - h, &mut evals);
        if fm < fx {
            x -= h;
            fx = fm;
        }
    }
    (x, fx, evals)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hmm_mrf_grad::tests::{grad_of, random_problem};
    use crate::hmm_mrf_step::hmm_mrf_step;
    use crate::rng::SplitMix64;

    #[test]
    fn line_search_never_worsens_and_finds_a_quadratic_minimum() {
        let mut rng = SplitMix64::new(3);
        for _ in 0..200 {
            let (c, s) = (rng.range(-10.0, 10.0), rng.range(0.1, 5.0));
            let x0 = rng.range(-10.0, 10.0);
            let step = rng.range(0.01, 3.0);
            let (x, fx, evals) = line_search(|x| s * (x - c).powi(2), x0, step, 100);
            assert!(fx <= s * (x0 - c).powi(2));
            assert!(evals <= 101);
            assert!(
                (x - c).abs() < 1e-3,
                "minimum at {c}, found {x} ({evals} evaluations)"
            );
        }
        // A bumpy function: never worse than the start.
        for _ in 0..200 {
            let x0 = rng.range(-10.0, 10.0);
            let f = |x: f64| (3.0 * x).sin() + 0.1 * x * x;
            let (_, fx, _) = line_search(f, x0, rng.range(0.01, 3.0), 100);
            assert!(fx <= f(x0));
        }
    }

    #[test]
    fn the_batch_sums_equal_the_per_invocation_terms() {
        for seed in 0..4 {
            let (p, n, uv) = random_problem(seed, 23, 13);
            let grad = grad_of(&p, &n, &uv);
            let ll: Vec<f64> = (0..uv.len()).map(|i| -(i as f64)).collect();
            let p = HmmMrfParams { alpha: 0.6, ..p };
            let batch = hmm_mrf_objective(&p, &n, &ll, &uv, &grad);
            let mut each = [0.0; 4];
            for i in 0..uv.len() {
                let o = hmm_mrf_objective_main(&p, &n, &ll, &uv, &grad, i);
                for q in 0..3 {
                    each[q] += o[q];
                }
                each[3] = f64::max(each[3], o[3]);
            }
            for q in 0..4 {
                assert!(
                    (batch[q] - each[q]).abs() <= 1e-10 * each[q].abs().max(1.0),
                    "{batch:?} {each:?}"
                );
            }
        }
    }

    #[test]
    fn objective_along_the_direction_is_q_map_of_the_moved_parameters() {
        // Seed 4: log odds; seed 6: the prob-space variant.
        for (seed, alpha) in [4, 6]
            .into_iter()
            .flat_map(|s| [(s, 0.0), (s, 0.3), (s, -1.7)])
        {
            let (p, n, uv) = random_problem(seed, 19, 9);
            let grad = grad_of(&p, &n, &uv);
            let ll = vec![0.0; uv.len()];
            let p = HmmMrfParams { alpha, ..p };
            let [data, prior, _, gmax] = hmm_mrf_objective(&p, &n, &ll, &uv, &grad);
            let mut moved = uv.clone();
            hmm_mrf_step(&p, &grad, &mut moved);
            let q = q_map(&p, &n, &moved);
            assert!((data + prior - q).abs() <= 1e-10 * q.abs(), "α {alpha}");
            let g = grad
                .iter()
                .map(|g| g[0].abs().max(g[1].abs()))
                .fold(0.0, f64::max);
            assert_eq!(gmax, g);
        }
    }

    #[test]
    fn a_preconditioned_ascent_step_with_the_line_search_increases_q_map() {
        for seed in 0..6 {
            let (p, n, mut uv) = random_problem(seed, 17, 11);
            let ll = vec![0.0; uv.len()];
            let mut q = q_map(&p, &n, &uv);
            for _ in 0..10 {
                let grad = grad_of(&p, &n, &uv);
                let phi = |alpha: f64| {
                    let [d, pr, ..] =
                        hmm_mrf_objective(&HmmMrfParams { alpha, ..p }, &n, &ll, &uv, &grad);
                    -(d + pr)
                };
                let (a, fa, _) = line_search(phi, 0.0, 1.0, 100);
                assert!(-fa >= q, "seed {seed}: Q_MAP fell from {q} to {}", -fa);
                hmm_mrf_step(&HmmMrfParams { alpha: a, ..p }, &grad, &mut uv);
                q = -fa;
            }
        }
    }
}
