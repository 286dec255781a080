//! ROS 1 bags (format 2.0): a streaming record parser.
//!
//! A bag is `#ROSBAG V2.0\n` then records, each `u32 header_len | header | u32 data_len | data`,
//! the header a list of `u32 len | name=value` fields with `op` giving the record type. Messages
//! (op 2) and their connections (op 7) live inside chunks (op 5), compressed with `bz2`, `lz4`
//! (the LZ4 frame format) or `none`; index records (ops 4, 6) and the file header (op 3) are
//! skipped. Reading is linear from the start: the index at the end is not needed, so a bag whose
//! recording was cut off (no index, `index_pos` 0) still reads up to its last whole chunk, and the
//! error names the byte offset where the data ends.
//!
//! Why our own parser and not the `rosbag` crate: that crate maps the file and slices it by the
//! header's `index_pos` without checking it against the file length (a truncated bag panics), and
//! allocates a chunk's declared size before decompressing it; here every length is checked against
//! the bytes that exist and a chunk is decompressed into at most its declared size.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use super::{Connection, RawMessage};
use crate::error::{Error, Location, Result};

/// The magic line of a ROS 1 bag.
pub const MAGIC: &[u8] = b"#ROSBAG V2.0\n";

/// Largest record header we accept (real ones are under a few hundred bytes; a connection's is
/// small too, its message definition is in the data).
const MAX_HEADER: u32 = 1 << 20;
/// Largest decompressed chunk (rosbag's default chunk is 768 KiB; `--chunksize` may raise it).
const MAX_CHUNK: u32 = 1 << 30;

/// Streams the messages of a ROS 1 bag.
pub struct Ros1Reader {
    path: PathBuf,
    file: BufReader<File>,
    /// Byte offset of the next record in the file.
    offset: u64,
    file_len: u64,
    /// Connections by their id in the bag, as indices into `connections`.
    conn_ids: HashMap<u32, usize>,
    /// Connections seen so far (topic, type).
    pub connections: Vec<Connection>,
    /// Records of the current chunk, decompressed, and the read position in it.
    chunk: Vec<u8>,
    chunk_pos: usize,
    /// File offset of the current chunk (for errors inside it).
    chunk_offset: u64,
    messages: u64,
    done: bool,
}

/// The fields of a record header.
type Fields<'a> = Vec<(&'a str, &'a [u8])>;

/// A top-level record read from the file: its op, its header fields (owned) and its data.
type FileRecord = (u8, Vec<(String, Vec<u8>)>, Vec<u8>);

fn fields(h: &[u8]) -> std::result::Result<Fields<'_>, String> {
    let mut out = Vec::new();
    let mut p = 0usize;
    while p < h.len() {
        if h.len() - p < 4 {
            return Err("record header ends inside a field length".into());
        }
        let n = u32::from_le_bytes(h[p..p + 4].try_into().expect("4 bytes")) as usize;
        p += 4;
        if n > h.len() - p {
            return Err(format!(
                "record header field of {n} bytes overruns the header"
            ));
        }
        let f = &h[p..p + n];
        p += n;
        let eq = f
            .iter()
            .position(|&b| b == b'=')
            .ok_or("record header field without '='")?;
        let name = std::str::from_utf8(&f[..eq]).map_err(|_| "field name is not UTF-8")?;
        out.push((name, &f[eq + 1..]));
    }
    Ok(out)
}

fn field<'a>(f: &Fields<'a>, name: &str) -> Option<&'a [u8]> {
    f.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
}

fn field_u32(f: &Fields<'_>, name: &str) -> std::result::Result<u32, String> {
    let v = field(f, name).ok_or_else(|| format!("record has no `{name}` field"))?;
    Ok(u32::from_le_bytes(v.try_into().map_err(|_| {
        format!("field `{name}` has {} bytes, not 4", v.len())
    })?))
}

fn field_str(f: &Fields<'_>, name: &str) -> std::result::Result<String, String> {
    let v = field(f, name).ok_or_else(|| format!("record has no `{name}` field"))?;
    String::from_utf8(v.to_vec()).map_err(|_| format!("field `{name}` is not UTF-8"))
}

/// Split one record off `buf` at `pos`: (header fields, data, record length).
fn split_record(buf: &[u8], pos: usize) -> std::result::Result<(Fields<'_>, &[u8], usize), String> {
    let rest = &buf[pos..];
    let len = |at: usize, what: &str| -> std::result::Result<usize, String> {
        rest.get(at..at + 4)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize)
            .ok_or_else(|| format!("the data ends inside a record's {what} length"))
    };
    let hl = len(0, "header")?;
    if hl > rest.len() - 4 {
        return Err(format!("a record header of {hl} bytes overruns the data"));
    }
    let dl = len(4 + hl, "data")?;
    if dl > rest.len() - 8 - hl {
        return Err(format!("record data of {dl} bytes overruns the data"));
    }
    let f = fields(&rest[4..4 + hl])?;
    Ok((f, &rest[8 + hl..8 + hl + dl], 8 + hl + dl))
}

impl Ros1Reader {
    /// Open `path`, check the magic. Errors name the file.
    pub fn open(path: &Path) -> Result<Self> {
        let f = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut file = BufReader::new(f);
        let mut magic = [0u8; 13];
        if super::super::read_full(&mut file, &mut magic).map_err(|e| Error::io(path, e))? < 13
            || magic != MAGIC
        {
            return Err(Error::parse(
                path,
                Location::Offset(0),
                "not a ROS 1 bag of format 2.0 (no `#ROSBAG V2.0` line)",
            ));
        }
        Ok(Ros1Reader {
            path: path.to_path_buf(),
            file,
            offset: MAGIC.len() as u64,
            file_len,
            conn_ids: HashMap::new(),
            connections: Vec::new(),
            chunk: Vec::new(),
            chunk_pos: 0,
            chunk_offset: 0,
            messages: 0,
            done: false,
        })
    }

    fn err(&self, at: u64, msg: impl Into<String>) -> Error {
        Error::parse(&self.path, Location::Offset(at), msg)
    }

    /// Read the next top-level record: (op, header fields owned, data).
    fn next_file_record(&mut self) -> Result<Option<FileRecord>> {
        if self.offset >= self.file_len {
            return Ok(None);
        }
        let at = self.offset;
        let mut len = [0u8; 4];
        let left = self.file_len - at;
        let truncated = |what: &str| {
            format!(
                "the bag ends inside a record's {what} ({left} bytes left): truncated (a recording \
                 cut off?)"
            )
        };
        if left < 4 {
            return Err(self.err(at, truncated("header length")));
        }
        self.file
            .read_exact(&mut len)
            .map_err(|e| Error::io(&self.path, e))?;
        let hl = u32::from_le_bytes(len);
        if hl > MAX_HEADER {
            return Err(self.err(
                at,
                format!("record header length {hl} is implausible (corrupt bag)"),
            ));
        }
        if (hl as u64) + 8 > left {
            return Err(self.err(at, truncated("header")));
        }
        let mut h = vec![0u8; hl as usize];
        self.file
            .read_exact(&mut h)
            .map_err(|e| Error::io(&self.path, e))?;
        self.file
            .read_exact(&mut len)
            .map_err(|e| Error::io(&self.path, e))?;
        let dl = u32::from_le_bytes(len) as u64;
        if dl > left - 8 - hl as u64 {
            return Err(self.err(
                at,
                format!(
                    "record data of {dl} bytes but the file has {} left: truncated",
                    left - 8 - hl as u64
                ),
            ));
        }
        let mut d = vec![0u8; dl as usize];
        self.file
            .read_exact(&mut d)
            .map_err(|e| Error::io(&self.path, e))?;
        self.offset = at + 8 + hl as u64 + dl;
        let f = fields(&h).map_err(|m| self.err(at, m))?;
        let op = match field(&f, "op") {
            Some([op]) => *op,
            _ => return Err(self.err(at, "record without a one-byte `op` field")),
        };
        let owned = f
            .into_iter()
            .map(|(n, v)| (n.to_owned(), v.to_vec()))
            .collect();
        Ok(Some((op, owned, d)))
    }

    fn decompress(&self, at: u64, f: &Fields<'_>, data: &[u8]) -> Result<Vec<u8>> {
        let compression = field_str(f, "compression").map_err(|m| self.err(at, m))?;
        let size = field_u32(f, "size").map_err(|m| self.err(at, m))?;
        if size > MAX_CHUNK {
            return Err(self.err(
                at,
                format!("chunk size {size} is more than the {MAX_CHUNK} bytes we accept"),
            ));
        }
        let mut out = Vec::new();
        let res = match compression.as_str() {
            "none" => {
                out.extend_from_slice(data);
                Ok(())
            }
            "bz2" => bzip2::read::BzDecoder::new(data)
                .take(size as u64 + 1)
                .read_to_end(&mut out)
                .map(|_| ()),
            "lz4" => lz4::Decoder::new(data)
                .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                .map(|_| ()),
            other => {
                return Err(self.err(
                    at,
                    format!("chunk compression `{other}` is not bz2, lz4 or none"),
                ));
            }
        };
        res.map_err(|e| self.err(at, format!("{compression} chunk does not decompress: {e}")))?;
        if out.len() != size as usize {
            return Err(self.err(
                at,
                format!(
                    "{compression} chunk decompresses to {} bytes, its header says {size}",
                    out.len()
                ),
            ));
        }
        Ok(out)
    }

    fn connection(&mut self, at: u64, f: &Fields<'_>, data: &[u8]) -> Result<()> {
        let id = field_u32(f, "conn").map_err(|m| self.err(at, m))?;
        let topic = field_str(f, "topic").map_err(|m| self.err(at, m))?;
        let d = fields(data).map_err(|m| self.err(at, format!("connection {id}: {m}")))?;
        let tp =
            field_str(&d, "type").map_err(|m| self.err(at, format!("connection {id}: {m}")))?;
        if !self.conn_ids.contains_key(&id) {
            self.conn_ids.insert(id, self.connections.len());
            self.connections.push(Connection {
                topic,
                type_name: tp,
                wire: super::msgs::Wire::Ros1,
            });
        }
        Ok(())
    }

    /// The next message, or `None` at the end of the bag.
    pub fn next_message(&mut self) -> Result<Option<RawMessage>> {
        loop {
            if self.done {
                return Ok(None);
            }
            // Records of the current chunk first.
            if self.chunk_pos < self.chunk.len() {
                let chunk = std::mem::take(&mut self.chunk);
                let at = self.chunk_offset;
                let r = split_record(&chunk, self.chunk_pos);
                let out = match r {
                    Err(m) => Err(self.err(at, format!("in the chunk at this offset: {m}"))),
                    Ok((f, data, len)) => {
                        self.chunk_pos += len;
                        match field(&f, "op") {
                            Some([7]) => self.connection(at, &f, data).map(|_| None),
                            Some([2]) => self.message(at, &f, data).map(Some),
                            Some([op]) => Err(self.err(
                                at,
                                format!("record op {op:#04x} inside a chunk (only connections and messages belong there)"),
                            )),
                            _ => Err(self.err(at, "chunk record without a one-byte `op` field")),
                        }
                    }
                };
                self.chunk = chunk;
                match out {
                    Ok(Some(m)) => return Ok(Some(m)),
                    Ok(None) => continue,
                    Err(e) => {
                        self.done = true;
                        return Err(e);
                    }
                }
            }
            let at = self.offset;
            let rec = match self.next_file_record() {
                Ok(r) => r,
                Err(e) => {
                    self.done = true;
                    return Err(e);
                }
            };
            let Some((op, owned, data)) = rec else {
                self.done = true;
                return Ok(None);
            };
            let f: Fields<'_> = owned
                .iter()
                .map(|(n, v)| (n.as_str(), v.as_slice()))
                .collect();
            let r = match op {
                0x05 => self.decompress(at, &f, &data).map(|c| {
                    self.chunk = c;
                    self.chunk_pos = 0;
                    self.chunk_offset = at;
                    None
                }),
                0x07 => self.connection(at, &f, &data).map(|_| None),
                0x02 => self.message(at, &f, &data).map(Some),
                // Bag header, index data, chunk info: nothing a reader needs.
                0x03 | 0x04 | 0x06 => Ok(None),
                other => Err(self.err(at, format!("unknown record op {other:#04x}"))),
            };
            match r {
                Ok(Some(m)) => return Ok(Some(m)),
                Ok(None) => {}
                Err(e) => {
                    self.done = true;
                    return Err(e);
                }
            }
        }
    }

    fn message(&mut self, at: u64, f: &Fields<'_>, data: &[u8]) -> Result<RawMessage> {
        let id = field_u32(f, "conn").map_err(|m| self.err(at, m))?;
        let &conn = self.conn_ids.get(&id).ok_or_else(|| {
            self.err(
                at,
                format!("message on connection {id}, which no connection record declared"),
            )
        })?;
        let time = field(f, "time").ok_or_else(|| self.err(at, "message without `time`"))?;
        let time: [u8; 8] = time
            .try_into()
            .map_err(|_| self.err(at, "message `time` is not 8 bytes"))?;
        let sec = u32::from_le_bytes(time[..4].try_into().expect("4")) as i64;
        let nsec = u32::from_le_bytes(time[4..].try_into().expect("4")) as i64;
        self.messages += 1;
        Ok(RawMessage {
            connection: conn,
            log_time_ns: sec * 1_000_000_000 + nsec,
            index: self.messages,
            data: data.to_vec(),
        })
    }
}
