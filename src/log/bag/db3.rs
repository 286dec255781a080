//! ROS 2 sqlite3 bags (`.db3`, rosbag2's storage before Iron): tables `topics(id, name, type,
//! serialization_format, …)` and `messages(id, topic_id, timestamp, data)`. Messages are read in
//! `(timestamp, id)` order in pages of [`PAGE`] rows (keyset pagination), so memory stays bounded
//! whatever the file's size and sqlite does the sorting through its index on `timestamp`.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

use rusqlite::{Connection as Db, OpenFlags};

use super::msgs::Wire;
use super::{Connection, RawMessage};
use crate::error::{Error, Location, Result};

/// The sqlite magic.
pub const MAGIC: &[u8] = b"SQLite format 3\0";

/// Rows per query.
const PAGE: usize = 512;

/// Streams the messages of a `.db3`.
pub struct Db3Reader {
    path: PathBuf,
    db: Db,
    /// Topics by their id in the file, as indices into `connections`.
    topic_ids: HashMap<i64, usize>,
    /// Every topic of the file.
    pub connections: Vec<Connection>,
    page: VecDeque<(i64, i64, i64, Vec<u8>)>,
    /// `(timestamp, id)` of the last row read: the next page starts after it.
    last: Option<(i64, i64)>,
    messages: u64,
    done: bool,
}

impl Db3Reader {
    /// Open `path` read-only and read its topics.
    pub fn open(path: &Path) -> Result<Self> {
        let err = |m: String| Error::parse(path, Location::File, m);
        let db = Db::open_with_flags(
            path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|e| err(format!("cannot open as sqlite3: {e}")))?;
        let mut topic_ids = HashMap::new();
        let mut connections = Vec::new();
        {
            let mut q = db
                .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
                .map_err(|e| err(format!("not a ROS 2 bag (no readable `topics` table): {e}")))?;
            let rows = q
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, String>(3)?,
                    ))
                })
                .map_err(|e| err(format!("reading the topics table: {e}")))?;
            for row in rows {
                let (id, name, tp, format) =
                    row.map_err(|e| err(format!("reading the topics table: {e}")))?;
                topic_ids.insert(id, connections.len());
                connections.push(Connection {
                    topic: name,
                    type_name: if format == "cdr" {
                        tp
                    } else {
                        format!("{tp} ({format} serialization)")
                    },
                    wire: Wire::Cdr,
                });
            }
        }
        Ok(Db3Reader {
            path: path.to_path_buf(),
            db,
            topic_ids,
            connections,
            page: VecDeque::new(),
            last: None,
            messages: 0,
            done: false,
        })
    }

    fn fill(&mut self) -> std::result::Result<(), rusqlite::Error> {
        let (t, id) = self.last.unwrap_or((i64::MIN, i64::MIN));
        let mut q = self.db.prepare_cached(
            "SELECT id, topic_id, timestamp, data FROM messages \
             WHERE timestamp > ?1 OR (timestamp = ?1 AND id > ?2) \
             ORDER BY timestamp, id LIMIT ?3",
        )?;
        let rows = q.query_map(rusqlite::params![t, id, PAGE as i64], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?))
        })?;
        for row in rows {
            self.page.push_back(row?);
        }
        Ok(())
    }

    /// The next message, or `None` at the end.
    pub fn next_message(&mut self) -> Result<Option<RawMessage>> {
        if self.done {
            return Ok(None);
        }
        if self.page.is_empty()
            && let Err(e) = self.fill()
        {
            self.done = true;
            return Err(Error::parse(
                &self.path,
                Location::Message(self.messages + 1),
                format!("reading the messages table: {e}"),
            ));
        }
        let Some((id, topic_id, timestamp, data)) = self.page.pop_front() else {
            self.done = true;
            return Ok(None);
        };
        self.last = Some((timestamp, id));
        self.messages += 1;
        let Some(&conn) = self.topic_ids.get(&topic_id) else {
            self.done = true;
            return Err(Error::parse(
                &self.path,
                Location::Message(self.messages),
                format!("message id {id} is on topic id {topic_id}, which the topics table lacks"),
            ));
        };
        Ok(Some(RawMessage {
            connection: conn,
            log_time_ns: timestamp,
            index: self.messages,
            data,
        }))
    }
}
