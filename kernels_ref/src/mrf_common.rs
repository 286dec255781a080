//! The stencil shared by the MRF kernels: neighbour sums of `x` around cells, with free boundary.

use crate::types::MrfParams;

/// `(Σ_j w_ij x_j, Σ_j w_ij)` over the in-grid neighbours of band-local cell `(col, k)`.
/// `x` has the halo layout of [`MrfParams`] (row `k` at `(k + 1)·width`). This is the definition;
/// [`for_row`] computes the same sums fast for a whole row.
#[inline]
pub fn neighbour_sum<T: Copy + Into<f64>>(p: &MrfParams, x: &[T], col: u32, k: u32) -> (f64, f64) {
    let w = p.width as i64;
    let row = (p.row0 + k) as i64;
    let col = col as i64;
    let mut s = 0.0;
    let mut ws = 0.0;
    for dy in -1i64..=1 {
        let r = row + dy;
        if r < 0 || r >= p.height as i64 {
            continue;
        }
        for dx in -1i64..=1 {
            if dx == 0 && dy == 0 {
                continue;
            }
            let c = col + dx;
            if c < 0 || c >= w {
                continue;
            }
            let wij = if dx != 0 && dy != 0 {
                p.w_diag as f64
            } else {
                1.0
            };
            if wij == 0.0 {
                continue;
            }
            let ix = ((k as i64 + 1 + dy) * w + c) as usize;
            s += wij * x[ix].into();
            ws += wij;
        }
    }
    (s, ws)
}

/// Call `f(col, Σ_j w_ij x_j, Σ_j w_ij)` for columns `start, start + step, …` of band-local row `k`,
/// with the same sums as [`neighbour_sum`] (same order of additions is not needed: the CPU path is
/// f64 and the GPU path is compared with a tolerance). Interior columns take a branch-free path.
#[inline]
pub fn for_row(
    p: &MrfParams,
    x: &[f64],
    k: u32,
    start: u32,
    step: u32,
    mut f: impl FnMut(u32, f64, f64),
) {
    let w = p.width as usize;
    let row = p.row0 + k;
    let has_up = row + 1 < p.height;
    let has_down = row > 0;
    let base = (k as usize + 1) * w;
    let mid = &x[base..base + w];
    let up = has_up.then(|| &x[base + w..base + 2 * w]);
    let down = has_down.then(|| &x[base - w..base]);
    let wd = p.w_diag as f64;
    let mut col = start as usize;
    while col < w {
        if col == 0 || col + 1 == w {
            let (s, ws) = neighbour_sum(p, x, col as u32, k);
            f(col as u32, s, ws);
        } else {
            let mut s = mid[col - 1] + mid[col + 1];
            let mut ws = 2.0;
            for r in [up, down].into_iter().flatten() {
                s += r[col] + wd * (r[col - 1] + r[col + 1]);
                ws += 1.0 + 2.0 * wd;
            }
            f(col as u32, s, ws);
        }
        col += step as usize;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    #[test]
    fn for_row_equals_the_definition() {
        let mut rng = SplitMix64::new(3);
        for (w, h, row0, rows, wd) in [
            (1, 1, 0, 1, 1.0),
            (2, 3, 0, 3, 0.5),
            (7, 5, 1, 3, 1.0),
            (9, 4, 0, 4, 0.0),
        ] {
            let p = MrfParams {
                width: w,
                height: h,
                row0,
                rows,
                colour: 0,
                omega: 1.0,
                coupling: 1.0,
                w_diag: wd,
            };
            let x: Vec<f64> = (0..(w * (rows + 2)) as usize)
                .map(|_| rng.range(-1.0, 1.0))
                .collect();
            for k in 0..rows {
                let mut seen = 0;
                for_row(&p, &x, k, 0, 1, |col, s, ws| {
                    let (s0, ws0) = neighbour_sum(&p, &x, col, k);
                    assert!(
                        (s - s0).abs() < 1e-12 && ws == ws0,
                        "{w}x{h} row {k} col {col}: {s} {ws} vs {s0} {ws0}"
                    );
                    seen += 1;
                });
                assert_eq!(seen, w, "every column visited");
            }
        }
    }
}
