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
        let text = Text::new_or_none(name)
            .filter(|_| !name.is_empty())
            .ok_or_else(|| {
                Error::Param(format!(
                    "{}: layer name {name:?} is not a valid EXR channel name",
                    path.display()
                ))
            })?;
        if names.contains(&text) {
            return Err(Error::Param(format!(
                "{}: layer {name} appears twice",
                path.display()
            )));
        }
        names.push(text.clone());
        channels.push(AnyChannel::new(
            text,
            FlatSamples::F32(flip_rows(data, g.width as usize)),
        ));
    }

    let mut attributes = LayerAttributes::default();
    attributes
        .other
        .insert(Text::from(ATTR_ORIGIN_X), AttributeValue::F64(g.origin_x));
    attributes
        .other
        .insert(Text::from(ATTR_ORIGIN_Y), AttributeValue::F64(g.origin_y));
    attributes.other.insert(
        Text::from(ATTR_RESOLUTION),
        AttributeValue::F64(g.resolution),
    );
    attributes
        .other
        .insert(Text::from(ATTR_LAYERS), AttributeValue::TextVector(names));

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
}
