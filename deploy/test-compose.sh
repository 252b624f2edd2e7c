#!/usr/bin/env bash
# Container test of the comix cluster (deploy/compose.yaml: a learner and two actors, each its
# own host on a private network). Run by .ci/run; skipped, with exit code 0, when no Docker
# engine (or no compose) is reachable. Every wait is bounded and the whole test is bounded by
# COMIX_TEST_LIMIT_S (default 450 s); everything it creates (its compose project, network,
# volume and image tag, all named after its pid) is removed on exit. COMIX_TEST_LOGS=DIR keeps
# the containers' logs and the learner's metrics.jsonl there.
#
#   bash deploy/test-compose.sh
#
# Checks, on the learner's metrics.jsonl (read from the runs volume) and the processes' logs:
#  1. both actors' transitions reach the learner, and both act with a weights version > 1;
#  2. `docker kill` of an actor: the learner keeps updating on the other's data; after
#     `docker start` the actor rejoins with the latest weights and a new epoch id;
#  3. a network cut of an actor (`docker network disconnect`, then reconnect): the learner keeps
#     updating, the actor reconnects and streams again, nothing crashes, and the counters
#     (too old, unknown epoch, decode errors, sequence gaps, backlog drops) say what happened;
#  4. `docker kill` of the learner and a restart (it runs with --auto-resume): the actors
#     reconnect and the update counter continues from the checkpoint.
# It prints the times to rejoin after an actor kill, after a cut and after a learner restart.
set -uo pipefail
cd "$(dirname "$0")/.."

LIMIT="${COMIX_TEST_LIMIT_S:-450}"
if [ -z "${COMIX_TEST_INNER:-}" ]; then
  # The hard bound: on expiry the inner script gets SIGTERM and its trap tears down.
  COMIX_TEST_INNER=1 timeout -k 60 "$LIMIT" bash "$0" "$@"
  rc=$?
  [ "$rc" = 124 ] && echo "test-compose: FAILED: over the time limit of $LIMIT s"
  exit "$rc"
fi

skip() { echo "test-compose: SKIPPED: $*"; exit 0; }
command -v docker >/dev/null 2>&1 || skip "no docker client on this machine"
timeout 20 docker info >/dev/null 2>&1 || skip "no Docker engine reachable (docker info failed)"
if timeout 20 docker compose version >/dev/null 2>&1; then
  COMPOSE=(docker compose)
elif command -v docker-compose >/dev/null 2>&1; then
  COMPOSE=(docker-compose)
else
  skip "neither docker compose nor docker-compose is installed"
fi
command -v python3 >/dev/null 2>&1 || skip "python3 (used to read metrics.jsonl) is missing"

T0=$(date +%s)
PROJECT="comix-test-$$"
export COMIX_IMAGE="comix:test-$$"
export COMIX_RUN="compose-test"
export COMIX_ENV_STEPS=1000000000 # never finishes by itself
export COMIX_ENVS="${COMIX_ENVS:-2}"
export COMIX_SYSTEM_LOG_MS=500
export COMIX_CHECKPOINT_EVERY=20
CKPT_EVERY=20
CUT_S="${COMIX_TEST_CUT_S:-12}"
RESUMED=$((1 << 40)) # weights versions of a resumed learner carry its restart count here
WORK="$(mktemp -d "${TMPDIR:-/tmp}/comix-test.XXXXXX")"
FAILED=()
FIGURES=()

dc() { timeout 180 "${COMPOSE[@]}" -f deploy/compose.yaml -p "$PROJECT" "$@"; }
log() { echo "[$(($(date +%s) - T0))s] $*"; }
now() { date +%s.%N; }
secs() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.1f", b - a }'; }
logs() { timeout 20 docker logs "$1" 2>&1; }
count() { logs "$1" | grep -c -- "$2"; }
# The (n+1)-th line of $1's log matching $2.
nth() { logs "$1" | grep -- "$2" | sed -n "$(($3 + 1))p"; }
# The tracing timestamp of a log line, in epoch seconds.
ts() { date -d "$(awk '{print $1}' <<<"$1")" +%s.%N; }
field() { sed -n "s/.* $2=\([^ ]*\).*/\1/p" <<<"$1"; }

teardown() {
  local rc=$?
  trap - EXIT INT TERM
  if [ -n "${LEARNER:-}" ]; then
    log "teardown: stopping the cluster (SIGINT: the actors print their summaries)"
    dc stop -t 20 >/dev/null 2>&1
    for c in "${ACTOR0:-}" "${ACTOR1:-}"; do
      [ -n "$c" ] && logs "$c" | grep -E '^actor [0-9]+:' | tail -1 | sed 's/^/  /'
    done
  fi
  if [ -n "${COMIX_TEST_LOGS:-}" ] && [ -n "${LEARNER:-}" ]; then
    mkdir -p "$COMIX_TEST_LOGS"
    for s in learner actor0 actor1; do dc logs --no-color -t "$s" >"$COMIX_TEST_LOGS/$s.log" 2>&1; done
    cp "$WORK/m.jsonl" "$COMIX_TEST_LOGS/metrics.jsonl" 2>/dev/null
    echo "test-compose: logs and metrics in $COMIX_TEST_LOGS"
  fi
  dc down -v --remove-orphans -t 5 >/dev/null 2>&1
  timeout 60 docker rmi "$COMIX_IMAGE" >/dev/null 2>&1
  rm -rf "$WORK"
  exit "$rc"
}
trap teardown EXIT
trap 'exit 143' INT TERM

dump() {
  echo "---- last system record"
  echo "$S"
  for c in "$LEARNER" "$ACTOR0" "$ACTOR1"; do
    echo "---- $(docker inspect -f '{{.Name}} {{.State.Status}} exit={{.State.ExitCode}}' "$c") (log tail)"
    logs "$c" | tail -15
  done
}
die() {
  echo "test-compose: FAILED: $*"
  dump
  exit 1
}
check() { # check OK_CONDITION_RESULT MESSAGE
  if [ "$1" = 1 ]; then log "ok: $2"; else log "NOT OK: $2"; FAILED+=("$2"); fi
}

cat >"$WORK/q.py" <<'EOF'
# Summarise the learner's metrics.jsonl as one JSON object (the last system record's counters,
# per-actor acting versions from episode records, the longest gap between system records).
import json, sys
path, since = sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else None
system, acted = [], {}
for line in open(path):
    try:
        r = json.loads(line)
    except ValueError:
        continue  # a line cut short by a kill
    if r.get("kind") == "system":
        system.append(r)
    elif r.get("kind") == "episode" and "actor" in r and "lag/episode" in r:
        # The version that acted: at least updates - weights_every + 2 - lag; weights_every = 2.
        a = str(int(r["actor"]))
        acted[a] = int(max(acted.get(a, 0), r["updates"] - r["lag/episode"]))
out = {"n": len(system), "acted": acted}
if system:
    s = system[-1]
    g = lambda k: s.get(k, 0)
    out.update(updates=s["updates"], env_steps=s["env_steps"], wall=s["wall_s"], version=int(g("system/weights_version")),
               actors=int(g("system/actors")), a0=int(g("system/actor_0_env_steps")), a1=int(g("system/actor_1_env_steps")),
               too_old=int(g("system/too_old")), unknown_epoch=int(g("system/unknown_epoch")), decode_errors=int(g("system/decode_errors")),
               shape_errors=int(g("system/shape_errors")), seq_gaps=int(g("system/seq_gaps")), backlog_dropped=int(g("system/backlog_dropped")),
               received=int(g("system/chunks_received")))
    resumed = [r for r in system if r.get("system/weights_version", 0) >= 2 ** 40]
    out["resumed_min_updates"] = min((r["updates"] for r in resumed), default=-1)
    if since is not None:
        walls = [r["wall_s"] for r in system if r["wall_s"] >= since]
        out["max_gap"] = max((b - a for a, b in zip(walls, walls[1:])), default=0.0)
        out["window_updates"] = [r["updates"] for r in system if r["wall_s"] >= since][:1]
print(json.dumps(out))
EOF
# S: the learner's metrics now (optionally with the longest record gap since learner wall $1).
S='{}'
poll() {
  if timeout 20 docker cp "$LEARNER:/runs/$COMIX_RUN/metrics.jsonl" "$WORK/m.jsonl" 2>/dev/null; then
    S=$(python3 "$WORK/q.py" "$WORK/m.jsonl" "$@" 2>/dev/null || echo '{}')
  fi
}
j() { jq -r "$1 // 0" <<<"$S"; }
# wait_for SECONDS WHAT CONDITION... : poll the metrics until CONDITION holds.
wait_for() {
  local limit=$1 what=$2 end
  shift 2
  end=$(($(date +%s) + limit))
  while :; do
    poll
    if eval "$@"; then return 0; fi
    [ "$(date +%s)" -lt "$end" ] || die "waited ${limit} s for: $what"
    sleep 0.5
  done
}
running() { [ "$(docker inspect -f '{{.State.Running}}' "$1" 2>/dev/null)" = true ]; }

log "compose: ${COMPOSE[*]}; project $PROJECT; image $COMIX_IMAGE"
bash deploy/build-image.sh || die "image build"
dc up -d >"$WORK/up.log" 2>&1 || { cat "$WORK/up.log"; die "compose up"; }
LEARNER=$(dc ps -q learner)
ACTOR0=$(dc ps -q actor0)
ACTOR1=$(dc ps -q actor1)
NET=$(docker inspect -f '{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}' "$ACTOR0")
log "cluster up: learner healthy, network $NET"

# ---- 1. both actors stream and act with new weights
log "1. both actors' transitions reach the learner; both act with weights version > 1"
wait_for 120 "data from both actors and episodes acted with version > 1" \
  '[ "$(j .a0)" -gt 0 ] && [ "$(j .a1)" -gt 0 ] && [ "$(j .version)" -gt 1 ] && [ "$(j ".acted[\"0\"]")" -gt 1 ] && [ "$(j ".acted[\"1\"]")" -gt 1 ]'
check 1 "1: actor 0 $(j .a0) env steps, actor 1 $(j .a1) env steps ingested; updates $(j .updates), weights v$(j .version); acted with v>=$(j '.acted["0"]') / v>=$(j '.acted["1"]')"

# ---- 2. kill an actor, the learner keeps going; restart it, it rejoins
log "2. docker kill actor1"
join1=$(nth "$ACTOR1" "node: joined the learner actor=1" 0)
epoch_old=$(field "$join1" epoch)
left0=$(count "$LEARNER" "actor left actor=1 ")
poll
w_kill=$(j .wall)
t_kill=$(now)
timeout 30 docker kill "$ACTOR1" >/dev/null || die "docker kill actor1"
end=$(($(date +%s) + 90))
until [ "$(count "$LEARNER" "actor left actor=1 ")" -gt "$left0" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "the learner did not see actor 1 leave"
  sleep 0.2
done
left_line=$(logs "$LEARNER" | grep -- "actor left actor=1 " | tail -1)
log "   learner saw actor 1 leave after $(secs "$t_kill" "$(ts "$left_line")") s"
poll
u_k=$(j .updates) a0_k=$(j .a0) a1_k=$(j .a1)
wait_for 90 "updates on actor 0's data after actor 1 was killed" \
  '[ "$(j .updates)" -ge $((u_k + 10)) ] && [ "$(j .a0)" -ge $((a0_k + 200)) ]'
poll "$w_kill"
gap_kill=$(printf "%.1f" "$(j .max_gap)")
awk -v g="$gap_kill" 'BEGIN { exit !(g <= 5.0) }' && running "$LEARNER" && ok=1 || ok=0
check $ok "2: with actor 1 down the learner went on: updates $u_k -> $(j .updates), actor 0 $a0_k -> $(j .a0) env steps (actor 1 $a1_k -> $(j .a1): chunks still queued); longest pause between its system records ${gap_kill} s (bound 5 s)"
v_start=$(j .version) a1_s=$(j .a1)
t_start=$(now)
timeout 30 docker start "$ACTOR1" >/dev/null || die "docker start actor1"
end=$(($(date +%s) + 60))
until [ -n "$(nth "$ACTOR1" "node: joined the learner actor=1" 1)" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "restarted actor 1 did not join"
  sleep 0.2
done
join2=$(nth "$ACTOR1" "node: joined the learner actor=1" 1)
epoch_new=$(field "$join2" epoch) v_join=$(field "$join2" version)
t_rejoin_kill=$(secs "$t_start" "$(ts "$join2")")
wait_for 90 "data from the restarted actor 1" '[ "$(j .a1)" -gt $((a1_s + 100)) ]'
t_stream_kill=$(secs "$t_start" "$(now)")
[ "$epoch_new" != "$epoch_old" ] && [ "$v_join" -ge "$v_start" ] && ok=1 || ok=0
check $ok "2: restarted actor 1 rejoined ${t_rejoin_kill} s after docker start with weights v$v_join (learner at v$v_start when started), epoch $epoch_old -> $epoch_new; its data at the learner after ${t_stream_kill} s"
FIGURES+=("actor kill -> docker start -> joined: ${t_rejoin_kill} s (its chunks counted by the learner after ${t_stream_kill} s)")

# ---- 3. cut an actor off the network, then reconnect it
log "3. network cut of actor0 for ${CUT_S} s (docker network disconnect $NET)"
poll
before="$S"
w0=$(j .wall) u0=$(j .updates) a0_c=$(j .a0) a1_c=$(j .a1)
vanished0=$(count "$ACTOR0" "learner vanished")
rejoined0=$(count "$ACTOR0" "rejoined the learner actor=0")
left0=$(count "$LEARNER" "actor left actor=0 ")
joined0=$(count "$LEARNER" "actor joined actor=0 ")
epoch_cut=$(field "$(logs "$ACTOR0" | grep -- "joined the learner actor=0" | tail -1)" epoch)
t_cut=$(now)
timeout 30 docker network disconnect "$NET" "$ACTOR0" || die "network disconnect"
end=$(($(date +%s) + CUT_S))
while [ "$(date +%s)" -lt "$end" ]; do sleep 1; poll; done
poll
u_cut=$(j .updates) a1_cut=$(j .a1)
t_reconnect=$(now)
timeout 30 docker network connect --alias actor0 "$NET" "$ACTOR0" || die "network connect"
t_connected=$(now)
log "   reconnected (docker network connect took $(secs "$t_reconnect" "$t_connected") s); during the cut: updates $u0 -> $u_cut, actor 1 $a1_c -> $a1_cut env steps"
# Back in the run when the learner sees actor 0's token again: with a new epoch when the actor
# noticed the learner's loss and rejoined, or with the same one when its QUIC session survived
# the cut and Zenoh re-declared the token.
end=$(($(date +%s) + 120))
until [ "$(count "$LEARNER" "actor joined actor=0 ")" -gt "$joined0" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "actor 0 did not rejoin after the cut"
  sleep 0.2
done
rj=$(nth "$LEARNER" "actor joined actor=0 " "$joined0")
t_rejoin_cut=$(secs "$t_reconnect" "$(ts "$rj")")
vl=$(nth "$ACTOR0" "learner vanished" "$vanished0")
[ -n "$vl" ] && t_vanish=$(secs "$t_cut" "$(ts "$vl")") || t_vanish="?"
poll
a0_r=$(j .a0)
wait_for 90 "data from actor 0 after the cut" '[ "$(j .a0)" -gt $((a0_r + 100)) ]'
t_stream_cut=$(secs "$t_reconnect" "$(now)")
ll=$(logs "$LEARNER" | grep -- "actor left actor=0 " | sed -n "$((left0 + 1))p")
[ -n "$ll" ] && t_left=$(secs "$t_cut" "$(ts "$ll")") || t_left="?"
poll "$w0"
gap=$(printf "%.1f" "$(j .max_gap)")
d() { echo $(($(jq -r ".$1" <<<"$S") - $(jq -r ".$1" <<<"$before"))); }
counters="too old +$(d too_old), unknown epoch +$(d unknown_epoch), decode errors +$(d decode_errors), shape errors +$(d shape_errors), seq gaps +$(d seq_gaps), backlog dropped +$(d backlog_dropped)"
log "   counters over the cut: $counters"
log "   actor 0 saw the learner vanish ${t_vanish} s after the cut; the learner saw actor 0 leave after ${t_left} s"
running "$ACTOR0" && ok=1 || ok=0
check $ok "3: actor 0 back in the run ${t_rejoin_cut} s after the reconnect (epoch $epoch_cut -> $(field "$rj" epoch)); its data at the learner after ${t_stream_cut} s"
awk -v g="$gap" 'BEGIN { exit !(g <= 5.0) }' && [ "$u_cut" -ge $((u0 + 3)) ] && running "$LEARNER" && ok=1 || ok=0
check $ok "3: the learner went on during the cut: updates $u0 -> $u_cut in ${CUT_S} s, longest pause between its system records ${gap} s (bound 5 s)"
[ "$(d decode_errors)" = 0 ] && [ "$(docker inspect -f '{{.RestartCount}}' "$LEARNER" "$ACTOR0" "$ACTOR1" | sort -u)" = 0 ] && ok=1 || ok=0
check $ok "3: nothing crashed (restart counts 0) and no decode errors"
FIGURES+=("network cut ${CUT_S} s -> reconnect -> rejoined: ${t_rejoin_cut} s, of which docker network connect $(secs "$t_reconnect" "$t_connected") s (data at the learner after ${t_stream_cut} s; learner's longest pause ${gap} s)")

# ---- 4. kill the learner, restart it from its checkpoint
log "4. docker kill learner"
poll
u_kill=$(j .updates)
v0=$(count "$ACTOR0" "learner vanished") v1=$(count "$ACTOR1" "learner vanished")
r0=$(count "$ACTOR0" "rejoined the learner actor=0") r1=$(count "$ACTOR1" "rejoined the learner actor=1")
resumed0=$(count "$LEARNER" "resumed from checkpoint")
t_kill=$(now)
timeout 30 docker kill "$LEARNER" >/dev/null || die "docker kill learner"
end=$(($(date +%s) + 30))
until [ "$(count "$ACTOR0" "learner vanished")" -gt "$v0" ] && [ "$(count "$ACTOR1" "learner vanished")" -gt "$v1" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "the actors did not notice the learner's death"
  sleep 0.2
done
log "   both actors saw the learner vanish within $(secs "$t_kill" "$(now)") s; restarting it in 2 s"
sleep 2
t_start=$(now)
timeout 30 docker start "$LEARNER" >/dev/null || die "docker start learner"
end=$(($(date +%s) + 60))
until [ "$(count "$LEARNER" "resumed from checkpoint")" -gt "$resumed0" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "the learner did not resume from its checkpoint"
  sleep 0.2
done
res=$(logs "$LEARNER" | grep "resumed from checkpoint" | tail -1)
u_res=$(field "$res" updates)
end=$(($(date +%s) + 120))
until [ "$(count "$ACTOR0" "rejoined the learner actor=0")" -gt "$r0" ] && [ "$(count "$ACTOR1" "rejoined the learner actor=1")" -gt "$r1" ]; do
  [ "$(date +%s)" -lt "$end" ] || die "the actors did not rejoin the restarted learner"
  sleep 0.2
done
j0=$(nth "$ACTOR0" "rejoined the learner actor=0" "$r0")
j1=$(nth "$ACTOR1" "rejoined the learner actor=1" "$r1")
t0s=$(ts "$j0") t1s=$(ts "$j1")
t_rejoin_learner=$(secs "$t_start" "$(awk -v a="$t0s" -v b="$t1s" 'BEGIN { print (a > b) ? a : b }')")
up_line=$(logs "$LEARNER" | grep "learner up" | tail -1)
t_up=$(secs "$t_start" "$(ts "$up_line")")
wait_for 120 "updates of the resumed learner" '[ "$(j .resumed_min_updates)" -ge 0 ] && [ "$(j .updates)" -gt $((u_res + 5)) ]'
t_updates=$(secs "$t_start" "$(now)")
[ "$u_res" -ge $((u_kill - CKPT_EVERY)) ] && [ "$u_res" -gt 0 ] && [ "$(j .resumed_min_updates)" -ge "$u_res" ] &&
  [ "$(field "$j0" version)" -ge "$RESUMED" ] && [ "$(field "$j1" version)" -ge "$RESUMED" ] && ok=1 || ok=0
check $ok "4: learner killed at >= $u_kill updates resumed from its checkpoint at $u_res (every $CKPT_EVERY); both actors rejoined ${t_rejoin_learner} s after docker start (learner up after ${t_up} s) with weights v$(field "$j0" version) / v$(field "$j1" version); updates $(j .updates) (resumed records start at $(j .resumed_min_updates)) ${t_updates} s after the start"
FIGURES+=("learner kill -> docker start -> both actors rejoined: ${t_rejoin_learner} s (learner up ${t_up} s, updating again after ${t_updates} s; resumed at update $u_res of >= $u_kill)")

# ---- health at the end
end=$(($(date +%s) + 60))
until [ "$(docker inspect -f '{{.State.Health.Status}}' "$LEARNER" "$ACTOR0" "$ACTOR1" | sort -u)" = healthy ]; do
  [ "$(date +%s)" -lt "$end" ] || break
  sleep 1
done
h=$(docker inspect -f '{{.State.Health.Status}}' "$LEARNER" "$ACTOR0" "$ACTOR1" | tr '\n' ' ')
[ "$h" = "healthy healthy healthy " ] && ok=1 || ok=0
check $ok "health checks at the end: learner, actor0, actor1: $h"

echo "== figures (test-compose.sh, $(($(date +%s) - T0)) s in all)"
for f in "${FIGURES[@]}"; do echo "  $f"; done
if [ "${#FAILED[@]}" -gt 0 ]; then
  echo "test-compose: FAILED (${#FAILED[@]}):"
  for f in "${FAILED[@]}"; do echo "  $f"; done
  exit 1
fi
echo "test-compose: all checks passed"
