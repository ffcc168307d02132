#!/bin/bash
# copy the rows' records into the repository every 5 min (results -> docs/records/<row>, results-val -> val-<row>)
W=/work/m/w35; R=/work/main/docs/records
while true; do
  for d in $W/results/*/ $W/results-val/*/; do
    [ -f $d/episodes.jsonl ] || continue
    n=$(basename $d); case $d in *results-val*) n=val-$n;; esac
    mkdir -p $R/$n; cp $d/config.json $d/episodes.jsonl $R/$n/ 2>/dev/null; [ -f $d/summary.json ] && cp $d/summary.json $R/$n/
  done
  sleep 300
done
