//! CPU reference of `shaders/beam_evidence.wgsl`: exact grid traversal (Amanatides–Woo) of each beam,
//! adding one to `hits` or `misses` of every cell of the current tile the beam passes through.
//!
//! One loop iteration per GPU invocation (one beam); counters are atomics so the result is exact and
//! independent of beam order, as on the GPU.

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use crate::types::{Beam, EvidenceParams};

/// Traverse every beam and count hits and misses in the tile `params.row0 .. row0 + rows`.
///
/// `hits` and `misses` hold `params.width · params.rows` counters, index `(row − row0)·width + col`.
pub fn beam_evidence(
    params: &EvidenceParams,
    beams: &[Beam],
    hits: &[AtomicU32],
    misses: &[AtomicU32],
) {
    let n = (params.width as usize) * (params.rows as usize);
    assert!(
        hits.len() >= n && misses.len() >= n,
        "counter buffers smaller than the tile"
    );
    let beams = &beams[..(params.n_beams as usize).min(beams.len())];
    // Chunks amortise rayon's per-item cost; a beam is only ~100 cell visits.
    beams.par_chunks(1024).for_each(|chunk| {
        for beam in chunk {
            beam_evidence_main(params, beam, hits, misses);
        }
    });
}

/// The body of one invocation. Keep it line-for-line comparable with `main` in the shader.
fn beam_evidence_main(p: &EvidenceParams, b: &Beam, hits: &[AtomicU32], misses: &[AtomicU32]) {
    traverse(p, b, |ix, hit| {
        if hit {
            hits[ix].fetch_add(1, Ordering::Relaxed);
        } else {
            misses[ix].fetch_add(1, Ordering::Relaxed);
        }
    });
}

/// Visit every cell of the tile that beam `b` passes through, in order, with its tile-local index and
/// whether the inverse sensor model calls it a hit (`true`) or free (`false`). The traversal of
/// [`beam_evidence`]; also used to label held-out beams in evaluation, so both see the same cells.
pub fn traverse(p: &EvidenceParams, b: &Beam, mut visit: impl FnMut(usize, bool)) {
    let row0 = p.row0 as i32;
    let row_end = (p.row0 + p.rows) as i32;
    if b.row_max < row0 || b.row_min >= row_end {
        return;
    }
    let width = p.width as i32;
    let mut cx = b.cell_x;
    let mut cy = b.cell_y;
    let mut t_max_x = b.t_max_x;
    let mut t_max_y = b.t_max_y;
    let mut t = 0.0f32;
    for _ in 0..b.n_cells {
        let t_next = t_max_x.min(t_max_y).min(b.t_end);
        let r = cy - row0;
        if cx >= 0 && cx < width && r >= 0 && cy < row_end {
            // Mid-parameter (t + t_next)/2 within α/2 of the reading ⇔ t + t_next > 2z − α.
            visit((r * width + cx) as usize, t + t_next > b.t_hit2);
        }
        if t_next >= b.t_end {
            break;
        }
        if t_max_x < t_max_y {
            cx += b.step_x;
            t = t_max_x;
            t_max_x += b.t_delta_x;
        } else {
            cy += b.step_y;
            t = t_max_y;
            t_max_y += b.t_delta_y;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::beams::{BeamFrame, BeamModel, prepare_beam};
    use crate::rng::SplitMix64;

    fn counters(n: usize) -> Vec<AtomicU32> {
        (0..n).map(|_| AtomicU32::new(0)).collect()
    }

    const MODEL: BeamModel = BeamModel {
        alpha: 0.1,
        no_return: 30.0,
        max_range_is_free: true,
        free_range: 5.0,
        usable_range: f64::INFINITY,
    };

    /// Exact oracle in f64: does the segment from p to q intersect the open interior of cell (c, k)?
    fn segment_hits_cell(p: (f64, f64), q: (f64, f64), c: i32, k: i32, r: f64) -> bool {
        // Liang–Barsky clip against the box shrunk by a hair (ties at corners are allowed either way).
        let eps = 1e-9;
        let (x0, x1) = (c as f64 * r + eps, (c + 1) as f64 * r - eps);
        let (y0, y1) = (k as f64 * r + eps, (k + 1) as f64 * r - eps);
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for (d, a, b) in [(dx, x0 - p.0, x1 - p.0), (dy, y0 - p.1, y1 - p.1)] {
            if d.abs() < 1e-15 {
                if a > 0.0 || b < 0.0 {
                    return false;
                }
            } else {
                let (t0, t1) = if d > 0.0 {
                    (a / d, b / d)
                } else {
                    (b / d, a / d)
                };
                lo = lo.max(t0);
                hi = hi.min(t1);
            }
        }
        lo <= hi
    }

    #[test]
    fn traversal_visits_exactly_the_cells_the_segment_crosses() {
        let frame = BeamFrame {
            origin_x: 0.0,
            origin_y: 0.0,
            resolution: 0.1,
        };
        let (w, h) = (97u32, 61u32);
        let mut rng = SplitMix64::new(7);
        for case in 0..500 {
            let sx = rng.range(0.0, w as f64 * 0.1);
            let sy = rng.range(0.0, h as f64 * 0.1);
            let a = rng.range(-3.2, 3.2);
            let z = rng.range(0.01, 4.0);
            let beam = prepare_beam(&frame, &MODEL, sx, sy, a, z).unwrap();
            let p = EvidenceParams {
                width: w,
                row0: 0,
                rows: h,
                n_beams: 1,
            };
            let (hits, misses) = (counters((w * h) as usize), counters((w * h) as usize));
            beam_evidence(&p, &[beam], &hits, &misses);
            let t_end = beam.t_end as f64;
            let q = (sx + t_end * a.cos(), sy + t_end * a.sin());
            for k in 0..h as i32 {
                for c in 0..w as i32 {
                    let ix = (k * w as i32 + c) as usize;
                    let n = hits[ix].load(Ordering::Relaxed) + misses[ix].load(Ordering::Relaxed);
                    let crossed = segment_hits_cell((sx, sy), q, c, k, 0.1);
                    assert!(n <= 1, "case {case}: cell ({c},{k}) counted {n} times");
                    if crossed {
                        assert_eq!(n, 1, "case {case}: cell ({c},{k}) crossed but not visited");
                    }
                }
            }
            let total: u32 = hits
                .iter()
                .chain(misses.iter())
                .map(|a| a.load(Ordering::Relaxed))
                .sum();
            let crossed_total = (0..h as i32)
                .flat_map(|k| (0..w as i32).map(move |c| (c, k)))
                .filter(|&(c, k)| segment_hits_cell((sx, sy), q, c, k, 0.1))
                .count() as u32;
            // Corner ties may add one cell that only touches the segment at a point.
            assert!(
                total <= crossed_total + 2,
                "case {case}: {total} visits for {crossed_total} crossed cells"
            );
        }
    }

    #[test]
    fn hit_cells_are_those_whose_mid_parameter_is_within_half_alpha() {
        // A beam along +x from the middle of cell 0 with z = 1.0, α = 0.1 = one cell.
        let frame = BeamFrame {
            origin_x: 0.0,
            origin_y: 0.0,
            resolution: 0.1,
        };
        let beam = prepare_beam(&frame, &MODEL, 0.05, 0.05, 0.0, 1.0).unwrap();
        let p = EvidenceParams {
            width: 20,
            row0: 0,
            rows: 1,
            n_beams: 1,
        };
        let (hits, misses) = (counters(20), counters(20));
        beam_evidence(&p, &[beam], &hits, &misses);
        let h: Vec<u32> = hits.iter().map(|a| a.load(Ordering::Relaxed)).collect();
        let m: Vec<u32> = misses.iter().map(|a| a.load(Ordering::Relaxed)).collect();
        // Segment ends at 1.05 m → x = 1.10, inside cell 10 (x ∈ [1.0, 1.1)), boundary at 1.1 → cells 0..=10.
        // Cell 10 spans t ∈ [0.95, 1.05]: mid 1.0 → hit. Cell 9 spans [0.85, 0.95]: mid 0.9 → free.
        assert_eq!(h[10], 1, "the cell of the reading is a hit: {h:?}");
        assert_eq!(
            h.iter().sum::<u32>(),
            1,
            "one hit cell when α is one cell: {h:?}"
        );
        assert!(
            m[..10].iter().all(|&v| v == 1),
            "cells before the hit are free: {m:?}"
        );
        assert!(
            m[11..].iter().all(|&v| v == 0),
            "nothing past the hit: {m:?}"
        );
    }

    #[test]
    fn tiles_partition_the_counts() {
        let frame = BeamFrame {
            origin_x: -1.0,
            origin_y: -2.0,
            resolution: 0.05,
        };
        let (w, h) = (131u32, 89u32);
        let mut rng = SplitMix64::new(11);
        let beams: Vec<Beam> = (0..2000)
            .filter_map(|_| {
                prepare_beam(
                    &frame,
                    &MODEL,
                    rng.range(-1.0, 5.5),
                    rng.range(-2.0, 2.45),
                    rng.range(-4.0, 4.0),
                    rng.range(0.0, 40.0),
                )
            })
            .collect();
        let full = EvidenceParams {
            width: w,
            row0: 0,
            rows: h,
            n_beams: beams.len() as u32,
        };
        let (hf, mf) = (counters((w * h) as usize), counters((w * h) as usize));
        beam_evidence(&full, &beams, &hf, &mf);
        let mut row0 = 0;
        while row0 < h {
            let rows = 13.min(h - row0);
            let p = EvidenceParams {
                width: w,
                row0,
                rows,
                n_beams: beams.len() as u32,
            };
            let (ht, mt) = (counters((w * rows) as usize), counters((w * rows) as usize));
            beam_evidence(&p, &beams, &ht, &mt);
            for i in 0..(w * rows) as usize {
                let g = row0 as usize * w as usize + i;
                assert_eq!(
                    ht[i].load(Ordering::Relaxed),
                    hf[g].load(Ordering::Relaxed),
                    "hits differ in tile at {row0}"
                );
                assert_eq!(
                    mt[i].load(Ordering::Relaxed),
                    mf[g].load(Ordering::Relaxed),
                    "misses differ in tile at {row0}"
                );
            }
            row0 += rows;
        }
    }
}
