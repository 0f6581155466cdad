#!/usr/bin/env bash
# A solved CartPole-v1 run's best policy (config.json, best-policy.msgpack, summary.json: what
# load_policy reads), for the tests that serve or act with a CartPole policy without training one.
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
out="$repo/tests/data/cartpole-policy"
run=$(mktemp -d)/run
"$repo/.venv/bin/qfleet" train --out "$run"
rm -rf "$out"; mkdir -p "$out"
cp "$run"/{config.json,best-policy.msgpack,summary.json} "$out"/
