#!/usr/bin/env python3
"""Run a planned fieldmap tile job on Ray: every tile as a remote task (retried when it fails or
its worker dies), then the merge on the driver.

    fieldmap plan --job JOB -- --input LOG --method mrf-filter --out MAP
    scripts/ray-tiles.py JOB [--address auto] [--cpus-per-tile 2] [--gpus-per-tile 1]

The job folder must be visible to every node at the same path (a shared file system), as must the
fieldmap binary (--fieldmap; default the one on PATH). Tiles are idempotent (`fieldmap tile`
skips a tile already done and writes atomically), so a retried task never merges a half-written
tile. Needs the `ray` package (pip install ray).

A job of several waves (`mrf-predict` and `grf`'s Schwarz rounds, `hmm-grf`'s EM then its GRF
step) runs wave after wave of tiles until `fieldmap merge` stops answering 75 ("another wave
pending"), at most the manifest's `waves`.

Testing: FIELDMAP_RAY_KILL_TILE=I makes the first attempt of tile I kill its fieldmap process
mid-run with SIGKILL, to show the retry (scripts/ray-test).
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import ray


@ray.remote
def run_tile(fieldmap, job, index, kill_tile):
    """`fieldmap tile JOB --index I` in this worker; raises on failure so that Ray retries."""
    marker = os.path.join(job, "tiles", f".ray-killed-{index}")
    proc = subprocess.Popen(
        [fieldmap, "tile", job, "--index", str(index), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if kill_tile == index and not os.path.exists(marker):
        # The test's fault: kill the tile mid-run, once (the marker survives the retry).
        time.sleep(0.3)
        open(marker, "w").close()
        proc.send_signal(signal.SIGKILL)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"tile {index} exited with {proc.returncode}: {err.strip()}")
    return index


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("job", help="the job folder (from `fieldmap plan`)")
    ap.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray)")
    ap.add_argument("--fieldmap", default=shutil.which("fieldmap") or "fieldmap", help="the fieldmap binary")
    ap.add_argument("--retries", type=int, default=3, help="retries per tile (default 3)")
    ap.add_argument("--cpus-per-tile", type=float, default=1.0)
    ap.add_argument("--gpus-per-tile", type=float, default=0.0)
    ap.add_argument("--no-merge", action="store_true", help="run the tiles only (one wave; not for jobs of several waves, whose merge decides the next)")
    args = ap.parse_args()

    job = os.path.abspath(args.job)
    fieldmap = os.path.abspath(args.fieldmap) if os.path.exists(args.fieldmap) else args.fieldmap
    with open(os.path.join(job, "manifest.json")) as f:
        manifest = json.load(f)
    tiles = manifest["tiles"]
    kill_tile = int(os.environ.get("FIELDMAP_RAY_KILL_TILE", "-1"))

    ray.init(address=args.address, include_dashboard=False, log_to_driver=False)
    task = run_tile.options(
        max_retries=args.retries,
        retry_exceptions=True,
        num_cpus=args.cpus_per_tile,
        num_gpus=args.gpus_per_tile,
    )
    waves = manifest.get("waves", 1)
    for wave in range(waves):
        refs = [task.remote(fieldmap, job, t["index"], kill_tile) for t in tiles]
        pending, failed = list(refs), []
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            try:
                print(f"wave {wave + 1}: tile {ray.get(ready[0])} done", file=sys.stderr)
            except Exception as e:  # the tile failed after its retries
                failed.append(str(e))
        if failed:
            ray.shutdown()
            print(f"{len(failed)} tiles failed:\n" + "\n".join(failed), file=sys.stderr)
            return 1
        if args.no_merge and waves == 1:
            break
        # Exit 75: the job needs another wave before the layers.
        rc = subprocess.run([fieldmap, "merge", job, "--quiet"]).returncode
        if rc == 0:
            print(f"merged {len(tiles)} tiles after {wave + 1} wave(s)", file=sys.stderr)
            break
        if rc != 75:
            ray.shutdown()
            print(f"fieldmap merge exited with {rc}", file=sys.stderr)
            return 1
    else:
        if waves > 1:
            ray.shutdown()
            print(f"not merged after {waves} waves", file=sys.stderr)
            return 1
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
