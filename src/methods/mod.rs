//! Methods: pure functions of evidence + parameters → named layers (DESIGN.md). Static methods live
//! in [`static_map`]; dynamic ones (HMM and its priors) in [`dynamic`].

pub mod dynamic;
pub mod static_map;
