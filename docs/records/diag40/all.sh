#!/bin/bash
# Session 40: rebuild the held base (rebuild.sh), put the recorded rows back where they ran (so they resume as
# finished, or from where they stopped), then session 39's chain5: fine's cache, DynaWM, the validation pick,
# K = 3; then coarse's. Copies of these scripts are in docs/records/diag40; run them from /work/m/exp40 (the logs).
set -u
W=/work/m/w35; R=/work/main/docs/records
mkdir -p /work/m/exp39
[ -f /work/m/exp39/chain5.sh ] || cp $R/diag39/chain5.sh /work/m/exp39/
$(dirname "$0")/rebuild.sh || exit 1
mkdir -p $W/results $W/results-val
for row in perceived-fine-held-release-K0 perceived-coarse-held-release-K0 dheld-perceived-fine-K0; do
  [ -f $W/results/$row/episodes.jsonl ] || cp -r $R/$row $W/results/$row
done
for row in dheld-fine-K0 dheld-fine-waithist-K0; do
  [ -f $W/results-val/$row/episodes.jsonl ] || cp -r $R/val-$row $W/results-val/$row
done
cd /work/m/exp39 && ./chain5.sh >> chain5.log 2>&1
