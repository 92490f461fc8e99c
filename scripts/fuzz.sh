#!/usr/bin/env bash
# Runs every cargo-fuzz target in fuzz/ (or those named in $ONLY) for
# SECONDS each (default 60),
# starting from the committed corpus in fuzz/corpus/<target>. New inputs go
# to a scratch directory, so the committed corpus only changes by hand
# (`cargo fuzz cmin`). A crash, a leak past 2 GB or a 10 s hang fails the
# run and leaves the input in fuzz/artifacts/<target>/.
#
# Built with `--sanitizer none` on the stable toolchain (the project's one
# toolchain; address sanitizing needs nightly): the code under test has no
# `unsafe`, and libFuzzer's coverage guidance still applies.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
secs="${1:-60}"
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --version 0.13.2
scratch="$(mktemp -d)"
trap 'rm -rf "$scratch"' EXIT
for target in ${ONLY:-$(cargo fuzz list)}; do
  mkdir -p "$scratch/$target"
  echo "fuzzing $target for ${secs}s"
  status=0
  cargo fuzz run --dev --sanitizer none "$target" "$scratch/$target" "corpus/$target" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -timeout=10 >"$scratch/$target.log" 2>&1 || status=$?
  if [ "$status" -ne 0 ]; then
    tail -n 60 "$scratch/$target.log"
    echo "fuzz target $target failed (exit $status)" >&2
    exit 1
  fi
  grep -E '^(#[0-9]+ +DONE|Done )' "$scratch/$target.log" || true
done
