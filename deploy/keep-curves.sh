#!/usr/bin/env bash
# Keep a run's learning curves in the repository: its evaluations and its training records
# (counters, losses and the Coordinator's figures; the per-episode lines left out), with its
# config, under docs/curves/<run name>/. `runs/` is not kept between machines, and the
# results' figures need every seed of every size in one plot (docs/results.md):
#
#   bash deploy/keep-curves.sh runs/predator_prey_8_s1 …
#   comix plot --group docs/curves/predator_prey_{4,8}_s* --metric eval/captures
#
# Needs jq. DEST (default docs/curves) is where they go.
set -euo pipefail
DEST=${DEST:-docs/curves}
[[ $# -ge 1 ]] || { echo "usage: keep-curves.sh RUN_DIR…" >&2; exit 2; }
command -v jq > /dev/null || { echo "keep-curves: needs jq" >&2; exit 2; }
for run in "$@"; do
  [[ -f "$run/metrics.jsonl" ]] || { echo "keep-curves: $run has no metrics.jsonl" >&2; exit 1; }
  out="$DEST/$(basename "$run")"
  mkdir -p "$out"
  jq -c 'select(.kind == "eval") // (select(.kind == "train")
         | {kind, env_steps, episodes, updates, wall_s,
            "coord/rate": .["coord/rate"], "coord/good_ratio": .["coord/good_ratio"],
            "coord/entropy": .["coord/entropy"], "losses/td": .["losses/td"],
            "losses/coord": .["losses/coord"], "perf/env_steps_per_s": .["perf/env_steps_per_s"]}
         | with_entries(select(.value != null)))' "$run/metrics.jsonl" > "$out/metrics.jsonl"
  [[ -f "$run/config.toml" ]] && cp "$run/config.toml" "$out/config.toml"
  [[ -f "$run/summary.json" ]] && cp "$run/summary.json" "$out/summary.json"
  echo "$out: $(wc -l < "$out/metrics.jsonl") records"
done
