//! OpenEXR output of all layers of a map: the lossless, full-precision exchange format.
//!
//! One single-part scan-line image with one 32-bit float channel per layer, the channel named like
//! the layer (`probability`, `logodds`, `hits`, ...). Image row 0 is the *north* edge (images are
//! top-down), so rows are flipped on the way out and back in. ZIP compression (16 lines a block) is
//! lossless on the bytes, so a write → read round trip is bit exact, NaN payloads included.
//!
//! The geometry travels in the header as custom `double` attributes `fieldmap.origin_x`,
//! `fieldmap.origin_y` and `fieldmap.resolution` (width and height are the image size). OpenEXR
//! stores channels sorted by name, so the layer order is kept in a `stringvector` attribute
//! `fieldmap.layers`. Other EXR tools ignore all of these and still show the channels.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use ::exr::prelude::{
    AnyChannel, AnyChannels, AttributeValue, Encoding, FlatSamples, Image, LayerAttributes,
    ReadChannels, ReadLayers, SmallVec, Text, WritableImage, read,
};

use super::atomic::write_atomic;
use crate::error::{Error, Location, Result};
use crate::grid::{GridGeometry, Layer, LayerSet};

/// Header attribute holding [`GridGeometry::origin_x`].
pub const ATTR_ORIGIN_X: &str = "fieldmap.origin_x";
/// Header attribute holding [`GridGeometry::origin_y`].
pub const ATTR_ORIGIN_Y: &str = "fieldmap.origin_y";
/// Header attribute holding [`GridGeometry::resolution`].
pub const ATTR_RESOLUTION: &str = "fieldmap.resolution";
/// Header attribute listing the layer names in their original order.
pub const ATTR_LAYERS: &str = "fieldmap.layers";

/// `data` (row 0 south, `width` columns) with its rows in reverse order.
fn flip_rows(data: &[f32], width: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(data.len());
    for row in data.chunks_exact(width).rev() {
        out.extend_from_slice(row);
    }
    out
}

/// An exr failure while writing `path`.
fn write_error(path: &Path, e: ::exr::error::Error) -> Error {
    match e {
        ::exr::error::Error::Io(io) => Error::io(path, io),
        other => Error::Param(format!("{}: cannot write OpenEXR: {other}", path.display())),
    }
}

/// The fieldmap attributes of the header: geometry and the original layer order.
fn header_attributes(g: &GridGeometry, names: Vec<Text>) -> LayerAttributes {
    let mut attributes = LayerAttributes::default();
    for (key, value) in [
        (ATTR_ORIGIN_X, g.origin_x),
        (ATTR_ORIGIN_Y, g.origin_y),
        (ATTR_RESOLUTION, g.resolution),
    ] {
        attributes
            .other
            .insert(Text::from(key), AttributeValue::F64(value));
    }
    attributes
        .other
        .insert(Text::from(ATTR_LAYERS), AttributeValue::TextVector(names));
    attributes
}

/// A layer name as an EXR channel name: non-empty, Latin-1, not repeated.
fn channel_name(path: &Path, name: &str, seen: &[Text]) -> Result<Text> {
    let text = Text::new_or_none(name)
        .filter(|_| !name.is_empty())
        .ok_or_else(|| {
            Error::Param(format!(
                "{}: layer name {name:?} is not a valid EXR channel name",
                path.display()
            ))
        })?;
    if seen.contains(&text) {
        return Err(Error::Param(format!(
            "{}: layer {name} appears twice",
            path.display()
        )));
    }
    Ok(text)
}

/// Write all layers of `layers` to `path` as one OpenEXR image (see the module docs), atomically.
///
/// Errors: [`Error::Param`] for an empty set, a layer of the wrong length, or a layer name that is
/// empty, repeated or not Latin-1; [`Error::Io`] naming `path` for file system failures.
pub fn write_exr(path: &Path, layers: &LayerSet) -> Result<()> {
    let g = &layers.geometry;
    if layers.layers.is_empty() {
        return Err(Error::Param(format!(
            "{}: no layers to write",
            path.display()
        )));
    }
    let mut names: Vec<Text> = Vec::with_capacity(layers.layers.len());
    let mut channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::new();
    for Layer { name, data } in &layers.layers {
        if data.len() != g.len() {
            return Err(Error::Param(format!(
                "{}: layer {name} has {} values, the grid has {} cells",
                path.display(),
                data.len(),
                g.len()
            )));
        }
        let text = channel_name(path, name, &names)?;
        names.push(text.clone());
        channels.push(AnyChannel::new(
            text,
            FlatSamples::F32(flip_rows(data, g.width as usize)),
        ));
    }

    let attributes = header_attributes(g, names);
    let layer = ::exr::prelude::Layer::new(
        (g.width as usize, g.height as usize),
        attributes,
        Encoding::SMALL_LOSSLESS,
        AnyChannels::sort(channels),
    );
    let image = Image::from_layer(layer);
    write_atomic(path, |w| {
        image
            .write()
            .to_buffered(w)
            .map_err(|e| write_error(path, e))
    })
}

/// Scan lines per ZIP block, as in [`write_exr`] (`Encoding::SMALL_LOSSLESS`).
pub const EXR_BLOCK_LINES: u32 = 16;

/// A band of blocks on its way to the writer thread: `(index in increasing y, block)`.
type BlockBatch = Vec<(usize, ::exr::block::UncompressedBlock)>;

/// [`write_exr`] band by band, for maps too large to hold (`crate::banded`): the same file (one
/// f32 channel per layer, the same header attributes, ZIP16 scan-line blocks), written atomically by
/// a thread that compresses each band's blocks in parallel while the next band is computed.
///
/// Bands may come in any order but must start on a block boundary: the north edge of each band
/// (image row `height − row0 − rows`) a multiple of [`EXR_BLOCK_LINES`]. Dropped without
/// [`ExrBandWriter::finish`], the writer thread stops and the temporary file is removed.
pub struct ExrBandWriter {
    path: std::path::PathBuf,
    geometry: GridGeometry,
    /// Layer names in the caller's order, and each sorted channel's index into them.
    names: Vec<String>,
    sorted: Vec<usize>,
    tx: Option<std::sync::mpsc::SyncSender<BlockBatch>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl ExrBandWriter {
    /// Start writing `path` for `names` (each band must have these layers, in this order).
    pub fn create(path: &Path, geometry: &GridGeometry, names: &[&str]) -> Result<Self> {
        use ::exr::block::chunk::Chunk;
        use ::exr::block::writer::ChunksWriter as _;
        use ::exr::meta::BlockDescription;
        use ::exr::meta::attribute::{ChannelDescription, SampleType};
        use ::exr::meta::header::Header;
        use ::exr::prelude::{Compression, LineOrder};
        use rayon::prelude::*;

        let mut texts: Vec<Text> = Vec::with_capacity(names.len());
        for name in names {
            let t = channel_name(path, name, &texts)?;
            texts.push(t);
        }
        if texts.is_empty() {
            return Err(Error::Param(format!(
                "{}: no layers to write",
                path.display()
            )));
        }
        let mut sorted: Vec<usize> = (0..texts.len()).collect();
        sorted.sort_by(|&a, &b| texts[a].cmp(&texts[b]));
        let channels = sorted
            .iter()
            .map(|&i| ChannelDescription::new(texts[i].clone(), SampleType::F32, false))
            .collect();
        let header = Header::new(
            Text::from("fieldmap"),
            (geometry.width as usize, geometry.height as usize),
            channels,
        )
        .with_encoding(
            Compression::ZIP16,
            BlockDescription::ScanLines,
            LineOrder::Increasing,
        )
        .with_attributes(header_attributes(geometry, texts));
        let mut headers: ::exr::meta::Headers = SmallVec::new();
        headers.push(header);
        let mut file = super::atomic::AtomicFile::create(path)?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<BlockBatch>(1);
        let thread_path = path.to_path_buf();
        let thread = std::thread::spawn(move || -> Result<()> {
            let compress_headers = headers.clone();
            let written = ::exr::block::write(file.writer(), headers, true, |_, writer| {
                let total = writer.total_chunks_count();
                let mut done = 0usize;
                for batch in rx {
                    let chunks: Vec<(usize, ::exr::error::Result<Chunk>)> = batch
                        .into_par_iter()
                        .map(|(i, block)| (i, block.compress_to_chunk(&compress_headers)))
                        .collect();
                    for (i, chunk) in chunks {
                        writer.write_chunk(i, chunk?)?;
                        done += 1;
                    }
                }
                // The sender went away before every block arrived: a failed run. Leave no file.
                if done < total {
                    return Err(::exr::error::Error::Aborted);
                }
                Ok(())
            });
            written.map_err(|e| write_error(&thread_path, e))?;
            file.commit()
        });
        Ok(ExrBandWriter {
            path: path.to_path_buf(),
            geometry: *geometry,
            names: names.iter().map(|s| s.to_string()).collect(),
            sorted,
            tx: Some(tx),
            thread: Some(thread),
        })
    }

    /// Queue the rows `row0 .. row0 + band.geometry.height` (grid rows, row 0 south) of every layer.
    pub fn push_band(&mut self, row0: u32, band: &LayerSet) -> Result<()> {
        let g = &self.geometry;
        let rows = band.geometry.height;
        let top = g.height.checked_sub(row0 + rows);
        let aligned = top.is_some_and(|t| t % EXR_BLOCK_LINES == 0)
            && (row0 == 0 || rows.is_multiple_of(EXR_BLOCK_LINES));
        if band.geometry.width != g.width || !aligned {
            return Err(Error::Param(format!(
                "{}: band of rows {row0}..{} ({} columns) does not fit the {}x{} image's {}-line blocks",
                self.path.display(),
                row0 + rows,
                band.geometry.width,
                g.width,
                g.height,
                EXR_BLOCK_LINES
            )));
        }
        let data: Vec<&[f32]> = self
            .sorted
            .iter()
            .map(|&i| {
                band.get(&self.names[i]).ok_or_else(|| {
                    Error::Param(format!(
                        "{}: band has no layer {}",
                        self.path.display(),
                        self.names[i]
                    ))
                })
            })
            .collect::<Result<_>>()?;
        let w = g.width as usize;
        let top = top.unwrap_or(0) as usize;
        let mut batch = BlockBatch::new();
        for y0 in (top..top + rows as usize).step_by(EXR_BLOCK_LINES as usize) {
            let lines = (top + rows as usize - y0).min(EXR_BLOCK_LINES as usize);
            let mut bytes = Vec::with_capacity(lines * w * 4 * data.len());
            for y in y0..y0 + lines {
                // Image row y (north first) is band row `top + rows − 1 − y` (south first).
                let k = top + rows as usize - 1 - y;
                for layer in &data {
                    for v in &layer[k * w..(k + 1) * w] {
                        bytes.extend_from_slice(&v.to_ne_bytes());
                    }
                }
            }
            let index = ::exr::block::BlockIndex {
                layer: 0,
                pixel_position: ::exr::math::Vec2(0, y0),
                pixel_size: ::exr::math::Vec2(w, lines),
                level: ::exr::math::Vec2(0, 0),
            };
            batch.push((
                y0 / EXR_BLOCK_LINES as usize,
                ::exr::block::UncompressedBlock { index, data: bytes },
            ));
        }
        let sent = self.tx.as_ref().map(|tx| tx.send(batch).is_ok());
        if sent != Some(true) {
            // The thread has stopped: its error is the one to report.
            return self.join().and(Err(Error::Param(format!(
                "{}: writer stopped",
                self.path.display()
            ))));
        }
        Ok(())
    }

    /// Wait for the last blocks and commit the file (errors if some rows were never pushed).
    pub fn finish(mut self) -> Result<()> {
        self.join()
    }

    fn join(&mut self) -> Result<()> {
        self.tx = None;
        match self.thread.take() {
            Some(t) => t.join().unwrap_or_else(|_| {
                Err(Error::Param(format!(
                    "{}: the EXR writer thread panicked",
                    self.path.display()
                )))
            }),
            None => Ok(()),
        }
    }
}

impl Drop for ExrBandWriter {
    fn drop(&mut self) {
        let _ = self.join();
    }
}

/// A `double` (or `float`) header attribute, if present.
fn f64_attribute(path: &Path, attributes: &LayerAttributes, name: &str) -> Result<Option<f64>> {
    match attributes.other.get(&Text::from(name)) {
        None => Ok(None),
        Some(AttributeValue::F64(v)) => Ok(Some(*v)),
        Some(AttributeValue::F32(v)) => Ok(Some(f64::from(*v))),
        Some(other) => Err(Error::parse(
            path,
            Location::File,
            format!("header attribute {name} should be a number, found {other:?}"),
        )),
    }
}

/// Read an OpenEXR image written by [`write_exr`] (or any flat single-part EXR) back into layers.
///
/// Every channel becomes a layer of the same name, rows flipped back to row 0 south. `half` samples
/// are widened and `uint` samples converted to f32. Without the geometry attributes the origin is
/// (0, 0) and the resolution 1; without `fieldmap.layers` the layers come in the file's (sorted)
/// channel order. Of a multi-part file the first part is read. Errors name `path`.
pub fn read_exr(path: &Path) -> Result<LayerSet> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(BufReader::new(file))
        .map_err(|e| match e {
            ::exr::error::Error::Io(io) => Error::io(path, io),
            other => Error::parse(
                path,
                Location::File,
                format!("not a readable OpenEXR image: {other}"),
            ),
        })?;
    let layer = image.layer_data;
    let attrs = &layer.attributes;

    let origin_x = f64_attribute(path, attrs, ATTR_ORIGIN_X)?.unwrap_or(0.0);
    let origin_y = f64_attribute(path, attrs, ATTR_ORIGIN_Y)?.unwrap_or(0.0);
    let resolution = f64_attribute(path, attrs, ATTR_RESOLUTION)?.unwrap_or(1.0);
    let (w, h) = (layer.size.x(), layer.size.y());
    let (Ok(width), Ok(height)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(Error::parse(
            path,
            Location::File,
            format!("image size {w} x {h} is too large"),
        ));
    };
    let geometry =
        GridGeometry::new(origin_x, origin_y, resolution, width, height).map_err(|e| {
            Error::parse(
                path,
                Location::File,
                format!("header describes no valid grid: {e}"),
            )
        })?;

    let mut out = LayerSet::new(geometry);
    for channel in layer.channel_data.list {
        let name = channel.name.to_string();
        let top_down: Vec<f32> = match channel.sample_data {
            FlatSamples::F32(v) => v,
            FlatSamples::F16(v) => v.into_iter().map(|s| s.to_f32()).collect(),
            FlatSamples::U32(v) => v.into_iter().map(|s| s as f32).collect(),
        };
        if top_down.len() != geometry.len() {
            return Err(Error::parse(
                path,
                Location::File,
                format!(
                    "channel {name} has {} samples for {w} x {h} pixels (subsampled channels are not supported)",
                    top_down.len()
                ),
            ));
        }
        out.layers.push(Layer {
            name,
            data: flip_rows(&top_down, w),
        });
    }

    // Restore the writer's layer order when the attribute matches the channels exactly.
    if let Some(AttributeValue::TextVector(order)) = attrs.other.get(&Text::from(ATTR_LAYERS)) {
        let order: Vec<String> = order.iter().map(|t| t.to_string()).collect();
        let mut sorted = order.clone();
        sorted.sort();
        let mut present: Vec<String> = out.layers.iter().map(|l| l.name.clone()).collect();
        present.sort();
        if sorted == present {
            out.layers
                .sort_by_key(|l| order.iter().position(|n| *n == l.name));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flip_rows_reverses_rows_only() {
        let d = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(flip_rows(&d, 3), vec![4.0, 5.0, 6.0, 1.0, 2.0, 3.0]);
        assert_eq!(
            flip_rows(&flip_rows(&d, 2), 2),
            d.to_vec(),
            "flipping twice is the identity"
        );
    }

    #[test]
    fn round_trip_keeps_order_bits_and_geometry() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.exr");
        let g = GridGeometry::new(-3.25, 7.5, 0.05, 3, 2).unwrap();
        let mut set = LayerSet::new(g);
        set.push(
            "zeta",
            vec![
                f32::NAN,
                -0.0,
                f32::MIN_POSITIVE / 2.0,
                1.0,
                f32::INFINITY,
                6.0,
            ],
        );
        set.push("alpha", vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        write_exr(&p, &set).unwrap();
        let back = read_exr(&p).unwrap();
        assert_eq!(back.geometry, g, "geometry survives");
        let names: Vec<&str> = back.layers.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(
            names,
            ["zeta", "alpha"],
            "layer order survives the sorted channel list"
        );
        for (a, b) in set.layers.iter().zip(&back.layers) {
            let (ab, bb): (Vec<u32>, Vec<u32>) = (
                a.data.iter().map(|v| v.to_bits()).collect(),
                b.data.iter().map(|v| v.to_bits()).collect(),
            );
            assert_eq!(ab, bb, "layer {} is bit exact", a.name);
        }
    }

    #[test]
    fn bad_layer_sets_are_param_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.exr");
        let g = GridGeometry::new(0.0, 0.0, 1.0, 2, 2).unwrap();
        assert!(
            matches!(write_exr(&p, &LayerSet::new(g)), Err(Error::Param(_))),
            "no layers"
        );
        let mut dup = LayerSet::new(g);
        dup.push("a", vec![0.0; 4]);
        dup.push("a", vec![1.0; 4]);
        assert!(
            matches!(write_exr(&p, &dup), Err(Error::Param(_))),
            "duplicate names"
        );
        let short = LayerSet {
            geometry: g,
            layers: vec![Layer {
                name: "a".into(),
                data: vec![0.0; 3],
            }],
        };
        assert!(
            matches!(write_exr(&p, &short), Err(Error::Param(_))),
            "wrong length"
        );
        assert!(!p.exists(), "nothing written on error");
    }

    /// A layer set of `w × h` seeded values (two layers, given out of name order).
    fn random_set(w: u32, h: u32) -> LayerSet {
        let g = GridGeometry::new(1.5, -2.0, 0.1, w, h).unwrap();
        let mut rng = kernels_ref::rng::SplitMix64::new(3);
        let mut set = LayerSet::new(g);
        for name in ["probability", "hits"] {
            set.push(
                name,
                (0..g.len()).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
            );
        }
        set
    }

    /// Rows `row0 .. row0 + rows` of every layer of `set`.
    fn band_of(set: &LayerSet, row0: u32, rows: u32) -> LayerSet {
        let g = set.geometry;
        let band = crate::grid::RowBand { row0, rows };
        let w = g.width as usize;
        let mut out = LayerSet::new(g.rows(band));
        for l in &set.layers {
            let k0 = row0 as usize * w;
            out.push(&l.name, l.data[k0..k0 + rows as usize * w].to_vec());
        }
        out
    }

    #[test]
    fn band_writer_makes_the_same_image_as_the_whole_writer() {
        let dir = tempfile::tempdir().unwrap();
        // 77 rows: bands of 32 from the north edge, the last (southern) one 13 rows.
        let set = random_set(45, 77);
        let whole = dir.path().join("whole.exr");
        write_exr(&whole, &set).unwrap();
        let banded = dir.path().join("banded.exr");
        let mut w =
            ExrBandWriter::create(&banded, &set.geometry, &["probability", "hits"]).unwrap();
        for (row0, rows) in [(45, 32), (13, 32), (0, 13)] {
            w.push_band(row0, &band_of(&set, row0, rows)).unwrap();
        }
        w.finish().unwrap();
        let (a, b) = (read_exr(&whole).unwrap(), read_exr(&banded).unwrap());
        assert_eq!(a.geometry, b.geometry);
        assert_eq!(a.layers, b.layers, "same layers, same order, same values");
    }

    #[test]
    fn band_writer_leaves_nothing_when_dropped_or_misaligned() {
        let dir = tempfile::tempdir().unwrap();
        let set = random_set(10, 40);
        let p = dir.path().join("m.exr");
        let mut w = ExrBandWriter::create(&p, &set.geometry, &["probability", "hits"]).unwrap();
        // North edge at image row 40 − 30 − 10 = 0 is fine; a band starting mid-block is refused.
        assert!(matches!(
            w.push_band(20, &band_of(&set, 20, 10)),
            Err(Error::Param(_))
        ));
        w.push_band(24, &band_of(&set, 24, 16)).unwrap();
        drop(w); // a run that fails half-way
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "neither the target nor a temporary file"
        );
        let w = ExrBandWriter::create(&p, &set.geometry, &["probability", "hits"]).unwrap();
        assert!(w.finish().is_err(), "finishing with rows missing fails");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
