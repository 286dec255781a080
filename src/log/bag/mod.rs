//! ROS bags as logs: ROS 1 `.bag`, ROS 2 MCAP and ROS 2 sqlite3 `.db3`, read in pure Rust (no ROS
//! install), turned into the same [`Scan`]s as every other reader.
//!
//! Two passes over the bag, each streaming (memory bounded by one chunk, or one page of rows, plus
//! the poses): the first reads every transform (`/tf`, `/tf_static`, any topic of type
//! `tf2_msgs/TFMessage` or `tf/tfMessage`) and, with `--pose-source odom:T` / `pose:T`, the pose
//! messages, and counts every topic; the second decodes the scans of the scan topic and gives each
//! the laser's pose at its stamp:
//! - `tf:FRAME` (default `tf:map`): the TF chain `FRAME ← … ← laser` at the scan's stamp,
//!   interpolated ([`tf`]); the default falls back to `odom` with a warning when the bag has no
//!   `map` frame (poses then are dead reckoning);
//! - `odom:TOPIC` / `pose:TOPIC`: the base's pose from those messages (interpolated the same way)
//!   composed with the static-or-sampled TF `base ← laser` (base = `Odometry.child_frame_id`, for
//!   pose messages `base_link`), and their covariance's (x, y, yaw) block, carried to the laser
//!   through its lever arm, as the scan's pose covariance, which pose-uncertain mapping uses.
//!
//! Ranges follow REP 117: `+inf` and readings above `range_max` are no return (they become
//! `range_max`, the scan's `sensor_max`), NaN, `−inf` and readings below `range_min` are invalid
//! (they become 0, which mapping drops). A scan whose stamp lies outside the poses' time span is
//! skipped and counted ([`ReadStats::scans_without_pose`]).

pub mod db3;
pub mod mcap;
pub mod msgs;
pub mod ros1;
pub mod tf;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use self::msgs::{Kind, Wire};
use super::{ReadOptions, ReadStats, check_scan};
use crate::error::{Error, Location, Result};
use crate::scan::Scan;

/// One topic of a bag (a ROS 1 connection, an MCAP channel, a db3 topic).
#[derive(Debug, Clone, PartialEq)]
pub struct Connection {
    /// Topic name.
    pub topic: String,
    /// Message type as the bag names it (`sensor_msgs/LaserScan`, `sensor_msgs/msg/LaserScan`).
    pub type_name: String,
    /// Wire format of its messages.
    pub wire: Wire,
}

/// One message as stored.
#[derive(Debug, Clone)]
pub struct RawMessage {
    /// Index into the container's connections.
    pub connection: usize,
    /// The time the recorder logged it, ns.
    pub log_time_ns: i64,
    /// 1-based index in the bag's order.
    pub index: u64,
    /// Serialised message.
    pub data: Vec<u8>,
}

/// Bag formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BagFormat {
    /// ROS 1 `.bag` (format 2.0).
    Ros1,
    /// ROS 2 MCAP.
    Mcap,
    /// ROS 2 sqlite3.
    Db3,
}

impl BagFormat {
    /// The format whose magic `head` (the file's first 16 bytes, or fewer if it is shorter)
    /// starts with.
    pub fn detect(head: &[u8]) -> Option<BagFormat> {
        if head.starts_with(b"#ROSBAG ") {
            Some(BagFormat::Ros1)
        } else if head.starts_with(mcap::MAGIC) {
            Some(BagFormat::Mcap)
        } else if head.starts_with(db3::MAGIC) {
            Some(BagFormat::Db3)
        } else {
            None
        }
    }

    /// Name in `ReadStats::format` and `info`.
    pub fn name(self) -> &'static str {
        match self {
            BagFormat::Ros1 => "ros1-bag",
            BagFormat::Mcap => "mcap",
            BagFormat::Db3 => "db3",
        }
    }
}

/// Where scans get their poses (`--pose-source`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseSource {
    /// The TF chain from the laser's frame to this fixed frame.
    Tf(String),
    /// `nav_msgs/Odometry` messages on this topic.
    Odom(String),
    /// `PoseStamped` / `PoseWithCovarianceStamped` messages on this topic.
    Pose(String),
}

impl std::str::FromStr for PoseSource {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let bad = || {
            format!(
                "--pose-source takes tf:FIXED_FRAME, odom:TOPIC or pose:TOPIC (e.g. tf:map, \
                 odom:/odom), got `{s}`"
            )
        };
        let (kind, arg) = s.split_once(':').ok_or_else(bad)?;
        if arg.is_empty() {
            return Err(bad());
        }
        Ok(match kind {
            "tf" => PoseSource::Tf(arg.to_owned()),
            "odom" => PoseSource::Odom(arg.to_owned()),
            "pose" => PoseSource::Pose(arg.to_owned()),
            _ => return Err(bad()),
        })
    }
}

impl std::fmt::Display for PoseSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoseSource::Tf(x) => write!(f, "tf:{x}"),
            PoseSource::Odom(x) => write!(f, "odom:{x}"),
            PoseSource::Pose(x) => write!(f, "pose:{x}"),
        }
    }
}

/// How to read a bag (`--scan-topic`, `--pose-source`); the defaults suit most bags.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BagOptions {
    /// The scan topic; `None`: the bag's only LaserScan/MultiEchoLaserScan topic.
    pub scan_topic: Option<String>,
    /// Where poses come from; `None`: `tf:map`, falling back to `tf:odom` with a warning.
    pub pose_source: Option<PoseSource>,
}

impl BagOptions {
    /// No options given.
    pub const DEFAULT: BagOptions = BagOptions {
        scan_topic: None,
        pose_source: None,
    };
}

/// The file holding a bag at `path`: the path itself, or for a rosbag2 folder (metadata.yaml
/// beside its storage file) the single `.mcap` or `.db3` in it.
pub fn storage_file(path: &Path) -> Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("mcap") || e.eq_ignore_ascii_case("db3"))
        })
        .collect();
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(Error::parse(
            path,
            Location::File,
            "a folder, with no .mcap or .db3 storage file in it (a rosbag2 bag folder holds one)",
        )),
        n => Err(Error::parse(
            path,
            Location::File,
            format!(
                "a rosbag2 folder with {n} storage files ({}): give one of them as --input",
                found
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// One of the three containers.
enum Container {
    Ros1(ros1::Ros1Reader),
    Mcap(mcap::McapReader),
    Db3(db3::Db3Reader),
}

impl Container {
    fn open(path: &Path, format: BagFormat) -> Result<Self> {
        Ok(match format {
            BagFormat::Ros1 => Container::Ros1(ros1::Ros1Reader::open(path)?),
            BagFormat::Mcap => Container::Mcap(mcap::McapReader::open(path)?),
            BagFormat::Db3 => Container::Db3(db3::Db3Reader::open(path)?),
        })
    }
    fn next_message(&mut self) -> Result<Option<RawMessage>> {
        match self {
            Container::Ros1(r) => r.next_message(),
            Container::Mcap(r) => r.next_message(),
            Container::Db3(r) => r.next_message(),
        }
    }
    fn connections(&self) -> &[Connection] {
        match self {
            Container::Ros1(r) => &r.connections,
            Container::Mcap(r) => &r.connections,
            Container::Db3(r) => &r.connections,
        }
    }
}

/// A topic's summary (`fieldmap info`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TopicInfo {
    /// Topic name.
    pub topic: String,
    /// Message type as stored.
    pub type_name: String,
    /// Messages on it.
    pub count: u64,
}

/// What the first pass learnt.
struct Survey {
    topics: Vec<TopicInfo>,
    tf: tf::TfTree,
    /// Pose messages of `--pose-source odom:/pose:` as a track, its frame, the base frame, and
    /// their covariances by stamp.
    poses: Option<PoseTrack>,
    /// What `map` reads, or why it cannot choose (no scan topic, several, no pose source): kept
    /// apart so that `info` can list a bag it cannot map without reading it again.
    choice: Result<Choice>,
    warnings: Vec<String>,
    bad: Vec<Error>,
}

/// The scan topic and pose source a run reads.
struct Choice {
    scan_topic: String,
    pose_source: PoseSource,
}

struct PoseTrack {
    track: tf::Track,
    base_frame: String,
    covariances: Vec<(i64, [f64; 9])>,
}

fn decode_err(path: &Path, m: &RawMessage, c: &Connection, e: String) -> Error {
    Error::parse(
        path,
        Location::Message(m.index),
        format!("{} ({}): {e}", c.topic, c.type_name),
    )
}

/// The covariance of the laser's planar pose from its base's (`cov`, row-major x, y, yaw) when
/// the laser sits at `(ax, ay)` in the base frame and the base heads `yaw`: `J Σ Jᵀ`, with `J` the
/// Jacobian of `laser = base ⊕ arm` (a heading error swings the laser around the base by the arm).
fn through_lever_arm(cov: &[f64; 9], yaw: f64, ax: f64, ay: f64) -> [f64; 9] {
    let (s, c) = yaw.sin_cos();
    let j = [
        [1.0, 0.0, -s * ax - c * ay],
        [0.0, 1.0, c * ax - s * ay],
        [0.0, 0.0, 1.0],
    ];
    let mut out = [0.0; 9];
    for r in 0..3 {
        for q in 0..3 {
            out[3 * r + q] = (0..3)
                .map(|a| {
                    (0..3)
                        .map(|b| j[r][a] * cov[3 * a + b] * j[q][b])
                        .sum::<f64>()
                })
                .sum();
        }
    }
    out
}

/// `(x, y, yaw)` block of a 6×6 row-major (x, y, z, roll, pitch, yaw) covariance.
fn planar_covariance(c: &[f64; 36]) -> [f64; 9] {
    let idx = [0usize, 1, 5];
    let mut out = [0.0; 9];
    for (i, &r) in idx.iter().enumerate() {
        for (j, &k) in idx.iter().enumerate() {
            out[3 * i + j] = c[6 * r + k];
        }
    }
    out
}

/// One row per (topic, type), in the order first seen: a ROS 1 topic has a connection per
/// publisher, an MCAP file may declare a channel twice.
fn topic_table(conns: &[Connection], counts: &BTreeMap<usize, u64>) -> Vec<TopicInfo> {
    let mut out: Vec<TopicInfo> = Vec::new();
    for (i, c) in conns.iter().enumerate() {
        let n = counts.get(&i).copied().unwrap_or(0);
        match out
            .iter_mut()
            .find(|t| t.topic == c.topic && t.type_name == c.type_name)
        {
            Some(t) => t.count += n,
            None => out.push(TopicInfo {
                topic: c.topic.clone(),
                type_name: c.type_name.clone(),
                count: n,
            }),
        }
    }
    out
}

fn survey(path: &Path, format: BagFormat, opts: &ReadOptions) -> Result<Survey> {
    let mut c = Container::open(path, format)?;
    let mut counts: BTreeMap<usize, u64> = BTreeMap::new();
    let mut tree = tf::TfTree::default();
    let want_pose = match &opts.bag.pose_source {
        Some(PoseSource::Odom(t)) | Some(PoseSource::Pose(t)) => Some(t.clone()),
        _ => None,
    };
    let mut poses = PoseTrack {
        track: tf::Track::default(),
        base_frame: String::new(),
        covariances: Vec::new(),
    };
    let mut pose_frame: Option<String> = None;
    let mut bad = Vec::new();
    while let Some(m) = c.next_message()? {
        *counts.entry(m.connection).or_default() += 1;
        let conn = c.connections()[m.connection].clone();
        let Some(kind) = Kind::of(&conn.type_name) else {
            continue;
        };
        let r: std::result::Result<(), String> = (|| {
            if kind == Kind::Tf {
                let statik = conn.topic.trim_end_matches('/').ends_with("tf_static");
                for t in msgs::tf_message(&m.data, conn.wire)? {
                    tree.add(&t.parent, &t.child, t.stamp_ns, &t.transform, statik);
                }
            } else if kind.is_pose() && want_pose.as_deref() == Some(conn.topic.as_str()) {
                let p = msgs::pose_message(&m.data, conn.wire, kind)?;
                let frame = p.frame_id.trim_start_matches('/').to_owned();
                match &pose_frame {
                    None => pose_frame = Some(frame),
                    Some(f) if *f != frame => {
                        return Err(format!(
                            "pose in frame `{frame}`, earlier ones in `{f}`: one frame per topic"
                        ));
                    }
                    _ => {}
                }
                poses.base_frame = p
                    .child_frame_id
                    .map(|c| c.trim_start_matches('/').to_owned())
                    .filter(|c| !c.is_empty())
                    .unwrap_or_else(|| "base_link".to_owned());
                poses.track.push(p.stamp_ns, tf::isometry(&p.pose));
                if let Some(cov) = p.covariance {
                    poses
                        .covariances
                        .push((p.stamp_ns, planar_covariance(&cov)));
                }
            }
            Ok(())
        })();
        if let Err(e) = r {
            let e = decode_err(path, &m, &conn, e);
            if opts.lenient {
                bad.push(e);
            } else {
                return Err(e);
            }
        }
    }
    tree.seal();
    poses.track.seal();
    poses.covariances.sort_by_key(|c| c.0);
    let topics = topic_table(c.connections(), &counts);
    let mut warnings = Vec::new();
    for (child, parent) in &tree.conflicts {
        warnings.push(format!(
            "frame `{child}` is also published under parent `{parent}`: kept its first parent \
             (a TF tree has one parent per frame)"
        ));
    }
    let scans: Vec<&TopicInfo> = topics
        .iter()
        .filter(|t| Kind::of(&t.type_name).is_some_and(Kind::is_scan))
        .collect();
    let list = |v: &[&TopicInfo]| {
        v.iter()
            .map(|t| format!("{} ({}, {} messages)", t.topic, t.type_name, t.count))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let choice = (|| -> Result<Choice> {
        let scan_topic = match &opts.bag.scan_topic {
            Some(t) => {
                if !scans.iter().any(|s| s.topic == *t) {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!(
                            "--scan-topic {t}: no LaserScan or MultiEchoLaserScan topic of that name; \
                         the bag has {}",
                            if scans.is_empty() {
                                "none".to_owned()
                            } else {
                                list(&scans)
                            }
                        ),
                    ));
                }
                t.clone()
            }
            None => match scans.as_slice() {
                [one] => one.topic.clone(),
                [] => {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!(
                            "no sensor_msgs/LaserScan or MultiEchoLaserScan topic in this bag (topics: {})",
                            topics
                                .iter()
                                .map(|t| format!("{} ({})", t.topic, t.type_name))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ));
                }
                many => {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!(
                            "{} scan topics: choose one with --scan-topic ({})",
                            many.len(),
                            list(many)
                        ),
                    ));
                }
            },
        };
        let pose_source = match &opts.bag.pose_source {
            Some(PoseSource::Tf(f)) => {
                if !tree.has_frame(f) {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!(
                            "--pose-source tf:{f}: no transform names frame `{f}` (frames: {})",
                            tree.frames().join(", ")
                        ),
                    ));
                }
                PoseSource::Tf(f.clone())
            }
            Some(p @ (PoseSource::Odom(t) | PoseSource::Pose(t))) => {
                let Some(info) = topics.iter().find(|x| x.topic == *t) else {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!("--pose-source {p}: the bag has no topic `{t}`"),
                    ));
                };
                let kind = Kind::of(&info.type_name);
                let ok = match p {
                    PoseSource::Odom(_) => kind == Some(Kind::Odometry),
                    _ => matches!(
                        kind,
                        Some(Kind::PoseStamped | Kind::PoseWithCovarianceStamped)
                    ),
                };
                if !ok {
                    return Err(Error::parse(
                        path,
                        Location::File,
                        format!(
                            "--pose-source {p}: `{t}` is of type {}, not {}",
                            info.type_name,
                            if matches!(p, PoseSource::Odom(_)) {
                                "nav_msgs/Odometry"
                            } else {
                                "geometry_msgs/PoseStamped or PoseWithCovarianceStamped"
                            }
                        ),
                    ));
                }
                p.clone()
            }
            None if tree.has_frame("map") => PoseSource::Tf("map".into()),
            None if tree.has_frame("odom") => {
                warnings.push(
                    "the bag's TF has no `map` frame: poses are taken in `odom` (dead reckoning, \
                 drifting); give --pose-source to choose"
                        .into(),
                );
                PoseSource::Tf("odom".into())
            }
            None => {
                return Err(Error::parse(
                    path,
                    Location::File,
                    format!(
                        "no pose source: the bag's TF has neither a `map` nor an `odom` frame \
                     (frames: {}); give --pose-source tf:FRAME, odom:TOPIC or pose:TOPIC",
                        if tree.frames().is_empty() {
                            "none".to_owned()
                        } else {
                            tree.frames().join(", ")
                        }
                    ),
                ));
            }
        };
        Ok(Choice {
            scan_topic,
            pose_source,
        })
    })();
    Ok(Survey {
        topics,
        tf: tree,
        poses: want_pose.map(|_| poses),
        choice,
        warnings,
        bad,
    })
}

/// What `fieldmap info --input BAG` prints.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BagInfo {
    /// `ros1-bag`, `mcap` or `db3`.
    pub format: String,
    /// Every topic with its type and message count.
    pub topics: Vec<TopicInfo>,
    /// The scan topic `map` would read.
    pub scan_topic: Option<String>,
    /// The pose source `map` would use.
    pub pose_source: Option<String>,
    /// Every TF frame.
    pub frames: Vec<String>,
    /// What stops `map` from reading the bag with these options, if anything.
    pub problem: Option<String>,
    /// Warnings `map` would print.
    pub warnings: Vec<String>,
}

/// Describe a bag: topics, types, counts, and what `map` would use with `opts`.
pub fn bag_info(path: &Path, opts: &ReadOptions) -> Result<BagInfo> {
    let file = storage_file(path)?;
    let format = sniff(&file)?.ok_or_else(|| {
        Error::parse(
            &file,
            Location::Offset(0),
            "not a ROS bag (no ROS 1, MCAP or sqlite3 magic)",
        )
    })?;
    let s = survey(&file, format, opts)?;
    let (scan_topic, pose_source, problem) = match &s.choice {
        Ok(c) => (
            Some(c.scan_topic.clone()),
            Some(c.pose_source.to_string()),
            None,
        ),
        // A bag `map` cannot use as it is is still worth listing.
        Err(e) => (None, None, Some(e.to_string())),
    };
    Ok(BagInfo {
        format: format.name().into(),
        frames: s.tf.frames(),
        topics: s.topics,
        scan_topic,
        pose_source,
        problem,
        warnings: s.warnings,
    })
}

/// The bag format of the file at `path`, from its first bytes (`None`: not a bag).
pub fn sniff(path: &Path) -> Result<Option<BagFormat>> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut head = [0u8; 16];
    let n = super::read_full(&mut f, &mut head).map_err(|e| Error::io(path, e))?;
    Ok(BagFormat::detect(&head[..n]))
}

/// Streams the scans of a bag (created by [`open_bag`]).
pub struct BagScans {
    path: PathBuf,
    container: Container,
    survey: Survey,
    choice: Choice,
    lenient: bool,
    stats: ReadStats,
    done: bool,
}

/// Open a bag (`path` a `.bag`, `.mcap`, `.db3`, or a rosbag2 folder): the first pass runs here,
/// so errors of choice (no scan topic, several, no pose source) and of transforms come at once.
pub fn open_bag(path: &Path, format: BagFormat, opts: &ReadOptions) -> Result<BagScans> {
    let mut s = survey(path, format, opts)?;
    // The choice moves out (the survey's placeholder is never read again).
    let choice = std::mem::replace(&mut s.choice, Err(Error::Param(String::new())))?;
    let mut stats = ReadStats::new(format.name());
    for w in &s.warnings {
        stats.warnings.push(w.clone());
    }
    for e in &s.bad {
        stats.note_bad(e);
    }
    for t in &s.topics {
        let used = t.topic == choice.scan_topic
            || Kind::of(&t.type_name) == Some(Kind::Tf)
            || matches!(&choice.pose_source, PoseSource::Odom(x) | PoseSource::Pose(x) if *x == t.topic);
        if !used && t.count > 0 {
            stats
                .unknown
                .insert(format!("{} ({})", t.topic, t.type_name), t.count);
        }
    }
    Ok(BagScans {
        path: path.to_path_buf(),
        container: Container::open(path, format)?,
        survey: s,
        choice,
        lenient: opts.lenient,
        stats,
        done: false,
    })
}

impl BagScans {
    /// Counts so far.
    pub fn stats(&self) -> &ReadStats {
        &self.stats
    }

    /// The laser's pose (and pose covariance) at `t`, `None` when the poses do not cover it.
    fn pose_at(
        &self,
        laser_frame: &str,
        t: i64,
    ) -> std::result::Result<(Isometry3<f64>, Option<[f64; 9]>), tf::LookupError> {
        let s = &self.survey;
        match (&self.choice.pose_source, &s.poses) {
            (PoseSource::Tf(fixed), _) => Ok((s.tf.lookup(fixed, laser_frame, t)?, None)),
            (_, Some(p)) => {
                let base = p.track.at(t, "pose topic")?;
                let offset = s.tf.lookup(&p.base_frame, laser_frame, t).or_else(|e| {
                    if laser_frame.trim_start_matches('/') == p.base_frame {
                        Ok(Isometry3::identity())
                    } else {
                        Err(e)
                    }
                })?;
                // The covariance of the nearest pose message at or before t, carried to the
                // laser through its lever arm.
                let k = p.covariances.partition_point(|c| c.0 <= t);
                let cov = p.covariances.get(k.saturating_sub(1)).map(|c| {
                    let yaw = base.rotation.euler_angles().2;
                    let arm = offset.translation.vector;
                    through_lever_arm(&c.1, yaw, arm.x, arm.y)
                });
                Ok((base * offset, cov))
            }
            (_, None) => unreachable!("odom/pose sources always have a pose track"),
        }
    }

    fn scan_of(&mut self, m: &RawMessage) -> std::result::Result<Option<Scan>, Error> {
        let conn = self.container.connections()[m.connection].clone();
        let kind = Kind::of(&conn.type_name).expect("the scan topic has a scan type");
        let s = msgs::laser_scan(&m.data, conn.wire, kind)
            .map_err(|e| decode_err(&self.path, m, &conn, e))?;
        let (pose, cov) = match self.pose_at(&s.frame_id, s.stamp_ns) {
            Ok(p) => p,
            Err(tf::LookupError::Extrapolation { .. }) => {
                self.stats.scans_without_pose += 1;
                return Ok(None);
            }
            Err(tf::LookupError::NoPath { from, to }) => {
                return Err(decode_err(
                    &self.path,
                    m,
                    &conn,
                    format!(
                        "no TF chain joins the scan's frame `{from}` to `{to}` (frames: {})",
                        self.survey.tf.frames().join(", ")
                    ),
                ));
            }
        };
        let range_max = s.range_max;
        let sensor_max = (range_max.is_finite() && range_max > 0.0).then_some(range_max);
        let ranges = s
            .ranges
            .iter()
            .map(|&r| {
                if r.is_nan() || r < s.range_min || r == f32::NEG_INFINITY {
                    0.0
                } else if sensor_max.is_some_and(|m| r >= m) || r == f32::INFINITY {
                    sensor_max.unwrap_or(0.0)
                } else {
                    r
                }
            })
            .collect();
        let scan = Scan {
            source_line: m.index,
            timestamp: s.stamp_ns as f64 * 1e-9,
            sensor_pose: tf::pose2(&pose),
            pose_cov: cov,
            angle_start: s.angle_min as f64,
            angle_step: s.angle_increment as f64,
            sensor_max,
            ranges,
        };
        check_scan(&scan).map_err(|e| decode_err(&self.path, m, &conn, e))?;
        Ok(Some(scan))
    }
}

impl Iterator for BagScans {
    type Item = Result<Scan>;

    fn next(&mut self) -> Option<Result<Scan>> {
        loop {
            if self.done {
                return None;
            }
            let m = match self.container.next_message() {
                Ok(Some(m)) => m,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            self.stats.lines += 1;
            // By topic, not connection: a ROS 1 topic may have one connection per publisher.
            let c = &self.container.connections()[m.connection];
            if c.topic != self.choice.scan_topic
                || !Kind::of(&c.type_name).is_some_and(Kind::is_scan)
            {
                continue;
            }
            match self.scan_of(&m) {
                Ok(Some(s)) => {
                    self.stats.scans += 1;
                    return Some(Ok(s));
                }
                Ok(None) => {}
                Err(e) if self.lenient => self.stats.note_bad(&e),
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
    }
}
