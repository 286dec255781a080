//! Methods: pure functions of evidence + parameters → named layers (DESIGN.md). Static methods live
//! in [`static_map`]; dynamic ones (HMM and its priors) will live in `dynamic_map`.

pub mod static_map;
