#!/usr/bin/env bash
# A real single-node SLURM cluster on this machine, for tests/test_sweep.py's SLURM test:
# installs Debian's slurm-wlm and munge when sinfo is absent, writes a minimal slurm.conf for this
# host (all its CPUs, no accounting, no cgroups), starts munged, slurmctld and slurmd, and waits
# until the node takes jobs. Idempotent: a cluster that answers with this configuration is left
# as it is. Needs root. Refuses to overwrite a slurm.conf that it did not write.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
STATE=/var/lib/rlbr-slurm
LOGS=/var/log/rlbr-slurm
MARK="# written by rlbr tests/slurm/setup.sh"

if ! command -v sinfo >/dev/null || ! command -v munged >/dev/null; then
  apt-get update -q
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge
fi

host=$(hostname -s)
cpus=$(nproc)
mem_mb=$(( $(awk '/^MemTotal:/ {print $2}' /proc/meminfo) / 1024 * 9 / 10 ))
# cred_expire: how long a requeued job waits before it may start again (default 120 s)
wanted="$MARK
ClusterName=rlbr-test
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=cred_expire=5
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/d
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SchedulerParameters=sched_interval=2
MinJobAge=60
KillWait=30
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP"

up() { sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; }

if up && [ "$(cat "$CONF" 2>/dev/null)" = "$wanted" ]; then
  echo "slurm: already up: $(sinfo -h -o '%N %c CPUs %T')"
  exit 0
fi
if [ -e "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
  echo "slurm: $CONF exists and was not written by this script; not touching it" >&2
  exit 1
fi
mkdir -p /etc/slurm "$STATE/ctld" "$STATE/d" "$LOGS"
printf '%s\n' "$wanted" > "$CONF"

# munge: a key, its directories, the daemon (as the munge user, which the package creates)
if [ ! -s /etc/munge/munge.key ]; then
  mungekey --create --keyfile=/etc/munge/munge.key 2>/dev/null \
    || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
fi
chown munge:munge /etc/munge/munge.key && chmod 400 /etc/munge/munge.key
mkdir -p /run/munge /var/log/munge /var/lib/munge
chown munge:munge /run/munge /var/log/munge /var/lib/munge
if ! munge -n </dev/null 2>/dev/null | unmunge >/dev/null 2>&1; then
  runuser -u munge -- /usr/sbin/munged --force
fi

# daemons of an earlier set-up may be gone (a fresh session) or run an old config: start anew
for daemon in slurmd slurmctld; do
  pid=$(cat "$STATE/$daemon.pid" 2>/dev/null || true)
  if [ -n "$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$daemon" ]; then
    kill "$pid"
    for _ in $(seq 20); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
  fi
done
slurmctld
slurmd

for _ in $(seq 60); do
  if up; then
    echo "slurm: up: $(sinfo -h -o '%N %c CPUs %T')"
    exit 0
  fi
  sleep 1
done
echo "slurm: the node did not come up; see $LOGS" >&2
sinfo >&2 || true
tail -n 20 "$LOGS/slurmctld.log" "$LOGS/slurmd.log" >&2 || true
exit 1
