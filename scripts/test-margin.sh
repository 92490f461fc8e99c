#!/usr/bin/env bash
# Shows that the tests do not depend on how fast the machine trains: runs
# the README's test command in a clean clone of HEAD, as another CPU sees it.
#
#   scripts/test-margin.sh fast   every test job's budgets divided by 4
#                                 (train, test and checkpoint steps), as a
#                                 CPU four times faster sees them
#   scripts/test-margin.sh slow   a CPU hog on every core, as a CPU twice
#                                 slower (or a shared node) sees it
#
# Extra arguments go to `cargo test` before its `--` (`-p worker`, say),
# and every test binary runs even when one fails. CARGO_TARGET_DIR
# may point at an existing build to save compiling the dependencies again.
#
# The budgets divided are those of the jobs the tests train through the
# binaries: the sweep files and budget arrays of tests/, examples/ci.toml,
# and the job worker/tests/cli.rs kills mid-training. The other jobs of
# cli.rs (what a budget's outputs hold), worker/tests/learning.rs (a
# learning threshold after 200,000 steps) and resume.rs (in-process,
# nothing waits on it) keep theirs: their budgets are what they check, not
# a guess at a speed.
set -euo pipefail
mode="${1:-}"
case "$mode" in
  fast | slow) shift ;;
  *)
    echo "usage: $0 fast|slow [cargo test arguments]" >&2
    exit 2
    ;;
esac
repo="$(cd "$(dirname "$0")/.." && pwd)"
clone="$(mktemp -d -t mergesweep-margin-XXXXXX)"
hogs=()
cleanup() {
  for pid in "${hogs[@]}"; do kill "$pid" 2>/dev/null || true; done
  rm -rf "$clone"
}
trap cleanup EXIT
git clone -q "$repo" "$clone"
cd "$clone"
# The Python environments the tests use, shared with the checkout's where
# it has them (.ci/run makes them), else installed here.
for venv in .venv-sumo .venv-clients; do
  if [ -d "$repo/$venv" ]; then ln -s "$repo/$venv" "$venv"; fi
done
bash scripts/install-sumo.sh >/dev/null
bash scripts/install-python-clients.sh >/dev/null

if [ "$mode" = fast ]; then
  python3 - <<'EOF'
import glob, re

def quarter(m):
    # A zero stays zero: it is a bad-input case, not a budget.
    n = int(m)
    return str(n if n == 0 else max(1, n // 4))

files = sorted(glob.glob("tests/*.rs")) + ["examples/ci.toml"]
patterns = [
    # `train_steps = 3000` in sweep files and the tests' inline ones, where
    # it follows a `\n` escape (so no word boundary before it).
    (re.compile(r"(train_steps|test_steps|checkpoint_every) = (\d+)"), lambda m: f"{m[1]} = {quarter(m[2])}"),
    # Budget arrays: `[&str; 3] = ["32000", "1000", "2000"]`.
    (re.compile(r'\[&str; 3\] = \["(\d+)", "(\d+)", "(\d+)"\]'),
     lambda m: '[&str; 3] = ["{}", "{}", "{}"]'.format(*(quarter(m[i]) for i in (1, 2, 3)))),
    # `worker train` flags: `"--train-steps", "20000"`.
    (re.compile(r'"--(train-steps|test-steps|checkpoint-every)", "(\d+)"'), lambda m: f'"--{m[1]}", "{quarter(m[2])}"'),
]
def divide(text):
    global changed
    for pattern, to in patterns:
        text, n = pattern.subn(to, text)
        changed += n
    return text

changed = 0
for path in files:
    text = open(path).read()
    open(path, "w").write(divide(text))
# In worker/tests/cli.rs only the job that is killed mid-training: the
# others check what their budget's outputs hold (rows, the last checkpoint).
path = "worker/tests/cli.rs"
text = open(path).read()
start = text.index("fn killed_with_sigkill_and_resumed_gives_identical_metrics")
end = text.index("\n}\n", start)
open(path, "w").write(text[:start] + divide(text[start:end]) + text[end:])
print(f"test-margin: {changed} budgets divided by 4")
EOF
else
  for _ in $(seq "$(nproc)"); do
    (while :; do :; done) &
    hogs+=("$!")
  done
  echo "test-margin: ${#hogs[@]} CPU hogs running"
fi

# With the budgets divided, two tests must fail: they pin the content ids
# of examples/ci.toml (a hash of its budgets, among the rest), which is what
# they check, not a speed.
skip=()
if [ "$mode" = fast ]; then
  skip=(--skip an_adaptive_sweep_starts_at_min_seeds_and_leaves_other_ids_as_they_were
    --skip the_help_and_the_docs_name_the_ids_examples_ci_toml_gets)
fi
CI="${CI:-true}" cargo test --workspace --no-fail-fast "$@" -- "${skip[@]}"
