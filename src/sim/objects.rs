//! The simulator's dynamic objects and the cell rectangles they occupy: below the scene generator
//! ([`super::dynamic`]) and the movers ([`super::movers`]) that both build them.

use crate::error::{Error, Result};
use crate::grid::GridGeometry;

/// A rectangle of cells: columns `c0..c1`, rows `k0..k1` (ends exclusive, row 0 south).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct CellRange {
    /// First column.
    pub c0: u32,
    /// One past the last column.
    pub c1: u32,
    /// First row (from the south).
    pub k0: u32,
    /// One past the last row.
    pub k1: u32,
}

impl CellRange {
    /// Does the range contain cell `(c, k)`?
    pub fn contains(&self, c: u32, k: u32) -> bool {
        (self.c0..self.c1).contains(&c) && (self.k0..self.k1).contains(&k)
    }

    /// Every cell `(c, k)` of the range, row by row.
    pub fn cells(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        (self.k0..self.k1).flat_map(move |k| (self.c0..self.c1).map(move |c| (c, k)))
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        (self.c1.saturating_sub(self.c0) as usize) * (self.k1.saturating_sub(self.k0) as usize)
    }

    /// Is the range empty?
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// World bounds `[min_x, min_y, max_x, max_y]` (metres) on `geometry`.
    pub fn bounds(&self, geometry: &GridGeometry) -> [f64; 4] {
        let (ox, oy, r) = (geometry.origin_x, geometry.origin_y, geometry.resolution);
        [
            ox + self.c0 as f64 * r,
            oy + self.k0 as f64 * r,
            ox + self.c1 as f64 * r,
            oy + self.k1 as f64 * r,
        ]
    }

    /// Euclidean distance (metres) from world point `(x, y)` to the range (0 inside it).
    pub fn distance(&self, geometry: &GridGeometry, x: f64, y: f64) -> f64 {
        let [x0, y0, x1, y1] = self.bounds(geometry);
        let dx = (x0 - x).max(0.0).max(x - x1);
        let dy = (y0 - y).max(0.0).max(y - y1);
        dx.hypot(dy)
    }
}

/// An object that is present (its cells occupied) or absent (free), switching by a Markov chain
/// with one step per lap.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DynamicObject {
    /// Unique name, e.g. `door_middle`.
    pub name: String,
    /// `door`, `box` or `furniture`.
    pub kind: String,
    /// The cells it fills when present.
    pub cells: CellRange,
    /// P(absent → present) per step.
    pub p01: f64,
    /// P(present → absent) per step.
    pub p10: f64,
}

impl DynamicObject {
    /// Stationary probability of being present, `p01 / (p01 + p10)`.
    pub fn stationary_occupied(&self) -> f64 {
        self.p01 / (self.p01 + self.p10)
    }

    /// Why the rates are unusable, if they are: each must lie in `[0, 1]` and not both be 0 (the
    /// stationary distribution would be undefined).
    pub(crate) fn check(&self) -> Result<()> {
        let ok = |p: f64| p.is_finite() && (0.0..=1.0).contains(&p);
        if !(ok(self.p01) && ok(self.p10) && self.p01 + self.p10 > 0.0) {
            return Err(Error::Param(format!(
                "object {}: p01 = {} and p10 = {} must lie in [0, 1] and not both be 0",
                self.name, self.p01, self.p10
            )));
        }
        Ok(())
    }
}
