#!/bin/bash
# The coordinator as a Slurm job of its own, for clusters without a
# service host. Its store lives on shared storage, and it writes the URL
# that workers dial to a file beside it ($DATA_DIR.url, or URL_FILE),
# which workers.sbatch reads:
#
#   export DATA_DIR=/shared/$USER/sweeps            # on storage every node sees
#   export TOKEN_FILE=$HOME/.mergesweep/token       # chmod 600
#   coord=$(sbatch --parsable deploy/slurm/coordinator.sbatch)
#   COORDINATOR_URL_FILE=$DATA_DIR.url sbatch --dependency=after:$coord \
#       --array=0-19 deploy/slurm/workers.sbatch
#   coordinator submit --coordinator "$(cat $DATA_DIR.url)" --token-file "$TOKEN_FILE" sweep.toml
#
# Slurm sends SIGTERM a minute before the time limit (--signal below): the
# coordinator finishes the calls in flight, flushes and exits 0; its own
# downtime expires no lease. Submit it again (same DATA_DIR) and it goes on
# where it stopped; workers retry meanwhile. One coordinator at a time: a
# second one on the same DATA_DIR is refused, the store being held.
#SBATCH --job-name=mergesweep-coordinator
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=7-00:00:00
#SBATCH --signal=B:TERM@60
#SBATCH --output=mergesweep-coordinator-%j.log
set -euo pipefail

: "${DATA_DIR:?set DATA_DIR to the store directory, on storage every node sees}"
: "${TOKEN_FILE:?set TOKEN_FILE: the coordinator listens beyond this node, so it needs a token}"
COORDINATOR=${COORDINATOR:-coordinator}          # path to the coordinator binary
PORT=${PORT:-50051}
HOST=${COORDINATOR_HOST:-$(hostname -f)}         # the name workers reach this node by
# Beside the store, not in it: a data directory holds the store alone.
URL_FILE=${URL_FILE:-${DATA_DIR%/}.url}

args=(serve --listen "0.0.0.0:$PORT" --data "$DATA_DIR" --token-file "$TOKEN_FILE" --allowed-host "$HOST")
scheme=http
if [[ -n "${TLS_CERT:-}" ]]; then
  args+=(--tls-cert "$TLS_CERT" --tls-key "${TLS_KEY:?set TLS_KEY with TLS_CERT}")
  scheme=https
fi

# Written whole, then renamed: a worker never reads half a URL.
echo "$scheme://$HOST:$PORT" >"$URL_FILE.tmp"
mv "$URL_FILE.tmp" "$URL_FILE"
# exec: the batch shell becomes the coordinator, so it receives the SIGTERM.
exec "$COORDINATOR" "${args[@]}"
