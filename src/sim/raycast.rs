//! Exact ray casting on a ground-truth grid: the true range `z*` of docs/methods.md A.2.
//!
//! Amanatides–Woo traversal in f64, with each boundary distance computed directly from the boundary's
//! world coordinate (never by accumulating increments), so a wall face on a cell boundary at distance
//! `d` gives `z* = d` to within a few ulps.

use crate::grid::GridGeometry;

/// Distance along the ray from `(x, y)` at world angle `angle` to the first occupied cell of
/// `occupied` (index `k·width + c`, row 0 south), capped at `z_max`.
///
/// A ray starting inside an occupied cell has range 0. Cells outside the grid (or beyond the end of
/// `occupied`) are free. A ray through a cell corner is blocked if the diagonal cell is occupied or
/// both cells beside the corner are (it cannot slip between two touching walls). Non-finite input,
/// or `z_max ≤ 0`, gives 0.
pub fn ray_cast(
    geometry: &GridGeometry,
    occupied: &[bool],
    x: f64,
    y: f64,
    angle: f64,
    z_max: f64,
) -> f64 {
    if !(x.is_finite() && y.is_finite() && angle.is_finite() && z_max > 0.0) {
        return 0.0;
    }
    let z_max = z_max.min(f64::MAX);
    let r = geometry.resolution;
    let (w, h) = (geometry.width as f64, geometry.height as f64);
    let (ox, oy) = (geometry.origin_x, geometry.origin_y);
    let occ = |c: f64, k: f64| -> bool {
        if c < 0.0 || k < 0.0 || c >= w || k >= h {
            return false;
        }
        occupied
            .get(k as usize * geometry.width as usize + c as usize)
            .copied()
            .unwrap_or(false)
    };
    let (dy, dx) = angle.sin_cos();
    let mut c = ((x - ox) / r).floor();
    let mut k = ((y - oy) / r).floor();
    if occ(c, k) {
        return 0.0;
    }
    let (sc, sk) = (
        if dx > 0.0 { 1.0 } else { -1.0 },
        if dy > 0.0 { 1.0 } else { -1.0 },
    );
    // Distance to the next boundary of cell index `cell` on one axis (world origin `o`, position `p`,
    // direction component `d`).
    let next = |cell: f64, o: f64, p: f64, d: f64| -> f64 {
        if d.abs() < 1e-300 {
            f64::INFINITY
        } else {
            let b = if d > 0.0 { cell + 1.0 } else { cell };
            ((o + b * r - p) / d).max(0.0)
        }
    };
    let mut tc = next(c, ox, x, dx);
    let mut tk = next(k, oy, y, dy);
    // Each step crosses one boundary; a ray of length z_max crosses at most |Δc| + |Δk| + 2 of them.
    let max_steps = (2.0 * (z_max / r).ceil() + 4.0).min(1e9) as u64;
    for _ in 0..max_steps {
        let t = tc.min(tk);
        if t >= z_max {
            return z_max;
        }
        let blocked = if tc < tk {
            c += sc;
            tc = next(c, ox, x, dx);
            occ(c, k)
        } else if tk < tc {
            k += sk;
            tk = next(k, oy, y, dy);
            occ(c, k)
        } else {
            let sides = occ(c + sc, k) && occ(c, k + sk);
            c += sc;
            k += sk;
            tc = next(c, ox, x, dx);
            tk = next(k, oy, y, dy);
            sides || occ(c, k)
        };
        if blocked {
            return t;
        }
        // Outside the grid and moving away from it: nothing left to hit.
        let away =
            |cell: f64, step: f64, n: f64| (cell < 0.0 && step < 0.0) || (cell >= n && step > 0.0);
        if away(c, sc, w) || away(k, sk, h) {
            return z_max;
        }
    }
    z_max
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 40 × 40 grid of 0.1 m cells, empty but for the given cells.
    fn grid(cells: &[(u32, u32)]) -> (GridGeometry, Vec<bool>) {
        let g = GridGeometry::new(0.0, 0.0, 0.1, 40, 40).unwrap();
        let mut occ = vec![false; g.len()];
        for &(c, k) in cells {
            occ[g.index(c, k)] = true;
        }
        (g, occ)
    }

    #[test]
    fn ray_cast_is_exact_at_a_wall_face() {
        // Column 15 occupied on every row: faces at x = 1.5 (west) and x = 1.6 (east).
        let cells: Vec<(u32, u32)> = (0..40).map(|k| (15, k)).collect();
        let (g, occ) = grid(&cells);
        let z = ray_cast(&g, &occ, 0.5, 0.55, 0.0, 3.0);
        assert!(
            (z - 1.0).abs() < 1e-9,
            "east-bound beam 1.0 m from the wall face measured {z}"
        );
        let z = ray_cast(&g, &occ, 2.6, 1.23, std::f64::consts::PI, 3.0);
        assert!(
            (z - 1.0).abs() < 1e-9,
            "west-bound beam 1.0 m from the east face measured {z}"
        );
        // Oblique: from (0.5, 0.55) at 30°, the face x = 1.5 is 1.0 / cos 30° away.
        let a = 30f64.to_radians();
        let z = ray_cast(&g, &occ, 0.5, 0.55, a, 3.0);
        assert!(
            (z - 1.0 / a.cos()).abs() < 1e-9,
            "oblique beam measured {z}, expected {}",
            1.0 / a.cos()
        );
    }

    #[test]
    fn ray_cast_vertical_walls_and_range_cap() {
        // Row 20 occupied: faces at y = 2.0 (south) and y = 2.1 (north).
        let cells: Vec<(u32, u32)> = (0..40).map(|c| (c, 20)).collect();
        let (g, occ) = grid(&cells);
        let z = ray_cast(&g, &occ, 1.03, 1.25, std::f64::consts::FRAC_PI_2, 3.0);
        assert!(
            (z - 0.75).abs() < 1e-9,
            "north-bound beam measured {z}, expected 0.75"
        );
        let z = ray_cast(&g, &occ, 1.03, 3.1, -std::f64::consts::FRAC_PI_2, 3.0);
        assert!(
            (z - 1.0).abs() < 1e-9,
            "south-bound beam measured {z}, expected 1.0"
        );
        let z = ray_cast(&g, &occ, 1.03, 1.25, std::f64::consts::FRAC_PI_2, 0.5);
        assert_eq!(z, 0.5, "a wall beyond z_max reads z_max");
        let z = ray_cast(&g, &occ, 1.03, 1.25, 0.0, 3.0);
        assert_eq!(z, 3.0, "a beam parallel to the wall reads z_max");
        let z = ray_cast(&g, &occ, 1.03, 2.05, 0.3, 3.0);
        assert_eq!(z, 0.0, "a beam starting inside an obstacle reads 0");
        let z = ray_cast(&g, &occ, 1.03, 1.25, -2.0, f64::INFINITY);
        assert_eq!(
            z,
            f64::MAX,
            "a beam leaving the grid ends at once, even with no range limit"
        );
        let z = ray_cast(&g, &occ, -1.0, 0.5, 0.0, 3.0);
        assert_eq!(z, 3.0, "a beam from outside sees nothing but the grid");
    }

    #[test]
    fn ray_cast_cannot_slip_through_a_closed_corner() {
        // Two cells touching at the corner (1.0, 1.0); a 45° ray from (0.55, 0.55) goes through it.
        let (g, occ) = grid(&[(10, 9), (9, 10)]);
        let z = ray_cast(&g, &occ, 0.55, 0.55, std::f64::consts::FRAC_PI_4, 3.0);
        let d = 0.45 * std::f64::consts::SQRT_2;
        assert!(
            (z - d).abs() < 1e-9,
            "the corner blocks the ray at {d}, measured {z}"
        );
    }
}
