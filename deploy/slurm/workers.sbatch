#!/bin/bash
# Workers for a merge-sweep coordinator, as a Slurm job array: each array
# task is one `worker join` running --jobs (one per CPU) at once.
#
#   export COORDINATOR_URL=https://coord.example.org:50051
#   export TOKEN_FILE=$HOME/.mergesweep/token        # same token as `serve --token-file`
#   sbatch --array=0-19 deploy/slurm/workers.sbatch   # 20 nodes' worth
#
# WORKER is the worker binary's path (default: `worker` on PATH), JOBS the
# jobs one task runs at once (default: its CPUs), WORK_DIR its scratch
# directory (default: under $TMPDIR, node-local), TLS_CA a CA certificate
# for an https:// coordinator. sbatch passes this environment on.
#
# Slurm sends SIGTERM two minutes before the time limit (--signal below):
# running jobs checkpoint, upload, release their leases, and another worker
# resumes them. A worker exits by itself once every sweep is finished.
#SBATCH --job-name=mergesweep-worker
#SBATCH --array=0-9
#SBATCH --cpus-per-task=4
#SBATCH --mem-per-cpu=3G
#SBATCH --time=12:00:00
#SBATCH --signal=B:TERM@120
#SBATCH --output=mergesweep-worker-%A_%a.log
set -euo pipefail

# The coordinator's URL, or a file holding it (coordinator.sbatch writes
# one), waited for while the coordinator's own job starts.
if [[ -z "${COORDINATOR_URL:-}" && -n "${COORDINATOR_URL_FILE:-}" ]]; then
  for _ in $(seq 1 600); do [[ -s "$COORDINATOR_URL_FILE" ]] && break; sleep 1; done
  COORDINATOR_URL=$(cat "$COORDINATOR_URL_FILE")
fi
: "${COORDINATOR_URL:?set COORDINATOR_URL to the coordinator URL (or COORDINATOR_URL_FILE to a file holding it)}"
WORKER=${WORKER:-worker}                         # path to the worker binary
JOBS=${JOBS:-${SLURM_CPUS_PER_TASK:-1}}
WORK_DIR=${WORK_DIR:-${TMPDIR:-/tmp}/mergesweep-${SLURM_ARRAY_JOB_ID:-0}-${SLURM_ARRAY_TASK_ID:-0}}

args=(join --coordinator "$COORDINATOR_URL" --jobs "$JOBS" --work-dir "$WORK_DIR")
[[ -n "${TOKEN_FILE:-}" ]] && args+=(--token-file "$TOKEN_FILE")
[[ -n "${TLS_CA:-}" ]] && args+=(--tls-ca "$TLS_CA")

# One thread per job keeps results identical to any other machine's and
# avoids oversubscribing the allocation.
export RAYON_NUM_THREADS=1
# exec: the batch shell becomes the worker, so it receives the SIGTERM.
exec "$WORKER" "${args[@]}"
