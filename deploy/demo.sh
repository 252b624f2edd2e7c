#!/usr/bin/env bash
# The docker-compose demo: build the image, bring up the learner and two actors (each its own
# host on a private network), follow the training for a bounded time, print the learner's
# summary (updates, weights version, env steps per actor, return) read from runs/<name>/ in
# the runs volume, then tear everything down.
#
#   bash deploy/demo.sh                      # Switch, 20 000 env steps (about 2–3 min on 2 cores)
#   COMIX_ENV_STEPS=100000 COMIX_DEMO_FOLLOW_S=900 bash deploy/demo.sh
#   COMIX_DEMO_KEEP=1 bash deploy/demo.sh    # leave the cluster up (prints how to take it down)
#
# Every COMIX_* variable of deploy/compose.yaml applies (COMIX_CONFIG, COMIX_RUN, COMIX_ENVS, …).
# COMIX_DEMO_FOLLOW_S (default 300) bounds the follow phase: past it the learner is stopped
# cleanly (SIGINT: checkpoint, final evaluation, summary.json) and the summary printed anyway.
set -euo pipefail
cd "$(dirname "$0")/.."

FOLLOW_S="${COMIX_DEMO_FOLLOW_S:-300}"
export COMIX_IMAGE="${COMIX_IMAGE:-comix:local}"
export COMIX_RUN="${COMIX_RUN:-switch-compose}"
export COMIX_ENV_STEPS="${COMIX_ENV_STEPS:-20000}"
PROJECT="${COMIX_DEMO_PROJECT:-comix-demo-$$}"

if docker compose version >/dev/null 2>&1; then
  COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null 2>&1; then
  COMPOSE=(docker-compose)
else
  echo "demo: needs docker compose (plugin) or docker-compose" >&2
  exit 1
fi
timeout 20 docker info >/dev/null 2>&1 || { echo "demo: no Docker engine reachable" >&2; exit 1; }
command -v python3 >/dev/null || { echo "demo: needs python3 (to read metrics.jsonl)" >&2; exit 1; }
dc() { timeout 180 "${COMPOSE[@]}" -f deploy/compose.yaml -p "$PROJECT" "$@"; }

work="$(mktemp -d "${TMPDIR:-/tmp}/comix-demo.XXXXXX")"
cleanup() {
  local rc=$?
  if [ "${COMIX_DEMO_KEEP:-0}" = 1 ]; then
    echo "demo: left running; take it down with: ${COMPOSE[*]} -f deploy/compose.yaml -p $PROJECT down -v"
  else
    echo "== tearing down ($PROJECT)"
    dc down -v --remove-orphans -t 10 >/dev/null 2>&1 || true
  fi
  rm -rf "$work"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

echo "== building the image ($COMIX_IMAGE)"
bash deploy/build-image.sh

echo "== starting learner + 2 actors (project $PROJECT, run $COMIX_RUN, $COMIX_ENV_STEPS env steps)"
start=$(date +%s)
dc up -d
learner=$(dc ps -q learner)

echo "== following the learner for at most ${FOLLOW_S} s"
last=""
while :; do
  state=$(docker inspect -f '{{.State.Status}}' "$learner")
  line=$(timeout 20 docker logs --tail 50 "$learner" 2>&1 | grep '^\[' | tail -1 || true)
  if [ -n "$line" ] && [ "$line" != "$last" ]; then
    echo "  $(($(date +%s) - start))s $line"
    last="$line"
  fi
  [ "$state" = running ] || break
  if [ $(($(date +%s) - start)) -ge "$FOLLOW_S" ]; then
    echo "  follow time is up: stopping the learner cleanly"
    timeout 90 docker stop -t 60 "$learner" >/dev/null || true
    break
  fi
  sleep 5
done
code=$(docker inspect -f '{{.State.ExitCode}}' "$learner")
echo "== learner exited with code $code after $(($(date +%s) - start)) s"
timeout 20 docker logs "$learner" 2>&1 | grep -v '^\[' | grep -E 'learner done|eval|results|error|ERROR' | sed 's/^/  /' || true
# The actors got Control::Stop from the learner; give them a moment to print their summary line.
for svc in actor0 actor1; do
  id=$(dc ps -q "$svc")
  timeout 30 docker wait "$id" >/dev/null 2>&1 || timeout 30 docker stop -t 20 "$id" >/dev/null 2>&1 || true
  timeout 20 docker logs "$id" 2>&1 | grep -E '^actor [0-9]+:' | sed 's/^/  /' || true
done

echo "== learner summary (runs/$COMIX_RUN in the runs volume)"
timeout 60 docker cp "$learner:/runs/$COMIX_RUN" "$work/run"
python3 - "$work/run" <<'EOF'
import json, os, sys
run = sys.argv[1]
recs = []
for line in open(os.path.join(run, "metrics.jsonl")):
    try:
        recs.append(json.loads(line))
    except ValueError:
        pass  # a line cut short by a kill
system = [r for r in recs if r.get("kind") == "system"]
episodes = [r for r in recs if r.get("kind") == "episode"]
evals = [r for r in recs if r.get("kind") == "eval"]
if not system:
    sys.exit("no system records in metrics.jsonl")
s = system[-1]
actors = sorted({k.split("_")[1] for k in s if k.startswith("system/actor_") and k.endswith("_env_steps")})
print(f"  updates          {s['updates']}")
print(f"  weights version  {int(s['system/weights_version'])}")
print(f"  env steps        {s['env_steps']} ingested, {len(episodes)} episodes, {s['wall_s']:.0f} s")
for a in actors:
    n = sum(1 for e in episodes if e.get("actor") == int(a))
    print(f"  actor {a}          {int(s[f'system/actor_{a}_env_steps'])} env steps, "
          f"{int(s[f'system/actor_{a}_chunks'])} chunks, {n} episodes")
print("  chunks           received {:.0f}, used {:.0f}, too old {:.0f}, unknown epoch {:.0f}, decode errors {:.0f}".format(
    s.get("system/chunks_received", 0), s.get("system/chunks_used", 0), s.get("system/too_old", 0),
    s.get("system/unknown_epoch", 0), s.get("system/decode_errors", 0)))
tail = [e["charts/team_return"] for e in episodes[-50:] if "charts/team_return" in e]
if tail:
    print(f"  return           {sum(tail) / len(tail):.2f} (training, mean of the last {len(tail)} episodes)")
if evals:
    e = evals[-1]
    extra = f", success rate {e['eval/success_rate']:.2f}" if "eval/success_rate" in e else ""
    print(f"  eval return      {e.get('eval/team_return', float('nan')):.2f} (greedy, at update {e['updates']}{extra})")
summ = os.path.join(run, "summary.json")
if os.path.exists(summ):
    print("  summary.json     " + json.dumps(json.load(open(summ)))[:400])
EOF
