//! Criterion benches, one group per kernel; the device is built once per process.
//!
//! `FIELDMAP_BENCH_SMOKE=1` shrinks every input and measurement so CI runs the benches as a test that
//! they still work (the numbers from a smoke run mean nothing).

mod beam_evidence;
mod dot;
mod grf_update;
mod hmm_em;
mod hmm_mrf;
mod mrf;

criterion::criterion_main!(
    beam_evidence::benches,
    dot::benches,
    grf_update::benches,
    hmm_em::benches,
    hmm_mrf::benches,
    mrf::benches
);

/// True when the benches should only smoke-test.
pub(crate) fn smoke() -> bool {
    std::env::var_os("FIELDMAP_BENCH_SMOKE").is_some_and(|v| v != "0")
}

/// Sample size and times of every kernel group: 10 samples of 10 s (1 s warm-up), or next to
/// nothing in a smoke run.
pub(crate) fn configure(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
) {
    use std::time::Duration;
    group.sample_size(10);
    if smoke() {
        group
            .warm_up_time(Duration::from_millis(10))
            .measurement_time(Duration::from_millis(50));
    } else {
        group
            .warm_up_time(Duration::from_secs(1))
            .measurement_time(Duration::from_secs(10));
    }
}
