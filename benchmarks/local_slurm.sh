#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, to try `reproduce.py --launcher slurm` without a cluster
# (and what CI tests it against). Debian or Ubuntu, as root, no systemd needed.
#
#   benchmarks/local_slurm.sh start    # install the packages if missing, start every daemon, wait for the node
#   benchmarks/local_slurm.sh stop     # stop every daemon it started, by pid
#   benchmarks/local_slurm.sh status   # sinfo, or exit 1 when no cluster answers
#
# Daemons: munged (authentication), MariaDB on a socket only and slurmdbd (accounting: without it
# submitit cannot see the state of a job that died before writing its result), slurmctld and slurmd.
# Everything they write lives in $LOCAL_SLURM_DIR (default /tmp/local-slurm); the configs go to
# /etc/slurm. `start` is safe to run twice: it returns at once when the node already answers.
set -euo pipefail

DIR=${LOCAL_SLURM_DIR:-/tmp/local-slurm}
CLUSTER=lorasa
DB_PASS=lorasa-local
HOST=$(hostname -s)
MUNGE_PID=/run/munge/munged.pid  # the daemons that drop root write their pid files where they may
MARIADB_PID=/run/mysqld/mysqld.pid

log() { echo "local_slurm: $*" >&2; }

node_idle() { sinfo -h -N -o '%T' 2>/dev/null | grep -Eq '^(idle|mixed|allocated)'; }

start_daemon() {  # name, pid file, command...: start unless its pid file names a live process
  local name=$1 pidfile=$2
  shift 2
  if [[ -f $pidfile ]] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    return
  fi
  "$@"
  for _ in $(seq 100); do
    [[ -s $pidfile ]] && kill -0 "$(cat "$pidfile")" 2>/dev/null && return
    sleep 0.1
  done
  log "$name did not start; see $DIR/*.log"
  exit 1
}

install_packages() {
  local missing=()
  for cmd in munged mariadbd slurmdbd slurmctld slurmd sbatch; do
    command -v "$cmd" >/dev/null || missing+=("$cmd")
  done
  if ((${#missing[@]})); then
    log "installing Slurm, munge and MariaDB (missing: ${missing[*]})"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurmctld slurmd slurm-client slurmdbd munge \
      mariadb-server >/dev/null
  fi
}

write_configs() {
  local node
  node=$(slurmd -C | head -1 | sed 's/ UpTime=.*//')
  mkdir -p /etc/slurm "$DIR/state" "$DIR/spool"
  cat >/etc/slurm/slurm.conf <<EOF
ClusterName=$CLUSTER
SlurmctldHost=$HOST(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/slurmctld.log
SlurmdLogFile=$DIR/slurmd.log
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=127.0.0.1
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MinJobAge=60
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
  cat >/etc/slurm/slurmdbd.conf <<EOF
AuthType=auth/munge
DbdHost=$HOST
DbdAddr=127.0.0.1
SlurmUser=root
PidFile=$DIR/slurmdbd.pid
LogFile=$DIR/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageLoc=slurm_acct_db
StorageUser=slurm
StoragePass=$DB_PASS
EOF
  chmod 600 /etc/slurm/slurmdbd.conf
}

start() {
  if node_idle; then
    log "the cluster already answers"
    sinfo
    return
  fi
  install_packages
  mkdir -p "$DIR"
  write_configs

  mkdir -p /run/munge && chown munge:munge /run/munge
  start_daemon munged $MUNGE_PID runuser -u munge -- /usr/sbin/munged

  mkdir -p /run/mysqld && chown mysql:mysql /run/mysqld
  start_daemon mariadb $MARIADB_PID bash -c "nohup mariadbd --user=mysql --skip-networking \
    --socket=/run/mysqld/mysqld.sock --pid-file=$MARIADB_PID >$DIR/mariadb.log 2>&1 &"
  for _ in $(seq 100); do mariadb -e 'select 1' >/dev/null 2>&1 && break; sleep 0.1; done
  mariadb -e "CREATE DATABASE IF NOT EXISTS slurm_acct_db;
    CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '$DB_PASS';
    GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost'; FLUSH PRIVILEGES;"

  start_daemon slurmdbd "$DIR/slurmdbd.pid" slurmdbd
  for _ in $(seq 100); do sacctmgr -n list cluster >/dev/null 2>&1 && break; sleep 0.2; done
  sacctmgr -n list cluster format=cluster | grep -qw "$CLUSTER" || sacctmgr -i add cluster "$CLUSTER" >/dev/null

  start_daemon slurmctld "$DIR/slurmctld.pid" slurmctld
  start_daemon slurmd "$DIR/slurmd.pid" slurmd
  for _ in $(seq 300); do
    if node_idle; then
      sinfo
      return
    fi
    sleep 0.2
  done
  log "the node did not become idle within 60 s; see $DIR/slurmctld.log and $DIR/slurmd.log"
  exit 1
}

stop() {
  for pidfile in "$DIR/slurmd.pid" "$DIR/slurmctld.pid" "$DIR/slurmdbd.pid" $MARIADB_PID $MUNGE_PID; do
    [[ -f $pidfile ]] || continue
    local pid
    pid=$(cat "$pidfile")
    if kill "$pid" 2>/dev/null; then
      for _ in $(seq 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -9 "$pid" 2>/dev/null || true
    fi
    rm -f "$pidfile"
  done
  log "stopped"
}

case ${1:-} in
  start) start ;;
  stop) stop ;;
  status) sinfo ;;
  *)
    echo "usage: $0 start|stop|status" >&2
    exit 2
    ;;
esac
