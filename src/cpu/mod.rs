//! The production CPU kernels: what the CPU backend runs, in f32 or f64.
//!
//! `kernels_ref` stays the readable oracle (one colour per call, a `Vec` of updates per row, f64
//! only); the kernels here compute the same thing without per-row allocation, in place, with loops
//! the compiler can keep in registers. Each has the reference's name, and a parity test against it:
//! bit-identical in f64 (same operations in the same order), within a stated tolerance in f32.

mod real;
mod stencil;

pub mod beam_evidence;
pub mod hmm_em;
pub mod mrf_apply;
pub mod mrf_residual;
pub mod mrf_sweep;

pub use beam_evidence::beam_evidence;
pub use hmm_em::hmm_em;
pub use mrf_apply::mrf_apply;
pub use mrf_residual::mrf_residual;
pub use mrf_sweep::{Order, mrf_sweep};
pub use real::Real;

#[cfg(test)]
mod tests {
    //! Production vs reference on seeded random bands: sizes that are not multiples of anything
    //! (1 × 1 … 67 × 23), first- and second-order neighbourhoods, bands starting at odd rows.
    //! f64: bit-identical per cell (`==`), sums within 1e-12 relative (reduction order). f32: within
    //! 1e-5 relative of the f64 reference (one rounding per operation over ~20 operations).

    use kernels_ref::rng::SplitMix64;
    use kernels_ref::types::MrfParams;

    use super::*;

    struct Band {
        p: MrfParams,
        d: Vec<f64>,
        b: Vec<f64>,
        x: Vec<f64>,
    }

    fn bands() -> Vec<Band> {
        let mut rng = SplitMix64::new(41);
        let mut out = Vec::new();
        for (w, h, row0, rows, wd, omega) in [
            (1, 1, 0, 1, 1.0, 1.0),
            (2, 3, 0, 3, 0.5, 1.3),
            (3, 2, 0, 2, 1.0, 1.0),
            (7, 9, 1, 5, 1.0, 1.7),
            (67, 23, 0, 23, 1.0, 1.0),
            (66, 31, 3, 17, 0.0, 1.5),
            (65, 40, 0, 40, 0.25, 0.8),
        ] {
            let n = (w * rows) as usize;
            let p = MrfParams {
                width: w,
                height: h,
                row0,
                rows,
                colour: 0,
                omega,
                coupling: rng.range(0.2, 3.0) as f32,
                w_diag: wd,
            };
            let d = (0..n)
                .map(|_| {
                    if rng.range(0.0, 1.0) < 0.4 {
                        1e-4
                    } else {
                        rng.range(0.5, 2.0)
                    }
                })
                .collect();
            let b = (0..n).map(|_| rng.range(-2.0, 2.0)).collect();
            let x = (0..n + 2 * w as usize)
                .map(|_| rng.range(-1.0, 1.0))
                .collect();
            out.push(Band { p, d, b, x });
        }
        out
    }

    fn f32s(v: &[f64]) -> Vec<f32> {
        v.iter().map(|&v| v as f32).collect()
    }

    fn close32(got: &[f32], want: &[f64], what: &str) {
        let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (*g as f64 - w).abs() <= 1e-5 * scale,
                "{what}: cell {i}: f32 {g} vs f64 reference {w}"
            );
        }
    }

    #[test]
    fn mrf_sweep_equals_four_reference_colours() {
        for Band { p, d, b, x } in bands() {
            for (order, colours) in [
                (Order::Forward, [0, 1, 2, 3]),
                (Order::Backward, [3, 2, 1, 0]),
            ] {
                let mut want = x.clone();
                for colour in colours {
                    kernels_ref::mrf_sweep(&MrfParams { colour, ..p }, &d, &b, &mut want);
                }
                let mut got = x.clone();
                mrf_sweep(&p, order, &d, &b, &mut got);
                let what = format!(
                    "{}x{} rows {}+{} {order:?}",
                    p.width, p.height, p.row0, p.rows
                );
                assert!(got == want, "{what}: f64 sweep differs from the reference");
                let mut got32 = f32s(&x);
                mrf_sweep(&p, order, &f32s(&d), &f32s(&b), &mut got32);
                close32(&got32, &want, &what);
            }
        }
    }

    #[test]
    fn mrf_residual_equals_the_reference() {
        for Band { p, d, b, x } in bands() {
            let n = d.len();
            let mut want = vec![0.0; n];
            let (rr0, bb0) = kernels_ref::mrf_residual(&p, &d, &b, &x, &mut want);
            let mut got = vec![0.0; n];
            let (rr, bb) = mrf_residual(&p, &d, &b, &x, &mut got);
            let what = format!("{}x{} rows {}+{}", p.width, p.height, p.row0, p.rows);
            assert!(got == want, "{what}: f64 residual differs");
            assert!(
                (rr - rr0).abs() <= 1e-12 * rr0 && (bb - bb0).abs() <= 1e-12 * bb0,
                "{what}"
            );
            let mut got32 = vec![0.0f32; n];
            let (rr32, _) = mrf_residual(&p, &f32s(&d), &f32s(&b), &f32s(&x), &mut got32);
            close32(&got32, &want, &what);
            assert!(
                (rr32 - rr0).abs() <= 1e-4 * rr0,
                "{what}: Σr² {rr32} vs {rr0}"
            );
        }
    }

    #[test]
    fn mrf_apply_equals_the_reference() {
        for Band { p, d, x, .. } in bands() {
            let n = d.len();
            let mut want = vec![0.0; n];
            let pq0 = kernels_ref::mrf_apply(&p, &d, &x, &mut want);
            let mut got = vec![0.0; n];
            let pq = mrf_apply(&p, &d, &x, &mut got);
            let what = format!("{}x{} rows {}+{}", p.width, p.height, p.row0, p.rows);
            assert!(got == want, "{what}: f64 product differs");
            assert!((pq - pq0).abs() <= 1e-12 * pq0.abs().max(1.0), "{what}");
            let mut got32 = vec![0.0f32; n];
            mrf_apply(&p, &f32s(&d), &f32s(&x), &mut got32);
            close32(&got32, &want, &what);
        }
    }
}
