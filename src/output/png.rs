//! PNG previews of maps: for looking at, not for exchanging numbers (use [`super::exr`] for that).
//!
//! All images are 8-bit RGB, north up (image row 0 = the grid's northern row), the map in the top
//! left and a legend strip below it: the colour ramp with its end values (and what the layer is),
//! the colour of cells without a value, and a scale bar in metres. Small grids are drawn with
//! `s × s` pixels per cell (`s` up to 8, so that the map is about [`MIN_PREVIEW_SIDE`] pixels on
//! its longer side); others one pixel per cell. Cells with no value — unobserved cells of an occupancy map, NaN cells of any layer — get the
//! light blue-grey [`UNKNOWN_RGB`], so that "never seen" is visibly different from an observed
//! p = 0.5 (mid grey).
//!
//! Grids wider or taller than [`MAX_PNG_SIDE`] are reduced by the smallest integer factor `f` that
//! brings both sides within the limit. Each pixel then shows the *maximum* over its `f × f` block of
//! cells (over the observed cells only, for occupancy): max pooling keeps a single occupied cell, a
//! thin wall or a lone hit visible, which averaging would wash out. Blocks are aligned at the
//! south-west corner of the grid; partial blocks lie along the north and east edges.

use std::io::Write;
use std::path::Path;

use super::atomic::write_atomic;
use crate::error::{Error, Result};
use crate::grid::GridGeometry;

/// Colour of cells without a value (unobserved, or NaN).
pub const UNKNOWN_RGB: [u8; 3] = [160, 170, 185];

/// The largest image side written; larger grids are downsampled (see the module docs).
pub const MAX_PNG_SIDE: u32 = 16384;

/// Grids smaller than this on their longer side are scaled up (whole pixels per cell, at most 8).
pub const MIN_PREVIEW_SIDE: u32 = 512;

/// How [`write_layer_png`] maps values to colours. Values outside `[min, max]` are clamped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ColorScale {
    /// Linear grey ramp: `min` black, `max` white.
    Gray {
        /// Value shown black.
        min: f32,
        /// Value shown white.
        max: f32,
    },
    /// Viridis (dark purple → yellow), linear or logarithmic in the value.
    Viridis {
        /// Value shown dark purple.
        min: f32,
        /// Value shown yellow.
        max: f32,
        /// Logarithmic scale; needs `min > 0`, and values `≤ 0` are shown like `min`.
        log: bool,
    },
}

/// Viridis (matplotlib, CC0) at 10 evenly spaced points, interpolated linearly in between.
const VIRIDIS: [[u8; 3]; 10] = [
    [68, 1, 84],
    [72, 40, 120],
    [62, 74, 137],
    [49, 104, 142],
    [38, 130, 142],
    [31, 158, 137],
    [53, 183, 121],
    [109, 205, 89],
    [180, 222, 44],
    [253, 231, 37],
];

/// Viridis at `t ∈ [0, 1]`.
fn viridis(t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f32;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f32;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    std::array::from_fn(|ch| (a[ch] as f32 + f * (b[ch] as f32 - a[ch] as f32)).round() as u8)
}

impl ColorScale {
    /// Reject ranges that cannot be drawn.
    fn validate(&self) -> Result<()> {
        let (min, max, log) = match *self {
            ColorScale::Gray { min, max } => (min, max, false),
            ColorScale::Viridis { min, max, log } => (min, max, log),
        };
        if !(min.is_finite() && max.is_finite() && max >= min) {
            return Err(Error::Param(format!(
                "colour scale range [{min}, {max}] must be finite with max >= min"
            )));
        }
        if log && min <= 0.0 {
            return Err(Error::Param(format!(
                "a logarithmic colour scale needs min > 0, got {min}"
            )));
        }
        Ok(())
    }

    /// Position of a (non-NaN) value on the scale, in `[0, 1]`; a zero-width range maps to 0.
    fn position(&self, v: f32) -> f32 {
        let (lo, hi, x) = match *self {
            ColorScale::Gray { min, max }
            | ColorScale::Viridis {
                min,
                max,
                log: false,
            } => (min, max, v),
            ColorScale::Viridis {
                min,
                max,
                log: true,
            } => {
                if v <= 0.0 {
                    return 0.0;
                }
                (min.ln(), max.ln(), v.ln())
            }
        };
        if hi > lo {
            ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
        } else {
            0.0
        }
    }

    /// Colour of a value; NaN is [`UNKNOWN_RGB`].
    fn colour(&self, v: f32) -> [u8; 3] {
        if v.is_nan() {
            return UNKNOWN_RGB;
        }
        let t = self.position(v);
        match self {
            ColorScale::Gray { .. } => [(255.0 * t).round() as u8; 3],
            ColorScale::Viridis { .. } => viridis(t),
        }
    }
}

/// Grey of an observed cell of occupancy probability `p`: free (0) white, occupied (1) black.
fn probability_grey(p: f32) -> [u8; 3] {
    [(255.0 * (1.0 - p.clamp(0.0, 1.0))).round() as u8; 3]
}

/// The downsampling factor for a grid (1 when it fits).
fn downsample_factor(g: &GridGeometry) -> u32 {
    g.width.max(g.height).div_ceil(MAX_PNG_SIDE).max(1)
}

/// Check that a layer matches the grid.
fn check_len(path: &Path, what: &str, len: usize, g: &GridGeometry) -> Result<()> {
    if len == g.len() {
        Ok(())
    } else {
        Err(Error::Param(format!(
            "{}: {what} has {len} values, the {} x {} grid has {} cells",
            path.display(),
            g.width,
            g.height,
            g.len()
        )))
    }
}

/// A png failure while writing `path`.
fn png_error(path: &Path, e: ::png::EncodingError) -> Error {
    match e {
        ::png::EncodingError::IoError(io) => Error::io(path, io),
        other => Error::Param(format!("{}: cannot encode PNG: {other}", path.display())),
    }
}

/// Pixels per cell side of a grid drawn without downsampling ([`MIN_PREVIEW_SIDE`]).
pub fn upscale_factor(g: &GridGeometry) -> u32 {
    (MIN_PREVIEW_SIDE / g.width.max(g.height).max(1)).clamp(1, 8)
}

/// What the legend strip below a preview explains.
struct Legend {
    /// What the colours show, e.g. "p(occupied)" or "variance".
    title: String,
    /// The ramp: colour at position `t ∈ [0, 1]`.
    ramp: Box<dyn Fn(f32) -> [u8; 3]>,
    /// Labels under the ramp's start, middle (if any) and end.
    ticks: [String; 3],
}

/// Text height of the legend font at scale `ts`, and the strip's height.
fn legend_height(ts: usize) -> usize {
    36 * ts
}

/// A label with 3 significant digits and no trailing zeros ("0.25", "1200", "3e-05").
fn short_number(v: f32) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let t = format!("{v:.digits$}");
        if t.contains('.') {
            t.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            t
        }
    } else {
        format!("{v:.1e}")
    }
}

/// A scale bar length (1, 2 or 5 × 10^k m) about a fifth of `width_px` and its pixel length.
fn scale_bar(metres_per_px: f64, width_px: usize) -> (f64, usize) {
    let target = metres_per_px * (width_px as f64 / 5.0).max(40.0);
    let k = 10f64.powf(target.log10().floor());
    let len = [5.0, 2.0, 1.0]
        .into_iter()
        .map(|m| m * k)
        .find(|&l| l <= target)
        .unwrap_or(k);
    (len, (len / metres_per_px).round().max(1.0) as usize)
}

/// The legend strip, `width` pixels wide (at least [`legend_width`]), as RGB rows.
/// `metres_per_px`: the map's scale, for the scale bar.
fn legend_strip(l: &Legend, metres_per_px: f64, width: usize, ts: usize) -> Vec<u8> {
    let h = legend_height(ts);
    let mut img = vec![255u8; 3 * width * h];
    let mut put = |x: usize, y: usize, rgb: [u8; 3]| {
        if x < width && y < h {
            let o = 3 * (y * width + x);
            img[o..o + 3].copy_from_slice(&rgb);
        }
    };
    let text = |put: &mut dyn FnMut(usize, usize, [u8; 3]), x: usize, y: usize, s: &str| {
        draw_text(put, x, y, s, ts, [40, 40, 40]);
    };
    let text_w = |s: &str| s.chars().count() * 6 * ts;
    let (x0, bar_w) = (8 * ts, 200 * ts);
    text(&mut put, x0, 4 * ts, &l.title);
    let (by, bh) = (14 * ts, 8 * ts);
    for x in 0..bar_w {
        let rgb = (l.ramp)(x as f32 / (bar_w - 1) as f32);
        for y in by..by + bh {
            put(x0 + x, y, rgb);
        }
    }
    for x in x0 - 1..=x0 + bar_w {
        put(x, by - 1, [60, 60, 60]);
        put(x, by + bh, [60, 60, 60]);
    }
    for y in by - 1..=by + bh {
        put(x0 - 1, y, [60, 60, 60]);
        put(x0 + bar_w, y, [60, 60, 60]);
    }
    let ty = by + bh + 3 * ts;
    text(&mut put, x0, ty, &l.ticks[0]);
    text(
        &mut put,
        x0 + bar_w / 2 - text_w(&l.ticks[1]) / 2,
        ty,
        &l.ticks[1],
    );
    text(
        &mut put,
        (x0 + bar_w).saturating_sub(text_w(&l.ticks[2])),
        ty,
        &l.ticks[2],
    );
    // The colour of cells without a value.
    let sx = x0 + bar_w + 16 * ts;
    for y in by..by + bh {
        for x in sx..sx + bh {
            let edge = y == by || x == sx || y == by + bh - 1 || x == sx + bh - 1;
            put(x, y, if edge { [60, 60, 60] } else { UNKNOWN_RGB });
        }
    }
    text(&mut put, sx + bh + 4 * ts, by + ts / 2, "unknown");
    // Scale bar.
    let bx = sx + bh + 4 * ts + text_w("unknown") + 20 * ts;
    let (metres, px) = scale_bar(metres_per_px, width);
    if bx + px < width {
        for x in bx..bx + px {
            for y in by + bh / 2 - ts..by + bh / 2 + ts {
                put(x, y, [40, 40, 40]);
            }
        }
        for y in by..by + bh {
            for w in 0..ts {
                put(bx + w, y, [40, 40, 40]);
                put(bx + px - 1 - w, y, [40, 40, 40]);
            }
        }
        text(
            &mut put,
            bx,
            ty,
            &format!("{} m", short_number(metres as f32)),
        );
    }
    img
}

/// The narrowest strip that holds the legend with a 40-pixel scale bar.
fn legend_width(ts: usize) -> usize {
    8 * ts + 200 * ts + 16 * ts + 8 * ts + 4 * ts + 7 * 6 * ts + 20 * ts + 40 * ts + 8 * ts
}

/// Write a north-up RGB image of the grid with its legend below, atomically. `value(i)` is the
/// value of cell `i` (row 0 south) or `None` for no value; blocks are max-pooled (see the module
/// docs) and the pooled value coloured by `colour`; a block without values is [`UNKNOWN_RGB`].
fn render(
    path: &Path,
    g: &GridGeometry,
    value: impl Fn(usize) -> Option<f32>,
    colour: impl Fn(f32) -> [u8; 3],
    legend: &Legend,
) -> Result<()> {
    let f = downsample_factor(g) as usize;
    let s = if f == 1 {
        upscale_factor(g) as usize
    } else {
        1
    };
    let (w, h) = (g.width as usize, g.height as usize);
    let (map_w, map_h) = (w.div_ceil(f) * s, h.div_ceil(f) * s);
    let ts = (map_w / 600).clamp(1, 4);
    let out_w = map_w.max(legend_width(ts));
    let out_h = map_h + legend_height(ts);
    let metres_per_px = g.resolution * f as f64 / s as f64;
    write_atomic(path, |file| {
        let mut encoder = ::png::Encoder::new(&mut *file, out_w as u32, out_h as u32);
        encoder.set_color(::png::ColorType::Rgb);
        encoder.set_depth(::png::BitDepth::Eight);
        encoder.set_compression(::png::Compression::Fast);
        let mut writer = encoder.write_header().map_err(|e| png_error(path, e))?;
        let mut stream = writer.stream_writer().map_err(|e| png_error(path, e))?;
        let mut pooled: Vec<Option<f32>> = vec![None; map_w / s];
        let mut row = vec![255u8; 3 * out_w];
        for out_k in (0..map_h / s).rev() {
            // Output row `map_h/s - 1 - out_k` (counted from the top) covers grid rows of block out_k.
            pooled.fill(None);
            for k in out_k * f..((out_k + 1) * f).min(h) {
                for c in 0..w {
                    if let Some(v) = value(k * w + c) {
                        let slot = &mut pooled[c / f];
                        *slot = Some(slot.map_or(v, |m| m.max(v)));
                    }
                }
            }
            for (px, v) in row.chunks_exact_mut(3 * s).zip(&pooled) {
                let rgb = v.map_or(UNKNOWN_RGB, &colour);
                for p in px.chunks_exact_mut(3) {
                    p.copy_from_slice(&rgb);
                }
            }
            for _ in 0..s {
                stream.write_all(&row).map_err(|e| Error::io(path, e))?;
            }
        }
        stream
            .write_all(&legend_strip(legend, metres_per_px, out_w, ts))
            .map_err(|e| Error::io(path, e))?;
        stream.finish().map_err(|e| png_error(path, e))?;
        writer.finish().map_err(|e| png_error(path, e))
    })
}

/// Write an occupancy map as a north-up PNG preview, atomically.
///
/// Observed cells (`observed > 0`) are grey `255·(1 − p)` (free white, occupied black, p clamped to
/// [0, 1]); unobserved cells and observed cells with a NaN probability are [`UNKNOWN_RGB`]. Grids
/// over [`MAX_PNG_SIDE`] are max-pooled over observed cells (the most occupied wins).
pub fn write_probability_png(
    path: &Path,
    geometry: &GridGeometry,
    probability: &[f32],
    observed: &[f32],
) -> Result<()> {
    check_len(path, "probability", probability.len(), geometry)?;
    check_len(path, "observed", observed.len(), geometry)?;
    let legend = Legend {
        title: "p(occupied)".into(),
        ramp: Box::new(probability_grey),
        ticks: ["0 free".into(), "0.5".into(), "1 occupied".into()],
    };
    render(
        path,
        geometry,
        |i| Some(probability[i]).filter(|p| observed[i] > 0.0 && !p.is_nan()),
        probability_grey,
        &legend,
    )
}

/// Write any layer (hits, misses, variance, ...) as a north-up PNG preview coloured by `scale`,
/// atomically. NaN cells are [`UNKNOWN_RGB`]; grids over [`MAX_PNG_SIDE`] are max-pooled over the
/// non-NaN cells.
///
/// Errors: [`Error::Param`] for a wrong length or an unusable scale (non-finite or inverted range,
/// log scale with `min ≤ 0`).
pub fn write_layer_png(
    path: &Path,
    geometry: &GridGeometry,
    data: &[f32],
    scale: ColorScale,
) -> Result<()> {
    check_len(path, "layer", data.len(), geometry)?;
    scale.validate()?;
    // The file's stem names the layer ("variance", "expected_duration").
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().replace('_', " "))
        .unwrap_or_default();
    let (min, max, log) = match scale {
        ColorScale::Gray { min, max } => (min, max, false),
        ColorScale::Viridis { min, max, log } => (min, max, log),
    };
    let mid = if log {
        (min * max).sqrt()
    } else {
        0.5 * (min + max)
    };
    let legend = Legend {
        title: if log {
            format!("{name} (log scale)")
        } else {
            name
        },
        ramp: Box::new(move |t| match scale {
            ColorScale::Gray { .. } => [(255.0 * t).round() as u8; 3],
            ColorScale::Viridis { .. } => viridis(t),
        }),
        ticks: [short_number(min), short_number(mid), short_number(max)],
    };
    render(
        path,
        geometry,
        |i| Some(data[i]).filter(|v| !v.is_nan()),
        |v| scale.colour(v),
        &legend,
    )
}

/// Write several probability maps of one small grid side by side (`cols` per row, 4-pixel white
/// gaps, each cell drawn as an `s × s` block with `s` chosen so a panel is about 200 pixels wide),
/// north up, free white, occupied black, NaN [`UNKNOWN_RGB`], each under its label (`labels[n]`,
/// e.g. the swept value; cut to the panel's width), with the probability legend below. For
/// parameter sweeps (the thesis's Figs 4.10–4.12); grids larger than 2048 cells on a side are
/// refused.
pub fn write_panel_png(
    path: &Path,
    geometry: &GridGeometry,
    maps: &[&[f32]],
    labels: &[String],
    cols: usize,
) -> Result<()> {
    let (w, h) = (geometry.width as usize, geometry.height as usize);
    if maps.is_empty() || cols == 0 || w.max(h) > 2048 || labels.len() != maps.len() {
        return Err(Error::Param(format!(
            "{}: a panel needs at least one map with one label each, cols ≥ 1 and a grid ≤ 2048 \
             cells a side",
            path.display()
        )));
    }
    for m in maps {
        check_len(path, "panel map", m.len(), geometry)?;
    }
    let s = (200 / w.max(h)).max(1);
    let gap = 4;
    let label_h = 12;
    let cols = cols.min(maps.len());
    let rows = maps.len().div_ceil(cols);
    let (pw, ph) = (w * s, h * s);
    let map_w = cols * pw + (cols - 1) * gap;
    let map_h = rows * (label_h + ph) + (rows - 1) * gap;
    let out_w = map_w.max(legend_width(1));
    let mut img = vec![255u8; 3 * out_w * map_h];
    for (n, m) in maps.iter().enumerate() {
        let (x0, y0) = ((n % cols) * (pw + gap), (n / cols) * (label_h + ph + gap));
        let fits = (pw / 6).max(1);
        let label: String = labels[n].chars().take(fits).collect();
        let mut put = |x: usize, y: usize, rgb: [u8; 3]| {
            if x < out_w && y < map_h {
                let o = 3 * (y * out_w + x);
                img[o..o + 3].copy_from_slice(&rgb);
            }
        };
        draw_text(&mut put, x0, y0 + 2, &label, 1, [40, 40, 40]);
        let y0 = y0 + label_h;
        for k in 0..h {
            for c in 0..w {
                let p = m[k * w + c];
                let rgb = if p.is_nan() {
                    UNKNOWN_RGB
                } else {
                    probability_grey(p)
                };
                // Row 0 of the grid is south: it goes to the bottom of the panel.
                for dy in 0..s {
                    let y = y0 + (h - 1 - k) * s + dy;
                    for dx in 0..s {
                        let o = 3 * (y * out_w + x0 + c * s + dx);
                        img[o..o + 3].copy_from_slice(&rgb);
                    }
                }
            }
        }
    }
    let legend = Legend {
        title: "p(occupied)".into(),
        ramp: Box::new(probability_grey),
        ticks: ["0 free".into(), "0.5".into(), "1 occupied".into()],
    };
    img.extend(legend_strip(
        &legend,
        geometry.resolution / s as f64,
        out_w,
        1,
    ));
    write_rgb(path, out_w, map_h + legend_height(1), &img)
}

/// Write a whole RGB image (`3·w·h` bytes, top row first) as a PNG, atomically.
pub(crate) fn write_rgb(path: &Path, w: usize, h: usize, img: &[u8]) -> Result<()> {
    write_atomic(path, |file| {
        let mut encoder = ::png::Encoder::new(&mut *file, w as u32, h as u32);
        encoder.set_color(::png::ColorType::Rgb);
        encoder.set_depth(::png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(|e| png_error(path, e))?;
        writer
            .write_image_data(img)
            .map_err(|e| png_error(path, e))?;
        writer.finish().map_err(|e| png_error(path, e))
    })
}

/// A 5 × 7 bitmap font for legend and plot labels: lowercase letters, digits, a few signs and
/// space (other capitals than F and Q render as lowercase). Each glyph
/// is 7 rows of 5 bits (bit 4 = leftmost column). Other characters render as a box.
pub(crate) fn glyph(ch: char) -> [u8; 7] {
    match ch {
        'a' => [0, 0, 14, 1, 15, 17, 15],
        'b' => [16, 16, 22, 25, 17, 17, 30],
        'c' => [0, 0, 14, 16, 16, 17, 14],
        'd' => [1, 1, 13, 19, 17, 17, 15],
        'e' => [0, 0, 14, 17, 31, 16, 14],
        'f' => [6, 9, 8, 28, 8, 8, 8],
        'i' => [4, 0, 12, 4, 4, 4, 14],
        'm' => [0, 0, 26, 21, 21, 17, 17],
        'n' => [0, 0, 22, 25, 17, 17, 17],
        'o' => [0, 0, 14, 17, 17, 17, 14],
        'p' => [0, 0, 30, 17, 30, 16, 16],
        'r' => [0, 0, 22, 25, 16, 16, 16],
        's' => [0, 0, 15, 16, 14, 1, 30],
        't' => [8, 8, 28, 8, 8, 9, 6],
        'u' => [0, 0, 17, 17, 17, 19, 13],
        'v' => [0, 0, 17, 17, 17, 10, 4],
        'y' => [0, 0, 17, 17, 15, 1, 14],
        'g' => [0, 0, 15, 17, 15, 1, 14],
        'h' => [16, 16, 22, 25, 17, 17, 17],
        'j' => [2, 0, 6, 2, 2, 18, 12],
        'k' => [16, 16, 18, 20, 24, 20, 18],
        'l' => [12, 4, 4, 4, 4, 4, 14],
        'q' => [0, 0, 13, 19, 15, 1, 1],
        'w' => [0, 0, 17, 17, 21, 21, 10],
        'x' => [0, 0, 17, 10, 4, 10, 17],
        'z' => [0, 0, 31, 2, 4, 8, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        ' ' => [0; 7],
        c if c.is_ascii_uppercase() => glyph(c.to_ascii_lowercase()),
        _ => [31, 17, 17, 17, 17, 17, 31],
    }
}

/// Draw `text` in the 5 × 7 font of [`glyph`] with its top left at `(x, y)`, each font pixel
/// `ts × ts` image pixels, through `put` (which clips to its image).
pub(crate) fn draw_text(
    put: &mut dyn FnMut(usize, usize, [u8; 3]),
    x: usize,
    y: usize,
    text: &str,
    ts: usize,
    rgb: [u8; 3],
) {
    for (k, ch) in text.chars().enumerate() {
        for (gy, bits) in glyph(ch).iter().enumerate() {
            for gx in 0..5 {
                if bits & (16 >> gx) != 0 {
                    for sy in 0..ts {
                        for sx in 0..ts {
                            put(x + (k * 6 + gx) * ts + sx, y + gy * ts + sy, rgb);
                        }
                    }
                }
            }
        }
    }
}

/// Write a class map (`class[i]` indexes `colours`; codes past the end are [`UNKNOWN_RGB`]) as a
/// north-up PNG with a legend strip below it: one swatch and label per `(name, colour)`. Each cell
/// is drawn as an `s × s` block so that the map is at least ~400 pixels wide; grids over
/// [`MAX_PNG_SIDE`] are subsampled (every f-th cell).
pub fn write_class_png(
    path: &Path,
    geometry: &GridGeometry,
    class: &[u8],
    colours: &[[u8; 3]],
    legend: &[(&str, [u8; 3])],
) -> Result<()> {
    if class.len() != geometry.len() {
        return Err(Error::Param(format!(
            "{}: class layer has {} cells, the grid {}",
            path.display(),
            class.len(),
            geometry.len()
        )));
    }
    let (w, h) = (geometry.width as usize, geometry.height as usize);
    let f = downsample_factor(geometry) as usize;
    let (mw, mh) = (w.div_ceil(f), h.div_ceil(f));
    let s = (400 / mw.max(1)).clamp(1, 8);
    let (text_scale, line) = (2usize, 20usize);
    let label_w = |n: &str| n.chars().count() * 6 * text_scale;
    let legend_w = legend
        .iter()
        .map(|(n, _)| 24 + label_w(n))
        .max()
        .unwrap_or(0)
        + 8;
    let out_w = (mw * s).max(legend_w);
    let out_h = mh * s + 8 + legend.len() * line;
    let mut img = vec![255u8; 3 * out_w * out_h];
    let mut put = |x: usize, y: usize, rgb: [u8; 3]| {
        if x < out_w && y < out_h {
            let o = 3 * (y * out_w + x);
            img[o..o + 3].copy_from_slice(&rgb);
        }
    };
    for mk in 0..mh {
        for mc in 0..mw {
            let c = class[(mk * f).min(h - 1) * w + (mc * f).min(w - 1)] as usize;
            let rgb = colours.get(c).copied().unwrap_or(UNKNOWN_RGB);
            for dy in 0..s {
                for dx in 0..s {
                    // Row 0 of the grid is south: it goes to the bottom of the map.
                    put(mc * s + dx, (mh - 1 - mk) * s + dy, rgb);
                }
            }
        }
    }
    for (n, (name, rgb)) in legend.iter().enumerate() {
        let y0 = mh * s + 8 + n * line;
        for dy in 0..14 {
            for dx in 0..14 {
                // A dark frame, so the white swatch shows.
                let edge = dy == 0 || dx == 0 || dy == 13 || dx == 13;
                put(4 + dx, y0 + dy, if edge { [60, 60, 60] } else { *rgb });
            }
        }
        draw_text(&mut put, 24, y0, name, text_scale, [0, 0, 0]);
    }
    write_rgb(path, out_w, out_h, &img)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_hits_its_end_points_and_is_monotone_in_green() {
        assert_eq!(viridis(0.0), VIRIDIS[0]);
        assert_eq!(viridis(1.0), VIRIDIS[9]);
        assert_eq!(viridis(-3.0), VIRIDIS[0], "clamped below");
        let greens: Vec<u8> = (0..=100).map(|i| viridis(i as f32 / 100.0)[1]).collect();
        assert!(
            greens.windows(2).all(|w| w[0] <= w[1]),
            "viridis gets lighter: {greens:?}"
        );
    }

    #[test]
    fn scales_map_range_ends_and_nan() {
        let g = ColorScale::Gray { min: 2.0, max: 4.0 };
        assert_eq!(g.colour(2.0), [0; 3]);
        assert_eq!(g.colour(4.0), [255; 3]);
        assert_eq!(g.colour(3.0), [128; 3]);
        assert_eq!(g.colour(100.0), [255; 3], "clamped above");
        assert_eq!(g.colour(f32::NAN), UNKNOWN_RGB);
        let l = ColorScale::Viridis {
            min: 1.0,
            max: 100.0,
            log: true,
        };
        assert_eq!(
            l.position(10.0),
            0.5,
            "log scale: 10 is half way from 1 to 100"
        );
        assert_eq!(l.position(0.0), 0.0, "zero counts shown like min");
        assert!(
            ColorScale::Viridis {
                min: 0.0,
                max: 1.0,
                log: true
            }
            .validate()
            .is_err(),
            "log needs min > 0"
        );
        assert!(
            ColorScale::Gray { min: 1.0, max: 0.0 }.validate().is_err(),
            "inverted range"
        );
        assert!(
            ColorScale::Gray {
                min: 0.0,
                max: f32::NAN
            }
            .validate()
            .is_err(),
            "NaN range"
        );
        assert_eq!(
            ColorScale::Gray { min: 1.0, max: 1.0 }.colour(1.0),
            [0; 3],
            "zero-width range"
        );
    }

    #[test]
    fn unknown_differs_from_half() {
        assert_ne!(probability_grey(0.5), UNKNOWN_RGB);
        assert_eq!(probability_grey(0.0), [255; 3]);
        assert_eq!(probability_grey(1.0), [0; 3]);
    }

    #[test]
    fn downsample_factor_keeps_sides_within_limit() {
        let fit = GridGeometry::new(0.0, 0.0, 1.0, MAX_PNG_SIDE, 10).unwrap();
        assert_eq!(downsample_factor(&fit), 1);
        let over = GridGeometry::new(0.0, 0.0, 1.0, 3, 2 * MAX_PNG_SIDE + 1).unwrap();
        assert_eq!(downsample_factor(&over), 3);
    }
}
