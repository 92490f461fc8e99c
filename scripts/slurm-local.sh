#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for the Slurm test and for
# anyone who wants to try `deploy/slurm/workers.sbatch` without a cluster.
#
#   sudo scripts/slurm-local.sh up     # install if missing, configure, start; waits for the node
#   sudo scripts/slurm-local.sh down   # stop the daemons (the packages and config stay)
#
# Debian's slurm-wlm (22.05 on Debian 12) and munge, as root. The node is
# this machine under its short hostname, with the CPUs and memory that
# `slurmd -C` finds, in one partition `local`. Nothing listens beyond
# this machine's addresses; jobs run as the user who submits them.
# Only a config this script wrote is overwritten (it starts with
# MARKER below): an existing Slurm setup is left alone and used as it is.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
MARKER="# written by mergesweep scripts/slurm-local.sh"
LOGS=/var/log/slurm

need_root() {
  [ "$(id -u)" = 0 ] || { echo "slurm-local: run as root (it installs packages and starts daemons)" >&2; exit 2; }
}

install() {
  command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null && return
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
}

configure() {
  if [ -f "$CONF" ] && ! head -1 "$CONF" | grep -qF "$MARKER"; then
    echo "slurm-local: $CONF exists and is not ours: using it as it is" >&2
    return
  fi
  mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd "$LOGS"
  # This machine as slurmd sees it: NodeName, CPUs, sockets, memory.
  local node host
  node=$(slurmd -C | head -1)
  host=$(hostname -s)
  cat >"$CONF" <<EOF
$MARKER
ClusterName=mergesweep-local
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
# No cgroups: a container may not delegate them, and one node needs none.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
# Quick to notice a task that ended, and to let go of a killed one.
MinJobAge=30
KillWait=10
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

start_munge() {
  if ! pgrep -x munged >/dev/null; then
    [ -s /etc/munge/munge.key ] || { mungekey --create 2>/dev/null || /usr/sbin/create-munge-key -f; }
    chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge 2>/dev/null || true
    mkdir -p /run/munge && chown munge:munge /run/munge
    runuser -u munge -- /usr/sbin/munged
  fi
}

up() {
  need_root
  install
  configure
  start_munge
  pgrep -x slurmctld >/dev/null || slurmctld
  pgrep -x slurmd >/dev/null || slurmd
  local host
  host=$(hostname -s)
  for _ in $(seq 1 60); do
    state=$(sinfo -h -n "$host" -o %t 2>/dev/null || true)
    case "$state" in
      idle | mix | alloc) echo "slurm-local: node $host is $state"; return 0 ;;
      down* | drain* | fail*) scontrol update nodename="$host" state=resume 2>/dev/null || true ;;
    esac
    sleep 1
  done
  echo "slurm-local: node $host did not come up (sinfo: ${state:-nothing}); see $LOGS/" >&2
  exit 1
}

down() {
  need_root
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  pkill -x munged 2>/dev/null || true
  echo "slurm-local: stopped"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  *) echo "usage: $0 up|down" >&2; exit 2 ;;
esac
