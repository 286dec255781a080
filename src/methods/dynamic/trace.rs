//! Optimisation diagnostics of the dynamic methods (docs/methods.md F.6; the thesis's Figs. 5.7–5.12
//! and Tables 5.1–5.3): for selected cells, the parameters and the log-likelihood's derivatives per
//! EM iteration, and the counts of the symbols (free / occupied / not observed) they were fitted
//! from. `hmm`'s traces come from the per-cell EM of the CPU reference run on those cells alone;
//! `hmm-mrf`'s from MAP-EM itself (`map_em`'s watch list).

use kernels_ref::hmm_em::{m_step, stats_gaps};
use kernels_ref::types::hmm_code;

use crate::methods::dynamic::hmm::HmmConfig;
use crate::methods::dynamic::sequence::Sequences;

/// `[free, occupied, not observed]` steps of `cell`: steps whose evidence favours free (`ℓ < 0`),
/// occupied (`ℓ > 0`), or is none.
pub fn symbol_counts(seqs: &Sequences, cell: u32) -> [u32; 3] {
    let mut c = [0u32; 3];
    for t in 0..seqs.n_steps {
        let code = seqs.code(cell, t);
        let l = hmm_code::llr(code);
        c[if code == hmm_code::NONE {
            2
        } else if l < 0.0 {
            0
        } else {
            1
        }] += 1;
    }
    c
}

/// `hmm`'s EM on `cells` for `iterations` iterations from `(a0, b0)`: per iteration (the first row
/// is the start), per cell `[p01, p10, ∂logL/∂p01, ∂logL/∂p10]`, the derivatives by Fisher's
/// identity from the E-step's expected counts (`N01/a − N00/(1 − a)`, `N10/b − N11/(1 − b)`) —
/// of the log-likelihood, so they vanish at EM's fixed point only under the flat prior `(1, 1)`.
pub fn hmm_trace(
    seqs: &Sequences,
    cfg: &HmmConfig,
    cells: &[u32],
    iterations: u32,
) -> Vec<Vec<[f64; 4]>> {
    let mut state: Vec<(f64, f64, f64)> = cells.iter().map(|_| (cfg.a0, cfg.b0, 0.5)).collect();
    let mut rows = Vec::with_capacity(iterations as usize + 1);
    for _ in 0..=iterations {
        let mut row = Vec::with_capacity(cells.len());
        for (s, &i) in state.iter_mut().zip(cells) {
            let (a, b, rho1) = *s;
            let st = stats_gaps(a, b, rho1, seqs.n_steps, |t| seqs.code(i, t));
            let n = st.n;
            row.push([
                a,
                b,
                n[0][1] / a - n[0][0] / (1.0 - a),
                n[1][0] / b - n[1][1] / (1.0 - b),
            ]);
            let prior = (cfg.rate_prior.0 - 1.0, cfg.rate_prior.1 - 1.0);
            *s = if st.n_obs > 0 {
                m_step(a, b, &st, prior)
            } else {
                *s
            };
        }
        rows.push(row);
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridGeometry;

    #[test]
    fn a_cell_seen_only_free_drives_p01_down_with_a_negative_derivative() {
        let g = GridGeometry::new(0.0, 0.0, 1.0, 2, 1).unwrap();
        let mut seqs = Sequences::empty(g, 60);
        let (free, occupied) = (hmm_code::encode(-2.2), hmm_code::encode(2.2));
        for t in 0..60 {
            seqs.set(0, t, free);
            if t % 3 == 0 {
                seqs.set(1, t, if (t / 6) % 2 == 0 { free } else { occupied });
            }
        }
        assert_eq!(symbol_counts(&seqs, 0), [60, 0, 0]);
        assert_eq!(symbol_counts(&seqs, 1), [10, 10, 40]);
        let flat = HmmConfig {
            rate_prior: (1.0, 1.0),
            ..HmmConfig::default()
        };
        let tr = hmm_trace(&seqs, &flat, &[0, 1], 30);
        assert_eq!(tr.len(), 31);
        // F.6: a cell seen only as free drives a → 0 (derivative negative all along).
        assert!(tr[30][0][0] < tr[0][0][0] / 10.0, "{:?}", tr[30][0]);
        assert!(tr.iter().take(10).all(|r| r[0][2] < 0.0));
        // At EM's fixed point the derivatives vanish (relative to the counts).
        assert!(
            tr[30][1][2].abs() < 1.0 && tr[30][1][3].abs() < 1.0,
            "{:?}",
            tr[30][1]
        );
    }
}
