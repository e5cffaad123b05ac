#!/bin/bash
# Time per step of the energy model against CConv, measured three ways that the shared
# machine's drift affects differently (bench/results_solve_speed.md). Each run is
# `BIN --threads 1 compare --models MODEL --data DATA [--scenes N]`; the output is one line
# per run: round, binary, model, seconds (or the timer figures).
#
#   bench/cpu_rounds.sh interleaved OLD NEW DATA [SCENES] [ROUNDS]
#       user CPU time; per round OLD default-cconv, OLD default-energy, NEW default-energy
#   bench/cpu_rounds.sh abba OLD NEW DATA SCENES [ROUNDS]
#       user CPU time; per round cconv, old, new, new, old, cconv (CConv from OLD)
#   bench/cpu_rounds.sh timers OLD_T NEW_T DATA SCENES [ROUNDS]
#       binaries built with bench/solve_phases/*.patch, taking turns on default-energy:
#       the time in solve_dynamics, the wall time, and s = solve / (wall − solve), the
#       solve's share read inside one process
#
# SCENES 0 means all. ROUNDS defaults to 3.
set -eu
mode=$1; old=$2; new=$3; data=$4; scenes=${5:-0}; rounds=${6:-3}
args=(--threads 1 compare --data "$data")
[ "$scenes" != 0 ] && args+=(--scenes "$scenes")
t=$(mktemp)
trap 'rm -f "$t"' EXIT
cpu() { # BIN MODEL ROUND
  /usr/bin/time -o "$t" -f %U "$1" "${args[@]}" --models "$2" > /dev/null 2>&1
  echo "$3 $1 $2 $(cat "$t")"
}
for r in $(seq "$rounds"); do
  case $mode in
    interleaved)
      cpu "$old" default-cconv "$r"; cpu "$old" default-energy "$r"; cpu "$new" default-energy "$r" ;;
    abba)
      cpu "$old" default-cconv "$r"; cpu "$old" default-energy "$r"; cpu "$new" default-energy "$r"
      cpu "$new" default-energy "$r"; cpu "$old" default-energy "$r"; cpu "$old" default-cconv "$r" ;;
    timers)
      for bin in "$old" "$new"; do
        solve=$(/usr/bin/time -o "$t" -f %e "$bin" "${args[@]}" --models default-energy 2>&1 \
          | awk '$1 == "TIMER" && $2 == "total" {print $3}')
        wall=$(cat "$t")
        share=$(awk -v a="$solve" -v b="$wall" 'BEGIN { printf "%.3f", a / (b - a) }')
        echo "$r $bin solve $solve wall $wall s $share"
      done ;;
    *) echo "unknown mode $mode" >&2; exit 2 ;;
  esac
done
