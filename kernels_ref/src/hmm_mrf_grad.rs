//! CPU reference of the M-step of `hmm-mrf` (ALGORITHMS.md §G, the thesis's Algorithm 5): the MAP
//! objective over the log-odds transition maps `u = logit(p01)`, `v = logit(p10)` with a Gaussian
//! MRF prior, its gradient and diagonal curvature (G.2), and the derivative-free line search of
//! Algorithm 7 (G.4). The GPU kernel of the same name (a stencil over the parameter grid plus the
//! per-cell Q terms) is still to come; this is its oracle, with a finite-difference test.
//!
//! `Q_MAP(u, v) = Σ_i Q_i(u_i, v_i) − β Σ_{pairs} w_ij [(u_i − u_j)² + (v_i − v_j)²]
//!                − (λ/2) Σ_i [(u_i − μ_u)² + (v_i − μ_v)²]`,
//! `Q_i = N01 ln σ(u) + N00 ln(1 − σ(u)) + N10 ln σ(v) + N11 ln(1 − σ(v))` with the expected
//! transition counts `N` of the E-step (`hmm_em`'s statistics; zero for unobserved cells, which then
//! enter only through the prior). Pairs: the 4-neighbourhood with weight 1, plus the diagonals with
//! weight `w_diag` for the second order.

use rayon::prelude::*;

/// The prior and grid of one `hmm-mrf` M-step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MrfPrior {
    /// Grid width (cells).
    pub width: usize,
    /// Grid height (cells).
    pub height: usize,
    /// Coupling β.
    pub beta: f64,
    /// Weak prior precision λ towards (μ_u, μ_v).
    pub lambda: f64,
    /// Prior mean of `u`.
    pub mu_u: f64,
    /// Prior mean of `v`.
    pub mu_v: f64,
    /// Diagonal pair weight (0: first order).
    pub w_diag: f64,
}

/// `ln σ(x)` and `ln(1 − σ(x))` without overflow.
fn log_sigmoids(x: f64) -> (f64, f64) {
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

fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// Neighbour offsets `(dc, dk, weight)` counted once per pair (right, up, and the two upward
/// diagonals).
fn half_stencil(p: &MrfPrior) -> Vec<(isize, isize, f64)> {
    let mut s = vec![(1, 0, 1.0), (0, 1, 1.0)];
    if p.w_diag > 0.0 {
        s.push((1, 1, p.w_diag));
        s.push((-1, 1, p.w_diag));
    }
    s
}

/// `Q_MAP(u, v)` for expected counts `n[i] = [N00, N01, N10, N11]`.
pub fn hmm_mrf_objective(p: &MrfPrior, n: &[[f64; 4]], u: &[f64], v: &[f64]) -> f64 {
    let data: f64 = (0..n.len())
        .into_par_iter()
        .map(|i| {
            let (lu, lu1) = log_sigmoids(u[i]);
            let (lv, lv1) = log_sigmoids(v[i]);
            let [n00, n01, n10, n11] = n[i];
            n01 * lu + n00 * lu1 + n10 * lv + n11 * lv1
                - 0.5 * p.lambda * ((u[i] - p.mu_u).powi(2) + (v[i] - p.mu_v).powi(2))
        })
        .sum();
    let stencil = half_stencil(p);
    let (w, h) = (p.width as isize, p.height as isize);
    let pairs: f64 = (0..h)
        .into_par_iter()
        .map(|k| {
            let mut s = 0.0;
            for c in 0..w {
                let i = (k * w + c) as usize;
                for &(dc, dk, wt) in &stencil {
                    let (c2, k2) = (c + dc, k + dk);
                    if (0..w).contains(&c2) && (0..h).contains(&k2) {
                        let j = (k2 * w + c2) as usize;
                        s += wt * ((u[i] - u[j]).powi(2) + (v[i] - v[j]).powi(2));
                    }
                }
            }
            s
        })
        .sum();
    data - p.beta * pairs
}

/// Gradient of [`hmm_mrf_objective`] and its diagonal curvature: `(g_u, g_v, h_u, h_v)` per cell
/// (one invocation per cell in the shader to come).
pub fn hmm_mrf_grad(p: &MrfPrior, n: &[[f64; 4]], u: &[f64], v: &[f64]) -> Vec<[f64; 4]> {
    let (w, h) = (p.width as isize, p.height as isize);
    let mut full: Vec<(isize, isize, f64)> =
        vec![(1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0)];
    if p.w_diag > 0.0 {
        for (dc, dk) in [(1, 1), (-1, 1), (1, -1), (-1, -1)] {
            full.push((dc, dk, p.w_diag));
        }
    }
    (0..n.len())
        .into_par_iter()
        .map(|i| {
            let (c, k) = ((i as isize) % w, (i as isize) / w);
            let (mut su, mut sv, mut sw) = (0.0, 0.0, 0.0);
            for &(dc, dk, wt) in &full {
                let (c2, k2) = (c + dc, k + dk);
                if (0..w).contains(&c2) && (0..h).contains(&k2) {
                    let j = (k2 * w + c2) as usize;
                    su += wt * (u[i] - u[j]);
                    sv += wt * (v[i] - v[j]);
                    sw += wt;
                }
            }
            let [n00, n01, n10, n11] = n[i];
            let (su_, sv_) = (sigmoid(u[i]), sigmoid(v[i]));
            [
                n01 - (n00 + n01) * su_ - 2.0 * p.beta * su - p.lambda * (u[i] - p.mu_u),
                n10 - (n10 + n11) * sv_ - 2.0 * p.beta * sv - p.lambda * (v[i] - p.mu_v),
                -(n00 + n01) * su_ * (1.0 - su_) - 2.0 * p.beta * sw - p.lambda,
                -(n10 + n11) * sv_ * (1.0 - sv_) - 2.0 * p.beta * sw - p.lambda,
            ]
        })
        .collect()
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
    use crate::rng::SplitMix64;

    fn random_problem(
        seed: u64,
        w: usize,
        h: usize,
    ) -> (MrfPrior, Vec<[f64; 4]>, Vec<f64>, Vec<f64>) {
        let mut rng = SplitMix64::new(seed);
        let p = MrfPrior {
            width: w,
            height: h,
            beta: rng.range(0.1, 3.0),
            lambda: 1e-4,
            mu_u: (0.05f64 / 0.95).ln(),
            mu_v: (0.05f64 / 0.95).ln(),
            w_diag: if seed.is_multiple_of(2) { 0.0 } else { 0.5 },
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
        let u = (0..w * h).map(|_| rng.range(-8.0, 3.0)).collect();
        let v = (0..w * h).map(|_| rng.range(-8.0, 3.0)).collect();
        (p, n, u, v)
    }

    #[test]
    fn gradient_matches_finite_differences() {
        for seed in 0..6 {
            let (p, n, mut u, mut v) = random_problem(seed, 13, 7);
            let g = hmm_mrf_grad(&p, &n, &u, &v);
            let eps = 1e-5;
            for i in [0usize, 6, 13, 45, 90] {
                for which in 0..2 {
                    let x = if which == 0 { &mut u } else { &mut v };
                    let x0 = x[i];
                    x[i] = x0 + eps;
                    let fp = hmm_mrf_objective(&p, &n, &u, &v);
                    let x = if which == 0 { &mut u } else { &mut v };
                    x[i] = x0 - eps;
                    let fm = hmm_mrf_objective(&p, &n, &u, &v);
                    let x = if which == 0 { &mut u } else { &mut v };
                    x[i] = x0;
                    let fd = (fp - fm) / (2.0 * eps);
                    let an = g[i][which];
                    assert!(
                        (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                        "seed {seed} cell {i} param {which}: analytic {an} vs finite difference {fd}"
                    );
                    // And the diagonal curvature against the second difference (a wider step:
                    // rounding in f over eps² would swamp a 1e-5 one).
                    let e2 = 1e-3;
                    let at = |u: &mut Vec<f64>, v: &mut Vec<f64>, d: f64| {
                        let x = if which == 0 { &mut *u } else { &mut *v };
                        x[i] = x0 + d;
                        let f = hmm_mrf_objective(&p, &n, u, v);
                        let x = if which == 0 { &mut *u } else { &mut *v };
                        x[i] = x0;
                        f
                    };
                    let (fp2, f0, fm2) = (
                        at(&mut u, &mut v, e2),
                        at(&mut u, &mut v, 0.0),
                        at(&mut u, &mut v, -e2),
                    );
                    let fd2 = (fp2 - 2.0 * f0 + fm2) / (e2 * e2);
                    let h = g[i][2 + which];
                    assert!(
                        (fd2 - h).abs() <= 1e-3 * (1.0 + h.abs()),
                        "seed {seed} cell {i} param {which}: curvature {h} vs {fd2}"
                    );
                }
            }
        }
    }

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
    fn a_preconditioned_ascent_step_with_the_line_search_increases_q_map() {
        for seed in 0..6 {
            let (p, n, mut u, mut v) = random_problem(seed, 17, 11);
            let mut q = hmm_mrf_objective(&p, &n, &u, &v);
            for _ in 0..10 {
                let g = hmm_mrf_grad(&p, &n, &u, &v);
                let du: Vec<f64> = g.iter().map(|g| g[0] / g[2].abs()).collect();
                let dv: Vec<f64> = g.iter().map(|g| g[1] / g[3].abs()).collect();
                let phi = |a: f64| {
                    let uu: Vec<f64> = u.iter().zip(&du).map(|(x, d)| x + a * d).collect();
                    let vv: Vec<f64> = v.iter().zip(&dv).map(|(x, d)| x + a * d).collect();
                    -hmm_mrf_objective(&p, &n, &uu, &vv)
                };
                let (a, fa, _) = line_search(phi, 0.0, 1.0, 100);
                assert!(-fa >= q, "seed {seed}: Q_MAP fell from {q} to {}", -fa);
                u.iter_mut().zip(&du).for_each(|(x, d)| *x += a * d);
                v.iter_mut().zip(&dv).for_each(|(x, d)| *x += a * d);
                q = -fa;
            }
        }
    }
}
