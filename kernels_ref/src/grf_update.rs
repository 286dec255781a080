//! CPU reference of `shaders/grf_update.wgsl`: the recursive, inversion-free Gaussian-process update
//! (docs/methods.md E.3) of every local map, in f64.
//!
//! E.3 conditions the prior `(m, S)` over all points `P` of a local map on one observation at a time:
//! `v = S[:, a_k]`, `q = S[a_k, a_k] + σ_k²`, `m += v (y_k − m[a_k]) / q`, `S −= v vᵀ / q`. The outputs
//! are the mean and the variance `diag S` of the test points, so only two parts of `S` are ever read:
//! the rows of training points not yet conditioned on (the future `v`s) and the test points' diagonal.
//! This kernel keeps exactly those — `R = S[train, P]`, `n_train × n_points`, and `var = diag S` — and
//! applies the same rank-1 downdates to them, so it is E.3 exactly, in `O(M·|P|)` memory instead of
//! `O(|P|²)`. Training point `k`'s own row is final once `k` is processed (its later entries are never
//! read), which is why the downdate at step `k` touches rows `k+1..M` only.
//!
//! Cost per tile: `Σ_k 2 (M − k)·|P| + 4|P| ≈ M²|P|` flops for `M` observations.

use rayon::prelude::*;

use crate::types::{GrfParams, GrfTile, grf_kernel};

/// The covariance `C(d)` of `p.kernel` between two points (cell units).
pub fn grf_covariance(p: &GrfParams, a: [f32; 2], b: [f32; 2]) -> f64 {
    let (dx, dy) = ((a[0] - b[0]) as f64, (a[1] - b[1]) as f64);
    let (ell, sf2) = (p.ell as f64, p.sf2 as f64);
    match p.kernel {
        grf_kernel::OU => sf2 * (-(dx * dx + dy * dy).sqrt() / ell).exp(),
        grf_kernel::TRIANGLE => sf2 * (1.0 - (dx * dx + dy * dy).sqrt() / ell).max(0.0),
        grf_kernel::TENSOR_TRIANGLE => {
            sf2 * (1.0 - dx.abs() / ell).max(0.0) * (1.0 - dy.abs() / ell).max(0.0)
        }
        grf_kernel::WENDLAND => {
            let r = (dx * dx + dy * dy).sqrt() / ell;
            let t = (1.0 - r).max(0.0);
            sf2 * t * t * t * t * (4.0 * r + 1.0)
        }
        _ => sf2 * (-(dx * dx + dy * dy) / (2.0 * ell * ell)).exp(),
    }
}

/// Run the recursion of every tile; writes `mean` and `var` of each tile's test points (indexed like
/// `points`). `obs[i] = (y_i, σ_i²)` for training points. Variances are clamped at 0.
pub fn grf_update(
    p: &GrfParams,
    tiles: &[GrfTile],
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
    mean: &mut [f32],
    var: &mut [f32],
) {
    let tiles = &tiles[..(p.n_tiles as usize).min(tiles.len())];
    let results: Vec<(usize, Vec<f64>, Vec<f64>)> = tiles
        .par_iter()
        .map(|t| {
            let (m, v) = grf_update_main(p, t, points, obs);
            (t.point0 as usize, m, v)
        })
        .collect();
    for (t, (point0, m, v)) in tiles.iter().zip(results) {
        let first = point0 + t.n_train as usize;
        for (j, (mj, vj)) in m.iter().zip(&v).enumerate() {
            mean[first + j] = *mj as f32;
            var[first + j] = vj.max(0.0) as f32;
        }
    }
}

/// The prior of one tile, shared by both backends (the GPU host uploads it): the training rows
/// `R₀ = C(train, P)` (row-major, `n_train × n_points`) and `C(s, s)` of every point.
pub fn grf_prior(p: &GrfParams, t: &GrfTile, points: &[[f32; 2]]) -> (Vec<f64>, Vec<f64>) {
    let (m_train, n) = (t.n_train as usize, t.n_points as usize);
    let pts = &points[t.point0 as usize..t.point0 as usize + n];
    let r = (0..m_train * n)
        .map(|ix| grf_covariance(p, pts[ix / n], pts[ix % n]))
        .collect();
    (r, pts.iter().map(|&s| grf_covariance(p, s, s)).collect())
}

/// One tile (one workgroup on the GPU): the test points' posterior mean and variance, f64.
pub fn grf_update_main(
    p: &GrfParams,
    t: &GrfTile,
    points: &[[f32; 2]],
    obs: &[[f32; 2]],
) -> (Vec<f64>, Vec<f64>) {
    let (m_train, n) = (t.n_train as usize, t.n_points as usize);
    let obs = &obs[t.point0 as usize..t.point0 as usize + m_train];
    // Prior: R = C(train, P), m = μ₀, var = C(s, s).
    let (mut r, mut var) = grf_prior(p, t, points);
    let mut m = vec![p.mu0 as f64; n];
    let mut col = vec![0.0; m_train];
    for k in 0..m_train {
        let (y, s2) = (obs[k][0] as f64, obs[k][1] as f64);
        // Rounding can drive a conditioned variance below 0 (E.3: clamp it).
        let q = r[k * n + k].max(0.0) + s2;
        let e = y - m[k];
        // As the shader: rk·e/q and rk²/q, col/q·rk.
        // The column of k in the rows still to come, before they change.
        for i in k + 1..m_train {
            col[i] = r[i * n + k];
        }
        let (done, rest) = r.split_at_mut((k + 1) * n);
        let row = &done[k * n..];
        for j in 0..n {
            m[j] += row[j] * e / q;
            var[j] -= row[j] * row[j] / q;
        }
        for (i, ri) in rest.chunks_exact_mut(n).enumerate() {
            let c = col[k + 1 + i] / q;
            for (x, &rk) in ri.iter_mut().zip(row) {
                *x -= c * rk;
            }
        }
    }
    (m[m_train..].to_vec(), var[m_train..].to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_observation_is_the_textbook_update() {
        let p = GrfParams {
            n_tiles: 1,
            kernel: grf_kernel::SE,
            ell: 2.0,
            sf2: 1.5,
            mu0: 0.25,
            ..GrfParams::default()
        };
        let points = [[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]];
        let obs = [[2.0, 0.5]];
        let tile = GrfTile {
            point0: 0,
            n_train: 1,
            n_points: 3,
            scratch0: 0,
        };
        let (m, v) = grf_update_main(&p, &tile, &points, &obs);
        for (j, s) in points[1..].iter().enumerate() {
            let k = grf_covariance(&p, points[0], *s);
            let q = 1.5 + 0.5;
            assert!((m[j] - (0.25 + k * (2.0 - 0.25) / q)).abs() < 1e-12);
            assert!((v[j] - (1.5 - k * k / q)).abs() < 1e-12);
        }
    }
}
