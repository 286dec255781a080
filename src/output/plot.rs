//! Line plots as PNG (optimisation traces, parameter sweeps): a grid of panels, each with a title,
//! its y range printed at the axis, a zero line when 0 is in range, and one polyline per series
//! with a colour legend. Drawn on an RGB canvas with the 5 × 7 font of [`super::png`]; no plotting
//! crate is needed for a few curves.

use std::path::Path;

use super::png::{draw_text, write_rgb};
use crate::error::Result;

/// One panel of [`write_line_plots`].
pub struct Panel {
    /// Title above the panel.
    pub title: String,
    /// `(label, colour, y values at x = 0, 1, …)`; NaN values leave gaps.
    pub series: Vec<(String, [u8; 3], Vec<f64>)>,
}

/// Distinct colours for series (blue, orange, green, red, purple, brown).
pub const SERIES_RGB: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

const PANEL_W: usize = 420;
const PANEL_H: usize = 240;
const LEFT: usize = 84;
const TOP: usize = 22;
const BOTTOM: usize = 18;
const RIGHT: usize = 10;

struct Canvas {
    w: usize,
    h: usize,
    img: Vec<u8>,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let o = 3 * (y as usize * self.w + x as usize);
            self.img[o..o + 3].copy_from_slice(&rgb);
        }
    }

    fn text(&mut self, x: usize, y: usize, s: &str, rgb: [u8; 3]) {
        draw_text(
            &mut |x, y, c| self.put(x as i64, y as i64, c),
            x,
            y,
            s,
            1,
            rgb,
        );
    }

    /// Bresenham's line, two pixels thick.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), rgb: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.put(x, y, rgb);
            self.put(x, y + 1, rgb);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
}

/// A short number for axis labels.
fn label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if (1e-2..1e4).contains(&v.abs()) {
        format!("{v:.3}")
    } else {
        format!("{v:.2e}")
    }
}

/// Write `panels` in a grid of `cols` columns as one PNG, atomically.
pub fn write_line_plots(path: &Path, panels: &[Panel], cols: usize) -> Result<()> {
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let mut c = Canvas {
        w: cols * PANEL_W,
        h: rows * PANEL_H,
        img: vec![255; 3 * cols * PANEL_W * rows * PANEL_H],
    };
    for (n, panel) in panels.iter().enumerate() {
        let (px, py) = ((n % cols) * PANEL_W, (n / cols) * PANEL_H);
        let (x0, y0) = (px + LEFT, py + TOP);
        let (pw, ph) = (PANEL_W - LEFT - RIGHT, PANEL_H - TOP - BOTTOM);
        c.text(px + 8, py + 6, &panel.title, [0, 0, 0]);
        let values = panel
            .series
            .iter()
            .flat_map(|s| s.2.iter())
            .copied()
            .filter(|v| v.is_finite());
        let (mut lo, mut hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        if hi - lo <= 1e-12 * hi.abs().max(1.0) {
            (lo, hi) = (lo - 0.5 * lo.abs().max(1e-3), hi + 0.5 * hi.abs().max(1e-3));
        }
        let n_x = panel
            .series
            .iter()
            .map(|s| s.2.len())
            .max()
            .unwrap_or(1)
            .max(2);
        let to_px = |i: usize, v: f64| {
            (
                (x0 as f64 + i as f64 / (n_x - 1) as f64 * (pw - 1) as f64).round() as i64,
                (y0 as f64 + (hi - v) / (hi - lo) * (ph - 1) as f64).round() as i64,
            )
        };
        let grey = [150, 150, 150];
        for x in x0..x0 + pw {
            c.put(x as i64, y0 as i64, grey);
            c.put(x as i64, (y0 + ph - 1) as i64, grey);
        }
        for y in y0..y0 + ph {
            c.put(x0 as i64, y as i64, grey);
            c.put((x0 + pw - 1) as i64, y as i64, grey);
        }
        if lo < 0.0 && hi > 0.0 {
            let (_, yz) = to_px(0, 0.0);
            for x in (x0..x0 + pw).step_by(3) {
                c.put(x as i64, yz, [200, 200, 200]);
            }
        }
        c.text(px + 4, y0, &label(hi), [0, 0, 0]);
        c.text(px + 4, y0 + ph - 7, &label(lo), [0, 0, 0]);
        c.text(x0, y0 + ph + 4, "0", [0, 0, 0]);
        let last = format!("{}", n_x - 1);
        c.text(x0 + pw - 6 * last.len(), y0 + ph + 4, &last, [0, 0, 0]);
        for (k, (name, rgb, ys)) in panel.series.iter().enumerate() {
            for i in 1..ys.len() {
                if ys[i - 1].is_finite() && ys[i].is_finite() {
                    c.line(to_px(i - 1, ys[i - 1]), to_px(i, ys[i]), *rgb);
                }
            }
            if ys.len() == 1 && ys[0].is_finite() {
                let (x, y) = to_px(0, ys[0]);
                c.line((x - 2, y), (x + 2, y), *rgb);
            }
            let ly = y0 + 6 + 11 * k;
            let lx = x0 + pw - 12 - 6 * name.chars().count() - 14;
            c.line(
                (lx as i64, ly as i64 + 3),
                (lx as i64 + 10, ly as i64 + 3),
                *rgb,
            );
            c.text(lx + 14, ly, name, [0, 0, 0]);
        }
    }
    write_rgb(path, c.w, c.h, &c.img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_written_and_reads_back_as_a_png_of_the_grid_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        let panels: Vec<Panel> = (0..3)
            .map(|k| Panel {
                title: format!("panel {k}: p01"),
                series: vec![
                    (
                        "hmm".into(),
                        SERIES_RGB[0],
                        (0..30).map(|i| (i as f64).sin()).collect(),
                    ),
                    ("flat".into(), SERIES_RGB[1], vec![2.0; 30]),
                    ("gap".into(), SERIES_RGB[2], vec![f64::NAN, 1.0, 2.0]),
                ],
            })
            .collect();
        write_line_plots(&path, &panels, 2).unwrap();
        let decoder =
            ::png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!(
            (info.width as usize, info.height as usize),
            (2 * PANEL_W, 2 * PANEL_H)
        );
    }
}
