#!/usr/bin/env python3
"""Make the ROS bag test fixtures in tests/fixtures/bags/ from one CARMEN log.

Run it through `scripts/make-bag-fixtures`, which sets up a virtual environment with
rosbags 0.11.9 (numpy comes with rosbags, which needs it for array fields). The outputs are
committed, so the Rust tests never need Python.

Source: data/orebro-gfs-corrected/orebro-corrected.log.gz (gzip CARMEN text). Only its FLASER
lines are used, in file order (ODOM, NEFF, PARAM and comment lines are ignored):

    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp

(x, y, theta), the first pose triplet, is the laser pose in the map frame.

Every output holds the same five topics (tests/fixtures/bags/SOURCE.md lists them in full):

    /scan       sensor_msgs/LaserScan              frame "laser"
    /tf         tf2_msgs/TFMessage                 map->odom (identity), odom->base_link (base pose)
    /tf_static  tf2_msgs/TFMessage (one message)   base_link->laser (the laser offset)
    /odom       nav_msgs/Odometry                  frame "odom", child "base_link", base pose
    /pose       geometry_msgs/PoseWithCovarianceStamped   frame "map", base pose

Stamps: the log's timestamps are all 0, so scan k (0-based) gets
t_k = 1_700_000_000_000_000_000 + k * 100_000_000 ns (1.7e9 s + k * 0.1 s). Every message of
scan k carries t_k in its header and as its bag/log time; /tf_static has t_0.

Beam angles follow the Rust CARMEN reader (src/log/carmen.rs): angle_min = -pi/2,
angle_increment = pi/(n-1) for odd n and pi/n for even n, angle_max = angle_min +
angle_increment*(n-1). They are computed in float64 and rounded to float32 by serialization.

Variants:
  zero offset  base_link->laser is the identity; base pose = laser pose.
               -> orebro.bag (ROS 1, LZ4 chunks), orebro-bz2.bag (ROS 1, BZ2 chunks),
                  orebro.mcap (ROS 2 MCAP, zstd chunks), orebro.db3 (ROS 2 sqlite3)
  offset       base_link->laser = (0.25, -0.10, 0), yaw 0.2; base pose = laser pose (-) offset.
               -> orebro-offset.mcap (ROS 2 MCAP, zstd chunks)

rosbags' rosbag2 writer makes a directory (metadata.yaml + <name>_0.<ext>); only the storage file
is kept, under its final name. Each file is written in a temporary directory, read back and
checked there, and then moved into place, so a failed run leaves the old fixtures alone.

Deterministic: a rerun with the same rosbags version gives the same bytes.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import math
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

REPO = Path(__file__).resolve().parent.parent
DEFAULT_LOG = REPO / 'data/orebro-gfs-corrected/orebro-corrected.log.gz'
DEFAULT_OUT = REPO / 'tests/fixtures/bags'

STAMP0_NS = 1_700_000_000_000_000_000  # stamp of scan 0
STEP_NS = 100_000_000  # 0.1 s between scans

# Diagonal of the 6x6 row-major pose covariance (x, y, z, roll, pitch, yaw) on /odom and /pose.
COV_DIAGONAL = (0.01, 0.01, 1e6, 1e6, 1e6, 0.0025)

ZERO_OFFSET = (0.0, 0.0, 0.0)  # base_link->laser (x, y, yaw) of the plain variant
OFFSET = (0.25, -0.10, 0.2)  # base_link->laser (x, y, yaw) of the "offset" variant

MAX_BYTES = 2 * 1000 * 1000  # every output must stay under 2 MB

TOPICS = ('/scan', '/tf', '/tf_static', '/odom', '/pose')
MSGTYPES = {
    '/scan': 'sensor_msgs/msg/LaserScan',
    '/tf': 'tf2_msgs/msg/TFMessage',
    '/tf_static': 'tf2_msgs/msg/TFMessage',
    '/odom': 'nav_msgs/msg/Odometry',
    '/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
}

# The ROS 1 Noetic type store of rosbags 0.11.9 lacks tf2_msgs; this is tf2_msgs/TFMessage.msg.
# Its generated md5sum is the real one, 94810edda583a504dfda3829e70d7eec.
TF2_MSGS_TFMESSAGE = 'geometry_msgs/TransformStamped[] transforms\n'


@dataclass(frozen=True)
class Scan:
    """One FLASER line: its ranges and the laser pose (x, y, theta)."""

    ranges: list[float]
    x: float
    y: float
    theta: float


def read_flaser(path: Path) -> list[Scan]:
    """Parse the FLASER lines of a (gzip) CARMEN log, in file order."""
    opener = gzip.open if path.suffix == '.gz' else open
    scans = []
    with opener(path, 'rt', encoding='ascii') as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if not fields or fields[0] != 'FLASER':
                continue
            n = int(fields[1])
            # n ranges, x y theta, odom x y theta, ipc_timestamp, hostname, logger_timestamp
            if len(fields) != 2 + n + 9:
                sys.exit(f'{path}:{lineno}: FLASER with {n} beams has {len(fields)} fields')
            ranges = [float(v) for v in fields[2 : 2 + n]]
            x, y, theta = (float(v) for v in fields[2 + n : 5 + n])
            scans.append(Scan(ranges, x, y, theta))
    if not scans:
        sys.exit(f'{path}: no FLASER lines')
    return scans


def beam_angles(n: int) -> tuple[float, float, float]:
    """(angle_min, angle_max, angle_increment) in float64, as the Rust CARMEN reader has them."""
    angle_min = -math.pi / 2.0
    increment = math.pi / (n - 1) if n % 2 == 1 else math.pi / n
    return angle_min, angle_min + increment * (n - 1), increment


def stamp_ns(k: int) -> int:
    """Synthetic stamp of scan k in integer nanoseconds."""
    return STAMP0_NS + k * STEP_NS


def base_pose(scan: Scan, offset: tuple[float, float, float]) -> tuple[float, float, float]:
    """Base pose = laser pose (-) offset, so that base (+) offset is the laser pose."""
    ox, oy, oyaw = offset
    if offset == ZERO_OFFSET:
        return scan.x, scan.y, scan.theta  # exactly, no rounding
    theta = scan.theta - oyaw
    c, s = math.cos(theta), math.sin(theta)
    return scan.x - (c * ox - s * oy), scan.y - (s * ox + c * oy), theta


class Messages:
    """Builds the messages for one type store (ROS 1 Noetic or ROS 2)."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        if ros1:
            self.store = get_typestore(Stores.ROS1_NOETIC)
            self.store.register(get_types_from_msg(TF2_MSGS_TFMESSAGE, 'tf2_msgs/msg/TFMessage'))
        else:
            self.store = get_typestore(Stores.ROS2_HUMBLE)
        t = self.store.types
        self.Header = t['std_msgs/msg/Header']
        self.Time = t['builtin_interfaces/msg/Time']
        self.LaserScan = t['sensor_msgs/msg/LaserScan']
        self.TFMessage = t['tf2_msgs/msg/TFMessage']
        self.TransformStamped = t['geometry_msgs/msg/TransformStamped']
        self.Transform = t['geometry_msgs/msg/Transform']
        self.Vector3 = t['geometry_msgs/msg/Vector3']
        self.Quaternion = t['geometry_msgs/msg/Quaternion']
        self.Point = t['geometry_msgs/msg/Point']
        self.Pose = t['geometry_msgs/msg/Pose']
        self.PoseWithCovariance = t['geometry_msgs/msg/PoseWithCovariance']
        self.PoseWithCovarianceStamped = t['geometry_msgs/msg/PoseWithCovarianceStamped']
        self.Twist = t['geometry_msgs/msg/Twist']
        self.TwistWithCovariance = t['geometry_msgs/msg/TwistWithCovariance']
        self.Odometry = t['nav_msgs/msg/Odometry']
        cov = np.zeros(36, dtype=np.float64)
        for i, v in enumerate(COV_DIAGONAL):
            cov[7 * i] = v
        self.pose_cov = cov

    def serialize(self, msg: object, msgtype: str) -> bytes:
        if self.ros1:
            return bytes(self.store.serialize_ros1(msg, msgtype))
        return bytes(self.store.serialize_cdr(msg, msgtype))

    def header(self, k: int, frame_id: str) -> object:
        ns = stamp_ns(k)
        stamp = self.Time(sec=ns // 10**9, nanosec=ns % 10**9)
        if self.ros1:
            return self.Header(seq=k, stamp=stamp, frame_id=frame_id)
        return self.Header(stamp=stamp, frame_id=frame_id)

    def quaternion(self, yaw: float) -> object:
        return self.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))

    def transform(self, k: int, parent: str, child: str, pose: tuple[float, float, float]):
        x, y, yaw = pose
        return self.TransformStamped(
            header=self.header(k, parent),
            child_frame_id=child,
            transform=self.Transform(
                translation=self.Vector3(x=x, y=y, z=0.0), rotation=self.quaternion(yaw)
            ),
        )

    def pose(self, pose: tuple[float, float, float]) -> object:
        x, y, yaw = pose
        return self.PoseWithCovariance(
            pose=self.Pose(position=self.Point(x=x, y=y, z=0.0), orientation=self.quaternion(yaw)),
            covariance=self.pose_cov.copy(),
        )

    def scan(self, k: int, scan: Scan, range_max: float) -> object:
        angle_min, angle_max, increment = beam_angles(len(scan.ranges))
        return self.LaserScan(
            header=self.header(k, 'laser'),
            angle_min=angle_min,
            angle_max=angle_max,
            angle_increment=increment,
            time_increment=0.0,
            scan_time=0.0,
            range_min=0.0,
            range_max=range_max,
            ranges=np.array(scan.ranges, dtype=np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )

    def stream(self, scans: list[Scan], offset: tuple[float, float, float]):
        """Yield (topic, log time ns, serialized message) in write order.

        Per scan: /tf_static (scan 0 only), /tf, /odom, /pose, /scan, all at the scan's stamp.
        """
        range_max = max(max(s.ranges) for s in scans) + 1.0
        zero = (0.0, 0.0, 0.0)
        for k, scan in enumerate(scans):
            t = stamp_ns(k)
            base = base_pose(scan, offset)
            if k == 0:
                msg = self.TFMessage(transforms=[self.transform(k, 'base_link', 'laser', offset)])
                yield '/tf_static', t, self.serialize(msg, MSGTYPES['/tf_static'])
            msg = self.TFMessage(
                transforms=[
                    self.transform(k, 'map', 'odom', zero),
                    self.transform(k, 'odom', 'base_link', base),
                ]
            )
            yield '/tf', t, self.serialize(msg, MSGTYPES['/tf'])
            zero_twist = self.Twist(
                linear=self.Vector3(x=0.0, y=0.0, z=0.0),
                angular=self.Vector3(x=0.0, y=0.0, z=0.0),
            )
            msg = self.Odometry(
                header=self.header(k, 'odom'),
                child_frame_id='base_link',
                pose=self.pose(base),
                twist=self.TwistWithCovariance(
                    twist=zero_twist, covariance=np.zeros(36, dtype=np.float64)
                ),
            )
            yield '/odom', t, self.serialize(msg, MSGTYPES['/odom'])
            msg = self.PoseWithCovarianceStamped(header=self.header(k, 'map'), pose=self.pose(base))
            yield '/pose', t, self.serialize(msg, MSGTYPES['/pose'])
            yield '/scan', t, self.serialize(self.scan(k, scan, range_max), MSGTYPES['/scan'])


def write_ros1(path: Path, scans: list[Scan], offset, compression: Writer1.CompressionFormat):
    m = Messages(ros1=True)
    writer = Writer1(path)
    writer.set_compression(compression)
    with writer:
        conns = {}
        for topic in TOPICS:
            # rosbag record marks latched topics; /tf_static is latched in ROS 1.
            latching = 1 if topic == '/tf_static' else None
            conns[topic] = writer.add_connection(
                topic, MSGTYPES[topic], typestore=m.store, latching=latching
            )
        for topic, t, data in m.stream(scans, offset):
            writer.write(conns[topic], t, data)


def write_ros2(tmp: Path, name: str, scans: list[Scan], offset, plugin: StoragePlugin) -> Path:
    """Write a rosbag2 directory under tmp and return the path of its single storage file."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    def qos(durability: QosDurability) -> Qos:
        # As ros2 bag record (Jazzy) stores a reliable publisher; durations are "infinite".
        infinite = QosTime(9223372036, 854775807)
        return Qos(
            QosHistory.UNKNOWN,
            0,
            QosReliability.RELIABLE,
            durability,
            infinite,
            infinite,
            QosLiveliness.AUTOMATIC,
            infinite,
            False,
        )

    m = Messages(ros1=False)
    bagdir = tmp / f'{name}.{plugin.name.lower()}.d' / name
    writer = Writer2(bagdir, version=9, storage_plugin=plugin)
    if plugin == StoragePlugin.MCAP:
        # Storage-side compression: MCAP chunks compressed with zstd.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conns = {}
        for topic in TOPICS:
            durability = (
                QosDurability.TRANSIENT_LOCAL if topic == '/tf_static' else QosDurability.VOLATILE
            )
            conns[topic] = writer.add_connection(
                topic, MSGTYPES[topic], typestore=m.store, offered_qos_profiles=[qos(durability)]
            )
        for topic, t, data in m.stream(scans, offset):
            writer.write(conns[topic], t, data)
    files = [p for p in bagdir.iterdir() if p.name != 'metadata.yaml']
    if len(files) != 1:
        sys.exit(f'{bagdir}: expected one storage file, found {sorted(p.name for p in files)}')
    return files[0]


def check(path: Path, scans: list[Scan], offset) -> None:
    """Read a written file back and check counts, stamps, ranges, angles and poses."""
    n_scans = len(scans)
    want = {'/scan': n_scans, '/tf': n_scans, '/tf_static': 1, '/odom': n_scans, '/pose': n_scans}
    ros1 = path.suffix == '.bag'
    store = Messages(ros1=ros1).store
    counts = dict.fromkeys(TOPICS, 0)
    f32 = lambda v: float(np.float32(v))  # noqa: E731
    angle_min, angle_max, increment = beam_angles(len(scans[0].ranges))
    range_max = max(max(s.ranges) for s in scans) + 1.0
    with AnyReader([path], default_typestore=store) as reader:
        got_types = {c.topic: c.msgtype for c in reader.connections}
        assert got_types == MSGTYPES, got_types
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            topic = conn.topic
            k = counts[topic]
            counts[topic] += 1
            if topic == '/tf_static':
                (tr,) = msg.transforms
                assert (tr.header.frame_id, tr.child_frame_id) == ('base_link', 'laser')
                assert t == stamp_ns(0)
                assert math.isclose(2 * math.atan2(tr.transform.rotation.z, tr.transform.rotation.w),
                                    offset[2], abs_tol=1e-12)
                assert (tr.transform.translation.x, tr.transform.translation.y) == offset[:2]
                continue
            assert t == stamp_ns(k), (path, topic, k, t)
            header = msg.transforms[0].header if topic == '/tf' else msg.header
            assert header.stamp.sec * 10**9 + header.stamp.nanosec == t
            if ros1:
                assert header.seq == k
            if topic == '/scan':
                assert msg.header.frame_id == 'laser'
                want_ranges = np.array(scans[k].ranges, dtype=np.float32)
                assert np.array_equal(msg.ranges, want_ranges), (path, k)
                assert msg.ranges.dtype == np.float32 and len(msg.intensities) == 0
                assert (msg.angle_min, msg.angle_max, msg.angle_increment) == (
                    f32(angle_min), f32(angle_max), f32(increment))
                assert (msg.range_min, msg.range_max) == (0.0, f32(range_max))
                assert (msg.time_increment, msg.scan_time) == (0.0, 0.0)
                continue
            if topic == '/tf':
                a, b = msg.transforms
                assert (a.header.frame_id, a.child_frame_id) == ('map', 'odom')
                assert (b.header.frame_id, b.child_frame_id) == ('odom', 'base_link')
                assert a.transform.rotation.w == 1.0 and a.transform.translation.x == 0.0
                pos, q = b.transform.translation, b.transform.rotation
            else:
                frames = {'/odom': ('odom', 'base_link'), '/pose': ('map', None)}[topic]
                assert msg.header.frame_id == frames[0]
                if topic == '/odom':
                    assert msg.child_frame_id == frames[1]
                    assert not msg.twist.covariance.any()
                assert list(msg.pose.covariance) == list(Messages(ros1=False).pose_cov)
                pos, q = msg.pose.pose.position, msg.pose.pose.orientation
            # base (+) offset must give the laser pose back.
            yaw = 2 * math.atan2(q.z, q.w)
            ox, oy, oyaw = offset
            lx = pos.x + math.cos(yaw) * ox - math.sin(yaw) * oy
            ly = pos.y + math.sin(yaw) * ox + math.cos(yaw) * oy
            s = scans[k]
            dyaw = math.remainder(yaw + oyaw - s.theta, 2 * math.pi)
            assert abs(lx - s.x) < 1e-9 and abs(ly - s.y) < 1e-9 and abs(dyaw) < 1e-9, (path, k)
            if offset == ZERO_OFFSET:
                assert (pos.x, pos.y) == (s.x, s.y)
    assert counts == want, (path, counts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--log', type=Path, default=DEFAULT_LOG, help='CARMEN log (gzip or text)')
    ap.add_argument('--out', type=Path, default=DEFAULT_OUT, help='output directory')
    args = ap.parse_args()

    scans = read_flaser(args.log)
    n = len(scans[0].ranges)
    print(f'{args.log}: {len(scans)} FLASER scans, {n} beams; '
          f'range_max {max(max(s.ranges) for s in scans) + 1.0}')
    args.out.mkdir(parents=True, exist_ok=True)

    outputs = [
        ('orebro.bag', 'ROS 1, LZ4 chunks', ZERO_OFFSET),
        ('orebro-bz2.bag', 'ROS 1, BZ2 chunks', ZERO_OFFSET),
        ('orebro.mcap', 'ROS 2 MCAP, zstd chunks', ZERO_OFFSET),
        ('orebro.db3', 'ROS 2 sqlite3', ZERO_OFFSET),
        ('orebro-offset.mcap', 'ROS 2 MCAP, zstd chunks', OFFSET),
    ]
    with tempfile.TemporaryDirectory(prefix='bag-fixtures-') as tmpname:
        tmp = Path(tmpname)
        for name, kind, offset in outputs:
            stem, ext = name.rsplit('.', 1)
            if ext == 'bag':
                fmt = Writer1.CompressionFormat.LZ4 if 'bz2' not in stem else \
                    Writer1.CompressionFormat.BZ2
                written = tmp / name
                write_ros1(written, scans, offset, fmt)
            else:
                plugin = StoragePlugin.MCAP if ext == 'mcap' else StoragePlugin.SQLITE3
                written = write_ros2(tmp, stem, scans, offset, plugin)
                # A lone storage file, as the Rust reader gets it.
                lone = tmp / name
                shutil.move(written, lone)
                written = lone
            check(written, scans, offset)
            size = written.stat().st_size
            if size > MAX_BYTES:
                sys.exit(f'{name}: {size} B is over the {MAX_BYTES} B limit')
            data = written.read_bytes()
            dst = args.out / name
            shutil.copyfile(written, dst.with_name(dst.name + '.tmp'))
            dst.with_name(dst.name + '.tmp').replace(dst)
            print(f'{name:20} {size:8} B  {kind:24} sha256 {hashlib.sha256(data).hexdigest()}  '
                  f'head {data[:16].hex(" ")}')
    print(f'all outputs checked: {len(scans)} /scan, /tf, /odom, /pose and 1 /tf_static each')


if __name__ == '__main__':
    main()
