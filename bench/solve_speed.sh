#!/bin/bash
# Time per rollout step of plain CConv and of an energy model, for two rivulet binaries
# taking turns (the machine is shared and noisy: compare the ratios within each run).
#
#   bench/solve_speed.sh OLD NEW ENERGY_MODEL DATA [SCENES] [ROUNDS]
set -eu
old=$1; new=$2; model=$3; data=$4; scenes=${5:-2}; rounds=${6:-3}
echo "| round | binary | CConv ms per step | energy ms per step (ratio) | err_n1 | whole_seq |"
echo "|---|---|---|---|---|---|"
for round in $(seq 1 "$rounds"); do
  for b in "$old" "$new"; do
    t=$("$b" compare --threads 1 --models default-cconv "$model" --data "$data" \
      --scenes "$scenes" 2>/dev/null)
    ms=$(echo "$t" | grep "ms per step" | awk -F'|' '{print $3 "|" $4}')
    e1=$(echo "$t" | grep "err_n1" | awk -F'|' '{print $4}')
    ws=$(echo "$t" | grep "whole_seq" | awk -F'|' '{print $4}')
    echo "| $round | $b |$ms|$e1|$ws|"
  done
done
