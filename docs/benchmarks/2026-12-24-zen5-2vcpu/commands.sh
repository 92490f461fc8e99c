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
# The load benchmark, without and with uploads alternated, three rounds.
# Its generator starts target/release/coordinator; the stores go to
# $TMPDIR (here /tmp, on the machine's disk, where fsync is not free).
LOAD=$(cargo bench -p coordinator --bench load --no-run 2>&1 | sed -n 's/.*Executable.*(\(.*\))/\1/p')
for round in 1 2 3; do
  for mode in plain uploads; do
    extra=; [ $mode = uploads ] && extra=--uploads
    "$LOAD" 1000 60 --bench $extra >"$OUT/load-$mode-$round.txt" 2>&1
  done
done
cargo bench -p coordinator --bench adaptive >"$OUT/adaptive.txt" 2>&1
# TD3 against DDPG: three runs of three alternated rounds each.
for run in 1 2 3; do
  cargo bench -p worker --bench train -- --td3-only --bench >"$OUT/train-td3-$run.txt" 2>&1
done
# The TD3 study: 18 runs at the study's budgets (about half an hour).
target/release/coordinator sweep examples/td3-vs-ddpg.toml --data "$data/td3" >"$OUT/td3-vs-ddpg.stdout.txt"
echo "raw output in $OUT"
