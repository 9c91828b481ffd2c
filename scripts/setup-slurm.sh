#!/usr/bin/env bash
# Slurm (slurmctld, slurmd, the client commands) and munge from Debian, for the one-node cluster
# the protocol tests start (scripts/slurm-node.sh). Idempotent; REVERIE_SKIP_APT=1 skips it.
set -euo pipefail
if [ "${REVERIE_SKIP_APT:-0}" = 1 ]; then
  exit 0
fi
if command -v slurmctld > /dev/null && command -v slurmd > /dev/null && command -v sbatch > /dev/null \
  && command -v munged > /dev/null; then
  exit 0
fi
echo "setup-slurm: installing slurmctld slurmd slurm-client munge"
if [ "$(id -u)" = 0 ]; then sudo=""; else sudo="sudo"; fi
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends \
  slurmctld slurmd slurm-client munge > /dev/null
