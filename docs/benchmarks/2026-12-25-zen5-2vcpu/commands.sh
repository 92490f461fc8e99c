#!/bin/sh
# The benchmarks of this folder, in the order they ran.
set -e
cargo bench -p coordinator --bench eta -- --bench --all --draws 16 > raw/eta.txt 2> raw/eta-readings.txt
# The previous estimator: a worktree of the last commit before
# coordinator/src/sched/forecast.rs, with this bench file copied in:
#   (cd /tmp/base && cargo bench -p coordinator --bench eta -- --bench --draws 16) > raw/eta-before.txt
cargo bench -p coordinator --bench page_view -- --bench > raw/page-view.txt 2>&1
cargo bench -p coordinator --bench page_view -- --bench --rounds=8 > raw/page-view-8-rounds.txt 2>&1
