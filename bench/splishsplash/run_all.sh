#!/usr/bin/env bash
# Reruns every measurement in docs/reference-solver.md, one run at a time (they must not overlap on a 2-core box).
# Usage: bash bench/splishsplash/run_all.sh [REPEATS]     results go to bench/splishsplash/results/
# Before each run it waits (up to QUIET_WAIT_S, default 900 s) until the machine is >= 90 % idle,
# because other jobs (e.g. cargo builds) on the same cores distort the timings; each result JSON
# records the contention it saw anyway (cpu_contention.other_cores_busy). With MAX_OTHER=0.15
# a run whose other_cores_busy exceeded 0.15 is repeated, up to ATTEMPTS times in all (the last
# attempt is kept either way). RES_DIR picks the output folder (default results/); ONLY=REGEX
# runs only the runs whose name matches.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
res="${RES_DIR:-$here/results}"
max_other="${MAX_OTHER:-}"
attempts="${ATTEMPTS:-1}"
reps="${1:-1}"
quiet_wait="${QUIET_WAIT_S:-900}"
mkdir -p "$res"

idle_frac() { # machine idle fraction over 3 s
  local a b
  a=($(head -1 /proc/stat)); sleep 3; b=($(head -1 /proc/stat))
  local tot=0 i
  for i in 1 2 3 4 5 6 7 8; do tot=$((tot + b[i] - a[i])); done
  local idle=$(( (b[4] - a[4]) + (b[5] - a[5]) ))
  echo $(( 100 * idle / (tot > 0 ? tot : 1) ))
}
wait_quiet() {
  local t0=$SECONDS f
  while :; do
    f=$(idle_frac)
    if [ "$f" -ge "${QUIET_IDLE_PCT:-90}" ]; then return; fi
    if [ $((SECONDS - t0)) -ge "$quiet_wait" ]; then echo "   (machine still busy: ${f}% idle; running anyway)" >&2; return; fi
  done
}
run() { # name, args...
  local name="$1"; shift
  if [ -n "${ONLY:-}" ] && ! [[ "$name" =~ $ONLY ]]; then return; fi
  local r sfx
  for r in $(seq 1 "$reps"); do
    sfx=""; [ "$reps" -gt 1 ] && sfx="_r$r"
    local a other
    for a in $(seq 1 "$attempts"); do
      wait_quiet
      echo "== $name$sfx $(date +%T) attempt $a" >&2
      python3 "$here/dam_break.py" --seconds 2 --out "$(mktemp -d)" --json "$res/$name$sfx.json" "$@" >/dev/null
      [ -z "$max_other" ] && break
      other=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['cpu_contention']['other_cores_busy'])" "$res/$name$sfx.json")
      echo "   other_cores_busy=$other" >&2
      python3 -c "import sys; sys.exit(0 if float(sys.argv[1]) <= float(sys.argv[2]) else 1)" "$other" "$max_other" && break
    done
  done
}
# main runs: Akinci boundaries, Standard (explicit) and Weiler 2018 (implicit) viscosity, 1 and 2 threads
run akinci_standard_t1   --threads 1 --boundary akinci --viscosity-method standard \
    --save-positions "$res/positions_akinci_standard" --save-boundary "$res/boundary_akinci.npy"
run akinci_standard_t2   --threads 2 --boundary akinci --viscosity-method standard
run akinci_weiler2018_t1 --threads 1 --boundary akinci --viscosity-method weiler2018 \
    --save-positions "$res/positions_akinci_weiler2018"
run akinci_weiler2018_t2 --threads 2 --boundary akinci --viscosity-method weiler2018
# for information
run volumemap_standard_t1 --threads 1 --boundary volume-map --viscosity-method standard
reps=1
run info_akinci_standard_cfl1_t1 --threads 1 --boundary akinci --viscosity-method standard --cfl-factor 1
run info_akinci_standard_cfl1_maxerr0.01_t1 --threads 1 --boundary akinci --viscosity-method standard \
    --cfl-factor 1 --max-error 0.01
python3 "$here/summarize.py" "$res"/*.json > "$res/summary.md"
cat "$res/summary.md"
