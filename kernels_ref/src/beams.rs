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
    // The walk steps in f32 (`t_max += t_delta`), so on a long beam at a fine resolution it can
    // end rows away from the f64 end cell `ey`: each addition is off by at most 2⁻²⁴ of `t`, and
    // `t` stays within about `t_end`. The row range that culls beams (per tile, per thread band)
    // must cover that drift, or a band starting just past it loses the beam's last cells (its
    // hit): the campus at 4.65 mm lost one hit in 2 of 128 bands on two threads.
    // At most 2²⁴ rows, so that with the cells' limit above the bounds stay inside i32.
    let drift = (n_cells as f64 * (t_end + r) * f32::EPSILON as f64 / r)
        .ceil()
        .min((1 << 24) as f64) as i32;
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
        row_min: cy.min(ey) as i32 - 1 - drift,
        row_max: cy.max(ey) as i32 + 1 + drift,
    })
}

fn clamp_far(t: f64) -> f32 {
    if t >= T_FAR as f64 { T_FAR } else { t as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::beam_evidence::traverse;
    use crate::types::EvidenceParams;

    /// The rows `b`'s walk visits, on a grid `65536 × 32000` with the row cull switched off.
    fn walked_rows(b: &Beam) -> (i32, i32) {
        let p = EvidenceParams {
            width: 65536,
            row0: 0,
            rows: 32000,
            n_beams: 1,
        };
        let open = Beam {
            row_min: i32::MIN / 2,
            row_max: i32::MAX / 2,
            ..*b
        };
        let (mut lo, mut hi) = (i32::MAX, i32::MIN);
        traverse(&p, &open, |ix, _| {
            let row = (ix / p.width as usize) as i32;
            lo = lo.min(row);
            hi = hi.max(row);
        });
        (lo, hi)
    }

    /// Long beams at the campus's 4.65 mm: every row the f32 walk visits lies in the beam's
    /// `row_min..=row_max`. The first beam walked a row past the bounds of the f64 end cell ± 1
    /// (found among 200 000 random ones); the random ones check the bound on 2 000 more.
    #[test]
    fn the_row_bounds_cover_the_f32_walk_of_long_beams() {
        let r = 0.00465;
        let frame = BeamFrame {
            origin_x: -43.5,
            origin_y: -218.5,
            resolution: r,
        };
        let model = BeamModel {
            alpha: r,
            no_return: 80.0,
            max_range_is_free: false,
            free_range: 0.0,
            usable_range: f64::INFINITY,
        };
        let b = prepare_beam(
            &frame,
            &model,
            150.3792021156254,
            -139.90909369883192,
            4.434841541921784,
            48.86636568854537,
        )
        .unwrap();
        let (lo, hi) = walked_rows(&b);
        assert_eq!(lo, 6792, "the walk's last row (the case this test keeps)");
        assert!(
            b.row_min <= lo && hi <= b.row_max,
            "rows {lo}..={hi} outside {}..={}",
            b.row_min,
            b.row_max
        );
        let mut rng = crate::rng::SplitMix64::new(7);
        for _ in 0..2000 {
            let sx = 50.0 + 200.0 * rng.uniform();
            let sy = -158.0 + 70.0 * rng.uniform();
            let a = std::f64::consts::TAU * rng.uniform();
            let z = 1.0 + 49.0 * rng.uniform();
            let b = prepare_beam(&frame, &model, sx, sy, a, z).unwrap();
            let (lo, hi) = walked_rows(&b);
            assert!(
                b.row_min <= lo && hi <= b.row_max,
                "beam from ({sx}, {sy}) at {a}: rows {lo}..={hi} outside {}..={}",
                b.row_min,
                b.row_max
            );
        }
    }
}
