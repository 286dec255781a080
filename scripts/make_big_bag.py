"""Write a large ROS 1 bag for the bounded-memory benchmark: a CARMEN log's scans repeated.

The bag has the fixtures' topics and conventions (make_bag_fixtures.py: /scan, /tf, /tf_static,
/odom, /pose; stamps 0.1 s apart and increasing through the repeats), uncompressed chunks, so its
size on disk is the data the reader streams. Used by benches/PERFORMANCE.md ("ROS bags larger than
memory"):

    out/.venv-rosbags/bin/python scripts/make_big_bag.py --repeat 400 --out out/big.bag

(the virtual environment is the one scripts/make-bag-fixtures makes).
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_bag_fixtures as fx  # noqa: E402
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--log', type=Path, default=fx.REPO / 'data/intel-lab-gfs-corrected/intel-corrected.log.gz')
    ap.add_argument('--repeat', type=int, required=True, help='times the log is repeated')
    ap.add_argument('--out', type=Path, required=True)
    a = ap.parse_args()
    scans = fx.read_flaser(a.log) * a.repeat
    tmp = a.out.with_name(a.out.name + '.tmp')
    m = fx.Messages(ros1=True)
    with Writer1(tmp) as writer:  # no compression
        conns = {
            t: writer.add_connection(
                t, fx.MSGTYPES[t], typestore=m.store, latching=1 if t == '/tf_static' else None
            )
            for t in fx.TOPICS
        }
        for topic, t, data in m.stream(scans, fx.ZERO_OFFSET):
            writer.write(conns[topic], t, data)
    tmp.replace(a.out)
    print(f'{a.out}: {len(scans)} scans, {a.out.stat().st_size} bytes')


if __name__ == '__main__':
    main()
