#!/usr/bin/env bash
# A run directory written by the code before issue 20's move (d6ed1af), interrupted after its first checkpoint.
set -euo pipefail
repo=$(cd "$(dirname "$0")/../.." && pwd)
out="$repo/tests/data/run-d6ed1af"
rm -rf "$out"; mkdir -p "$(dirname $out)"
old=$(mktemp -d)
git -C "$repo" worktree add -q "$old" d6ed1af
cd "$old"
PYTHONPATH="$old" "$repo/.venv/bin/python" -c "import deploy.cli, sys; print(deploy.cli.__file__)"
PYTHONPATH="$old" "$repo/.venv/bin/python" -m deploy.cli train deploy/configs/gridworld.toml --local --out "$out" \
  --set actors.num_collectors=1 --set replay.num_shards=1 --set replay.capacity=2048 --set replay.min_size=256 \
  --set actors.chunk_size=256 --set replay.rate_tolerance=4096 --set run.checkpoint_period_s=1 \
  --set run.snapshot_period_s=1 --set run.max_env_steps=40000 --set learner.hidden=[16] &
pid=$!
for i in $(seq 1 120); do
  sleep 0.5
  if ls "$out"/checkpoint/learner-*.msgpack >/dev/null 2>&1 && ls "$out"/replay-shard-*.msgpack >/dev/null 2>&1; then sleep 1; break; fi
done
kill -INT $pid; wait $pid || true
cd /; git -C "$repo" worktree remove --force "$old"
rm -rf "$out/tb" "$out/.qfleet.lock"
du -sh "$out"; ls -la "$out" "$out/checkpoint"; python3 -c "import json;print(json.load(open('$out/summary.json'))['status'])"
