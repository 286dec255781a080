#!/usr/bin/env bash
# Seed the fuzz corpora from the repository's own data: real CARMEN logs (heads of them), the
# malformed logs of tests/corpus, fmlogs converted from them, the bag fixtures (their heads, and
# whole messages cut out of them are found by the fuzzer itself), and the robot's frames.
#   fuzz/seed.sh            (then: cargo +nightly fuzz run TARGET fuzz/corpus/TARGET)
set -eu   # no pipefail: `zcat | head` ends zcat by SIGPIPE
cd "$(dirname "$0")/.."
c=fuzz/corpus
mkdir -p $c/carmen $c/fmlog $c/frames $c/bag_messages $c/log_file
for f in data/*/*.gz; do
  n=$(basename "$f" .gz)
  zcat "$f" | head -c 4000 > "$c/carmen/$n.head"
  zcat "$f" | head -c 4000 > "$c/log_file/$n.head"
  head -c 4000 "$f" > "$c/log_file/$n.gz.head"
done
for f in data/mit-csail-course-robotlaser/csail.log data/mit-csail-raw-benchmark/mit-csail.clf; do
  head -c 4000 "$f" > "$c/carmen/$(basename "$f").head"
done
cp tests/corpus/* $c/carmen/ 2>/dev/null || true
cargo build --release --quiet
bin=target/release/fieldmap
printf 'FLASER 3 1 2 3 0.5 0.25 0.1 0.5 0.25 0.1 12.5 host 12.5\nFLASER 2 4 5 1 2 3 1 2 3 13.5 host 13.5\n' > $c/carmen/tiny.log
$bin convert $c/carmen/tiny.log $c/fmlog/tiny.fmlog 2>/dev/null
cp $c/fmlog/tiny.fmlog $c/log_file/
for f in tests/fixtures/bags/*.bag tests/fixtures/bags/*.mcap tests/fixtures/bags/*.db3; do
  head -c 8000 "$f" > "$c/log_file/$(basename "$f").head"
  head -c 4000 "$f" | tail -c 1000 > "$c/bag_messages/$(basename "$f").mid"
done
# Robot frames: the simulator's serial stream.
$bin simulate robot --out /tmp/fieldmap-seed-robot --laps 1 >/dev/null 2>&1 || true
find /tmp/fieldmap-seed-robot -name '*.bin' -exec sh -c 'head -c 4000 "$1" > fuzz/corpus/frames/sim.bin' _ {} \; 2>/dev/null || true
printf '\xaa\x55' > $c/frames/sync
echo "corpora in $c: $(find $c -type f | wc -l) files"
