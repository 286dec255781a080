//! ROS 2 MCAP files, streamed through the `mcap` crate's sans-io [`LinearReader`]: the file is read
//! in the pieces the reader asks for (one record, one chunk at a time, decompressed by it: zstd or
//! lz4), so memory stays bounded by the largest chunk whatever the file's size.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use mcap::records::{Record, op};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::msgs::Wire;
use super::{Connection, RawMessage};
use crate::error::{Error, Location, Result};

/// The MCAP magic.
pub const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Largest record we let the reader buffer (a chunk is a record; writers default to a few MiB).
const MAX_RECORD: usize = 1 << 30;

/// Streams the messages of an MCAP file.
pub struct McapReader {
    path: PathBuf,
    file: File,
    file_len: u64,
    /// Bytes of the file handed to the reader so far.
    read: u64,
    reader: LinearReader,
    /// Schemas by id: (name, encoding).
    schemas: HashMap<u16, (String, String)>,
    /// Channels by id, as indices into `connections`.
    channels: HashMap<u16, usize>,
    /// Channels seen so far.
    pub connections: Vec<Connection>,
    messages: u64,
    done: bool,
}

impl McapReader {
    /// Open `path` (the magic is checked by the caller's detection and again by the reader).
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        Ok(McapReader {
            path: path.to_path_buf(),
            file,
            file_len,
            read: 0,
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default().with_record_length_limit(MAX_RECORD),
            ),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            connections: Vec::new(),
            messages: 0,
            done: false,
        })
    }

    fn err(&self, msg: impl std::fmt::Display) -> Error {
        Error::parse(
            &self.path,
            Location::Offset(self.read),
            format!("MCAP (after message {} of the file): {msg}", self.messages),
        )
    }

    /// The next message, or `None` at the end of the file.
    pub fn next_message(&mut self) -> Result<Option<RawMessage>> {
        if self.done {
            return Ok(None);
        }
        let r = self.step();
        if !matches!(r, Ok(Some(_))) {
            self.done = true;
        }
        r
    }

    fn step(&mut self) -> Result<Option<RawMessage>> {
        loop {
            let event = match self.reader.next_event() {
                None => return Ok(None),
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    return Err(
                        self.err("the file ends inside a record: truncated (a recording cut off?)")
                    );
                }
                Some(Err(e)) => {
                    let e = e.to_string();
                    return Err(self.err(e));
                }
                Some(Ok(ev)) => ev,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    // Never buffer more than the file has: a corrupt length would otherwise
                    // allocate what it claims.
                    let want = (need as u64).min(self.file_len - self.read.min(self.file_len));
                    let buf = self.reader.insert(want as usize);
                    let got = self.file.read(buf).map_err(|e| Error::io(&self.path, e))?;
                    self.reader.notify_read(got);
                    self.read += got as u64;
                }
                LinearReadEvent::Record { opcode, data } => {
                    // Only the records a map needs are parsed: the others are skipped unread.
                    // Besides saving work, this keeps corrupt records of other kinds away from
                    // `mcap::parse_record`, which panics on an attachment record shorter than its
                    // own header (mcap 0.26, read.rs:176, `&body[header_len..body.len() - 4]`;
                    // found by the `log_file` fuzz target, tests/fuzz_regressions/log_file/).
                    if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) {
                        continue;
                    }
                    let rec = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => {
                            let e = e.to_string();
                            return Err(self.err(format!("record {opcode:#04x}: {e}")));
                        }
                    };
                    match rec {
                        Record::Schema { header, .. } => {
                            self.schemas
                                .insert(header.id, (header.name, header.encoding));
                        }
                        // The summary section repeats the channels: keep the first of each id.
                        Record::Channel(c) if self.channels.contains_key(&c.id) => {}
                        Record::Channel(c) => {
                            let Some((name, _)) = self.schemas.get(&c.schema_id).cloned() else {
                                let m = format!(
                                    "channel {} ({}) names schema {}, which no schema record declared",
                                    c.id, c.topic, c.schema_id
                                );
                                return Err(self.err(m));
                            };
                            // A channel in another encoding (json, protobuf…) keeps a type
                            // name no decoder matches, so its messages count as unused.
                            self.channels.insert(c.id, self.connections.len());
                            self.connections.push(Connection {
                                topic: c.topic,
                                type_name: if c.message_encoding == "cdr" {
                                    name
                                } else {
                                    format!("{name} ({} encoding)", c.message_encoding)
                                },
                                wire: Wire::Cdr,
                            });
                        }
                        Record::Message { header, data } => {
                            let Some(&conn) = self.channels.get(&header.channel_id) else {
                                let m = format!(
                                    "message on channel {}, which no channel record declared",
                                    header.channel_id
                                );
                                return Err(self.err(m));
                            };
                            self.messages += 1;
                            return Ok(Some(RawMessage {
                                connection: conn,
                                log_time_ns: header.log_time as i64,
                                index: self.messages,
                                data: data.into_owned(),
                            }));
                        }
                        _ => {}
                    }
                }
            }
        }
    }
}
