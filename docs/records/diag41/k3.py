"""Session 41: a part-run two-arm row, per task, paired by seed (only (task, seed) pairs that have both arms)."""
import json
import sys
from collections import defaultdict

rs = [json.loads(line) for line in open(sys.argv[1] + "/episodes.jsonl")]
by = defaultdict(dict)
for r in rs:
    by[(r["task"], r["seed"])][r["arm"]] = r["success"]
pairs = {k: v for k, v in by.items() if len(v) == 2}
tot = [0, 0, 0, 0]
for t in dict.fromkeys(k[0] for k in pairs):
    ks = [k for k in pairs if k[0] == t]
    b = sum(pairs[k]["base"] for k in ks)
    d = sum(pairs[k]["dynawm"] for k in ks)
    w = sum(pairs[k]["dynawm"] and not pairs[k]["base"] for k in ks)
    lo = sum(pairs[k]["base"] and not pairs[k]["dynawm"] for k in ks)
    print(f"{t}: {len(ks)} pairs, base {b}, + DynaWM {d} (won {w}, lost {lo})")
    tot = [tot[0] + len(ks), tot[1] + b, tot[2] + d, tot[3] + w - lo]
print(f"all: {tot[0]} pairs, base {tot[1]}, + DynaWM {tot[2]}")
