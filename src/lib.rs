//! fieldmap: batch occupancy mapping of static and dynamic environments from logged range data,
//! after H. Li, *Mapping in uncertain environments for mobile robots* (Évora, 2019).
//!
//! Data flow (DESIGN.md): log readers ([`log`]) stream [`scan::Scan`]s → [`evidence`] turns beams into
//! per-cell counts on a backend (CPU reference in `kernels_ref`, or [`gpu`]) → a method
//! ([`methods`]) turns evidence into named layers → writers ([`output`]) put them on disk atomically.
//! [`mapping`] strings these together; [`sim`] and [`eval`] make and score test worlds; [`robot`] is
//! the serial capture, localisation and pose-uncertain input of a small robot.

pub mod alloc;
pub mod banded;
pub mod cpu;
pub mod dynamic_mapping;
pub mod error;
pub mod eval;
pub mod evidence;
pub mod gpu;
pub mod grid;
pub mod jobs;
pub mod log;
pub mod mapping;
pub mod methods;
pub mod output;
pub mod progress;
pub mod robot;
pub mod scan;
pub mod sim;

pub use error::{Error, Result};
pub mod bench;
pub mod cli;
pub mod solver;
