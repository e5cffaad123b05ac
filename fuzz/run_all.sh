#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 60) with a 2 GiB RSS limit, one at a time,
# and prints one line per target: executions, corpus size, and whether it found anything.
# New corpus entries go to fuzz/corpus/TARGET (minimise with `cargo fuzz cmin` before
# committing); crashes go to fuzz/artifacts/TARGET.  Needs nightly and cargo-fuzz.
set -u
cd "$(dirname "$0")"
seconds=${1:-60}
shift || true
targets=${*:-ply bgeo vtk vtu obj dlf record model scene camera image}
for t in $targets; do
    log=$(mktemp)
    cargo +nightly fuzz run -O "$t" -- -max_total_time="$seconds" -rss_limit_mb=2048 \
        -max_len=65536 -print_final_stats=1 >"$log" 2>&1
    rc=$?
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
    found=$(ls artifacts/"$t" 2>/dev/null | wc -l)
    echo "$t: rc $rc, ${execs:-?} executions in ${seconds} s, corpus $(ls corpus/"$t" | wc -l) files, artifacts $found"
    [ "$rc" -ne 0 ] && tail -30 "$log"
    rm -f "$log"
done
