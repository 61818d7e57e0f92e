#!/usr/bin/env bash
# Set up swarmshape on a fresh machine: system tools for the network tests, a virtualenv, the package.
# Idempotent: a second run only checks. Usage: bash setup.sh
set -euo pipefail
cd "$(dirname "$0")"

need_apt=()
command -v ip >/dev/null 2>&1 || need_apt+=(iproute2)
command -v nft >/dev/null 2>&1 || need_apt+=(nftables)
# the delay of the netns tests: an NFQUEUE rule, written by iptables-nft (this kernel's nft has no queue)
command -v iptables-nft-restore >/dev/null 2>&1 || need_apt+=(iptables)
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing ${need_apt[*]} (for the network fault-injection tests)"
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "setup: ${need_apt[*]} missing and not root: the netns tests will be skipped" >&2
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
if [ ! -x .venv/bin/swarm ] || ! .venv/bin/python -c "import swarmshape, zenoh, pymavlink, mcap, pytest, foxglove, google.protobuf, websockets, cryptography" >/dev/null 2>&1; then
  echo "setup: installing swarmshape and its dependencies into .venv"
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -e ".[test]"
fi
.venv/bin/swarm --help >/dev/null || { echo "setup: the swarm command does not run (see above)" >&2; exit 1; }
echo "setup: ready (swarm command OK)"
