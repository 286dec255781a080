//! An OpenEXR map read block by block (16 image rows at a time for the ZIP16 files
//! [`super::exr`] writes), for maps too large to hold: `compare` streams two 65 536² maps through
//! this in a few MB. Single-part flat scan-line images only (what fieldmap writes).

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use ::exr::block::reader::{ChunksReader, SequentialBlockDecompressor};
use ::exr::block::{BlockIndex, UncompressedBlock};
use ::exr::meta::attribute::SampleType;
use ::exr::prelude::{AttributeValue, Text};

use super::exr::{ATTR_ORIGIN_X, ATTR_ORIGIN_Y, ATTR_RESOLUTION};
use crate::error::{Error, Location, Result};
use crate::grid::GridGeometry;

/// One block of rows: `rows` image rows from image row `top` (north first), every channel's
/// samples as f32 (`half` widened, `uint` converted), channel-major: `data[c][line * width + x]`.
#[derive(Debug, Clone)]
pub struct ExrBlock {
    /// First image row (0 = north edge).
    pub top: usize,
    /// Rows in the block.
    pub rows: usize,
    /// Per channel (in [`ExrBlocks::names`]' order), the block's samples.
    pub data: Vec<Vec<f32>>,
}

/// The blocks of one EXR file, in the order the file stores them.
pub struct ExrBlocks {
    path: PathBuf,
    geometry: GridGeometry,
    names: Vec<String>,
    header: ::exr::meta::header::Header,
    blocks: SequentialBlockDecompressor<::exr::block::reader::AllChunksReader<BufReader<File>>>,
}

fn parse_error(path: &Path, e: ::exr::error::Error) -> Error {
    match e {
        ::exr::error::Error::Io(io) => Error::io(path, io),
        other => Error::parse(
            path,
            Location::File,
            format!("not a readable OpenEXR image: {other}"),
        ),
    }
}

impl ExrBlocks {
    /// Open `path` and read its header. Errors name the file: not EXR, multi-part, tiled or
    /// deep, subsampled channels.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let reader =
            ::exr::block::read(BufReader::new(file), false).map_err(|e| parse_error(path, e))?;
        let headers = reader.headers();
        let bad = |msg: String| Error::parse(path, Location::File, msg);
        if headers.len() != 1 {
            return Err(bad(format!("{} image parts; a map has one", headers.len())));
        }
        let header = headers[0].clone();
        if header.deep || header.blocks != ::exr::meta::BlockDescription::ScanLines {
            return Err(bad("a tiled or deep image; a map is flat scan lines".into()));
        }
        if let Some(c) = header
            .channels
            .list
            .iter()
            .find(|c| c.sampling != ::exr::math::Vec2(1, 1))
        {
            return Err(bad(format!("channel {} is subsampled", c.name)));
        }
        let number = |name: &str| -> Result<Option<f64>> {
            match header.own_attributes.other.get(&Text::from(name)) {
                None => Ok(None),
                Some(AttributeValue::F64(v)) => Ok(Some(*v)),
                Some(AttributeValue::F32(v)) => Ok(Some(f64::from(*v))),
                Some(other) => Err(bad(format!(
                    "header attribute {name} should be a number, found {other:?}"
                ))),
            }
        };
        let (w, h) = (header.layer_size.x(), header.layer_size.y());
        let (Ok(width), Ok(height)) = (u32::try_from(w), u32::try_from(h)) else {
            return Err(bad(format!("image size {w} x {h} is too large")));
        };
        let geometry = GridGeometry::new(
            number(ATTR_ORIGIN_X)?.unwrap_or(0.0),
            number(ATTR_ORIGIN_Y)?.unwrap_or(0.0),
            number(ATTR_RESOLUTION)?.unwrap_or(1.0),
            width,
            height,
        )
        .map_err(|e| bad(format!("header describes no valid grid: {e}")))?;
        let names = header
            .channels
            .list
            .iter()
            .map(|c| c.name.to_string())
            .collect();
        let blocks = reader
            .all_chunks(false)
            .map_err(|e| parse_error(path, e))?
            .sequential_decompressor(false);
        Ok(ExrBlocks {
            path: path.to_path_buf(),
            geometry,
            names,
            header,
            blocks,
        })
    }

    /// The grid the header describes.
    pub fn geometry(&self) -> GridGeometry {
        self.geometry
    }

    /// Channel names, in the file's (sorted) order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Blocks in the file.
    pub fn len(&self) -> usize {
        self.blocks.len()
    }

    /// Whether the file has no blocks (never for a valid image).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn convert(&self, block: UncompressedBlock) -> Result<ExrBlock> {
        let BlockIndex {
            pixel_position,
            pixel_size,
            ..
        } = block.index;
        let (w, rows) = (pixel_size.x(), pixel_size.y());
        if pixel_position.x() != 0 || w != self.geometry.width as usize {
            return Err(Error::parse(
                &self.path,
                Location::File,
                format!(
                    "block at image row {} is not whole rows",
                    pixel_position.y()
                ),
            ));
        }
        let mut data = vec![vec![0.0f32; w * rows]; self.names.len()];
        let channels = &self.header.channels;
        for line in block.lines(channels) {
            let c = line.location.channel;
            let y = line.location.position.y() - pixel_position.y();
            let out = &mut data[c][y * w..(y + 1) * w];
            let read = match channels.list[c].sample_type {
                SampleType::F32 => line.read_samples_into_slice(out),
                SampleType::F16 => {
                    let mut v = vec![::exr::prelude::f16::ZERO; w];
                    let r = line.read_samples_into_slice(&mut v);
                    for (o, s) in out.iter_mut().zip(v) {
                        *o = s.to_f32();
                    }
                    r
                }
                SampleType::U32 => {
                    let mut v = vec![0u32; w];
                    let r = line.read_samples_into_slice(&mut v);
                    for (o, s) in out.iter_mut().zip(v) {
                        *o = s as f32;
                    }
                    r
                }
            };
            read.map_err(|e| parse_error(&self.path, e))?;
        }
        Ok(ExrBlock {
            top: pixel_position.y(),
            rows,
            data,
        })
    }
}

impl Iterator for ExrBlocks {
    type Item = Result<ExrBlock>;

    fn next(&mut self) -> Option<Self::Item> {
        let block = self.blocks.next()?;
        Some(
            block
                .map_err(|e| parse_error(&self.path, e))
                .and_then(|b| self.convert(b)),
        )
    }
}
