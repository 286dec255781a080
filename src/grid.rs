//! Grid geometry (resolution, origin, size), world↔cell transforms, layers and tiles.
//!
//! Conventions (DESIGN.md, "Names other tools rely on"): cell (col `c`, row `k`) has its lower-left
//! corner at `(origin_x + c·r, origin_y + k·r)`; row 0 is the *south* edge and the linear index is
//! `k·width + c`. Images are written north-up, so writers flip rows.

use crate::error::{Error, Result};

/// The most cells one grid may have. 2³⁴ cells is 64 GiB per f32 layer: far beyond this machine but
/// not absurd for a tiled run; anything larger is an input mistake (e.g. a resolution in mm).
pub const MAX_CELLS: u64 = 1 << 34;

/// Memory the system can still give (bytes): `MemAvailable` of `/proc/meminfo`, `None` where that
/// cannot be read (not Linux). For refusing runs that could not finish before they allocate.
pub fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The shape and placement of a grid shared by all layers of a map.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GridGeometry {
    /// World x of the lower-left corner of cell (0, 0), metres.
    pub origin_x: f64,
    /// World y of the lower-left corner of cell (0, 0), metres.
    pub origin_y: f64,
    /// Side of a cell, metres.
    pub resolution: f64,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl GridGeometry {
    /// A validated geometry.
    pub fn new(
        origin_x: f64,
        origin_y: f64,
        resolution: f64,
        width: u32,
        height: u32,
    ) -> Result<Self> {
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(Error::Grid(format!(
                "resolution must be a positive number of metres, got {resolution}"
            )));
        }
        if !(origin_x.is_finite() && origin_y.is_finite()) {
            return Err(Error::Grid(format!(
                "origin must be finite, got ({origin_x}, {origin_y})"
            )));
        }
        if width == 0 || height == 0 {
            return Err(Error::Grid(format!(
                "grid must have at least one cell, got {width} x {height}"
            )));
        }
        let n = width as u64 * height as u64;
        if n > MAX_CELLS {
            return Err(Error::Grid(format!(
                "{width} x {height} = {n} cells exceeds the limit of {MAX_CELLS} (is the resolution in metres?)"
            )));
        }
        Ok(GridGeometry {
            origin_x,
            origin_y,
            resolution,
            width,
            height,
        })
    }

    /// The smallest grid of cells of side `resolution` covering `[min_x, max_x] × [min_y, max_y]`,
    /// with the origin snapped to a multiple of the resolution so that maps of one site line up.
    pub fn covering(
        min_x: f64,
        min_y: f64,
        max_x: f64,
        max_y: f64,
        resolution: f64,
    ) -> Result<Self> {
        if !(min_x.is_finite() && min_y.is_finite() && max_x.is_finite() && max_y.is_finite()) {
            return Err(Error::Grid(format!(
                "bounds must be finite, got [{min_x}, {max_x}] x [{min_y}, {max_y}]"
            )));
        }
        if !(max_x >= min_x && max_y >= min_y) {
            return Err(Error::Grid(format!(
                "empty bounds [{min_x}, {max_x}] x [{min_y}, {max_y}]"
            )));
        }
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(Error::Grid(format!(
                "resolution must be a positive number of metres, got {resolution}"
            )));
        }
        let ox = (min_x / resolution).floor() * resolution;
        let oy = (min_y / resolution).floor() * resolution;
        let w = ((max_x - ox) / resolution).floor() + 1.0;
        let h = ((max_y - oy) / resolution).floor() + 1.0;
        if w * h > MAX_CELLS as f64 || w > u32::MAX as f64 || h > u32::MAX as f64 {
            // Shortest exact-enough form: 1e300 m bounds must not print 300 digits.
            let num = |v: f64, digits: usize| {
                if v.abs() < 1e9 {
                    format!("{v:.digits$}")
                } else {
                    format!("{v:.3e}")
                }
            };
            return Err(Error::Grid(format!(
                "bounds {} x {} m at {resolution} m would need {} x {} cells, over the limit of \
                 {MAX_CELLS}",
                num(max_x - min_x, 1),
                num(max_y - min_y, 1),
                num(w, 0),
                num(h, 0)
            )));
        }
        Self::new(ox, oy, resolution, w as u32, h as u32)
    }

    /// The sub-grid of rows `band.row0 .. band.row0 + band.rows` (which must lie inside this grid):
    /// same columns and resolution, origin moved north by `row0` cells.
    pub fn rows(&self, band: RowBand) -> GridGeometry {
        debug_assert!(band.rows > 0 && band.row0 + band.rows <= self.height);
        GridGeometry {
            origin_y: self.origin_y + band.row0 as f64 * self.resolution,
            height: band.rows,
            ..*self
        }
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Always false: a valid geometry has at least one cell.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// World extent `(max_x, max_y)` of the upper-right corner.
    pub fn max_corner(&self) -> (f64, f64) {
        (
            self.origin_x + self.width as f64 * self.resolution,
            self.origin_y + self.height as f64 * self.resolution,
        )
    }

    /// The cell containing a world point, if inside.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(u32, u32)> {
        let c = ((x - self.origin_x) / self.resolution).floor();
        let k = ((y - self.origin_y) / self.resolution).floor();
        if c >= 0.0 && k >= 0.0 && c < self.width as f64 && k < self.height as f64 {
            Some((c as u32, k as u32))
        } else {
            None
        }
    }

    /// World centre of cell (c, k).
    pub fn cell_center(&self, c: u32, k: u32) -> (f64, f64) {
        (
            self.origin_x + (c as f64 + 0.5) * self.resolution,
            self.origin_y + (k as f64 + 0.5) * self.resolution,
        )
    }

    /// Linear index of (c, k).
    pub fn index(&self, c: u32, k: u32) -> usize {
        k as usize * self.width as usize + c as usize
    }
}

/// A named f32 grid over a [`GridGeometry`], row 0 south.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    /// Layer name, as listed in DESIGN.md (`probability`, `logodds`, `hits`, ...).
    pub name: String,
    /// `width·height` values, index `k·width + c`.
    pub data: Vec<f32>,
}

/// The layers of one map, all of one geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerSet {
    /// Shared geometry.
    pub geometry: GridGeometry,
    /// Layers in output order.
    pub layers: Vec<Layer>,
}

impl LayerSet {
    /// An empty set over a geometry.
    pub fn new(geometry: GridGeometry) -> Self {
        LayerSet {
            geometry,
            layers: Vec::new(),
        }
    }
    /// Add a layer; panics only on a programming error (wrong length).
    pub fn push(&mut self, name: &str, data: Vec<f32>) {
        assert_eq!(
            data.len(),
            self.geometry.len(),
            "layer {name} has the wrong length"
        );
        self.layers.push(Layer {
            name: name.to_string(),
            data,
        });
    }
    /// A layer by name.
    pub fn get(&self, name: &str) -> Option<&[f32]> {
        self.layers
            .iter()
            .find(|l| l.name == name)
            .map(|l| l.data.as_slice())
    }
}

/// A rectangle of rows `[row0, row0 + rows)` of a grid: the unit in which grids larger than one GPU
/// storage binding are processed. Row bands keep each tile contiguous in the row-major layers, so a
/// tile's result is a plain copy into the full grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowBand {
    /// First row.
    pub row0: u32,
    /// Number of rows.
    pub rows: u32,
}

/// Cut a grid into row bands of at most `max_cells` cells each (at least one row per band).
pub fn row_bands(geometry: &GridGeometry, max_cells: u64) -> Vec<RowBand> {
    let rows_per = (max_cells / geometry.width as u64).clamp(1, geometry.height as u64) as u32;
    let mut out = Vec::new();
    let mut row0 = 0;
    while row0 < geometry.height {
        let rows = rows_per.min(geometry.height - row0);
        out.push(RowBand { row0, rows });
        row0 += rows;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covering_contains_bounds_and_snaps_origin() {
        let g = GridGeometry::covering(-1.23, 0.04, 3.0, 2.0, 0.05).unwrap();
        assert!(
            g.origin_x <= -1.23 && g.origin_y <= 0.04,
            "origin must be below the bounds"
        );
        let (mx, my) = g.max_corner();
        assert!(mx > 3.0 && my > 2.0, "far corner must be above the bounds");
        assert!(
            g.cell_of(-1.23, 0.04).is_some() && g.cell_of(3.0, 2.0).is_some(),
            "both corners inside"
        );
    }

    #[test]
    fn a_huge_grid_error_stays_short() {
        let e = GridGeometry::covering(0.0, 0.0, 1e300, 1.0, 0.05)
            .unwrap_err()
            .to_string();
        assert!(
            e.len() < 200 && e.contains("1.000e300") && e.contains("x 21 cells"),
            "{e}"
        );
    }

    #[test]
    fn impossible_grids_are_errors() {
        assert!(
            GridGeometry::new(0.0, 0.0, 0.0, 10, 10).is_err(),
            "zero resolution"
        );
        assert!(
            GridGeometry::new(0.0, 0.0, f64::NAN, 10, 10).is_err(),
            "NaN resolution"
        );
        assert!(
            GridGeometry::new(0.0, 0.0, 0.1, 0, 10).is_err(),
            "zero width"
        );
        assert!(
            GridGeometry::covering(0.0, 0.0, 1e6, 1e6, 1e-4).is_err(),
            "10^20 cells"
        );
    }

    #[test]
    fn row_bands_cover_grid_once() {
        let g = GridGeometry::new(0.0, 0.0, 1.0, 7, 10).unwrap();
        let bands = row_bands(&g, 21);
        assert_eq!(
            bands.iter().map(|b| b.rows).sum::<u32>(),
            10,
            "every row once"
        );
        assert!(
            bands.iter().all(|b| b.rows as u64 * 7 <= 21),
            "no band over the cap"
        );
    }
}
