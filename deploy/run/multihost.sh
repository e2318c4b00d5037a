#!/bin/sh
# Every service as a separate host on this machine: each in its own network namespace (ip netns + veth),
# all of them reaching one Zenoh router that authenticates them and checks every message (adpdock run --netns).
# Needs root or CAP_NET_ADMIN. Usage: deploy/run/multihost.sh [SCENARIO] [adpdock run options, e.g. --tls --keys DIR]
set -eu
here=$(cd "$(dirname "$0")/../.." && pwd)
scenario=${1:-docking}
[ $# -gt 0 ] && shift
PYTHONPATH="$here" exec "${PYTHON:-$here/.venv/bin/python}" -m deploy.cli run "$scenario" --netns "$@"
