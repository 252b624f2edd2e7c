#!/usr/bin/env bash
# Soak: a cluster run over the secured bus (QUIC with mutual TLS, passwords, the learner's ACL) whose
# actors are SIGKILLed in turn every KILL_EVERY seconds and restarted, and whose learner is
# SIGKILLed once and restarted with --resume (ARCHITECTURE.md, "Reliability"). Prints, and
# writes to <run>/soak.tsv, when each process was started and when it was back in the run.
#
#   bash deploy/soak.sh NAME [--set KEY=VALUE …]     (the rest goes to learner and actors)
#
# Environment: COMIX (the binary, default target/release/comix), CONFIG (default: the embedded
# Switch preset), ACTORS (2), KILL_EVERY (120 s), LEARNER_KILL_AT (900 s after the start),
# RUNS (runs), PORT (a free one). KILL_EVERY=0 LEARNER_KILL_AT=0 kill nothing: the undisturbed
# run to compare with, launched the same way. Then `comix summarize runs/NAME runs/OTHER`.
set -euo pipefail

NAME=${1:?usage: soak.sh NAME [--set KEY=VALUE …]}
shift
COMIX=${COMIX:-target/release/comix}
ACTORS=${ACTORS:-2}
KILL_EVERY=${KILL_EVERY:-120}
LEARNER_KILL_AT=${LEARNER_KILL_AT:-900}
RUNS=${RUNS:-runs}
PORT=${PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])' 2>/dev/null || echo 17447)}
EP="quic/127.0.0.1:$PORT"
RUN="$RUNS/$NAME"
cfg=(--set "name=$NAME")
[[ -n "${CONFIG:-}" ]] && cfg=(--config "$CONFIG" "${cfg[@]}")
cfg+=("$@")

[[ -e "$RUN" ]] && { echo "soak: $RUN exists; pick another NAME" >&2; exit 2; }
LOGS="$RUNS/$NAME-soak"
mkdir -p "$LOGS"
SECRETS="$LOGS/secrets"
"$COMIX" secrets --out "$SECRETS" --actors "$ACTORS" --host 127.0.0.1 >/dev/null

now() { date +%s.%N; }
T0=$(now)
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
log() { echo "[$(since "$T0") s] $*" >&2; }

declare -a APID
LPID=
start_learner() { # $1: extra flags
    "$COMIX" learner "${cfg[@]}" --runs "$RUNS" --listen "$EP" --secrets "$SECRETS" --quiet $1 \
        >>"$LOGS/learner.log" 2>&1 &
    LPID=$!
}
start_actor() { # $1: id
    "$COMIX" actor "${cfg[@]}" --learner "$EP" --id "$1" --secrets "$SECRETS" \
        >>"$LOGS/actor-$1.log" 2>&1 &
    APID[$1]=$!
}
# Seconds until the n-th line matching $2 appears in $1 (bounded by 120 s); "-" if never.
back_after() { # $1: log, $2: pattern, $3: count before the restart, $4: start time
    local deadline=$(( $(date +%s) + 120 ))
    while (( $(date +%s) < deadline )); do
        if (( $(grep -c -- "$2" "$1" || true) > $3 )); then since "$4"; return; fi
        sleep 0.1
    done
    echo "-"
}
alive() { kill -0 "$1" 2>/dev/null; }
cleanup() {
    for p in "${APID[@]}" $LPID; do kill -INT "$p" 2>/dev/null || true; done
}
trap cleanup EXIT

TSV="$LOGS/soak.tsv"
printf 'at_s\tevent\tprocess\tback_after_s\n' >"$TSV"
record() { printf '%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$4" | tee -a "$TSV" >&2; }

start_learner ""
for ((k = 0; k < ACTORS; k++)); do start_actor "$k"; done
log "learner $LPID and $ACTORS actors up on $EP; killing an actor every $KILL_EVERY s, the learner at $LEARNER_KILL_AT s"

next_kill=$KILL_EVERY
victim=0
learner_killed=0
while alive "$LPID"; do
    sleep 1
    t=$(since "$T0")
    if (( learner_killed == 0 && LEARNER_KILL_AT > 0 )) && awk -v t="$t" -v at="$LEARNER_KILL_AT" 'BEGIN { exit !(t >= at) }'; then
        declare -a before
        for ((k = 0; k < ACTORS; k++)); do before[$k]=$(grep -c "rejoined the learner" "$LOGS/actor-$k.log" || true); done
        kill -KILL "$LPID"; wait "$LPID" 2>/dev/null || true
        sleep 1
        at=$(now)
        start_learner "--resume"
        for ((k = 0; k < ACTORS; k++)); do
            record "$t" "learner killed, restarted --resume" "actor $k" "$(back_after "$LOGS/actor-$k.log" "rejoined the learner" "${before[$k]}" "$at")"
        done
        learner_killed=1
        continue
    fi
    if (( KILL_EVERY > 0 )) && alive "$LPID" && awk -v t="$t" -v at="$next_kill" 'BEGIN { exit !(t >= at) }'; then
        pid=${APID[$victim]}
        if alive "$pid"; then
            n=$(grep -c "joined the learner" "$LOGS/actor-$victim.log" || true)
            kill -KILL "$pid"; wait "$pid" 2>/dev/null || true
            sleep 1
            at=$(now)
            start_actor "$victim"
            record "$t" "actor killed, restarted" "actor $victim" "$(back_after "$LOGS/actor-$victim.log" "joined the learner" "$n" "$at")"
        fi
        victim=$(( (victim + 1) % ACTORS ))
        next_kill=$(awk -v a="$next_kill" -v b="$KILL_EVERY" 'BEGIN { print a + b }')
    fi
done
wait "$LPID" 2>/dev/null || true
for p in "${APID[@]}"; do wait "$p" 2>/dev/null || true; done
trap - EXIT
log "run over: $RUN (rejoin times in $TSV)"
