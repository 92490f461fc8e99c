#!/bin/sh
# The benchmarks of this folder, in the order they ran.
set -e
cargo bench -p coordinator --bench eta -- --bench --all > raw/eta.txt 2> raw/eta-readings.txt
cargo bench -p coordinator --bench page_view -- --bench > raw/page-view.txt 2>&1
cargo bench -p coordinator --bench page_view -- --bench --rounds=8 > raw/page-view-8-rounds.txt 2>&1
