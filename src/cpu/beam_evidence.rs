//! Production twin of `kernels_ref::beam_evidence` (and `shaders/beam_evidence.wgsl`): the exact
//! traversal of every beam, counting hits and misses per cell — without atomics.
//!
//! The reference increments shared `AtomicU32` counters from every thread (as the GPU does); on the
//! CPU each `lock xadd` costs more than the traversal step it counts. Here each thread counts the
//! beams it takes into counters of its own, summed at the end — as long as the extra counters
//! fit [`PRIVATE_BUDGET`]; past that (huge windows) each thread owns a band of rows instead and walks
//! the beams that touch its band. Both give the reference's counts exactly: the sums are of
//! integers, and [`walk`] does the reference traversal's float operations (`min`, `+`, `<`) in the
//! same order, with the integer part of each step as conditional moves and without `f32::min`'s NaN
//! handling (benches/PERFORMANCE.md has what else was tried and measured).

use kernels_ref::types::{Beam, EvidenceParams};
use std::hint::select_unpredictable;
use std::sync::Mutex;

use rayon::prelude::*;

/// Most bytes of per-thread pair counters (8 B per cell per thread) before switching to row bands.
pub const PRIVATE_BUDGET: usize = 512 << 20;

/// Fewer beams than this run on one thread (no split, no sum).
const SERIAL_BEAMS: usize = 8192;

/// Add the hits and misses of `beams` in the tile `params.row0 .. row0 + rows` to `hits` and
/// `misses` (`params.width · params.rows` counters each, index `(row − row0)·width + col`).
pub fn beam_evidence(
    params: &EvidenceParams,
    beams: &[Beam],
    hits: &mut [u32],
    misses: &mut [u32],
) {
    let w = params.width as usize;
    let n = w * params.rows as usize;
    assert!(
        hits.len() >= n && misses.len() >= n,
        "counter buffers smaller than the tile"
    );
    let beams = &beams[..(params.n_beams as usize).min(beams.len())];
    let (hits, misses) = (&mut hits[..n], &mut misses[..n]);
    let threads = rayon::current_num_threads();
    if threads == 1 || beams.len() < SERIAL_BEAMS || n == 0 {
        count(params, beams, hits, misses);
    } else if threads * n * 8 <= PRIVATE_BUDGET {
        private_counters(params, beams, threads, hits, misses);
    } else {
        row_bands(params, beams, threads, hits, misses);
    }
}

/// Traverse `beams` on this thread into `hits` / `misses` directly (no extra counters: a small
/// batch on a huge window costs no allocation).
fn count(p: &EvidenceParams, beams: &[Beam], hits: &mut [u32], misses: &mut [u32]) {
    for b in beams {
        walk(p, b, |ix, hit| {
            if hit {
                hits[ix] += 1;
            } else {
                misses[ix] += 1;
            }
        });
    }
}

/// `hits[i] += Σ parts[·][i][0]`, `misses[i] += Σ parts[·][i][1]`, in parallel over cells.
fn add_pairs(hits: &mut [u32], misses: &mut [u32], parts: &[Vec<[u32; 2]>]) {
    const CHUNK: usize = 1 << 14;
    hits.par_chunks_mut(CHUNK)
        .zip(misses.par_chunks_mut(CHUNK))
        .enumerate()
        .for_each(|(i, (h, m))| {
            let lo = i * CHUNK;
            for part in parts {
                let part = &part[lo..lo + h.len()];
                for ((h, m), [ph, pm]) in h.iter_mut().zip(m.iter_mut()).zip(part) {
                    *h += ph;
                    *m += pm;
                }
            }
        });
}

/// `kernels_ref::beam_evidence::traverse` of one beam, `visit(index, hit)` per cell of the tile:
/// the same cells, in the same order, classified the same way.
#[inline]
fn walk(p: &EvidenceParams, b: &Beam, mut visit: impl FnMut(usize, bool)) {
    let row0 = p.row0 as i32;
    if b.row_max < row0 || b.row_min >= row0 + p.rows as i32 {
        return;
    }
    let (width, rows) = (p.width, p.rows);
    let (mut cx, mut cy) = (b.cell_x, b.cell_y);
    let (mut t_max_x, mut t_max_y) = (b.t_max_x, b.t_max_y);
    let mut t = 0.0f32;
    for _ in 0..b.n_cells {
        let t_next = min(min(t_max_x, t_max_y), b.t_end);
        let r = cy - row0;
        // Both tests at once: a negative column or row wraps past the bound.
        if (cx as u32) < width && (r as u32) < rows {
            let ix = r as usize * width as usize + cx as usize;
            let hit = t + t_next > b.t_hit2;
            visit(ix, hit);
        }
        if t_next >= b.t_end {
            break;
        }
        // The step as selects (the integer ones become conditional moves; the compiler keeps a
        // branch for the floats, which measured faster than bit-mask selects here).
        let along_x = t_max_x < t_max_y;
        cx += select_unpredictable(along_x, b.step_x, 0);
        cy += select_unpredictable(along_x, 0, b.step_y);
        t = select_unpredictable(along_x, t_max_x, t_max_y);
        let (next_x, next_y) = (t_max_x + b.t_delta_x, t_max_y + b.t_delta_y);
        t_max_x = select_unpredictable(along_x, next_x, t_max_x);
        t_max_y = select_unpredictable(along_x, t_max_y, next_y);
    }
}

/// `f32::min` for the traversal's values, which are never NaN: one `minss`, without `f32::min`'s
/// NaN handling (the same result on non-NaN inputs).
#[inline(always)]
fn min(a: f32, b: f32) -> f32 {
    select_unpredictable(a < b, a, b)
}

/// Chunks of beams taken by whichever thread is free (so a share of long beams does not hold the
/// others up), each thread counting into `[hits, misses]` pairs of its own — the two counters of a
/// cell side by side, so a visit touches one cache line, not two; the pairs are summed at the end.
fn private_counters(
    p: &EvidenceParams,
    beams: &[Beam],
    threads: usize,
    hits: &mut [u32],
    misses: &mut [u32],
) {
    let n = hits.len();
    let slots: Vec<Mutex<Vec<[u32; 2]>>> = (0..threads).map(|_| Mutex::new(Vec::new())).collect();
    beams.par_chunks(CHUNK_BEAMS).for_each(|chunk| {
        // Each thread has its own slot: the lock is never contended, only taken once per chunk.
        let slot = rayon::current_thread_index().unwrap_or(0) % threads;
        let mut pairs = slots[slot].lock().unwrap_or_else(|e| e.into_inner());
        if pairs.is_empty() {
            *pairs = vec![[0u32; 2]; n];
        }
        for b in chunk {
            walk(p, b, |ix, hit| pairs[ix][usize::from(!hit)] += 1);
        }
    });
    let parts: Vec<Vec<[u32; 2]>> = slots
        .into_iter()
        .map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()))
        .filter(|v| !v.is_empty())
        .collect();
    add_pairs(hits, misses, &parts);
}

/// Beams per unit of work of [`private_counters`].
const CHUNK_BEAMS: usize = 4096;

/// Each thread owns a band of rows and walks the beams whose row range meets it, counting only its
/// band's cells (the traversal skips the rest).
fn row_bands(
    p: &EvidenceParams,
    beams: &[Beam],
    threads: usize,
    hits: &mut [u32],
    misses: &mut [u32],
) {
    let w = p.width as usize;
    // A few bands per thread balance beams that crowd into some rows.
    let band_rows = (p.rows as usize).div_ceil(4 * threads).max(1);
    hits.par_chunks_mut(band_rows * w)
        .zip(misses.par_chunks_mut(band_rows * w))
        .enumerate()
        .for_each(|(i, (h, m))| {
            let band = EvidenceParams {
                row0: p.row0 + (i * band_rows) as u32,
                rows: (h.len() / w) as u32,
                ..*p
            };
            count(&band, beams, h, m);
        });
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicU32, Ordering};

    use kernels_ref::beams::{BeamFrame, BeamModel, prepare_beam};
    use kernels_ref::rng::SplitMix64;

    use super::*;

    /// Random beams over a `w × h` grid at 0.1 m, some starting outside it.
    fn beams(w: u32, h: u32, count: usize, seed: u64) -> Vec<Beam> {
        let frame = BeamFrame {
            origin_x: 0.0,
            origin_y: 0.0,
            resolution: 0.1,
        };
        let model = BeamModel {
            alpha: 0.1,
            no_return: 30.0,
            max_range_is_free: true,
            free_range: 5.0,
            usable_range: f64::INFINITY,
        };
        let mut rng = SplitMix64::new(seed);
        (0..count)
            .filter_map(|_| {
                let sx = rng.range(-0.5, w as f64 * 0.1 + 0.5);
                let sy = rng.range(-0.5, h as f64 * 0.1 + 0.5);
                let a = rng.range(-3.2, 3.2);
                let z = rng.range(0.05, 8.0);
                prepare_beam(&frame, &model, sx, sy, a, z)
            })
            .collect()
    }

    /// Every strategy (one thread, private counters, row bands) against the atomic reference, on
    /// tiles of 1, 7 and all rows of grids that are not multiples of anything. Counts are integers:
    /// equal exactly.
    #[test]
    fn beam_evidence_counts_equal_the_reference() {
        for (w, gh, count_beams) in [(7u32, 5u32, 100usize), (301, 177, 20_000), (97, 61, 9000)] {
            let all = beams(w, gh, count_beams, 5 + w as u64);
            for (row0, rows) in [(0, gh), (gh / 3, 7.min(gh - gh / 3)), (gh - 1, 1)] {
                let p = EvidenceParams {
                    width: w,
                    row0,
                    rows,
                    n_beams: all.len() as u32,
                };
                let n = (w * rows) as usize;
                let zeros = || (0..n).map(|_| AtomicU32::new(0)).collect::<Vec<_>>();
                let (rh, rm) = (zeros(), zeros());
                kernels_ref::beam_evidence(&p, &all, &rh, &rm);
                let want: Vec<(u32, u32)> = rh
                    .iter()
                    .zip(&rm)
                    .map(|(a, b)| (a.load(Ordering::Relaxed), b.load(Ordering::Relaxed)))
                    .collect();
                type Strategy = fn(&EvidenceParams, &[Beam], &mut [u32], &mut [u32]);
                let strategies: [(&str, Strategy); 4] = [
                    ("dispatch", beam_evidence),
                    ("one thread", count),
                    ("private", |p, b, h, m| private_counters(p, b, 3, h, m)),
                    ("bands", |p, b, h, m| row_bands(p, b, 3, h, m)),
                ];
                for (name, f) in strategies {
                    // Start from non-zero counters: the kernel adds.
                    let (mut h, mut m) = (vec![1u32; n], vec![2u32; n]);
                    f(&p, &all, &mut h, &mut m);
                    let got: Vec<(u32, u32)> =
                        h.iter().zip(&m).map(|(a, b)| (a - 1, b - 2)).collect();
                    assert!(got == want, "{w}x{gh} rows {row0}+{rows}: {name} differs");
                }
            }
        }
    }
}
