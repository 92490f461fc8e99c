#!/bin/bash
# Workers for a merge-sweep coordinator, as a Slurm job array: each array
# task is one `worker join` running --jobs (one per CPU) at once.
#
#   export COORDINATOR_URL=https://coord.example.org:50051
#   export TOKEN_FILE=$HOME/.mergesweep/token        # same token as `serve --token-file`
#   sbatch --array=0-19 deploy/slurm/workers.sbatch   # 20 nodes' worth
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

: "${COORDINATOR_URL:?set COORDINATOR_URL to the coordinator URL}"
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
