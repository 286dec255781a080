//! An OpenEXR map read block by block (16 image rows at a time for the ZIP16 files
//! [`super::exr`] writes), for maps too large to hold: `compare` streams two 65 536² maps through
//! this in a few MB. Single-part flat scan-line images only (what fieldmap writes).
//!
//! The file is read in order; each run of a few blocks is decompressed (zip inflate: most of the
//! time of a digest or a merge) on all threads, and handed out in the file's order.

use std::collections::VecDeque;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use ::exr::block::reader::{AllChunksReader, ChunksReader};
use ::exr::block::{BlockIndex, UncompressedBlock};
use ::exr::meta::attribute::SampleType;
use ::exr::prelude::{AttributeValue, Text};
use rayon::prelude::*;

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
    decode: Decode,
    chunks: AllChunksReader<BufReader<File>>,
    /// Blocks in the file.
    total: usize,
    /// Decompressed, not yet handed out, in file order.
    ready: VecDeque<Result<ExrBlock>>,
    /// Blocks decompressed at once.
    batch: usize,
}

/// What decompressing and converting a block needs (shared by the threads).
struct Decode {
    path: PathBuf,
    geometry: GridGeometry,
    names: Vec<String>,
    header: ::exr::meta::header::Header,
    meta: ::exr::meta::MetaData,
}

/// Decompressed bytes held at once by a batch (besides the one being handed out).
const BATCH_BYTES: usize = 256 << 20;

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
        let meta = reader.meta_data().clone();
        let chunks = reader.all_chunks(false).map_err(|e| parse_error(path, e))?;
        let total = chunks.expected_chunk_count();
        let block_bytes = 4 * header.channels.list.len().max(1) * width.max(1) as usize * 16;
        let batch = (2 * rayon::current_num_threads()).clamp(1, (BATCH_BYTES / block_bytes).max(1));
        Ok(ExrBlocks {
            decode: Decode {
                path: path.to_path_buf(),
                geometry,
                names,
                header,
                meta,
            },
            chunks,
            total,
            ready: VecDeque::new(),
            batch,
        })
    }

    /// The grid the header describes.
    pub fn geometry(&self) -> GridGeometry {
        self.decode.geometry
    }

    /// Channel names, in the file's (sorted) order.
    pub fn names(&self) -> &[String] {
        &self.decode.names
    }

    /// Blocks in the file.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the file has no blocks (never for a valid image).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Decode {
    fn block(&self, chunk: ::exr::error::Result<::exr::block::chunk::Chunk>) -> Result<ExrBlock> {
        let chunk = chunk.map_err(|e| parse_error(&self.path, e))?;
        let block = UncompressedBlock::decompress_chunk(chunk, &self.meta, false)
            .map_err(|e| parse_error(&self.path, e))?;
        self.convert(block)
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
        if self.ready.is_empty() {
            let chunks: Vec<_> = (&mut self.chunks).take(self.batch).collect();
            let decode = &self.decode;
            let blocks: Vec<Result<ExrBlock>> =
                chunks.into_par_iter().map(|c| decode.block(c)).collect();
            self.ready.extend(blocks);
        }
        self.ready.pop_front()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::LayerSet;
    use crate::output::{read_exr, write_exr};

    /// Blocks come back in the file's order, each equal to the rows the whole-file reader gives,
    /// however many blocks a batch decompresses at once (1, 2 and 3 threads: batches of 2, 4, 6
    /// over 9 blocks, the last one short).
    #[test]
    fn blocks_come_in_file_order_on_any_thread_count() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (37u32, 139u32);
        let g = GridGeometry::new(0.0, 0.0, 0.1, w, h).unwrap();
        let mut rng = kernels_ref::rng::SplitMix64::new(9);
        let mut set = LayerSet::new(g);
        for name in ["a", "b", "c"] {
            set.push(
                name,
                (0..g.len()).map(|_| rng.range(-1.0, 1.0) as f32).collect(),
            );
        }
        let path = dir.path().join("m.exr");
        write_exr(&path, &set).unwrap();
        let whole = read_exr(&path).unwrap();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let blocks: Vec<ExrBlock> = pool.install(|| {
                let r = ExrBlocks::open(&path).unwrap();
                assert_eq!(r.len(), (h as usize).div_ceil(16));
                r.map(|b| b.unwrap()).collect()
            });
            let mut top = 0;
            for b in &blocks {
                assert_eq!(b.top, top, "{threads} threads: blocks out of order");
                for (c, layer) in whole.layers.iter().enumerate() {
                    for line in 0..b.rows {
                        // Image row top + line is grid row h − 1 − (top + line).
                        let k = (h as usize - 1 - (b.top + line)) * w as usize;
                        assert_eq!(
                            &b.data[c][line * w as usize..(line + 1) * w as usize],
                            &layer.data[k..k + w as usize],
                            "{threads} threads: block at {} layer {c}",
                            b.top
                        );
                    }
                }
                top += b.rows;
            }
            assert_eq!(top, h as usize);
        }
    }
}
