//! Parallel sums whose bits do not depend on the thread count.
//!
//! rayon's `sum` and `reduce` add partial results in an order set by how the work was split, and
//! rayon splits by the pool's size (and by stealing): the same solve on one and on two threads
//! differs in the last bits of its dot products, so CG takes slightly different steps and a tile job
//! run with `RAYON_NUM_THREADS=1` no longer matches the single-process run bit for bit (measured on
//! the campus map: max |Δp| 2.3e-7). These fold fixed runs of `chunk` items in order, in parallel,
//! then the runs' results in order: the order of every addition is a function of the indices alone.
//! The cost is one `Vec` of `len / chunk` partial results.
//!
//! Not for the shaders' sums: a GPU reduction's order is fixed by its workgroup tree already.

use rayon::prelude::*;

/// Items per run for element-wise sums (dot products over cells): large enough that a run's fold
/// outweighs its task, small enough that two cores share a 100 k-cell grid evenly.
pub const CHUNK: usize = 4096;

/// Rows per run for row-wise sums (a row is a grid's width of cells).
pub const ROWS: usize = 4;

/// `Σ items`, in an order fixed by the items' indices (runs of `chunk`, then the runs in order).
pub fn ordered_sum<I>(items: I, chunk: usize) -> f64
where
    I: IndexedParallelIterator<Item = f64>,
{
    ordered_fold(items, chunk, 0.0, |a, b| a + b)
}

/// `zero ⊕ x₀ ⊕ x₁ ⊕ …` with `⊕ = add`, grouped in runs of `chunk` items fixed by the indices:
/// the same bits on any number of threads even when `add` is not associative (floating point).
pub fn ordered_fold<I, T, F>(items: I, chunk: usize, zero: T, add: F) -> T
where
    I: IndexedParallelIterator<Item = T>,
    T: Copy + Send + Sync,
    F: Fn(T, T) -> T + Send + Sync,
{
    let parts: Vec<T> = items.fold_chunks(chunk.max(1), || zero, &add).collect();
    parts.into_iter().fold(zero, add)
}

/// `Σ aᵢ bᵢ` over the common length, in fixed runs of [`CHUNK`].
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    ordered_sum(a.par_iter().zip(b).map(|(x, y)| x * y), CHUNK)
}

/// `Σ aᵢ²`, in fixed runs of [`CHUNK`].
pub fn norm_sq(a: &[f64]) -> f64 {
    ordered_sum(a.par_iter().map(|x| x * x), CHUNK)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn on_threads<R: Send>(n: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(f)
    }

    /// Values spanning 2⁻³⁰..2³⁰ with both signs: any change of grouping changes the bits.
    fn awkward(n: usize, seed: u64) -> Vec<f64> {
        let mut rng = SplitMix64::new(seed);
        (0..n)
            .map(|_| rng.range(-1.0, 1.0) * 2f64.powf(rng.range(-30.0, 30.0)))
            .collect()
    }

    #[test]
    fn ordered_sums_have_the_same_bits_on_any_thread_count() {
        // Not multiples of the run length; one shorter than a run.
        for n in [1usize, 4095, 4097, 100_003] {
            let (a, b) = (awkward(n, 7 + n as u64), awkward(n, 11 + n as u64));
            let serial: f64 = a
                .chunks(CHUNK)
                .zip(b.chunks(CHUNK))
                .map(|(x, y)| x.iter().zip(y).fold(0.0, |s, (p, q)| s + p * q))
                .fold(0.0, |s, v| s + v);
            for threads in [1, 2, 3, 8] {
                let got = on_threads(threads, || dot(&a, &b));
                assert_eq!(got.to_bits(), serial.to_bits(), "n {n}, {threads} threads");
            }
        }
    }

    #[test]
    fn rayon_sum_is_not_so_ordered() {
        // The reason for this module: the same data on 1 and 8 threads, summed by rayon, differs
        // (checked here so that a rayon that became deterministic would show the module is moot).
        let a = awkward(200_003, 3);
        let sums: Vec<u64> = [1, 8]
            .into_iter()
            .map(|t| on_threads(t, || a.par_iter().sum::<f64>().to_bits()))
            .collect();
        assert_ne!(
            sums[0], sums[1],
            "rayon's sum gave the same bits on 1 and 8 threads"
        );
    }
}
