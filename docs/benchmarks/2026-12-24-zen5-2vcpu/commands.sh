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
# Two builds of `coordinator` alternated under one load generator (built
# by `cargo bench ... --no-run`), which starts target/release/coordinator:
# BEFORE and NOW are copies of that binary from the two builds. The stores
# go to $TMPDIR (here /tmp, on the machine's disk).
LOAD=$(cargo bench -p coordinator --bench load --no-run 2>&1 | sed -n 's/.*Executable.*(\(.*\))/\1/p')
BIN=target/release/coordinator
for round in 1 2; do
  for mode in plain uploads; do
    for build in before now; do
      if [ $build = before ]; then cp "$BEFORE" $BIN; else cp "$NOW" $BIN; fi
      extra=; [ $mode = uploads ] && extra=--uploads
      "$LOAD" 1000 60 --bench $extra >"$OUT/load-$mode-$build-$round.txt" 2>&1
    done
  done
done
cp "$NOW" $BIN
cargo bench -p coordinator --bench adaptive >"$OUT/adaptive.txt" 2>&1
echo "raw output in $OUT"
