#!/usr/bin/env bash
# The commands behind this folder's figures, in the order they ran, from the
# repository root after `cargo build --release -p coordinator -p worker`.
# Raw output goes to $OUT (default: a scratch directory).
set -u
OUT="${OUT:-$(mktemp -d)}"
data="$(mktemp -d)"
{ /usr/bin/time -v target/release/coordinator sweep examples/quick.toml --data "$data/quick"; } \
  >"$OUT/quick-sweep.stdout.txt" 2>"$OUT/quick-sweep.time.txt"
cargo bench -p worker --bench train >"$OUT/train.txt" 2>&1
cargo bench -p sim-core >"$OUT/sim-core.txt" 2>&1
cargo bench -p coordinator --bench pareto >"$OUT/pareto.txt" 2>&1
# Alternated, a sync and 3 s between runs; the stores go to $TMPDIR (here
# /tmp, on the machine's disk).
for round in 1 2; do
  cargo bench -p coordinator --bench load -- 1000 60 --bench >"$OUT/load-$round.txt" 2>&1
  sync; sleep 3
  cargo bench -p coordinator --bench load -- 1000 60 --bench --uploads >"$OUT/load-uploads-$round.txt" 2>&1
  sync; sleep 3
done
cargo bench -p coordinator --bench adaptive >"$OUT/adaptive.txt" 2>&1
echo "raw output in $OUT"
