#!/usr/bin/env bash
# Chaos test of lagnet's supervision (issue 12, item 8): run a graph as
# processes N times and kill -9 one of its processes (a node, the
# recorder or the launcher itself) at a random moment of each run, then
# report, per kill and in total:
#   - orphans: processes of the run still alive 10 s after the kill;
#   - files left: the run's shared memory and iceoryx2 files after the run
#     (after `lagnet clean` when the launcher itself was killed, which is
#     the documented recovery);
#   - the verdict: a run whose node or recorder was killed before its end
#     must say "failed";
#   - the recording: `lagnet export` must read it (to its last complete
#     chunk when its recorder was killed).
#
# Usage: scripts/chaos.sh [kills] [graph]   (after cargo build --release --workspace)
# Default: 100 kills of launch/graphs/mrrc_manipulator.toml, 6 s simulated at
# its speed (0.6 s of wall time a run). Exit code 1 if any check fails.
set -uo pipefail
cd "$(dirname "$0")/.."
N=${1:-100}
GRAPH=${2:-launch/graphs/mrrc_manipulator.toml}
LAGNET=target/release/lagnet
WORK=$(mktemp -d /tmp/lagnet-chaos.XXXXXX)
[ -x "$LAGNET" ] || { echo "build first: cargo build --release --workspace" >&2; exit 2; }

pids_of_run() { pgrep -f -- "--run $1( |$)" || true; }
files_of_run() {
  local n=0
  n=$(( $(ls /dev/shm 2>/dev/null | grep -c "^lagnet_$1_") ))
  [ -d "/tmp/iceoryx2/lagnet/$1" ] && n=$(( n + $(find "/tmp/iceoryx2/lagnet/$1" -type f | wc -l) ))
  echo "$n"
}

declare -A victims
orphans=0 left=0 wrong=0 unreadable=0
printf '%-4s %-12s %-8s %-8s %-8s %-10s %s\n' kill victim at_s orphans files verdict recording
for i in $(seq 1 "$N"); do
  run="chaos$$x$i"
  out="$WORK/$i"
  "$LAGNET" run "$GRAPH" --quiet --run-id "$run" --out "$out" --duration 6 >"$WORK/$i.out" 2>"$WORK/$i.err" &
  launcher=$!
  # wait until the graph is up (4 nodes + recorder), at most 10 s
  for _ in $(seq 1 200); do
    [ "$(pids_of_run "$run" | wc -l)" -ge 5 ] && break
    sleep 0.05
  done
  at=$(python3 -c "import random; print(round(random.uniform(0.05, 0.55), 3))")
  sleep "$at"
  mapfile -t procs < <(pids_of_run "$run")
  procs+=("$launcher")
  victim_pid=${procs[$((RANDOM % ${#procs[@]}))]}
  if [ "$victim_pid" = "$launcher" ]; then
    victim=launcher
  else
    victim=$(tr '\0' ' ' <"/proc/$victim_pid/cmdline" 2>/dev/null | sed -n 's/.*--node \([^ ]*\).*/\1/p')
    [ -z "$victim" ] && victim=recorder
  fi
  victims[$victim]=$(( ${victims[$victim]:-0} + 1 ))
  kill -9 "$victim_pid" 2>/dev/null
  wait "$launcher" 2>/dev/null
  # the nodes notice a dead launcher within a tick or two
  for _ in $(seq 1 100); do
    [ -z "$(pids_of_run "$run")" ] && break
    sleep 0.1
  done
  o=$(pids_of_run "$run" | wc -l)
  [ "$victim" = launcher ] && "$LAGNET" clean >/dev/null 2>&1
  f=$(files_of_run "$run")
  verdict=-
  if [ -f "$out/summary.json" ]; then
    verdict=$(jq -r '.verdict.verdict' "$out/summary.json")
    # a kill that landed after the run's end changes nothing
    if [ "$victim" != launcher ] && [ "$verdict" != failed ] && ! grep -q "exit code 0" <<<"$(jq -r ".nodes[] | select(.name == \"$victim\") | .exit_status" "$out/summary.json")"; then
      wrong=$((wrong + 1)); verdict="$verdict(WRONG)"
    fi
  elif [ "$victim" != launcher ]; then
    wrong=$((wrong + 1)); verdict="none(WRONG)"
  fi
  rec=-
  if [ -f "$out/recording.mcap" ]; then
    if "$LAGNET" export "$out" --csv >/dev/null 2>"$WORK/$i.export"; then
      grep -q recovered "$WORK/$i.export" && rec=recovered || rec=complete
    else
      rec=UNREADABLE; unreadable=$((unreadable + 1))
    fi
  fi
  orphans=$((orphans + o)); left=$((left + f))
  printf '%-4s %-12s %-8s %-8s %-8s %-10s %s\n' "$i" "$victim" "$at" "$o" "$f" "$verdict" "$rec"
done
echo
echo "kills: $N  victims: $(for k in "${!victims[@]}"; do printf '%s=%s ' "$k" "${victims[$k]}"; done)"
echo "orphans: $orphans  files left: $left  wrong verdicts: $wrong  unreadable recordings: $unreadable"
rm -rf "$WORK"
[ $((orphans + left + wrong + unreadable)) -eq 0 ]
