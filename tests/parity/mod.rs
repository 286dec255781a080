//! GPU kernels against their CPU references (`kernels_ref`), on seeded random inputs.

mod beam_evidence;
mod calibrated;
mod grf;
mod hmm_em;
mod hmm_mrf;
mod mg;
mod mrf;
