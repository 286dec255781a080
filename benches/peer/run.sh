#!/usr/bin/env bash
# Peer comparison: fieldmap vs OctoMap (Debian liboctomap-dev) on the same real CARMEN logs, one run.
#
#   benches/peer/run.sh            # from anywhere; REPEAT=5 RES=0.05 by default
#   REPEAT=9 RES=0.05 benches/peer/run.sh
#   FIELDMAP=/path/to/fieldmap benches/peer/run.sh   # pick the fieldmap binary
#
# Installs liboctomap-dev if missing (apt-get, needs root), builds target/peer/octomap_carmen, runs
# it and `fieldmap bench` on each log, then prints one table.
#
# THE TWO DO DIFFERENT WORK -- read the ratio with that in mind:
# * OctoMap is 3-D: an octree of 0.05 m voxels addressed by OcTreeKey. Per scan, one ray per beam
#   end (hits only: no-return readings >= 81.8 m are dropped), a 3-D DDA (computeRayKeys) collects
#   the free voxels along each ray into a per-scan KeySet (hash set) plus the end voxel into an
#   occupied KeySet, then updateNode() (log-odds update, descending the octree, inner-node
#   occupancy refreshed since lazy_eval=false) once per distinct key of the scan. The points lie in
#   the plane z = 0, so only one voxel layer is touched, but every access pays the 16-level octree.
# * fieldmap is 2-D: exact grid traversal of each beam on a dense grid, hit and miss counters per
#   cell, no per-scan de-duplication (a cell crossed by k beams of a scan is visited k times).
# * "A cell update" means one counter/occupancy update on one cell in both. For OctoMap we count
#   them exactly as the keys it updates (sizes of the per-scan KeySets from computeDiscreteUpdate,
#   which is what insertPointCloud(..., discretize=true) applies; computeUpdate, i.e.
#   discretize=false, gives ~1% more). Because OctoMap de-duplicates per scan it performs about half
#   as many updates as it traverses ray cells; the "OctoMap ray cells/s" column (sum over rays of
#   computeRayKeys().size()+1, the closest analogue of fieldmap's per-beam cell visits) is given as
#   well, and the second ratio uses it.
# * fieldmap's "cell visits/s" is from its own `bench` (median of its repeats); OctoMap's is the
#   median of REPEAT insertion loops, each on a fresh tree, timing only insertPointCloud calls (the
#   log is parsed and the world-frame point clouds built beforehand; fieldmap likewise times only
#   accumulation of beams prepared beforehand). Both run on the same machine, back to back.
# * Threads: this OctoMap build is single-threaded (Debian's liboctomap is not built with OpenMP and
#   octomap_carmen is compiled without -fopenmp). fieldmap's CPU backend uses rayon on all cores
#   (atomic counters), so it is also run with RAYON_NUM_THREADS=1 for a per-thread comparison.
set -euo pipefail
cd "$(dirname "$0")/../.."

REPEAT="${REPEAT:-5}"
RES="${RES:-0.05}"
LOGS=(
  data/intel-lab-gfs-corrected/intel-corrected.log.gz
  data/fr079-gfs-corrected/freiburg-079-corrected.log.gz
)
OUTDIR=target/peer
mkdir -p "$OUTDIR"

# --- OctoMap ---------------------------------------------------------------------------------
if ! dpkg-query -W -f='${Status}' liboctomap-dev 2>/dev/null | grep -q "install ok installed"; then
  echo "installing liboctomap-dev ..." >&2
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq liboctomap-dev >&2
fi
OCTOMAP_VERSION="$(dpkg-query -W -f='${Version}' liboctomap-dev)"

g++ -O3 -march=native -std=c++17 -Wall -Wextra -o "$OUTDIR/octomap_carmen" \
  benches/peer/octomap_carmen.cpp -loctomap -loctomath

# --- fieldmap --------------------------------------------------------------------------------
if [ -n "${FIELDMAP:-}" ]; then
  FM=("$FIELDMAP")
elif [ -x ./target/release/fieldmap ]; then
  FM=(./target/release/fieldmap)
else
  FM=(cargo run --release --quiet --)
fi

echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//'), load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "OctoMap: liboctomap-dev $OCTOMAP_VERSION; fieldmap: ${FM[*]}; resolution $RES m; repeat $REPEAT"
echo

ROWS=()
GPU_ADAPTER="none (gpu not measured)"
for log in "${LOGS[@]}"; do
  name="$(basename "$log" .log.gz)"
  if [ ! -f "$log" ]; then
    echo "missing log: $log" >&2
    exit 1
  fi
  om="$OUTDIR/$name.octomap.txt"
  fm="$OUTDIR/$name.fieldmap.txt"
  fm1="$OUTDIR/$name.fieldmap-1thread.txt"

  echo "== OctoMap: $log"
  zcat "$log" | "$OUTDIR/octomap_carmen" - "$RES" "$REPEAT" | tee "$om"
  echo
  echo "== fieldmap: $log"
  WGPU_BACKEND=vulkan XDG_RUNTIME_DIR=/tmp "${FM[@]}" bench --input "$log" --resolution "$RES" \
    --repeat "$REPEAT" 2>&1 | tee "$fm"
  echo
  echo "== fieldmap, RAYON_NUM_THREADS=1: $log"
  RAYON_NUM_THREADS=1 WGPU_BACKEND=vulkan XDG_RUNTIME_DIR=/tmp "${FM[@]}" bench --input "$log" \
    --resolution "$RES" --repeat "$REPEAT" 2>&1 | tee "$fm1"
  echo

  kv() { awk -v k="$1" '$1 == k { print $2; exit }' "$om"; }
  om_scans="$(kv scans)"
  om_sps="$(kv scans_per_s)"
  om_cups="$(kv cell_updates_discrete_per_s)"
  om_rays="$(kv ray_cells_per_s)"
  # fieldmap: first line "<log>: <N> scans, ..."; then "cpu <time s> <beams/s> <cell visits/s> ..."
  fm_scans="$(head -n1 "$fm" | sed -n 's/.*: \([0-9][0-9]*\) scans.*/\1/p')"
  fm_cpu_t="$(awk '$1 == "cpu" { print $2; exit }' "$fm")"
  fm_cpu_cv="$(awk '$1 == "cpu" { print $4; exit }' "$fm")"
  fm_gpu_cv="$(awk '$1 == "gpu" { print $4; exit }' "$fm")"
  fm1_cv="$(awk '$1 == "cpu" { print $4; exit }' "$fm1")"
  adapter="$(sed -n 's/^GPU\/CPU throughput ratio: .*(GPU: \(.*\))$/\1/p' "$fm" | head -n1)"
  [ -n "$adapter" ] && GPU_ADAPTER="$adapter"
  [ -z "$fm_gpu_cv" ] && fm_gpu_cv="n/a"
  if [ -z "$fm_cpu_cv" ] || [ -z "$om_cups" ]; then
    echo "could not parse the outputs for $log (see $om, $fm)" >&2
    exit 1
  fi
  [ "$fm_scans" != "$om_scans" ] && echo "warning: scan counts differ: fieldmap $fm_scans, OctoMap $om_scans" >&2
  ROWS+=("$name|$om_scans|$om_sps|$om_cups|$om_rays|$fm_cpu_t|$fm_cpu_cv|$fm1_cv|$fm_gpu_cv")
done

echo "== fieldmap vs OctoMap $OCTOMAP_VERSION, $RES m, median of $REPEAT, $(nproc) cores"
echo "   OM upd/s  = OctoMap cell updates/s (distinct keys per scan, as updated by insertPointCloud)"
echo "   OM ray/s  = OctoMap ray cells/s (per-ray traversal, computeRayKeys + end voxel), 1 thread"
echo "   fm cpu/s  = fieldmap cpu cell visits/s (per-beam 2-D traversal, hits+misses), all $(nproc) cores;"
echo "   fm 1thr/s = the same with RAYON_NUM_THREADS=1; fm gpu/s = fieldmap gpu cell visits/s"
for row in "${ROWS[@]}"; do echo "$row"; done | awk -F'|' '
  BEGIN {
    printf "%-23s %5s %10s %10s %10s %10s %10s %10s %10s %10s %10s %10s %10s\n", "log", "scans",
      "OM scans/s", "OM upd/s", "OM ray/s", "fm scans/s", "fm cpu/s", "fm 1thr/s", "fm gpu/s",
      "cpu/OMupd", "1thr/OMupd", "cpu/OMray", "1thr/OMray"
  }
  {
    printf "%-23s %5d %10.1f %10.3g %10.3g %10.1f %10.3g %10.3g %10s %9.1fx %9.1fx %9.1fx %9.1fx\n",
      $1, $2, $3, $4, $5, $2 / $6, $7, $8, $9, $7 / $4, $8 / $4, $7 / $5, $8 / $5
  }'
echo "fieldmap gpu adapter: $GPU_ADAPTER"
