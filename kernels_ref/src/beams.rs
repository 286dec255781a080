//! Host-side beam preparation shared by both backends: a range reading becomes a [`Beam`] record
//! (start cell, boundary distances, segment length, hit threshold), following the inverse sensor
//! model of docs/methods.md A.3 with the mid-parameter rule of A.4.

use crate::types::{Beam, T_FAR};

/// How a range reading is interpreted (docs/methods.md A.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamModel {
    /// Obstacle thickness `α` in metres (default: one cell).
    pub alpha: f64,
    /// Readings at or above this value are "no return" (the sensor's no-return code or `--max-range`);
    /// `f64::INFINITY` when every reading is a return.
    pub no_return: f64,
    /// Table 9.2's switch: does a no-return beam mark its whole ray free (up to `free_range`)?
    pub max_range_is_free: bool,
    /// How far a no-return beam clears when `max_range_is_free` (metres).
    pub free_range: f64,
    /// Returns beyond this distance are clipped to it and count only as free space (GMapping's
    /// "usable range"); `f64::INFINITY` keeps every return.
    pub usable_range: f64,
}

/// What a reading contributes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// A return at this range: free cells up to it, hit cells around it.
    Hit(f64),
    /// Free space only, up to this range (a no-return beam with `max_range_is_free`, or a clipped return).
    Free(f64),
    /// Nothing (no return and max range not free, or a zero/invalid reading).
    None,
}

impl BeamModel {
    /// Classify a raw reading.
    pub fn classify(&self, z: f64) -> Reading {
        if !(z.is_finite() && z > 0.0) {
            return Reading::None;
        }
        if z >= self.no_return {
            return if self.max_range_is_free {
                Reading::Free(self.free_range.min(self.usable_range))
            } else {
                Reading::None
            };
        }
        if z > self.usable_range {
            return Reading::Free(self.usable_range);
        }
        Reading::Hit(z)
    }
}

/// The geometry a beam is prepared against: origin of the grid and cell side (metres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamFrame {
    /// World x of the grid's lower-left corner.
    pub origin_x: f64,
    /// World y of the grid's lower-left corner.
    pub origin_y: f64,
    /// Cell side.
    pub resolution: f64,
}

/// Prepare one beam from sensor position `(sx, sy)` at world angle `angle`, or `None` if the reading
/// contributes nothing.
pub fn prepare_beam(
    frame: &BeamFrame,
    model: &BeamModel,
    sx: f64,
    sy: f64,
    angle: f64,
    z: f64,
) -> Option<Beam> {
    let (t_end, t_hit2) = match model.classify(z) {
        Reading::Hit(z) => (
            (z + model.alpha / 2.0).min(model.no_return),
            2.0 * z - model.alpha,
        ),
        Reading::Free(l) if l > 0.0 => (l, f64::INFINITY),
        _ => return None,
    };
    let r = frame.resolution;
    let (dy, dx) = angle.sin_cos();
    let px = sx - frame.origin_x;
    let py = sy - frame.origin_y;
    let cx = (px / r).floor();
    let cy = (py / r).floor();
    // A cell index beyond i32 means the pose is absurdly far from the grid: drop the beam rather than wrap.
    let ex = ((px + t_end * dx) / r).floor();
    let ey = ((py + t_end * dy) / r).floor();
    let lim = (i32::MAX / 2) as f64;
    if [cx, cy, ex, ey].iter().any(|v| v.abs() > lim) {
        return None;
    }
    let axis = |p: f64, c: f64, d: f64| -> (i32, f32, f32) {
        if d.abs() < 1e-12 {
            (1, T_FAR, 0.0)
        } else if d > 0.0 {
            (1, clamp_far(((c + 1.0) * r - p) / d), clamp_far(r / d))
        } else {
            (-1, clamp_far((c * r - p) / d), clamp_far(-r / d))
        }
    };
    let (step_x, t_max_x, t_delta_x) = axis(px, cx, dx);
    let (step_y, t_max_y, t_delta_y) = axis(py, cy, dy);
    let n_cells = ((ex - cx).abs() + (ey - cy).abs()) as u32 + 2;
    Some(Beam {
        cell_x: cx as i32,
        cell_y: cy as i32,
        step_x,
        step_y,
        t_max_x,
        t_max_y,
        t_delta_x,
        t_delta_y,
        t_end: t_end as f32,
        t_hit2: clamp_far(t_hit2),
        n_cells,
        row_min: cy.min(ey) as i32 - 1,
        row_max: cy.max(ey) as i32 + 1,
    })
}

fn clamp_far(t: f64) -> f32 {
    if t >= T_FAR as f64 { T_FAR } else { t as f32 }
}
