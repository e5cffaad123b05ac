#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 60) with a 2 GiB RSS limit and a 10 s
# per-input timeout, JOBS at a time (default 1, one after another), and prints one line per
# target: executions, corpus size, and whether it found anything.  Each target's full log is
# kept in LOGDIR (default a fresh temporary folder, printed first).
# New corpus entries go to fuzz/corpus/TARGET (minimise with `cargo fuzz cmin` before
# committing); crashes go to fuzz/artifacts/TARGET.  Needs nightly and cargo-fuzz.
#   fuzz/run_all.sh 1800                   # 30 minutes per target, one at a time
#   JOBS=4 nice -n 19 fuzz/run_all.sh 1800 # four at a time
set -u
cd "$(dirname "$0")"
seconds=${1:-60}
shift || true
targets=${*:-ply bgeo vtk vtu obj dlf record model scene camera image}
jobs=${JOBS:-1}
logdir=${LOGDIR:-$(mktemp -d)}
mkdir -p "$logdir"
echo "logs in $logdir"

# Build once up front, so parallel runs do not race to build the same targets.
cargo +nightly fuzz build -O || exit 1

run_one() {
    t=$1
    log="$logdir/$t.log"
    start=$(date +%s)
    cargo +nightly fuzz run -O "$t" -- -max_total_time="$seconds" -rss_limit_mb=2048 \
        -max_len=65536 -timeout=10 -print_final_stats=1 >"$log" 2>&1
    rc=$?
    wall=$(($(date +%s) - start))
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    found=$(ls artifacts/"$t" 2>/dev/null | wc -l)
    # One write per target, so the lines of parallel jobs do not interleave.
    report="$t: rc $rc, ${execs:-?} executions in $wall s, corpus $(ls corpus/"$t" | wc -l) files, artifacts $found"
    [ "$rc" -ne 0 ] && report="$report"$'\n'"$(tail -30 "$log")"
    printf '%s\n' "$report"
}

running=0
for t in $targets; do
    if [ "$jobs" -le 1 ]; then
        run_one "$t"
        continue
    fi
    if [ "$running" -ge "$jobs" ]; then
        wait -n
        running=$((running - 1))
    fi
    run_one "$t" &
    running=$((running + 1))
done
wait
